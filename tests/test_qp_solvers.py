"""The RTI QP solvers: PIQP (sparse) and DAQP (condensed) solve the sparse RTI QP of
Problem 1 exactly, against an independent solver; HPIPM (the default) agrees to its
tolerance; a step PIQP or DAQP fails falls back to HPIPM."""

import casadi as ca
import numpy as np
import pytest

from dfav_fc.core.codegen import BufferedFunction
from dfav_fc.core.hpipm_ocp import native_status
from dfav_fc.core.mpc import MpcConfig, ProblemOne
from dfav_fc.core.params import VehicleParams
from dfav_fc.core.trim import trim_hover

P = VehicleParams()
N = 8


@pytest.fixture(params=["hpipm-ocp", "hpipm-native"])
def ocp_solver(request) -> str:
    """HPIPM's own interface on CasADi's library and on the native one (AVX2 BLASFEO;
    where this CPU cannot run it, tests/test_hpipm_native.py says so)."""
    if request.param == "hpipm-native" and not native_status()[0]:
        pytest.skip(native_status()[1])
    return request.param


def _sparse_solution(prob: ProblemOne, args) -> np.ndarray:
    """The sparse QP of the HPIPM path, solved to high accuracy by IPOPT (an independent
    solver on the uncondensed form): the reference the condensed QP must reproduce."""
    a, lba, uba, g, lbx, ubx = prob._sparse_data(*args)
    qp = ca.conic("ref", "nlpsol", {"h": prob._h.sparsity(), "a": a.sparsity()},
                  {"nlpsol": "ipopt", "error_on_fail": True,
                   "nlpsol_options": {"print_time": False, "ipopt": {
                       "print_level": 0, "sb": "yes", "tol": 1e-12}}})
    return np.asarray(qp(h=prob._h, g=g, a=a, lba=lba, uba=uba, lbx=lbx, ubx=ubx)["x"]).ravel()


def _problem_pair():
    dense = ProblemOne(MpcConfig(horizon=N, compile=False, qp_solver="daqp"), P)
    sparse = ProblemOne(MpcConfig(horizon=N, compile=False, qp_solver="hpipm"), P)
    return dense, sparse


@pytest.mark.parametrize("offset_m, tilt_rad, gust", [
    (0.3, 0.05, 0.0),     # near hover: nothing active
    (4.0, 0.3, 3.0),      # far off, tilted, in a gust: inputs saturate, slacks open
])
def test_the_condensed_qp_is_the_sparse_qp(offset_m, tilt_rad, gust):
    dense, sparse = _problem_pair()
    tr = trim_hover(P)
    x0 = tr.x.copy()
    x0[0] += offset_m
    x0[3] = -offset_m
    x0[6] = tilt_rad
    x0[10] = 0.5
    xref = np.tile(tr.x, (N + 1, 1))
    uref = np.tile(tr.u, (N, 1))
    d = np.array([gust, -gust, 0.5, 0.0, 0.0, 0.0])
    w = dense._initial_guess(x0, xref, uref)
    args = (w, x0, xref.T, uref.T, d, np.zeros(0))
    ref = _sparse_solution(sparse, args)
    got = dense._dense_qp.solve(dense._dense_data(*args))
    assert got.success
    assert np.max(np.abs(got.dw - ref)) < 1e-6 * max(1.0, np.max(np.abs(ref)))
    if offset_m > 1:       # the far case does exercise the bounds: something is active
        ue = (w + got.dw).reshape(-1)[[i for k in range(N) for i in range(
            dense._iu(k).start, dense._iu(k).stop)]].reshape(N, -1)
        lo, hi = dense._u_lo, dense._u_hi
        assert np.any(np.isclose(ue[:, :4], lo) | np.isclose(ue[:, :4], hi)) or np.max(
            ue[:, 4]) > 1e-6


def test_one_rti_step_with_either_qp_gives_the_same_plan():
    """The condensed (DAQP) and the previous default (sparse, HPIPM) take the same RTI step;
    they differ by HPIPM's interior-point tolerance only."""
    dense, sparse = _problem_pair()
    tr = trim_hover(P)
    x0 = tr.x.copy()
    x0[0:3] += [0.2, -0.1, 0.1]
    xref, uref = np.tile(tr.x, (N + 1, 1)), np.tile(tr.u, (N, 1))
    a, b = dense.solve(x0, xref, uref), sparse.solve(x0, xref, uref)
    assert a.success and b.success
    du = np.abs(a.u_plan - b.u_plan)
    assert np.max(du[:, 0]) < 1e-3 * tr.u[0]                 # thrust (N)
    assert np.max(du[:, 1:]) < 0.01                          # vane commands
    dx = np.abs(a.x_plan - b.x_plan)
    assert np.max(dx[:, 0:3]) < 1e-3 and np.max(dx) < 0.05    # m; m/s, rad, rad/s


