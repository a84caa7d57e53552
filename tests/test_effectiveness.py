"""The actuator lag of the learner's samples and the control-effectiveness check: a learned
thrust sign flip never flies; the lag follows the plant's own integration."""

import numpy as np
import pytest

from dfav_fc.core.actuators import ActuatorLag, allocate
from dfav_fc.core.effectiveness import EffectivenessBand, EffectivenessCheck
from dfav_fc.core.library import default_library, flatten_coefficients
from dfav_fc.core.model_gate import ModelGate
from dfav_fc.core.params import ActuatorLimits, VehicleParams
from dfav_fc.core.setpoints import HoldReference
from dfav_fc.core.trim import trim_hover
from sim_bridge.lockstep import make_loop

P = VehicleParams()
LIB = default_library(P)
NAMES = LIB.names


def _coef(**terms: float) -> np.ndarray:
    """(n_features, 6) coefficients from ``{feature__output: value}`` (output index)."""
    c = np.zeros((len(NAMES), 6))
    for key, v in terms.items():
        name, out = key.rsplit("__", 1)
        c[NAMES.index(name), int(out)] = v
    return c


@pytest.fixture(scope="module")
def check():
    return EffectivenessCheck(LIB, P)


def test_physics_and_plausible_corrections_pass(check):
    """Physics alone, an offset, and a thrust effectiveness 15 % weaker or stronger."""
    inv_m = 1.0 / P.mass_kg
    assert check.violation(np.zeros(LIB.n_features * 6)) is None
    assert check.violation(flatten_coefficients(_coef(**{"1__2": -2.0}))) is None
    for k in (0.15 * inv_m, -0.15 * inv_m):        # a_z = -T/m + k T: 0.85 and 1.15 x
        assert check.violation(flatten_coefficients(_coef(**{"T__2": k}))) is None


def test_a_learned_thrust_sign_flip_is_named(check):
    """The pair a realtime flight's recovery fitted (docs/learner.md): -9.8 + 0.625 T on
    the vertical acceleration, about as good as physics at 15.7 N, but more thrust no
    longer lifts the vehicle."""
    why = check.violation(flatten_coefficients(_coef(**{"1__2": -9.798, "T__2": 0.625})))
    assert why is not None and "thrust" in why and "az_frd_m_s2" in why
    band = EffectivenessBand(lo=0.01, hi=2.0)              # a band that allows ~0 x
    assert EffectivenessCheck(LIB, P, band=band).violation(
        flatten_coefficients(_coef(**{"T__2": 0.6 / P.mass_kg}))) is None
    with pytest.raises(ValueError):
        EffectivenessBand(lo=1.5)


def test_the_model_gate_refuses_it_and_keeps_flying_the_last_model():
    loop = make_loop("learned-dob", HoldReference((0.0, 0.0, -50.0)), P)
    ctrl = loop.controller
    ctrl.set_coefficients(np.zeros(ctrl.n_coef), 0)
    gate = ModelGate(ctrl, NAMES)
    assert not gate.offer(1, NAMES, _coef(**{"1__2": -9.798, "T__2": 0.625}))
    assert gate.counters["refused_effectiveness"] == 1 and "thrust" in gate.last_refusal
    assert gate.apply_pending(0.0) is None and ctrl.model_version == 0
    assert gate.offer(2, NAMES, _coef(**{"1__2": -0.5}))   # a sane one still goes in
    assert gate.apply_pending(0.1) == 2


def test_actuator_lag_is_the_plants_first_order_lag():
    """A thrust step: the fan speed reaches 1 - e^-1 of it after one fan time constant,
    the vanes theirs after one vane time constant; a gap or a stale time restarts it."""
    lim = ActuatorLimits()
    lag = ActuatorLag(P, lim)
    tr = trim_hover(P, lim)
    u0 = tr.u.copy()
    u1 = u0.copy()
    u1[0] *= 1.3
    u1[1] = 0.02
    assert np.allclose(lag.update(0, u0), allocate(u0, P, lim).u_achieved)
    t_us, dt_us = 0, 1000
    while t_us < int(lim.tau_fan_s * 1e6):
        t_us += dt_us
        got = lag.update(t_us, u1)
        if t_us == int(lim.tau_vane_s * 1e6):
            w0, w1 = (allocate(u, P, lim) for u in (u0, u1))
            moved = np.abs(w1.delta_rad - w0.delta_rad) > 1e-9
            assert moved.any()
            d = (lag._delta - w0.delta_rad)[moved] / (w1.delta_rad - w0.delta_rad)[moved]
            np.testing.assert_allclose(d, 1 - np.exp(-1), rtol=1e-9)
    w0, w1 = (allocate(u, P, lim).omega_r_rad_s for u in (u0, u1))
    assert (lag._omega - w0) / (w1 - w0) == pytest.approx(1 - np.exp(-1), rel=1e-9)
    assert got[0] < u1[0]
    assert np.allclose(lag.update(t_us + 500_000, u0), allocate(u0, P, lim).u_achieved)
    assert np.allclose(lag.update(t_us, u1), allocate(u1, P, lim).u_achieved)


def test_the_correction_on_buffers_is_the_casadi_evaluation_bit_for_bit(check):
    """``correction_at`` evaluates on numpy buffers (nonzeros scattered into the dense
    matrix): the same matrix as through CasADi's DM, at every probe point, for random
    models with thrust, vane and state terms."""
    rng = np.random.default_rng(11)
    for _ in range(5):
        c = flatten_coefficients(rng.normal(0.0, 0.05, (len(NAMES), 6)))
        for k, (xp, up) in enumerate(check._points):
            want = np.asarray(check._b_corr(xp, up, c))
            got = check.correction_at(k, c)
            assert got.shape == want.shape and np.array_equal(got, want), k
