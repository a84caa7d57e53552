"""Eq. 12 data from the real plant; gyro differentiation; ring buffer drop rules."""

import numpy as np
import pytest

from dfav_fc.core.actuators import inputs_from_actuators
from dfav_fc.core.discrepancy import (
    AngularAccelConfig,
    AngularAccelEstimator,
    BufferConfig,
    DiscrepancyBuffer,
    DiscrepancyEstimator,
    Measurement,
    model_angular_accel_rad_s2,
    translational_residual_m_s2,
)
from dfav_fc.core.model import model_functions
from dfav_fc.core.params import VehicleParams
from sim_bridge.plant import ActuatorCommand, Plant
from sim_bridge.scenario import plant_config

P = VehicleParams()
DT_S = 0.01


def fly_plant(n_steps: int, seed: int = 3):
    """Case-1 plant (30 % parametric uncertainty: seed 3's raw draw), open loop around
    nominal hover thrust."""
    cfg = plant_config(1, seed=seed, draw="any")
    plant = Plant(cfg)
    w_hover = np.sqrt(P.mass_kg * P.g_m_s2 / P.a_wt_n_s2)
    plant.reset(np.zeros(12), omega_r_rad_s=w_hover)
    mf = model_functions()
    for k in range(n_steps):
        t = k * DT_S
        x = plant.x.copy()
        # The controller's view of the input: nominal map of the actuator positions.
        u_nom = inputs_from_actuators(plant.omega_r_rad_s, plant.delta_rad, P)
        u_true = plant.inputs()
        force_true, _, _, _ = mf.forces(x, u_true, plant.wind_frd_m_s, plant.params_vector)
        force_nom, _, _, _ = mf.forces(x, u_nom, np.zeros(3), P.to_vector())
        wd_true = np.asarray(mf.f(x, u_true, plant.wind_frd_m_s, plant.params_vector))[9:12]
        yield {
            "t_us": round(t * 1e6), "x": x, "u_nom": u_nom,
            "accel": plant.specific_force_frd_m_s2(),
            "trans_truth": (np.asarray(force_true).ravel() / cfg.params.mass_kg
                            - np.asarray(force_nom).ravel() / P.mass_kg),
            "ang_truth": wd_true.ravel() - model_angular_accel_rad_s2(x, u_nom, P),
        }
        cmd = ActuatorCommand(
            w_hover * (1 + 0.03 * np.sin(2 * np.pi * 0.7 * t)),
            tuple(0.05 * np.sin(2 * np.pi * f * t + ph)
                  for f, ph in ((0.9, 0.0), (1.3, 1.0), (0.6, 2.0), (1.1, 3.0))))
        plant.step(cmd, DT_S)


def test_translational_residual_is_true_minus_nominal_specific_force():
    largest = 0.0
    for s in fly_plant(60):
        res = translational_residual_m_s2(s["x"], s["u_nom"], s["accel"], P)
        np.testing.assert_allclose(res, s["trans_truth"], rtol=1e-9, atol=1e-9)
        largest = max(largest, float(np.max(np.abs(res))))
    # The uncertainty really shows up (thrust coefficient, mass, drag differ by up to 30 %).
    assert largest > 0.03


def test_estimator_residuals_follow_the_plant_discrepancy():
    est = DiscrepancyEstimator(P, AngularAccelConfig(cutoff_hz=15.0))
    truth = {}
    pairs = []
    for s in fly_plant(150):
        truth[s["t_us"]] = (s["trans_truth"], s["ang_truth"])
        out = est.update(Measurement(s["t_us"], s["x"], s["u_nom"], s["accel"], s["x"][9:12]))
        if out is not None:
            pairs.append((out, *truth[out.t_us]))
    assert len(pairs) == 148                       # one sample late, two to start
    assert pairs[0][0].t_us == 10_000              # centred on the previous sample
    for out, trans, _ in pairs:
        np.testing.assert_allclose(out.target[:3], trans, rtol=1e-9, atol=1e-9)
    ang_err = np.array([out.target[3:] - ang for out, _, ang in pairs])
    ang_true = np.array([ang for _, _, ang in pairs])
    # Central difference + low-pass on the unexplained part: a few % of the discrepancy.
    tol = 0.05 * np.max(np.abs(ang_true), axis=0) + 0.03
    assert np.all(np.max(np.abs(ang_err), axis=0) <= tol)


