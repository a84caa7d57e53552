"""Physics model: trim, derivatives, and the sanity laws the equations must obey."""

import casadi as ca
import numpy as np
import pytest

from dfav_fc.core.actuators import allocate, inputs_from_actuators
from dfav_fc.core.model import NP, NU, NW, NX, model_functions, state_derivative, xdot
from dfav_fc.core.params import ActuatorLimits, VehicleParams
from dfav_fc.core.trim import TrimError, linearize_trim, trim_hover, trim_level

P = VehicleParams()


def random_state(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    x = np.concatenate([rng.uniform(-5, 5, 3), rng.uniform(-8, 8, 3),
                        rng.uniform(-0.6, 0.6, 3), rng.uniform(-2, 2, 3)])
    u = np.array([rng.uniform(5, 25), *rng.uniform(-0.05, 0.05, 3)])
    w = rng.uniform(-3, 3, 3)
    return x, u, w


def test_hover_trim_matches_design_values():
    tr = trim_hover(P)
    assert tr.residual <= 1e-9
    assert abs(tr.omega_r_rad_s - 735.8) / 735.8 < 0.01
    assert abs(tr.v_af_m_s - 12.52) / 12.52 < 0.01
    assert tr.u[0] == pytest.approx(P.mass_kg * P.g_m_s2, rel=1e-9)
    assert np.allclose(tr.delta_rad, 0.0, atol=1e-9)
    assert not tr.saturated


def test_level_trim_converges_at_10_m_s():
    tr = trim_level(P, 10.0)
    assert tr.residual <= 1e-9
    assert tr.speed_m_s == 10.0
    assert -np.pi / 4 < tr.x[7] < 0  # nose down to tilt thrust forward against drag
    # Conventional angle of attack equals the pitch in calm level flight.
    assert tr.alpha_body_x_rad == pytest.approx(tr.x[7], abs=1e-12)
    assert not tr.saturated
    res = xdot(tr.x, tr.u, P)
    assert np.max(np.abs(res[[3, 4, 5, 9, 10, 11]])) <= 1e-9


def test_level_trim_reports_when_out_of_reach():
    with pytest.raises(TrimError, match="saturated"):
        trim_level(P, 20.0)


def test_jacobians_equal_central_differences():
    rng = np.random.default_rng(1)
    mf = model_functions()
    pv = P.to_vector()
    for _ in range(20):
        x, u, w = random_state(rng)
        a, b = (np.asarray(m) for m in mf.jac(x, u, w, pv))
        for mat, arg, n in ((a, 0, NX), (b, 1, NU)):
            fd = np.zeros_like(mat)
            for j in range(n):
                args = [x.copy(), u.copy()]
                h = 1e-6 * max(1.0, abs(args[arg][j]))
                args[arg][j] += h
                fp = xdot(args[0], args[1], P, w)
                args[arg][j] -= 2 * h
                fm = xdot(args[0], args[1], P, w)
                fd[:, j] = (fp - fm) / (2 * h)
            scale = np.maximum(np.abs(mat), 1.0)
            assert np.max(np.abs(mat - fd) / scale) < 1e-6


def test_numeric_and_symbolic_evaluation_agree():
    rng = np.random.default_rng(2)
    xs, us, ws, ps = (ca.SX.sym(n, k) for n, k in (("x", NX), ("u", NU), ("w", NW), ("p", NP)))
    expr = state_derivative(xs, us, ws, ps)
    f_mx = ca.Function("f_mx", [mx := ca.MX.sym("x", NX), mu := ca.MX.sym("u", NU),
                                mw := ca.MX.sym("w", NW), mp := ca.MX.sym("p", NP)],
                       [model_functions().f(mx, mu, mw, mp)])
    for _ in range(10):
        x, u, w = random_state(rng)
        num = xdot(x, u, P, w)
        sym = np.asarray(ca.evalf(ca.substitute(
            [expr], [xs, us, ws, ps], [ca.DM(x), ca.DM(u), ca.DM(w), ca.DM(P.to_vector())])[0]))
        assert np.max(np.abs(num - sym.ravel())) <= 1e-12
        assert np.max(np.abs(num - np.asarray(f_mx(x, u, w, P.to_vector())).ravel())) <= 1e-12


def test_free_fall_at_zero_thrust_and_airspeed():
    rng = np.random.default_rng(3)
    for _ in range(5):
        x = np.zeros(NX)
        x[6:9] = rng.uniform(-0.7, 0.7, 3)
        d = xdot(x, np.zeros(NU), P)
        assert np.allclose(d[3:6], [0, 0, P.g_m_s2], atol=1e-12)
        assert np.allclose(d[9:12], 0.0, atol=1e-12)


def _aero_force(params: VehicleParams, va_body: np.ndarray, thrust: float) -> np.ndarray:
    """Aerodynamic force (thrust removed) at level attitude with body velocity va."""
    x = np.zeros(NX)
    x[3:6] = va_body  # level attitude, psi=0: NED velocity equals body velocity
    f, _, _, _ = model_functions().forces(x, [thrust, 0, 0, 0], np.zeros(3), params.to_vector())
    return np.asarray(f).ravel() + np.array([0, 0, thrust])


@pytest.mark.parametrize("seed", range(5))
def test_duct_and_momentum_drag_oppose_relative_wind(seed):
    rng = np.random.default_rng(seed)
    va = rng.uniform(-6, 6, 3)
    no_wings = P.replace(wing_left_eff=0.0, wing_right_eff=0.0)
    duct_drag = _aero_force(no_wings.replace(zeta_ratio=0.0, a_ld_kg_m=0.0), va, 15.0)
    assert np.dot(duct_drag, va) < 0
    assert np.allclose(np.cross(duct_drag, va), 0.0, atol=1e-9)  # along -va
    mom = _aero_force(no_wings.replace(a_dd_kg_m=0.0, a_ld_kg_m=0.0), va, 15.0)
    assert mom[2] == pytest.approx(0.0, abs=1e-12)
    assert np.dot(mom[:2], va[:2]) < 0
    assert mom[0] * va[1] - mom[1] * va[0] == pytest.approx(0.0, abs=1e-9)
    lift = _aero_force(no_wings.replace(a_dd_kg_m=0.0, zeta_ratio=0.0), va, 15.0)
    assert np.dot(lift, va) == pytest.approx(0.0, abs=1e-9)  # lift is perpendicular


def _mirror(v: np.ndarray, kind: str) -> np.ndarray:
    """Left-right mirror (y -> -y) of a state, input or wind vector."""
    s = {"x": [1, -1, 1, 1, -1, 1, -1, 1, -1, -1, 1, -1],
         "u": [1, -1, 1, -1], "w": [1, -1, 1]}[kind]
    return v * np.array(s, dtype=float)


def test_mirror_symmetry_without_fan_spin():
    p = P.replace(i_fan_kg_m2=0.0, k_ws_nm_s2=0.0, a_ar_kg_m=0.0)
    rng = np.random.default_rng(4)
    for _ in range(20):
        x, u, w = random_state(rng)
        d = xdot(x, u, p, w)
        dm = xdot(_mirror(x, "x"), _mirror(u, "u"), p, _mirror(w, "w"))
        assert np.allclose(dm, _mirror(d, "x"), atol=1e-10)
    # With the fan spinning the symmetry must break (gyroscopic moment).
    x, u, w = random_state(rng)
    assert not np.allclose(xdot(_mirror(x, "x"), _mirror(u, "u"), P, _mirror(w, "w")),
                           _mirror(xdot(x, u, P, w), "x"), atol=1e-6)


def test_wing_fault_moments_in_forward_flight_only():
    faulty = P.replace(wing_right_eff=0.0)
    mf = model_functions()
    fwd = trim_level(P, 10.0)
    _, m_ok, _, _ = mf.forces(fwd.x, fwd.u, np.zeros(3), P.to_vector())
    _, m_bad, _, _ = mf.forces(fwd.x, fwd.u, np.zeros(3), faulty.to_vector())
    diff = np.asarray(m_bad - m_ok).ravel()
    assert abs(diff[0]) > 1e-3 and abs(diff[2]) > 1e-4  # roll and yaw moments appear
    hov = trim_hover(P)
    _, h_ok, _, _ = mf.forces(hov.x, hov.u, np.zeros(3), P.to_vector())
    _, h_bad, _, _ = mf.forces(hov.x, hov.u, np.zeros(3), faulty.to_vector())
    assert np.allclose(np.asarray(h_bad - h_ok), 0.0, atol=1e-15)


def test_linearisation_about_hover_is_the_expected_structure():
    tr = trim_hover(P)
    a, b = linearize_trim(tr, P)
    assert a.shape == (NX, NX) and b.shape == (NX, NU)
    assert np.allclose(a[0:3, 3:6], np.eye(3))
    # Pitch tilts thrust: d(vn_dot)/d(theta) = -g; roll: d(ve_dot)/d(phi) = +g (NED, FRD).
    assert a[3, 7] == pytest.approx(-P.g_m_s2, rel=1e-9)
    assert a[4, 6] == pytest.approx(P.g_m_s2, rel=1e-9)
    assert b[5, 0] == pytest.approx(-1 / P.mass_kg, rel=1e-9)
    v_af2 = tr.v_af_m_s**2
    assert b[9, 1] == pytest.approx(P.a_cs_kg_m * v_af2 / P.ixx_kg_m2, rel=1e-6)


def test_allocation_round_trip_and_saturation():
    lim = ActuatorLimits()
    rng = np.random.default_rng(5)
    for _ in range(50):
        delta = rng.uniform(-0.15, 0.15, 4)
        # Only deflections in the range of the allocation (min-norm) round-trip exactly.
        u = inputs_from_actuators(700.0, delta, P)
        al = allocate(u, P, lim)
        assert not al.saturated
        assert np.allclose(al.u_achieved, u, atol=1e-12)
        assert al.omega_r_rad_s == pytest.approx(700.0)
    big = allocate(np.array([100.0, 1.0, -1.0, 1.0]), P, lim)
    assert set(big.saturated) == {"thrust_high", "roll", "pitch", "yaw"}
    assert np.all(np.abs(big.delta_rad) <= lim.delta_max_rad + 1e-15)
    assert big.omega_r_rad_s == pytest.approx(lim.omega_r_max_rad_s)
    yaw_only = allocate(np.array([15.0, 0.0, 0.0, 0.5]), P, lim)
    assert yaw_only.saturated == ("yaw",)
    assert yaw_only.u_achieved[3] == pytest.approx(4 * P.l2_m * lim.delta_max_rad)
    with pytest.raises(ValueError, match="finite"):
        allocate(np.array([np.nan, 0, 0, 0]), P, lim)


def test_params_validation():
    with pytest.raises(ValueError, match="mass_kg"):
        VehicleParams(mass_kg=-1.0)
    with pytest.raises(ValueError, match="finite"):
        VehicleParams(ixx_kg_m2=float("nan"))
    rng = np.random.default_rng(0)
    pert = P.perturbed(0.3, rng)
    ratio = pert.to_vector() / P.to_vector()
    assert np.all((ratio >= 0.7 - 1e-12) & (ratio <= 1.3 + 1e-12))
    assert pert.l1_m == P.l1_m and pert.g_m_s2 == P.g_m_s2
    assert not np.allclose(ratio, 1.0)


def test_docs_parameter_table_matches_code():
    from pathlib import Path

    from dfav_fc.core.params import parameter_table_markdown

    doc = (Path(__file__).parents[1] / "docs" / "model.md").read_text()
    block = doc.split("<!-- BEGIN PARAMS -->")[1].split("<!-- END PARAMS -->")[0].strip()
    assert block == parameter_table_markdown()


def test_inputs_from_actuators_refuses_non_finite_and_does_not_share_its_matrix():
    import math

    from dfav_fc.core.actuators import vane_matrix

    p = VehicleParams()
    for w, d in ((math.nan, np.zeros(4)), (700.0, np.array([0.0, math.inf, 0.0, 0.0])),
                 (700.0, np.zeros(3))):
        with pytest.raises(ValueError):
            inputs_from_actuators(w, d, p)
    d = np.array([0.01, -0.02, 0.03, 0.005])
    u = inputs_from_actuators(700.0, d, p)
    np.testing.assert_array_equal(u[1:], vane_matrix(p) @ d)
    assert u[0] == p.a_wt_n_s2 * 700.0 ** 2
    u[:] = 0.0                        # the caller's array: the next call is unaffected
    np.testing.assert_array_equal(inputs_from_actuators(700.0, d, p)[1:], vane_matrix(p) @ d)
    other = p.replace(l1_m=0.2)
    np.testing.assert_array_equal(inputs_from_actuators(0.0, d, other)[1:],
                                  vane_matrix(other) @ d)