def test_a_warm_solve_reuses_the_active_set():
    """The second solve of the same problem starts from the first one's active set."""
    dense, _ = _problem_pair()
    tr = trim_hover(P)
    x0 = tr.x.copy()
    x0[0] += 4.0
    xref, uref = np.tile(tr.x, (N + 1, 1)), np.tile(tr.u, (N, 1))
    w = dense._initial_guess(x0, xref, uref)
    args = (w, x0, xref.T, uref.T, np.zeros(6), np.zeros(0))
    cold = dense._dense_qp.solve(dense._dense_data(*args))
    warm = dense._dense_qp.solve(dense._dense_data(*args))
    assert cold.success and warm.success
    assert cold.iterations > 1 and warm.iterations <= 1
    assert np.allclose(cold.dw, warm.dw, atol=1e-9)


def test_buffered_function_writes_numpy_in_place_and_checks_its_inputs():
    x = ca.MX.sym("x", 2, 3)
    fn = BufferedFunction(ca.Function("f", [x], [ca.densify(2 * x.T)]))
    a = np.arange(6.0).reshape(2, 3)
    out = fn(a)[0]
    assert np.array_equal(out, 2 * a.T)
    assert fn(a + 1)[0] is out                      # the same buffer, overwritten
    assert np.array_equal(out, 2 * (a + 1).T)
    with pytest.raises(ValueError, match="expected"):
        fn(np.zeros(5))
    sparse = ca.Function("g", [x], [ca.MX.eye(3)])
    with pytest.raises(ValueError, match="not dense"):
        BufferedFunction(sparse)


def test_a_condensed_qp_the_active_set_cannot_finish_is_solved_sparse():
    """Condensing is ill-conditioned when the predicted dynamics grow fast over the horizon
    (seen after a learned-model update: Hessian condition number 2e15, DAQP out of
    iterations). Such a step is solved by the sparse QP instead, and counted."""
    prob = ProblemOne(MpcConfig(horizon=N, compile=False, qp_solver="daqp",
                                qp_active_set_iter_max=0), P)
    tr = trim_hover(P)
    x0 = tr.x.copy()
    x0[0] += 1.0
    xref, uref = np.tile(tr.x, (N + 1, 1)), np.tile(tr.u, (N, 1))
    res = prob.solve(x0, xref, uref)
    assert res.success and res.status.startswith("daqp_exitflag_-4>hpipm")
    assert prob.qp_fallbacks == 1
    ref = ProblemOne(MpcConfig(horizon=N, compile=False, qp_solver="hpipm"), P)
    assert np.allclose(res.u_plan, ref.solve(x0, xref, uref).u_plan)


def _far_state():
    tr = trim_hover(P)
    x0 = tr.x.copy()
    x0[0], x0[3], x0[6], x0[10] = 4.0, -4.0, 0.3, 0.5
    return tr, x0


def _qp_case(prob: ProblemOne, far: bool):
    """Hover 0.3 m off, or far off, tilted and in a gust (inputs saturate, slacks open):
    the state, references, disturbance and initial guess of one QP."""
    tr, x0 = _far_state()
    if not far:
        x0 = tr.x.copy()
        x0[0] += 0.3
    xref, uref = np.tile(tr.x, (N + 1, 1)), np.tile(tr.u, (N, 1))
    d = np.array([3.0, -3.0, 0.5, 0.0, 0.0, 0.0]) if far else np.zeros(6)
    return x0, xref, uref, d, prob._initial_guess(x0, xref, uref)


@pytest.mark.parametrize("far", [False, True])
def test_piqp_solves_the_sparse_qp_exactly(far):
    """PIQP, on the same sparse QP the HPIPM path assembles, with its initial state fixed by
    equal bounds, matches the independent IPOPT solution to its tolerance."""
    prob = ProblemOne(MpcConfig(horizon=N, compile=False, qp_solver="piqp"), P)
    x0, xref, uref, d, w = _qp_case(prob, far)
    args = (w, x0, xref.T, uref.T, d, np.zeros(0))
    ref = _sparse_solution(prob, args)
    got = prob._piqp.solve(*prob._sparse_buf(*args))
    assert got.success, got.status
    assert np.max(np.abs(got.dw - ref)) < 1e-4 * max(1.0, np.max(np.abs(ref)))
    second = prob._piqp.solve(*prob._sparse_buf(*args))     # the updated workspace
    assert second.success and np.allclose(second.dw, got.dw, atol=1e-6)


