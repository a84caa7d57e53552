"""The state estimator: sources, complementary filter, input hygiene (pure, no I/O)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dfav_fc.core.estimator import Estimator, EstimatorConfig
from dfav_fc.core.frames import quat_from_euler_zyx, rotation_from_euler_zyx
from sim_bridge.sensors import SensorConfig, SensorModel

G = 9.8


def imu_for(est: Estimator, sm: SensorModel, t_us: int, x: np.ndarray) -> bool:
    sf = rotation_from_euler_zyx(*x[6:9]).T @ np.array([0.0, 0.0, -G])
    s = sm.highres_imu(t_us, x, sf)
    return est.on_highres_imu(t_us, (s.xacc, s.yacc, s.zacc), (s.xgyro, s.ygyro, s.zgyro),
                              (s.xmag, s.ymag, s.zmag))


def test_quaternion_and_position_give_the_state_predicted_to_the_query_time():
    est = Estimator()
    q = quat_from_euler_zyx(0.1, -0.2, 0.3)
    assert est.on_local_position_ned(1_000_000, (1.0, 2.0, -3.0), (1.0, 0.0, -0.5))
    assert est.on_attitude_quaternion(1_000_000, tuple(q), (0.01, 0.02, 0.03))
    e = est.estimate(1_010_000)
    assert e.valid and e.attitude_source == "quaternion"
    assert np.allclose(e.x[0:3], [1.01, 2.0, -3.005]) and np.allclose(e.x[3:6], [1, 0, -0.5])
    assert np.allclose(e.x[6:9], [0.1, -0.2, 0.3]) and np.allclose(e.x[9:12], [.01, .02, .03])
    late = est.estimate(1_200_000)
    assert not late.valid and "position" in late.reason


def test_without_quaternions_the_filter_converges_to_tilt_and_heading():
    est = Estimator()
    sm = SensorModel(SensorConfig(seed=3))
    x = np.zeros(12)
    x[6:9] = [0.15, -0.1, 1.2]
    # seed the filter with a wrong attitude, then only IMU + position
    est.on_attitude_quaternion(0, tuple(quat_from_euler_zyx(-0.1, 0.2, -0.4)), (0, 0, 0))
    for k in range(1, 2001):
        t = k * 10_000
        imu_for(est, sm, t, x)
        if k % 2 == 0:
            est.on_local_position_ned(t, (0.0, 0.0, -5.0), (0.0, 0.0, 0.0))
    e = est.estimate(2001 * 10_000 - 10_000)
    assert e.valid and e.attitude_source == "filter"
    assert np.allclose(e.x[6:8], [0.15, -0.1], atol=0.01)
    assert abs(e.x[8] - 1.2) < 0.03


def test_initial_attitude_from_the_imu_alone():
    est = Estimator()
    sm = SensorModel(SensorConfig.noiseless())
    x = np.zeros(12)
    x[6:9] = [0.2, 0.1, -2.0]
    imu_for(est, sm, 0, x)
    est.on_local_position_ned(0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    e = est.estimate(0)
    assert e.valid and np.allclose(e.x[6:9], [0.2, 0.1, -2.0], atol=1e-6)


def test_rejects_non_finite_implausible_duplicate_reordered_and_jumps():
    est = Estimator()
    good = ((0.0, 0.0, -G), (0.0, 0.0, 0.0), (0.2, 0.0, 0.4))
    assert est.on_highres_imu(100_000, *good)
    assert not est.on_highres_imu(110_000, (math.nan, 0, 0), (0, 0, 0))
    assert not est.on_highres_imu(110_000, (0, 0, -G), (0, math.inf, 0))
    assert not est.on_highres_imu(110_000, (0, 0, -G), (0, 100.0, 0))
    assert not est.on_highres_imu(100_000, *good)                       # duplicate
    assert not est.on_highres_imu(90_000, *good)                        # reordered
    assert not est.on_highres_imu(100_000 + 11_000_000, *good)          # 11 s jump
    assert est.on_highres_imu(110_000, *good)
    assert not est.on_local_position_ned(0, (math.nan, 0, 0), (0, 0, 0))
    assert not est.on_local_position_ned(0, (1e9, 0, 0), (0, 0, 0))
    assert not est.on_attitude_quaternion(0, (0.0, 0.0, 0.0, 0.1), (0, 0, 0))
    assert not est.on_attitude_quaternion(0, (1.0, math.nan, 0.0, 0.0), (0, 0, 0))
    r = est.stats()["rejected"]
    assert r == {"imu_non_finite": 2, "imu_implausible": 1, "imu_duplicate": 1,
                 "imu_reordered": 1, "imu_jump": 1, "position_non_finite": 1,
                 "position_implausible": 1, "attitude_implausible": 1,
                 "attitude_non_finite": 1}


def test_a_restarted_vehicle_timeline_is_followed_after_consistent_samples():
    est = Estimator()
    good = ((0.0, 0.0, -G), (0.0, 0.0, 0.0), None)
    for k in range(10):
        est.on_highres_imu(50_000_000 + k * 10_000, *good)
    for k in range(19):
        assert not est.on_highres_imu(k * 10_000, *good)
    est.on_highres_imu(19 * 10_000, *good)          # the 20th consistent one resets
    assert est.timeline_resets == 1
    assert est.on_highres_imu(20 * 10_000, *good)


@pytest.mark.parametrize("seed", range(3))
def test_random_garbage_never_makes_a_non_finite_estimate(seed):
    rng = np.random.default_rng(seed)
    est = Estimator()
    vals = [0.0, -0.0, 1.0, math.nan, math.inf, -math.inf, 1e30, -1e-30, 3.4e38]
    for _ in range(3000):
        kind = rng.integers(3)
        t = int(rng.integers(0, 2**40))
        pick = [float(rng.choice(vals)) if rng.random() < 0.3 else float(rng.normal(0, 50))
                for _ in range(10)]
        if kind == 0:
            est.on_highres_imu(t, tuple(pick[0:3]), tuple(pick[3:6]), tuple(pick[6:9]))
        elif kind == 1:
            est.on_local_position_ned(t, tuple(pick[0:3]), tuple(pick[3:6]))
        else:
            est.on_attitude_quaternion(t, tuple(pick[0:4]), tuple(pick[4:7]))
        e = est.estimate(t)
        assert np.all(np.isfinite(e.x))


# ---------------------------------------------------------------------- gates (issue 15)
LEVEL_IMU = ((0.0, 0.0, -G), (0.0, 0.0, 0.0), None)
HOVER = (0.0, 0.0, -2.5)


def _hovering(est: Estimator, t0_us: int, t1_us: int, pos=HOVER) -> None:
    """IMU at 100 Hz, LOCAL_POSITION_NED and attitude at 50 Hz, hovering still at pos."""
    for t in range(t0_us, t1_us, 10_000):
        assert est.on_highres_imu(t, *LEVEL_IMU)
        if t % 20_000 == 0:
            assert est.on_local_position_ned(t, pos, (0.0, 0.0, 0.0))
            assert est.on_attitude_quaternion(t, (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0))


def test_one_position_or_velocity_outlier_is_refused_and_counted():
    est = Estimator()
    _hovering(est, 0, 1_000_000)
    assert est.on_highres_imu(1_000_000, *LEVEL_IMU)
    # 1 km off for one sample (inside the old |p| <= 1e5 m bound): refused.
    assert not est.on_local_position_ned(1_000_000, (1000.0, 0.0, -2.5), (0.0, 0.0, 0.0))
    assert not est.on_local_position_ned(1_000_000, HOVER, (40.0, 0.0, 0.0))
    assert "velocity innovation 40.0 m/s" in est.last_rejection
    r = est.stats()["rejected"]
    assert r["position_innovation"] == 1 and r["velocity_innovation"] == 1
    e = est.estimate(1_000_000)
    assert e.valid and np.allclose(e.x[0:3], HOVER)         # the estimate did not move
    _hovering(est, 1_010_000, 1_200_000)                   # the true samples go on
    assert est.estimate(1_200_000).valid
    # Inside the gate (a real 1 m/s velocity change, 0.5 m step): accepted.
    assert est.on_local_position_ned(1_200_000, (0.5, 0.0, -2.5), (1.0, 0.0, 0.0))


def test_time_jumps_either_way_are_refused_and_do_not_block_the_real_stream():
    est = Estimator()
    _hovering(est, 0, 1_000_000)
    assert not est.on_highres_imu(1_000_000 + 10_000_000, *LEVEL_IMU)   # 10 s ahead
    assert not est.on_highres_imu(1_000_000 + 2_000_000, *LEVEL_IMU)    # 2 s ahead
    assert not est.on_highres_imu(1_000_000 - 5_000_000, *LEVEL_IMU)    # 5 s behind
    # A position stamp 0.9 s ahead of the IMU (within the jump bound): refused, and the
    # stream's stamp is not advanced by it, so the true samples after it are taken.
    assert not est.on_local_position_ned(1_900_000, HOVER, (0.0, 0.0, 0.0))
    assert not est.on_local_position_ned(1_000_000 + 50_000, (900.0, 0, 0), (0.0, 0.0, 0.0))
    _hovering(est, 1_000_000, 1_300_000)
    r = est.stats()["rejected"]
    assert r["imu_jump"] == 2 and r["imu_reordered"] == 1 and r["position_ahead"] == 1
    assert est.timeline_resets == 0 and est.estimate(1_290_000).valid


def test_gates_that_keep_refusing_feed_the_state_loss_failsafe_then_reanchor():
    """A shifted but self-consistent track (the vehicle's own estimate jumped 50 m): refused
    until the estimate goes stale, so the commander's state-loss failsafe fires; after
    gate_reanchor_s of consistent samples the estimator takes the new track (and the
    commander holds where it now is)."""
    from dfav_fc.core.modes import Commander, Mode, VehicleState

    est = Estimator()
    c = Commander()
    shifted = (50.0, 0.0, -2.5)

    def step(t_us: int, pos) -> None:
        _hovering(est, t_us, t_us + 50_000, pos) if pos is HOVER else None
        e = est.estimate(t_us)
        c.update_state(t_us * 1e-6, VehicleState.from_x(e.x, e.valid))
        c.tick(t_us * 1e-6)

    for t in range(0, 1_000_000, 50_000):
        step(t, HOVER)
    assert c.arm(1.0).accepted
    for t in range(1_000_000, 1_500_000, 50_000):
        step(t, HOVER)
    assert c.goto(1.5, HOVER).accepted
    for t in range(1_500_000, 2_000_000, 50_000):
        step(t, HOVER)
    assert c.mode == Mode.HOLD and c.armed
    modes, valid = [], []
    for t in range(2_000_000, 4_000_000, 10_000):
        assert est.on_highres_imu(t, *LEVEL_IMU)
        if t % 20_000 == 0:
            est.on_local_position_ned(t, shifted, (0.0, 0.0, 0.0))
            est.on_attitude_quaternion(t, (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
        if t % 50_000 == 0:
            e = est.estimate(t)
            valid.append(e.valid)
            c.update_state(t * 1e-6, VehicleState.from_x(e.x, e.valid))
            c.tick(t * 1e-6)
            modes.append(c.mode)
    assert c.counters["state_loss_failsafes"] == 1
    assert Mode.FAILSAFE in modes and not all(valid)
    assert est.position_reanchors == 1, (est.stats(), est._gated and est._gated[:2])
    assert est.stats()["rejected"]["position_innovation"] >= 25     # ~1 s of 50 Hz samples
    e = est.estimate(3_990_000)
    assert e.valid and np.allclose(e.x[0:3], shifted)
    assert c.mode == Mode.HOLD and c.armed                         # recovered in the air


def test_each_attitude_message_gives_its_own_euler_angles_once_converted():
    """The Euler angles are converted once per attitude message and shared by the
    estimates until the next one: every estimate has the newest message's angles, to the
    bit of a fresh conversion, also across a reset."""
    from dfav_fc.core.frames import euler_zyx_from_quat

    est = Estimator()
    est.on_local_position_ned(1_000_000, (0.0, 0.0, -1.0), (0.0, 0.0, 0.0))
    for k, ang in enumerate([(0.1, -0.2, 0.3), (0.1, -0.2, 0.3), (-0.4, 0.05, 2.9)]):
        t = 1_000_000 + 20_000 * k
        q = quat_from_euler_zyx(*ang)
        est.on_attitude_quaternion(t, tuple(q), (0.0, 0.0, 0.0))
        want = euler_zyx_from_quat(q / np.linalg.norm(q))
        for dt in (0, 5_000, 10_000):
            np.testing.assert_array_equal(est.estimate(t + dt).x[6:9], want)
    est.reset()
    est.on_local_position_ned(0, (0.0, 0.0, -1.0), (0.0, 0.0, 0.0))
    est.on_attitude_quaternion(0, tuple(quat_from_euler_zyx(0.2, 0.0, 0.0)), (0.0, 0.0, 0.0))
    assert est.estimate(0).x[6] == pytest.approx(0.2)


def _accelerating_flight(est: Estimator, accel_ned: np.ndarray, duration_s: float,
                         pos_noise_m: float = 0.0, seed: int = 0):
    """Level flight at constant NED acceleration: IMU at 100 Hz (its specific force),
    attitude and position at 50 Hz; yields each control instant (20 Hz) with the truth."""
    rng = np.random.default_rng(seed)
    q = quat_from_euler_zyx(0.0, 0.0, 0.4)
    r_nb = rotation_from_euler_zyx(0.0, 0.0, 0.4)
    f_frd = r_nb.T @ (accel_ned - np.array([0.0, 0.0, 9.80665]))
    v0 = np.array([1.0, -0.5, 0.2])
    for k in range(int(duration_s * 100) + 1):
        t = k * 0.01
        t_us = k * 10_000
        pos = v0 * t + 0.5 * accel_ned * t * t
        vel = v0 + accel_ned * t
        assert est.on_highres_imu(t_us, tuple(f_frd), (0.0, 0.0, 0.0))
        if k % 2 == 0:
            assert est.on_attitude_quaternion(t_us, tuple(q), (0.0, 0.0, 0.0))
            noisy = pos + rng.normal(0.0, pos_noise_m, 3)
            assert est.on_local_position_ned(t_us, tuple(noisy), tuple(vel))
        if k % 5 == 4:          # a control instant 10 ms after the newest position, or 0
            t_c = t + 0.01
            yield est.estimate(t_us + 10_000), v0 * t_c + 0.5 * accel_ned * t_c**2, \
                v0 + accel_ned * t_c


def test_velocity_and_position_are_predicted_with_the_accelerometer():
    """A position sample 10 ms old at a control instant (20 Hz on 50 Hz samples): the
    velocity is predicted with the newest specific force in NED plus gravity, not held."""
    a = np.array([2.0, -1.0, -0.5])
    for est_cfg in (EstimatorConfig(), EstimatorConfig(position_filter_s=0.0)):
        errs_v, errs_p = [], []
        for e, pos, vel in _accelerating_flight(Estimator(est_cfg), a, 2.0):
            assert e.valid
            errs_v.append(np.abs(e.x[3:6] - vel).max())
            errs_p.append(np.abs(e.x[0:3] - pos).max())
        # Held, the velocity would be a * 10 ms = 2 cm/s off; predicted, exact.
        assert max(errs_v) < 1e-9 and max(errs_p) < 1e-9


def test_position_filter_halves_the_sample_noise_without_lag():
    a = np.array([1.5, 0.5, -0.3])
    raw, filt = [], []
    for cfg, out in ((EstimatorConfig(position_filter_s=0.0), raw),
                     (EstimatorConfig(), filt)):
        for e, pos, _ in _accelerating_flight(Estimator(cfg), a, 20.0, pos_noise_m=0.01):
            out.append(e.x[0:3] - pos)
    raw, filt = np.asarray(raw)[20:], np.asarray(filt)[20:]
    assert 0.008 < raw.std() < 0.012
    assert filt.std() < 0.55 * raw.std()
    assert np.abs(filt.mean(axis=0)).max() < 0.002        # no lag while accelerating


def test_position_filter_setting_is_checked():
    with pytest.raises(ValueError, match="position_filter_s"):
        EstimatorConfig(position_filter_s=-0.1)
    with pytest.raises(ValueError, match="position_filter_s"):
        EstimatorConfig(position_filter_s=float("nan"))


def test_a_glitched_accelerometer_sample_moves_the_predicted_velocity_by_a_bounded_amount():
    """One IMU sample at the plausibility bound (150 m/s^2) between two positions: the
    prediction uses at most the estimator's acceleration bound (gate_accel_m_s2)."""
    est = Estimator()
    q = quat_from_euler_zyx(0.0, 0.0, 0.0)
    hover = (0.0, 0.0, -9.80665)
    for k in range(10):
        t_us = k * 20_000
        assert est.on_highres_imu(t_us, hover, (0.0, 0.0, 0.0))
        assert est.on_attitude_quaternion(t_us, tuple(q), (0.0, 0.0, 0.0))
        assert est.on_local_position_ned(t_us, (0.0, 0.0, -5.0), (0.0, 0.0, 0.0))
    assert est.on_highres_imu(190_000, (150.0, 0.0, -9.80665), (0.0, 0.0, 0.0))
    e = est.estimate(190_000)
    bound = est.config.gate_accel_m_s2 * 0.01
    assert e.valid and 0.0 < np.linalg.norm(e.x[3:6]) <= bound + 1e-12
