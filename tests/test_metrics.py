"""Evaluation metrics on hand-computed cases: Eq. 67 MAE, pitch, body-x angle of attack."""

import math

import numpy as np
import pytest

from dfav_fc.core.frames import rotation_from_euler_zyx
from ground_tools.metrics import (
    AXES,
    alpha_body_x_rad,
    body_velocity_frd,
    landing_check,
    mae,
    mae_per_axis,
    theta_rad,
    tracking_errors,
    wrap_angle_rad,
)


def state(pos=(0, 0, 0), vel=(0, 0, 0), euler=(0, 0, 0), rates=(0, 0, 0)) -> np.ndarray:
    return np.array([*pos, *vel, *euler, *rates], dtype=float)


def test_mae_of_known_signals():
    assert mae([1.0, -2.0, 3.0]) == pytest.approx(2.0)
    assert mae(np.array([[1.0, -4.0], [-3.0, 0.0]])) == pytest.approx([2.0, 2.0])
    # Mean |sin| over whole periods is 2/pi.
    t = np.linspace(0.0, 4 * np.pi, 40000, endpoint=False)
    assert mae(np.sin(t)) == pytest.approx(2 / np.pi, rel=1e-6)
    # A constant offset e gives MAE |e| whatever its sign.
    assert mae(np.full(7, -0.06)) == pytest.approx(0.06)
    assert math.isnan(mae(np.zeros(0)))


def test_theta_is_the_pitch_entry():
    assert theta_rad(state(euler=(0.3, -0.1, 2.0))) == pytest.approx(-0.1)
    many = np.stack([state(euler=(0, th, 0)) for th in (0.0, 0.2, -0.4)])
    assert theta_rad(many) == pytest.approx([0.0, 0.2, -0.4])
    with pytest.raises(ValueError):
        theta_rad(np.zeros(11))


def test_alpha_level_attitude_is_the_flight_path_angle_below_the_nose():
    # Level attitude, 10 m/s north, 1 m/s DOWN (NED z +): the air comes from below the nose.
    assert alpha_body_x_rad(state(vel=(10, 0, 1))) == pytest.approx(math.atan2(1, 10))
    assert alpha_body_x_rad(state(vel=(10, 0, 0))) == pytest.approx(0.0)


def test_alpha_equals_pitch_in_level_flight():
    th = math.radians(5.0)
    # Nose 5 deg up, velocity horizontal north: u = V cos th, w = V sin th, alpha = +5 deg.
    x = state(vel=(10, 0, 0), euler=(0, th, 0))
    assert body_velocity_frd(x) == pytest.approx([10 * math.cos(th), 0, 10 * math.sin(th)])
    assert alpha_body_x_rad(x) == pytest.approx(th)
    # Heading east (yaw 90 deg) with the velocity east: the same.
    assert alpha_body_x_rad(state(vel=(0, 10, 0), euler=(0, th, math.pi / 2))) == \
        pytest.approx(th)


def test_alpha_rolled_90_deg_turns_climb_into_sideslip():
    # Rolled 90 deg right, 10 m/s north, climbing 1 m/s: the body z axis is horizontal
    # (east), the climb appears on body y (v = -1), alpha stays 0.
    x = state(vel=(10, 0, -1), euler=(math.pi / 2, 0, 0))
    assert body_velocity_frd(x) == pytest.approx([10, -1, 0], abs=1e-12)
    assert alpha_body_x_rad(x) == pytest.approx(0.0, abs=1e-12)


def test_body_velocity_is_the_transposed_rotation_for_any_state():
    rng = np.random.default_rng(3)
    for _ in range(20):
        e = rng.uniform(-1.2, 1.2, 3)
        v = rng.normal(size=3) * 5
        r = rotation_from_euler_zyx(*e)
        assert body_velocity_frd(state(vel=v, euler=e)) == pytest.approx(r.T @ v)


def test_tracking_errors_units_and_attitude_reference():
    x = state(pos=(1.0, -2.0, -50.5), vel=(10, 0, 0), euler=(0, 0.1, 0))
    ref = state(pos=(1.5, -2.0, -50.0), vel=(10, 0, 0))
    att = ref.copy()
    att[7] = 0.1 + math.radians(1.0)            # trimmed target pitch: 1 deg above the vehicle
    e = tracking_errors(x, ref, att)
    assert tuple(e) == AXES
    assert float(e["xi_x"]) == pytest.approx(-0.5)
    assert float(e["xi_y"]) == pytest.approx(0.0)
    assert float(e["xi_z"]) == pytest.approx(-0.5)
    assert float(e["theta"]) == pytest.approx(-1.0)     # degrees, against the target
    # Level velocity: alpha = pitch for both, so the alpha error is the pitch error too.
    assert float(e["alpha"]) == pytest.approx(-1.0)
    # Without a separate attitude reference the flat one is used.
    assert float(tracking_errors(x, ref)["theta"]) == pytest.approx(math.degrees(0.1))


def test_alpha_error_wraps_at_180_deg():
    # Flying backwards, level attitude: alpha = +179 deg (vehicle) and -179 deg (reference).
    w = 10 * math.tan(math.radians(1.0))
    x, ref = state(vel=(-10, 0, w)), state(vel=(-10, 0, -w))
    assert math.degrees(alpha_body_x_rad(x)) == pytest.approx(179.0)
    assert math.degrees(alpha_body_x_rad(ref)) == pytest.approx(-179.0)
    assert float(tracking_errors(x, ref)["alpha"]) == pytest.approx(-2.0)


