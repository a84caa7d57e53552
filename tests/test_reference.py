"""Reference trajectories: analytic derivatives, flatness signs, paper-form feasibility."""

import math

import numpy as np
import pytest

from dfav_fc.core.frames import euler_rate_matrix, rotation_from_euler_zyx
from dfav_fc.core.reference import (
    FORMS,
    TRAJECTORY_NAMES,
    Helix,
    HelixConfig,
    StraightLevel,
    StraightLevelConfig,
    TakeoffBankTurn,
    TakeoffBankTurnConfig,
    Trajectory,
    TrajectorySample,
    feasibility_report,
    flat_state_input,
    make_trajectory,
    reference_window,
)

MASS_KG = 1.6
G_M_S2 = 9.8
THRUST_MAX_N = 2 * MASS_KG * G_M_S2
TILT_MAX_RAD = math.pi / 4  # the paper's |phi|, |theta| <= pi/4
E3 = np.array([0.0, 0.0, 1.0])

ALL = [(name, form) for name in TRAJECTORY_NAMES for form in FORMS]
# A tilted, yawed, time-varying case so every flatness term (incl. r) is exercised.
YAWED = [("helix", {"yaw_rad": 0.7}), ("takeoff_bank_turn", {"yaw_rad": -2.5})]


def _times(n: int = 25, seed: int = 1) -> np.ndarray:
    return np.random.default_rng(seed).uniform(0.0, 10.0, n)


def _fd(f, t: float, h: float) -> np.ndarray:
    return (f(t + h) - f(t - h)) / (2 * h)


