"""Candidate library: one definition, identical numpy and CasADi values; discrepancy rows."""

import re

import casadi as ca
import numpy as np
import pytest

from dfav_fc.core.library import (
    N_OUT,
    OUTPUT_NAMES,
    augmented_dynamics,
    default_library,
    discrepancy_xdot,
    flatten_coefficients,
    largest_real_eigenvalue_1_s,
)
from dfav_fc.core.model import model_functions, rotation_body_to_ned
from dfav_fc.core.params import VehicleParams
from dfav_fc.core.trim import trim_hover

P = VehicleParams()
LIB = default_library(P)


def random_xu(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    x = np.column_stack([rng.uniform(-50, 50, (n, 3)), rng.uniform(-10, 10, (n, 3)),
                         rng.uniform(-1.2, 1.2, (n, 2)), rng.uniform(-np.pi, np.pi, n),
                         rng.uniform(-3, 3, (n, 3))])
    u = np.column_stack([rng.uniform(-2, 32, n), rng.uniform(-0.12, 0.12, (n, 3))])
    return x, u


def test_numpy_and_casadi_evaluations_are_identical():
    x, u = random_xu(np.random.default_rng(0), 400)
    theta_np = LIB.evaluate(x, u)
    f = LIB.casadi_function()
    theta_ca = np.array([np.asarray(f(x[i], u[i])).ravel() for i in range(len(x))])
    assert theta_np.shape == (400, LIB.n_features)
    assert np.all(np.isfinite(theta_np))
    # Relative to the term's size (V_af^2 terms reach ~1e3).
    np.testing.assert_allclose(theta_ca, theta_np, rtol=1e-12, atol=1e-12)
    # The per-sample path is the CasADi function too.
    np.testing.assert_allclose(LIB.evaluate_one(x[5], u[5]), theta_np[5], rtol=1e-12)
    assert LIB.casadi_function() is f  # cached
    # The per-sample path on its own buffers (the learner's, the gate's) is that function.
    row = LIB.row_function()
    for i in range(0, 400, 37):
        first = row(x[i], u[i])
        np.testing.assert_array_equal(first, LIB.evaluate_one(x[i], u[i]))
        row(x[i + 1], u[i + 1])
        assert np.array_equal(first, LIB.evaluate_one(x[i], u[i]))  # a copy, not the buffer


def test_names_unique_readable_and_cover_eq16_families():
    names = LIB.names
    assert len(names) == len(set(names)) == LIB.n_features
    assert all(re.fullmatch(r"[A-Za-z0-9_^*|()+\-]+", n) for n in names)
    for expected in ("1", "vb_x", "sin(phi)", "cos(theta)", "p", "T", "u13", "vb_x^2",
                     "vb_x*q", "q*u12", "V_af^2", "V_af*vb_y", "|V_B|*vb_z",
                     "r*omega_r", "V_af^2*u12"):
        assert expected in names
    # Translation/yaw invariance: no position or yaw variable appears in any term.
    assert not any(re.search(r"psi|x_n|y_e|z_d", n) for n in names)
    # V_af*vb_z is an exact combination of V_af^2 and T (documented): left out.
    assert "V_af*vb_z" not in names
    x, u = random_xu(np.random.default_rng(1), 300)
    th = LIB.evaluate(x, u)
    assert np.linalg.matrix_rank(th / np.linalg.norm(th, axis=0)) == LIB.n_features


def test_physics_variables_match_the_model():
    rng = np.random.default_rng(2)
    x, u = random_xu(rng, 50)
    u[:, 0] = np.abs(u[:, 0])
    th = LIB.evaluate(x, u)
    forces = model_functions().forces
    for i in range(50):
        _, _, v_af, _ = forces(x[i], u[i], np.zeros(3), P.to_vector())
        r_nb = np.asarray(ca.DM(rotation_body_to_ned(*x[i, 6:9])))
        vb = r_nb.T @ x[i, 3:6]
        assert th[i, LIB.names.index("V_af^2")] == pytest.approx(float(v_af) ** 2, rel=1e-12)
        np.testing.assert_allclose(th[i, [LIB.names.index(n) for n in ("vb_x", "vb_y",
                                                                       "vb_z")]],
                                   vb, rtol=1e-12, atol=1e-12)
        omega_r = np.sqrt(u[i, 0] / P.a_wt_n_s2)
        assert th[i, LIB.names.index("p*omega_r")] == pytest.approx(x[i, 9] * omega_r,
                                                                    rel=1e-9, abs=1e-9)
    # Yaw and position do not change any term.
    x2 = x.copy()
    x2[:, 0:3] += 100.0
    yaw = 0.7
    x2[:, 8] += yaw
    c, s = np.cos(yaw), np.sin(yaw)
    x2[:, 3:5] = x[:, 3:5] @ np.array([[c, s], [-s, c]])  # rotate NED velocity with yaw
    np.testing.assert_allclose(LIB.evaluate(x2, u), th, rtol=1e-10, atol=1e-10)


def test_discrepancy_xdot_rows():
    rng = np.random.default_rng(3)
    x_s, u_s = ca.SX.sym("x", 12), ca.SX.sym("u", 4)
    coef = rng.normal(size=(LIB.n_features, N_OUT)) * 1e-2
    c_flat = ca.SX.sym("c", LIB.n_features * N_OUT)
    c_mat = ca.SX.sym("C", LIB.n_features, N_OUT)
    f_flat = ca.Function("d", [x_s, u_s, c_flat], [discrepancy_xdot(x_s, u_s, c_flat, LIB)])
    f_mat = ca.Function("d", [x_s, u_s, c_mat], [discrepancy_xdot(x_s, u_s, c_mat, LIB)])
    x, u = random_xu(rng, 20)
    for i in range(20):
        out = (LIB.evaluate(x[i:i + 1], u[i:i + 1]) @ coef).ravel()
        d = np.asarray(f_flat(x[i], u[i], flatten_coefficients(coef))).ravel()
        np.testing.assert_allclose(np.asarray(f_mat(x[i], u[i], coef)).ravel(), d, rtol=1e-12)
        assert d.shape == (12,)
        np.testing.assert_array_equal(d[0:3], 0.0)
        np.testing.assert_array_equal(d[6:9], 0.0)
        r_nb = np.asarray(ca.DM(rotation_body_to_ned(*x[i, 6:9])))
        np.testing.assert_allclose(d[3:6], r_nb @ out[0:3], rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(d[9:12], out[3:6], rtol=1e-10, atol=1e-12)
    with pytest.raises(ValueError):
        discrepancy_xdot(x_s, u_s, ca.SX.sym("bad", 5), LIB)
    assert OUTPUT_NAMES[0] == "ax_frd_m_s2" and OUTPUT_NAMES[5] == "r_dot_rad_s2"


def test_augmented_dynamics_adds_the_discrepancy_and_reports_instability():
    tr = trim_hover(P)
    dyn = augmented_dynamics(LIB)
    zero = np.zeros(LIB.n_features * N_OUT)
    xdot0 = np.asarray(dyn.f(tr.x, tr.u, P.to_vector(), zero)).ravel()
    np.testing.assert_allclose(xdot0, np.asarray(model_functions().f(
        tr.x, tr.u, np.zeros(3), P.to_vector())).ravel(), atol=1e-12)
    coef = np.zeros((LIB.n_features, N_OUT))
    coef[LIB.names.index("1"), 5] = 0.5          # constant yaw acceleration
    xdot1 = np.asarray(dyn.f(tr.x, tr.u, P.to_vector(), flatten_coefficients(coef))).ravel()
    assert xdot1[11] - xdot0[11] == pytest.approx(0.5)
    lam = largest_real_eigenvalue_1_s(np.asarray(dyn.jac(tr.x, tr.u, P.to_vector(), zero)))
    assert np.isfinite(lam) and lam > 0      # the open-loop DFAV at hover is unstable