def test_angular_accel_exact_for_quadratics_with_jitter():
    est = AngularAccelEstimator(AngularAccelConfig(cutoff_hz=1e9))   # no filtering
    a, b, c = np.array([0.1, -0.2, 0.3]), np.array([1.0, 2.0, -3.0]), np.array([0.5, -4, 2])
    times = np.cumsum([0, 9_000, 11_500, 10_000, 8_000, 12_000])
    outs = [est.update(int(t), a + b * t * 1e-6 + c * (t * 1e-6) ** 2) for t in times]
    assert outs[0] is None and outs[1] is None
    for k, out in enumerate(outs[2:], start=1):
        t_c, wd = out
        assert t_c == times[k]
        np.testing.assert_allclose(wd, b + 2 * c * times[k] * 1e-6, rtol=1e-9, atol=1e-9)


def test_angular_accel_filter_reduces_noise_and_restarts_after_gap():
    rng = np.random.default_rng(0)
    gyro = rng.normal(0.0, 0.01, (4000, 3))
    raw = AngularAccelEstimator(AngularAccelConfig(cutoff_hz=1e9))
    filt = AngularAccelEstimator(AngularAccelConfig(cutoff_hz=15.0))
    r = [raw.update(k * 10_000, g) for k, g in enumerate(gyro)]
    f = [filt.update(k * 10_000, g) for k, g in enumerate(gyro)]
    std_raw = np.std([o[1] for o in r if o is not None])
    std_f = np.std([o[1] for o in f if o is not None])
    # Central difference of white noise: sigma / (sqrt(2) dt).
    assert std_raw == pytest.approx(0.01 / (np.sqrt(2) * 0.01), rel=0.05)
    assert std_f < 0.75 * std_raw
    est = AngularAccelEstimator(AngularAccelConfig(max_gap_us=50_000))
    assert [est.update(t, np.zeros(3)) is None for t in (0, 10_000, 20_000)] == [
        True, True, False]
    assert est.update(200_000, np.zeros(3)) is None          # gap: chain restarts
    assert est.update(210_000, np.zeros(3)) is None
    assert est.update(220_000, np.zeros(3)) is not None
    assert est.update(220_000, np.zeros(3)) is None          # duplicate time: restart
    assert est.update(230_000, np.full(3, np.nan)) is None


def test_estimator_drops_non_finite_measurements():
    est = DiscrepancyEstimator(P)
    x, u = np.zeros(12), np.array([15.68, 0, 0, 0])
    sf = np.array([0.0, 0.0, -9.8])
    outs = [est.update(Measurement(t, x, u, sf, np.zeros(3))) for t in (0, 10_000, 20_000)]
    assert outs[2] is not None and outs[2].t_us == 10_000
    bad_x = x.copy()
    bad_x[4] = np.nan
    assert est.update(Measurement(30_000, bad_x, u, sf, np.zeros(3))) is None
    assert est.update(Measurement(40_000, x, u, sf, np.zeros(3))) is None  # chain restarted


def test_buffer_drops_and_counts_nan_gap_stale():
    buf = DiscrepancyBuffer(3, BufferConfig(capacity=8, max_gap_us=50_000))
    f, y = np.ones(3), np.zeros(6)
    assert buf.push(0, f, y)
    assert buf.push(10_000, f, y)
    assert not buf.push(10_000, f, y)                 # duplicated
    assert not buf.push(5_000, f, y)                  # reordered
    assert not buf.push(20_000, np.array([1, np.nan, 1]), y)
    assert not buf.push(20_000, f, np.full(6, np.inf))
    assert buf.push(20_000, f, y)
    assert not buf.push(200_000, f, y)                # gap: dropped, starts a new segment
    assert buf.push(210_000, f, y)
    assert buf.counters == {"accepted": 4, "dropped_nonfinite": 2, "dropped_gap": 1,
                            "dropped_stale": 2}
    assert len(buf) == 4
    np.testing.assert_array_equal(buf.all().t_us, [0, 10_000, 20_000, 210_000])


def test_buffer_window_views_after_wraparound():
    buf = DiscrepancyBuffer(2, BufferConfig(capacity=5))
    for k in range(13):
        assert buf.push(k * 1000, np.array([k, -k]), np.full(6, float(k)))
    assert len(buf) == 5 and buf.total_accepted == 13
    w = buf.all()
    np.testing.assert_array_equal(w.t_us, np.arange(8, 13) * 1000)
    np.testing.assert_array_equal(w.features[:, 0], np.arange(8, 13))
    np.testing.assert_array_equal(w.targets[:, 5], np.arange(8, 13))
    w3 = buf.window(3)
    np.testing.assert_array_equal(w3.t_us, np.arange(10, 13) * 1000)
    assert np.shares_memory(w3.features, buf.all().features)      # a view, not a copy
    assert not w3.features.flags.writeable
    assert buf.window(0).t_us.size == 0 and buf.window(99).t_us.size == 5