def test_piqp_failure_is_a_failed_solve_not_an_exception():
    """A QP the interior point cannot finish (iteration limit) is reported as a failed
    solve, which Algorithm 1 answers with its fallbacks; non-finite data never reaches it."""
    prob = ProblemOne(MpcConfig(horizon=N, compile=False, qp_solver="piqp", qp_iter_max=1), P)
    tr, x0 = _far_state()
    xref, uref = np.tile(tr.x, (N + 1, 1)), np.tile(tr.u, (N, 1))
    res = prob.solve(x0, xref, uref)        # HPIPM, its fallback, has the same limit
    assert not res.success and res.status.startswith("piqp_") and ">hpipm:" in res.status
    assert prob.qp_fallbacks == 1
    bad = x0.copy()
    bad[9] = np.nan
    w = prob._initial_guess(bad, xref, uref)
    got = prob._piqp.solve(*prob._sparse_buf(w, bad, xref.T, uref.T, np.zeros(6), np.zeros(0)))
    assert not got.success and got.status == "qp_data_not_finite"


def test_the_qp_pattern_holds_no_structural_zeros_of_the_dynamics():
    """The stage Jacobians' exact zeros (translation and yaw invariance) are out of the QP's
    pattern: every entry the pattern keeps is nonzero somewhere over a flight-like set of
    linearisation points (random states, inputs and disturbances)."""
    prob = ProblemOne(MpcConfig(horizon=N, compile=False, qp_solver="piqp"), P)
    pat = prob._sparse_data.sparsity_out(0)
    seen = np.zeros(pat.nnz(), dtype=bool)
    rng = np.random.default_rng(0)
    tr = trim_hover(P)
    for _ in range(5):
        x0 = tr.x + rng.normal(0, 0.3, 12)
        xref, uref = np.tile(tr.x, (N + 1, 1)), np.tile(tr.u, (N, 1)) * (1 + 0.1 * rng.normal())
        w = prob._initial_guess(x0, xref, uref) + rng.normal(0, 0.05, prob.nw)
        a_nz = prob._sparse_buf(w, x0, xref.T, uref.T, rng.normal(0, 1, 6), np.zeros(0))[0]
        seen |= a_nz != 0
    assert seen.mean() > 0.99


def test_the_buffered_hpipm_call_is_the_keyword_call_call_after_call():
    """``HpipmQp`` (the default path) calls CasADi's HPIPM conic on numpy buffers. The
    conic uses its pointer arrays as scratch: a buffer set once returned zeros from the
    second call on. Call after call, on changing data, it must give the keyword call's
    answer exactly."""
    prob = ProblemOne(MpcConfig(horizon=N, compile=False), P)
    tr = trim_hover(P)
    rng = np.random.default_rng(3)
    xref = np.tile(tr.x, (N + 1, 1))
    uref = np.tile(tr.u, (N, 1))
    for k in range(4):
        x0 = tr.x.copy()
        x0[0:3] += rng.normal(0, 1.0, 3)
        w = prob._initial_guess(x0, xref, uref)
        args = (w, x0, xref.T, uref.T, rng.normal(0, 0.5, 6), np.zeros(0))
        a, lba, uba, g, lbx, ubx = prob._sparse_data(*args)
        ref = prob._qp(h=prob._h, g=g, a=a, lba=lba, uba=uba, lbx=lbx, ubx=ubx)
        got = prob._hpipm.solve(*prob._sparse_buf(*args))
        assert got.success, (k, got.status)
        assert np.max(np.abs(got.dw)) > 1e-3            # a real step, not an empty buffer
        np.testing.assert_array_equal(got.dw, np.asarray(ref["x"]).ravel())
        assert got.cost == float(ref["cost"])


