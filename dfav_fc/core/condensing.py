"""The RTI QP of Problem 1 in condensed form, built and solved without a sparse solver.

Why: the sparse QP (352 variables, 540 rows at N = 20) spends most of its time in the
interior point's per-call set-up and its 10-15 iterations. Eliminating the states through
the linearised dynamics leaves a dense QP in the input and slack deviations only (5 N = 100
variables, 15 N rows), which a dual active-set solver (DAQP) warm-started from the previous
active set solves in one or two iterations, exactly (no interior-point tolerance).

One compiled CasADi function per action linearises the horizon and condenses it:

* prediction ``dx_{k+1} = A_k dx_k + B_k du_k + c_k`` gives ``dx_k = G_k dU + chat_k``
  (forward, ``G_k`` nonzero in its first 4 k columns only);
* Hessian and gradient by the backward recursion ``W_k = Q_k G_k + A_k^T W_{k+1}``,
  ``H(i, :) = B_i^T W_{i+1}`` (O(N^2), not the O(N^3) of ``G^T Q G``);
* the stage rows are Problem 1's own (``ProblemOne._stage_rows``), linear in
  ``(x_{k+1}, u_k, s_k)``: their Jacobians times ``G_{k+1}``.

Variables are ordered ``z = [dU (4 N), dS (N)]``: the slacks enter neither the dynamics nor
the quadratic coupling, so their Hessian block stays diagonal.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import casadi as ca
import numpy as np

from dfav_fc.core.model import NU, NX

if TYPE_CHECKING:
    from dfav_fc.core.mpc import ProblemOne

DAQP_INF = 1e30   # DAQP's "no bound"
# The slacks are solved for in units of SLACK_SCALE (the QP is the same, its variables
# scaled). In unit scale a contraction row carries its slack with kappa = rho_bounds /
# rho_soft = 100 against O(10) state coefficients, and DAQP cycled (exit -2) on the QP of a
# repeated hover solve with the shifted guess, warm or cold; at 0.1 or 0.01 it solved it
# (tests/test_controller.py, the deadline test, flies that sequence).
SLACK_SCALE = 0.1
VERSION = "condensed-v3"  # part of the compiled artefact's cache key: bump on any change here


def build_condensed(prob: ProblemOne) -> tuple[ca.Function, np.ndarray, np.ndarray]:
    """The compiled-to-be function (wbar, x0, xref, uref, d, coef) -> (H, g, D, lo, hi,
    z_lo, z_hi, G, chat), and the constant row bounds it subtracts from."""
    n, nc, nue = prob.n, prob.n_coef, NU + 1
    h_dm = prob._h
    # Row Jacobians of one stage (rows are linear in xn and ue for a fixed xbar_next).
    xn_s, ue_s = ca.SX.sym("xn", NX), ca.SX.sym("ue", nue)
    xr_s, xb_s = ca.SX.sym("xr", NX), ca.SX.sym("xb", NX)
    r_s, lo0, hi0 = prob._stage_rows(xn_s, ue_s, xr_s, 0, xb_s)
    rows_fn = ca.Function("rows", [xn_s, ue_s, xr_s, xb_s],
                          [r_s, ca.jacobian(r_s, xn_s), ca.jacobian(r_s, ue_s)])
    nr = r_s.shape[0]
    lo, hi = [], []
    for k in range(n):
        lo += lo0
        hi += hi0[:-1] + [float(prob._c2[k])]
    # Cost: 0.5 dw' H dw + (H wbar + grad)' dw, split into stage blocks.
    xr_sx, ur_sx = ca.SX.sym("xr", NX, n + 1), ca.SX.sym("ur", NU, n)
    _, grad_sx = prob._hessian_gradient(xr_sx, ur_sx)
    grad_fn = ca.Function("grad", [xr_sx, ur_sx], [grad_sx])

    wbar = ca.MX.sym("wbar", prob.nw)
    x0 = ca.MX.sym("x0", NX)
    xref = ca.MX.sym("xref", NX, n + 1)
    uref = ca.MX.sym("uref", NU, n)
    d, coef = ca.MX.sym("d", 6), ca.MX.sym("coef", nc)
    xb = [wbar[prob._ix(k)] for k in range(n + 1)]
    ueb = [wbar[prob._iu(k)] for k in range(n)]
    fb, am, bm = prob._stage.map(n)(ca.horzcat(*xb[:n]),
                                    ca.horzcat(*[u[:NU] for u in ueb]),
                                    ca.repmat(d, 1, n), ca.repmat(coef, 1, n))
    a_k = [am[:, k * NX:(k + 1) * NX] for k in range(n)]
    b_k = [bm[:, k * NU:(k + 1) * NU] for k in range(n)]
    gw = ca.mtimes(ca.DM(h_dm), wbar) + grad_fn(xref, uref)
    nu_all = NU * n
    # Forward: G_k (NX x 4k, the nonzero columns) and chat_k.
    g_k: list[ca.MX] = [ca.MX(NX, 0)]
    c_k: list[ca.MX] = [x0 - xb[0]]
    for k in range(n):
        gk = ca.mtimes(a_k[k], g_k[k]) if k else ca.MX(NX, 0)
        g_k.append(ca.horzcat(gk, b_k[k]))
        c_k.append(ca.mtimes(a_k[k], c_k[k]) + fb[:, k] - xb[k + 1])

    def full(gk: ca.MX) -> ca.MX:
        return ca.horzcat(gk, ca.MX(gk.shape[0], nu_all - gk.shape[1]))

    # Backward: W_k = Q_k G_k + A_k' W_{k+1}; lam_k likewise for the gradient.
    q_k = [ca.DM(h_dm[prob._ix(k), prob._ix(k)]) for k in range(n + 1)]
    gx = [gw[prob._ix(k)] for k in range(n + 1)]
    w_next = ca.mtimes(q_k[n], full(g_k[n]))
    lam_next = ca.mtimes(q_k[n], c_k[n]) + gx[n]
    h_rows: list[ca.MX] = [None] * n    # type: ignore[list-item]
    g_u: list[ca.MX] = [None] * n       # type: ignore[list-item]
    for i in range(n - 1, -1, -1):
        h_rows[i] = ca.mtimes(b_k[i].T, w_next)
        g_u[i] = ca.mtimes(b_k[i].T, lam_next)
        if i:
            w_next = ca.mtimes(q_k[i], full(g_k[i])) + ca.mtimes(a_k[i].T, w_next)
            lam_next = ca.mtimes(q_k[i], c_k[i]) + gx[i] + ca.mtimes(a_k[i].T, lam_next)
    huu = ca.vertcat(*h_rows)
    r_blocks = [ca.DM(h_dm[prob._iu(k), prob._iu(k)]) for k in range(n)]
    hu_diag = ca.diagcat(*[r[:NU, :NU] for r in r_blocks])
    sc = SLACK_SCALE
    hs_diag = sc**2 * ca.diagcat(*[r[NU:, NU:] for r in r_blocks])
    huu = 0.5 * (huu + huu.T) + hu_diag
    h_c = ca.diagcat(huu, hs_diag)
    g_c = ca.vertcat(ca.vertcat(*[g_u[i] + gw[prob._iu(i)][:NU] for i in range(n)]),
                     sc * ca.vertcat(*[gw[prob._iu(i)][NU:] for i in range(n)]))
    # Stage rows: value at z = 0 and their Jacobians through G_{k+1}.
    d_u, d_s, r0 = [], [], []
    for k in range(n):
        val, jx, ju = rows_fn(xb[k + 1] + c_k[k + 1], ueb[k], xref[:, k + 1], xb[k + 1])
        sel_u = ca.horzcat(ca.MX(nr, NU * k), ju[:, :NU], ca.MX(nr, NU * (n - k - 1)))
        d_u.append(full(ca.mtimes(jx, g_k[k + 1])) + sel_u)
        d_s.append(ca.horzcat(ca.MX(nr, k), sc * ju[:, NU:], ca.MX(nr, n - k - 1)))
        r0.append(val)
    d_c = ca.horzcat(ca.vertcat(*d_u), ca.vertcat(*d_s))
    r0 = ca.vertcat(*r0)
    lo_dm, hi_dm = ca.DM(lo), ca.DM(hi)
    u_lo = ca.DM(np.tile(prob._u_lo, n))
    u_hi = ca.DM(np.tile(prob._u_hi, n))
    ubar = ca.vertcat(*[u[:NU] for u in ueb])
    sbar = ca.vertcat(*[u[NU:] for u in ueb])
    z_lo = ca.vertcat(u_lo - ubar, -sbar / sc)
    z_hi = ca.vertcat(u_hi - ubar, ca.DM.ones(n) * DAQP_INF)
    g_stack = ca.vertcat(*[full(g) for g in g_k])
    c_stack = ca.vertcat(*c_k)
    # Dense outputs for numpy buffers (codegen.BufferedFunction); the row matrix comes out
    # transposed, so its column-major buffer is the row-major matrix DAQP reads in place.
    outs = [h_c, g_c, d_c.T, lo_dm - r0, hi_dm - r0, z_lo, z_hi, g_stack, c_stack]
    fn = ca.Function("dfav_condensed", [wbar, x0, xref, uref, d, coef],
                     [ca.densify(o) for o in outs],
                     ["wbar", "x0", "xref", "uref", "d", "coef"],
                     ["h", "g", "a_t", "lba", "uba", "lbz", "ubz", "gx", "cx"])
    return fn, np.array(lo), np.array(hi)


@dataclass
class DaqpResult:
    success: bool
    status: str
    dw: np.ndarray
    iterations: int
    cost: float


class DaqpQp:
    """DAQP on the condensed QP, its workspace kept between calls (warm active set)."""

    def __init__(self, prob: ProblemOne, iter_max: int) -> None:
        import daqp

        self._daqp = daqp
        self.n = n = prob.n
        self.nw = prob.nw
        self.iter_max = iter_max
        self._model = None
        # Where z = [dU, dS] and the predicted dX land in the stacked decision vector w.
        ue = prob._ue_idx.reshape(n, NU + 1)
        self._x_idx, self._u_idx, self._s_idx = prob._x_idx, ue[:, :NU].ravel(), ue[:, NU]

    def reset(self) -> None:
        """Drop the workspace: the next solve starts from an empty active set."""
        self._model = None

    @staticmethod
    def _failed(nw: int, status: str) -> DaqpResult:
        return DaqpResult(False, status, np.zeros(nw), 0, float("nan"))

    def solve(self, data: list[np.ndarray]) -> DaqpResult:
        """``data``: the condensed function's outputs as numpy arrays (its buffers)."""
        h, g, a_t, lba, uba, lbz, ubz, gx, cx = data
        g, lba, uba, lbz, ubz, cx = (v.ravel() for v in (g, lba, uba, lbz, ubz, cx))
        a = a_t.T   # row-major view of the rows (see build_condensed)
        bu = np.minimum(np.concatenate([ubz, uba]), DAQP_INF)
        bl = np.maximum(np.concatenate([lbz, lba]), -DAQP_INF)
        if not all(np.all(np.isfinite(v)) for v in (h, g, a, bu, bl, gx, cx)):
            # A linearisation that overflowed (absurd state): no QP to hand to the solver.
            self.reset()
            return self._failed(self.nw, "qp_data_not_finite")
        try:
            if self._model is None:
                self._model = self._daqp.Model()
                flag = self._model.setup(h, g, a, bu, bl, np.zeros(bu.size, dtype=np.intc))[0]
                self._model.settings = {"iter_limit": self.iter_max}
            else:
                flag = self._model.update(H=h, f=g, A=a, bupper=bu, blower=bl)
            if flag < 0:     # set-up refused (e.g. H not positive definite)
                self.reset()
                return self._failed(self.nw, f"daqp_setup_{flag}")
            z, fval, flag, info = self._model.solve()
        except RuntimeError as exc:
            self.reset()
            return self._failed(self.nw, f"daqp_error:{exc}")
        z = np.asarray(z, dtype=float)
        if flag not in (1, 2) or not np.all(np.isfinite(z)):
            self.reset()
            return self._failed(self.nw, f"daqp_exitflag_{flag}")
        du = z[:NU * self.n]
        dw = np.empty(self.nw)
        dw[self._x_idx] = gx @ du + cx
        dw[self._u_idx] = du
        dw[self._s_idx] = SLACK_SCALE * z[NU * self.n:]
        iters = int(info.get("iterations", 0)) if isinstance(info, dict) else 0
        return DaqpResult(True, "optimal" if flag == 1 else "soft_optimal", dw, iters,
                          float(fval))