def test_mae_per_axis_over_a_mask():
    t = np.arange(10) * 0.1
    xs = np.stack([state(pos=(0.1 * k, 0, 0)) for k in range(10)])
    ref = np.zeros_like(xs)
    full = mae_per_axis(xs, ref)
    assert full["xi_x"] == pytest.approx(0.45)
    assert full["xi_y"] == 0 and full["theta"] == 0 and full["alpha"] == 0
    late = mae_per_axis(xs, ref, mask=t >= 0.5)
    assert late["xi_x"] == pytest.approx(np.mean([0.5, 0.6, 0.7, 0.8, 0.9]))


def test_wrap_angle():
    assert wrap_angle_rad([0.0, 3 * math.pi / 2, -3 * math.pi / 2, 2 * math.pi]) == \
        pytest.approx([0.0, -math.pi / 2, math.pi / 2, 0.0])


def test_paired_median_ratio_and_bootstrap_ci_on_hand_built_pairs():
    from ground_tools.study.stats import _change, median_ratio_ci

    pairs = [(1.0, 2.0), (1.0, 4.0), (3.0, 3.0), (2.0, 1.0), (1.0, 1.0)]   # ratios .5 .25 1 2 1
    med, lo, hi = median_ratio_ci(pairs)
    assert med == 1.0 and lo <= med <= hi and lo >= 0.25 and hi <= 2.0
    assert median_ratio_ci(pairs) == (med, lo, hi)                        # reproducible
    text = _change(pairs)
    assert "median paired ratio 1" in text and "lower in 2 of 5" in text
    assert "95 % CI" in text
    assert all(math.isnan(v) for v in median_ratio_ci([]))                 # no pair


def test_flight_figure_joins_the_logs_and_writes_the_png(tmp_path):
    """``ground_tools.flight_figure``: the error series is |true - reference| at the
    trajectory steps the vehicle recorded, timed from the trajectory's start; a PNG per
    call; a folder without trajectory steps is a clear error."""
    from ground_tools.flight_figure import main, tracking_error

    t_us = np.arange(0, 2_000_000, 50_000)
    mode = np.array(["takeoff"] * 10 + ["trajectory"] * 30)
    x_ref = np.zeros((40, 12))
    x_true = np.zeros((40, 12))
    x_true[:, 0] = 0.03                    # 3 cm north of the reference everywhere
    x_true[25:, 1] = 0.04                  # and 4 cm east from step 25 on
    version = np.r_[np.zeros(20, int), np.ones(20, int)]
    flight = {"t_us": t_us, "commander_mode": mode, "x_ref": x_ref, "model_version": version}
    truth = {"t_us": t_us[:-2], "x": x_true[:-2]}          # the vehicle missed two steps
    t, err, ver = tracking_error(flight, truth)
    assert t.size == 28 and t[0] == 0.0 and np.isclose(t[-1], 27 * 0.05)
    assert np.allclose(err[:15], 0.03) and np.allclose(err[15:], 0.05)
    assert list(ver[:10]) == [0] * 10 and list(ver[10:]) == [1] * 18
    for name, flt, tru in (("a", flight, truth), ("b", {**flight, "x_ref": x_ref + 0.01},
                                                     truth)):
        d = tmp_path / name
        d.mkdir()
        np.savez(d / "flight-dfav1.npz", **flt)
        np.savez(d / "truth-dfav1.npz", **tru)
    png = tmp_path / "fig.png"
    assert main([f"{tmp_path / 'a'}:A", f"{tmp_path / 'b'}:B", "--out", str(png),
                 "--fault-time", "1.0"]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    np.savez(tmp_path / "a" / "flight-dfav1.npz", **{**flight, "commander_mode": mode[:0]
                                                     .tolist() + ["hold"] * 40})
    assert main([f"{tmp_path / 'a'}:A", "--out", str(tmp_path / "x.png")]) == 1


def _landing_logs(vz_m_s: np.ndarray, drift_m: float = 0.0) -> tuple[dict, dict]:
    """A flight log (hold, then land) and the true states of a descent at ``vz_m_s``."""
    n = len(vz_m_s)
    t_us = np.arange(n, dtype=np.int64) * 50_000
    x = np.zeros((n, 12))
    x[:, 5] = vz_m_s
    x[:, 2] = -5.0 + np.cumsum(vz_m_s) * 0.05
    x[:, 0] = np.linspace(0.0, drift_m, n)
    modes = np.array(["hold"] * 5 + ["land"] * (n - 5))
    return {"t_us": t_us, "commander_mode": modes}, {"t_us": t_us, "x": x}


def test_landing_check_tells_a_landing_from_a_fall_or_a_wander():
    ok = landing_check(*_landing_logs(np.full(160, 0.7), drift_m=0.3))
    assert ok["why"] == "" and ok["samples"] == 155
    assert ok["max_descent_m_s"] == pytest.approx(0.7) and ok["drift_m"] == pytest.approx(
        0.3 * 154 / 159)
    vz = np.full(160, 0.7)
    vz[60:80] = 8.7                                   # the fall the demo once missed
    fell = landing_check(*_landing_logs(vz))
    assert "descended at 8.7 m/s" in fell["why"]
    wander = landing_check(*_landing_logs(np.full(160, 0.7), drift_m=9.0))
    assert "m from where it began" in wander["why"] and "descended" not in wander["why"]
    # the hold before the landing does not count; no landing at all is not a crash
    vz = np.full(160, 0.7)
    vz[:5] = 9.0
    assert landing_check(*_landing_logs(vz))["why"] == ""
    none = landing_check({"t_us": np.zeros(0), "commander_mode": np.zeros(0)},
                         {"t_us": np.zeros(0), "x": np.zeros((0, 12))})
    assert none == {"samples": 0, "max_descent_m_s": None, "drift_m": None, "why": ""}