@pytest.mark.parametrize("far", [False, True])
def test_hpipm_through_its_own_interface_solves_the_sparse_qp(far, ocp_solver):
    """``HpipmOcpQp`` (HPIPM's C interface, x_0 eliminated, one-sided rows masked) solves
    the same sparse QP as the independent IPOPT reference, to HPIPM's tolerance, in the
    iterations CasADi's HPIPM conic takes; its kept workspace gives the same answer on the
    next call, and an initial state off the linearisation point is eliminated exactly.
    Warm-started from its own solution, it converges to it again in fewer iterations."""
    prob = ProblemOne(MpcConfig(horizon=N, compile=False, qp_solver=ocp_solver), P)
    warm = ProblemOne(MpcConfig(horizon=N, compile=False, qp_solver=ocp_solver,
                                qp_warm_start=True), P)
    x0, xref, uref, d, w = _qp_case(prob, far)
    for shift in (0.0, 0.2):          # 0.2: w's x_0 is not the state, dx_0 = -0.2 m
        w_k = w.copy()
        w_k[0] += shift
        args = (w_k, x0, xref.T, uref.T, d, np.zeros(0))
        ref = _sparse_solution(prob, args)
        got = prob._ocp.solve(*prob._sparse_buf(*args))
        casadi = prob._hpipm.solve(*prob._sparse_buf(*args))
        assert got.success and casadi.success, (got.status, casadi.status)
        scale = max(1.0, np.max(np.abs(ref)))
        assert np.max(np.abs(got.dw - ref)) < 2e-3 * scale
        if ocp_solver == "hpipm-ocp":   # the same library: as close as CasADi's call
            assert np.max(np.abs(got.dw - ref)) <= 2 * np.max(np.abs(casadi.dw - ref)) + 1e-6
        # (the native library is HPIPM's previous generation: its residuals stop it an
        # iteration earlier here, 1.7e-3 off where CasADi's call is 4.9e-4 off; both within
        # the bound above)
        assert abs(got.iterations - casadi.iterations) <= 2
        assert got.dw[0] == pytest.approx(-shift)
        again = prob._ocp.solve(*prob._sparse_buf(*args))
        np.testing.assert_array_equal(again.dw, got.dw)
        warm._ocp.reset()
        first = warm._ocp.solve(*warm._sparse_buf(*args))     # cold after a reset
        np.testing.assert_array_equal(first.dw, got.dw)
        second = warm._ocp.solve(*warm._sparse_buf(*args))
        assert second.success and second.iterations < first.iterations
        assert np.max(np.abs(second.dw - ref)) < 2e-3 * scale
        warm._ocp.reset()                                     # cold again
        np.testing.assert_array_equal(warm._ocp.solve(*warm._sparse_buf(*args)).dw, got.dw)
    if far:                           # the far QP is constrained: inputs at their bounds
        ue = (w + got.dw)[np.concatenate([np.arange(prob._iu(k).start, prob._iu(k).start + 4)
                                          for k in range(N)])].reshape(N, 4)
        assert np.any(np.isclose(ue, prob._u_lo, atol=1e-4) | np.isclose(ue, prob._u_hi,
                                                                        atol=1e-4))


def test_hpipm_ocp_refuses_bad_data_and_flies_the_rti_step(ocp_solver):
    """Non-finite data never reaches the library; a failed solve falls back to CasADi's
    HPIPM like the other solvers; one RTI step plans what CasADi's HPIPM plans."""
    prob = ProblemOne(MpcConfig(horizon=N, compile=False, qp_solver=ocp_solver), P)
    ref = ProblemOne(MpcConfig(horizon=N, compile=False, qp_solver="hpipm"), P)
    tr, x0 = _far_state()
    xref, uref = np.tile(tr.x, (N + 1, 1)), np.tile(tr.u, (N, 1))
    a, b = prob.solve(x0, xref, uref), ref.solve(x0, xref, uref)
    assert a.success and b.success and prob.qp_fallbacks == 0
    np.testing.assert_allclose(a.u_plan, b.u_plan, atol=2e-3 * np.max(np.abs(b.u_plan)))
    bad = x0.copy()
    bad[9] = np.inf
    w = prob._initial_guess(bad, xref, uref)
    got = prob._ocp.solve(*prob._sparse_buf(w, bad, xref.T, uref.T, np.zeros(6), np.zeros(0)))
    assert not got.success and got.status == "qp_data_not_finite"
    one = ProblemOne(MpcConfig(horizon=N, compile=False, qp_solver=ocp_solver,
                               qp_iter_max=1), P)
    res = one.solve(x0, xref, uref)
    assert not res.success and res.status.startswith("hpipm_max_iter>hpipm:")
    assert one.qp_fallbacks == 1