@pytest.mark.parametrize(("name", "form"), ALL)
def test_analytic_derivatives_match_finite_differences(name: str, form: str) -> None:
    traj = make_trajectory(name, form)
    h = 1e-5
    for t in _times():
        s = traj.sample(t)
        pos = lambda tt: traj.sample(tt).pos_ned_m  # noqa: E731
        vel = lambda tt: traj.sample(tt).vel_ned_m_s  # noqa: E731
        acc = lambda tt: traj.sample(tt).acc_ned_m_s2  # noqa: E731
        np.testing.assert_allclose(s.vel_ned_m_s, _fd(pos, t, h), rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(s.acc_ned_m_s2, _fd(vel, t, h), rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(s.jerk_ned_m_s3, _fd(acc, t, h), rtol=1e-6, atol=1e-6)
        h2 = 1e-3
        acc_from_pos = (pos(t + h2) - 2 * pos(t) + pos(t - h2)) / h2**2
        np.testing.assert_allclose(s.acc_ned_m_s2, acc_from_pos, rtol=1e-4, atol=1e-4)


def test_printed_equations_in_ned() -> None:
    t = 0.37
    s = make_trajectory("takeoff_bank_turn", "printed").sample(t)
    np.testing.assert_allclose(
        s.pos_ned_m, [math.sin(2 * t), 5 * math.cos(2 * t), -(50 - math.exp(-3 * t))]
    )
    s = make_trajectory("helix", "printed").sample(t)
    np.testing.assert_allclose(
        s.pos_ned_m, [math.sin(2 * t), 5 * math.cos(2 * t), -(50 * t - math.cos(-2 * t))]
    )
    for form, alt0 in (("printed", 40.0), ("feasible", 39.0)):
        slf = make_trajectory("straight_level", form)
        assert slf.sample(0.0).pos_ned_m[2] == pytest.approx(-alt0)
        assert slf.sample(60.0).pos_ned_m[2] == pytest.approx(-40.0)
        np.testing.assert_allclose(slf.sample(3.0).vel_ned_m_s[:2], [10.0, 0.0])


@pytest.mark.parametrize(("name", "form"), ALL)
def test_sample_many_matches_sample(name: str, form: str) -> None:
    traj = make_trajectory(name, form)
    assert isinstance(traj, Trajectory)
    assert (traj.name, traj.form, traj.duration_s) == (name, form, 10.0)
    t = _times(7)
    many = traj.sample_many(t)
    assert many.pos_ned_m.shape == (7, 3) and many.yaw_rad.shape == (7,)
    for k, tk in enumerate(t):
        one = traj.sample(tk)
        np.testing.assert_allclose(many.jerk_ned_m_s3[k], one.jerk_ned_m_s3, rtol=1e-14)
        np.testing.assert_allclose(many.pos_ned_m[k], one.pos_ned_m, rtol=1e-14)
    with pytest.raises(ValueError):
        many.pos_ned_m[0, 0] = 1.0  # read-only: samples can be shared safely


def _feasible_cases() -> list[Trajectory]:
    cases = [make_trajectory(name, "feasible") for name in TRAJECTORY_NAMES]
    cases += [make_trajectory(name, "feasible", **kw) for name, kw in YAWED]
    return cases


@pytest.mark.parametrize("traj", _feasible_cases(), ids=lambda tr: f"{tr.name}")
def test_flat_thrust_and_attitude_reproduce_acceleration(traj: Trajectory) -> None:
    for t in _times():
        s = traj.sample(t)
        x_ref, u_ref = flat_state_input(s, MASS_KG, G_M_S2)
        assert x_ref.shape == (12,) and u_ref.shape == (4,)
        np.testing.assert_array_equal(x_ref[:6], np.r_[s.pos_ned_m, s.vel_ned_m_s])
        np.testing.assert_array_equal(u_ref[1:], 0.0)
        r_nb = rotation_from_euler_zyx(*x_ref[6:9])
        vel_dot = r_nb @ [0.0, 0.0, -u_ref[0] / MASS_KG] + G_M_S2 * E3
        np.testing.assert_allclose(vel_dot, s.acc_ned_m_s2, atol=1e-9)
        assert x_ref[8] == pytest.approx(float(s.yaw_rad))


@pytest.mark.parametrize("traj", _feasible_cases(), ids=lambda tr: f"{tr.name}")
def test_flat_body_rates_match_euler_rates_through_w(traj: Trajectory) -> None:
    # The sign check of p = h.y_b, q = -h.x_b and the ZYX r: Theta_dot = W(Theta) omega.
    h = 1e-5

    def euler(tt: float) -> np.ndarray:
        return flat_state_input(traj.sample(tt), MASS_KG, G_M_S2)[0][6:9]

    for t in _times():
        x_ref, _ = flat_state_input(traj.sample(t), MASS_KG, G_M_S2)
        phi, theta = x_ref[6], x_ref[7]
        euler_dot_fd = _fd(euler, t, h)
        np.testing.assert_allclose(
            euler_rate_matrix(phi, theta) @ x_ref[9:12], euler_dot_fd, atol=1e-5
        )


def test_nonzero_yaw_rate_enters_r() -> None:
    # No shipped trajectory turns its yaw, so check r on a hand-built yaw ramp while tilted
    # (constant NED acceleration: phi and theta change too as the heading turns).
    acc, yaw0, yaw_rate = np.array([1.0, -2.0, 0.5]), 0.4, 0.3

    def x_ref(t: float) -> np.ndarray:
        z = np.zeros(3)
        s = TrajectorySample(z, z, acc, z, np.array(yaw0 + yaw_rate * t), np.array(yaw_rate))
        return flat_state_input(s, MASS_KG, G_M_S2)[0]

    x0 = x_ref(0.0)
    assert abs(x0[11]) > 0.1
    euler_dot_fd = _fd(lambda t: x_ref(t)[6:9], 0.0, 1e-5)
    np.testing.assert_allclose(euler_rate_matrix(x0[6], x0[7]) @ x0[9:12], euler_dot_fd, atol=1e-8)


def test_hover_like_straight_sample_gives_mg_and_level_attitude() -> None:
    for heading in (0.0, 1.2):
        traj = make_trajectory("straight_level", "printed", heading_rad=heading)
        x_ref, u_ref = flat_state_input(traj.sample(2.0), MASS_KG, G_M_S2)
        assert u_ref[0] == pytest.approx(MASS_KG * G_M_S2, rel=1e-12)
        np.testing.assert_allclose(x_ref[6:12], [0, 0, heading, 0, 0, 0], atol=1e-12)


def test_flatness_signs_by_hand() -> None:
    # Accelerating north needs nose-down pitch (theta < 0), east needs right roll (phi > 0).
    def sample(acc: list[float], jerk: list[float]) -> TrajectorySample:
        z = np.zeros(3)
        return TrajectorySample(z, z, np.array(acc), np.array(jerk), np.array(0.0), np.array(0.0))

    x_n, u_n = flat_state_input(sample([2.0, 0, 0], [0, 0, 0]), MASS_KG, G_M_S2)
    x_e, _ = flat_state_input(sample([0, 2.0, 0], [0, 0, 0]), MASS_KG, G_M_S2)
    assert x_n[7] == pytest.approx(-math.atan2(2.0, G_M_S2))
    assert x_e[6] == pytest.approx(math.atan2(2.0, G_M_S2))
    assert u_n[0] == pytest.approx(MASS_KG * math.hypot(2.0, G_M_S2))
    # From hover, a northward jerk must pitch nose down (q < 0); eastward jerk rolls right.
    x_jn, _ = flat_state_input(sample([0, 0, 0], [1.0, 0, 0]), MASS_KG, G_M_S2)
    x_je, _ = flat_state_input(sample([0, 0, 0], [0, 1.0, 0]), MASS_KG, G_M_S2)
    assert x_jn[10] == pytest.approx(-1.0 / G_M_S2) and x_jn[9] == pytest.approx(0.0)
    assert x_je[9] == pytest.approx(1.0 / G_M_S2) and x_je[10] == pytest.approx(0.0)


def test_flatness_rejects_free_fall() -> None:
    z = np.zeros(3)
    falling = TrajectorySample(z, z, G_M_S2 * E3, z, np.array(0.0), np.array(0.0))
    with pytest.raises(ValueError, match="singular"):
        flat_state_input(falling, MASS_KG, G_M_S2)
    with pytest.raises(ValueError):
        flat_state_input(falling, -1.0, G_M_S2)


def _report(traj: Trajectory, **kw) -> dict:
    return feasibility_report(traj, MASS_KG, G_M_S2, THRUST_MAX_N, TILT_MAX_RAD, dt_s=0.01, **kw)


def test_printed_bank_turn_is_infeasible() -> None:
    rep = _report(make_trajectory("takeoff_bank_turn", "printed"))
    assert rep["max_tilt_rad"] > math.radians(45)
    assert rep["max_acc_m_s2"] > 20.0
    assert any(v.startswith("tilt") for v in rep["violations"])


def test_printed_helix_is_infeasible() -> None:
    # 20 m/s is this test's limit, not the paper's; the point is the ~50 m/s climb.
    rep = _report(make_trajectory("helix", "printed"), speed_max_m_s=20.0)
    assert rep["max_speed_m_s"] >= 50.0
    assert any(v.startswith("speed") for v in rep["violations"])
    assert any(v.startswith("tilt") for v in rep["violations"])


@pytest.mark.parametrize("name", TRAJECTORY_NAMES)
@pytest.mark.parametrize("duration_s", [10.0, 30.0])
def test_feasible_defaults_pass_with_margin(name: str, duration_s: float) -> None:
    rep = _report(make_trajectory(name, "feasible", duration_s=duration_s), speed_max_m_s=15.0)
    assert rep["violations"] == []
    assert rep["max_thrust_n"] <= 1.5 * MASS_KG * G_M_S2
    assert rep["max_tilt_rad"] <= math.radians(25)
    assert rep["max_abs_roll_rad"] <= rep["max_tilt_rad"] + 1e-12
    assert rep["max_abs_pitch_rad"] <= rep["max_tilt_rad"] + 1e-12


def test_reference_window_matches_pointwise_and_runs_past_duration() -> None:
    traj = make_trajectory("helix", "feasible", duration_s=2.0)
    t0, dt, n = 1.5, 0.1, 20  # ends at 3.5 s, past the 2 s duration
    x_win, u_win = reference_window(traj, t0, dt, n, MASS_KG, G_M_S2)
    assert x_win.shape == (n + 1, 12) and u_win.shape == (n, 4)
    for k in (0, 7, n):
        x_k, u_k = flat_state_input(traj.sample(t0 + k * dt), MASS_KG, G_M_S2)
        np.testing.assert_allclose(x_win[k], x_k, rtol=1e-12, atol=1e-12)
        if k < n:
            np.testing.assert_allclose(u_win[k], u_k, rtol=1e-12)
    assert x_win[-1, 2] < x_win[0, 2]  # still climbing (down decreasing) after duration
    batch_x, batch_u = flat_state_input(traj.sample_many([0.1, 0.2]), MASS_KG, G_M_S2)
    assert batch_x.shape == (2, 12) and batch_u.shape == (2, 4)
    with pytest.raises(ValueError):
        reference_window(traj, t0, 0.0, n, MASS_KG, G_M_S2)
    with pytest.raises(ValueError):
        reference_window(traj, t0, dt, 0, MASS_KG, G_M_S2)


def test_factory_and_configs_reject_bad_input() -> None:
    with pytest.raises(ValueError, match="unknown trajectory"):
        make_trajectory("loop", "feasible")
    with pytest.raises(ValueError, match="unknown form"):
        make_trajectory("helix", "approximate")
    with pytest.raises(ValueError, match="unknown parameter"):
        make_trajectory("helix", "feasible", amplitude=1.0)
    with pytest.raises(ValueError, match="duration_s"):
        make_trajectory("helix", "feasible", duration_s=0.0)
    with pytest.raises(ValueError, match="omega_rad_s"):
        make_trajectory("takeoff_bank_turn", "feasible", omega_rad_s=-1.0)
    with pytest.raises(ValueError, match="tau_s"):
        make_trajectory("straight_level", "feasible", tau_s=0.0)
    with pytest.raises(ValueError, match="speed_m_s"):
        StraightLevelConfig(-1.0, 0.0, 40.0, 39.0, 1.0)
    with pytest.raises(ValueError, match="amp_east_m"):
        HelixConfig(1.0, float("nan"), 1.0, 0.5, 1.0, 0.0)
    with pytest.raises(ValueError, match="alt_final_m"):
        TakeoffBankTurnConfig(1.0, 1.0, 1.0, "high", 1.0, 1.0)  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        feasibility_report(make_trajectory("helix", "feasible"), 1.6, 9.8, 31.0, 0.7, dt_s=0)


def test_direct_construction_and_overrides() -> None:
    assert isinstance(TakeoffBankTurn(), Trajectory)
    assert Helix().config == HelixConfig.feasible()
    slf = StraightLevel(form="printed", config=StraightLevelConfig.printed())
    assert slf.form == "printed"
    traj = make_trajectory("takeoff_bank_turn", "printed", amp_east_m=2.0)
    assert traj.config.amp_east_m == 2.0 and traj.config.omega_rad_s == 2.0  # type: ignore
