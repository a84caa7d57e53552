"""Problem 1 of the paper (Eq. 34) as a nonlinear MPC over a multiple-shooting RK4 horizon.

The prediction model is the nominal physics plus two additive terms that enter as NLP
*parameters*, so changing them never rebuilds anything:

* ``d`` (6): a constant acceleration on the velocity (NED) and rate rows: MPC-CFC's
  disturbance estimate, held over the horizon;
* ``coef`` (n): the learned discrepancy coefficients (adaptive SINDy), through a
  ``Discrepancy`` that maps (x, u, coef) to a state-derivative correction.

Nominal MPC, MPC-CFC and the proposed controller therefore share one problem and one
compiled artefact; they differ only in parameter values.

Two solvers answer the same problem:

* ``"sqp"`` (default): Gauss-Newton SQP in real-time-iteration form. Each iteration
  linearises the horizon with one compiled, stage-mapped CasADi function and solves the QP
  with ``qp_solver``: CasADi's HPIPM interface (default), PIQP on the same sparse QP
  (``sparse_qp.py``) or DAQP on the condensed QP (``condensing.py``). The Hessian is the constant
  Gauss-Newton one of the least-squares cost. ``sqp_iter`` iterations per step (1 = RTI).
  Full Gauss-Newton steps need not converge: from a 0.2 m offset at N = 8 the iterates
  oscillate with every QP solver (tests/test_qp_solvers.py compares single steps).
* ``"ipopt"``: the paper's configuration (CasADi + IPOPT, exact Hessian, full convergence)
  on the exact NLP, as the reference.

Constraints (34f) contraction and (34g) terminal set are softened with exact L1 penalties
(one non-negative slack per stage, carried as an extra control, shared with the state
bounds (34e)); input bounds (34d) and the vane-allocation polytope are hard. Every constraint on
x_{k+1} is written at stage k through x_{k+1} = F(x_k, u_k), so each stage owns its slacks.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import sys
import time
from dataclasses import dataclass, field
from typing import Protocol

import casadi as ca
import numpy as np
import scipy.linalg

from dfav_fc.core.actuators import input_bounds
from dfav_fc.core.codegen import BufferedFunction, compile_function
from dfav_fc.core.hpipm_ocp import HpipmOcpQp, HpipmOptions, native_status
from dfav_fc.core.model import NU, NX, model_functions, rk4_step
from dfav_fc.core.params import ActuatorLimits, VehicleParams
from dfav_fc.core.sparse_qp import HpipmQp
from dfav_fc.core.trim import trim_hover

NS = 1                      # one slack per stage, shared by state bounds and contraction
NUE = NU + NS               # extended control per stage
DYN_ROWS = (3, 4, 5, 9, 10, 11)
_BOUNDED = (6, 7, 9, 10, 11)  # phi, theta, p, q, r (34e); psi and translation are free
_MODULE_VERSION = "mpc-v8"
QP_SOLVERS = ("auto", "hpipm", "hpipm-ocp", "hpipm-native", "piqp", "daqp")


def resolve_qp_solver(name: str) -> tuple[str, str]:
    """``auto``: ``hpipm-native`` where that library loads on this CPU, else ``hpipm``;
    any other name is itself. With the reason, for the daemon's and the benches' start."""
    if name != "auto":
        return name, "asked for"
    ok, why = native_status()
    return ("hpipm-native", why) if ok else ("hpipm", f"CasADi's HPIPM: {why}")


@contextlib.contextmanager
def _quiet_stdout():
    """Silence C-level writes to fd 1 (solver interfaces that print on set-up)."""
    sys.stdout.flush()
    saved = os.dup(1)
    with open(os.devnull, "w") as null:
        os.dup2(null.fileno(), 1)
        try:
            yield
        finally:
            sys.stdout.flush()
            os.dup2(saved, 1)
            os.close(saved)


class Discrepancy(Protocol):
    """A learned model correction: x_dot += correction(x, u, coef)."""

    key: str
    n_coef: int

    def xdot_correction(self, x: ca.SX, u: ca.SX, coef: ca.SX) -> ca.SX: ...


@dataclass(frozen=True)
class NoDiscrepancy:
    key: str = "none"
    n_coef: int = 0

    def xdot_correction(self, x: ca.SX, u: ca.SX, coef: ca.SX) -> ca.SX:
        return ca.SX.zeros(NX)


@dataclass(frozen=True)
class MpcConfig:
    """Problem 1 settings. Weights are per unit of state/input in SI units."""

    horizon: int = 20
    dt_s: float = 0.05
    rk4_substeps: int = 1
    q_diag: tuple[float, ...] = (40.0, 40.0, 40.0, 4.0, 4.0, 4.0, 2.0, 2.0, 1.0, 0.1, 0.1, 0.1)
    p_diag: tuple[float, ...] = (0.05, 40.0, 40.0, 40.0)
    terminal_scale: float = 1.0        # R = scale * DARE solution at hover (see docs)
    omega_contraction: float = 0.08    # paper's omega (Eq. 35), bound t_p omega/(tau - t_l)
    vartheta_terminal: float = 0.04    # paper's vartheta: ||e(t_l + t_p)|| <= vartheta
    use_contraction: bool = True
    rho_soft: float = 20.0             # L1 penalty on contraction/terminal slack (1/m^2)
    rho_bounds: float = 2000.0         # L1 penalty on state-bound slack
    angle_max_rad: float = math.pi / 4
    rate_max_rad_s: float = 2.0
    solver: str = "sqp"                # 'sqp' | 'ipopt'
    sqp_iter: int = 1
    sqp_tol: float = 1e-6
    # 'auto' (default): 'hpipm-native' where it loads on this CPU, else 'hpipm'.
    # 'hpipm': the sparse QP through CasADi's HPIPM interface; 'hpipm-ocp': the
    # same QP and library through HPIPM's own C interface (hpipm_ocp.py); 'hpipm-native':
    # that interface on an HPIPM whose BLASFEO is built for AVX2 and FMA (CasADi's is the
    # generic C target; `dfav-fc hpipm install`); 'piqp': the same
    # QP by PIQP (multistage KKT, workspace kept, updated in place); 'daqp': the QP
    # condensed onto the inputs in the same compiled call that linearises, solved by DAQP
    # (dual active set, warm workspace). The others fall back to hpipm on a step they
    # fail. Faster, exact, and worse in transients: docs/controller.md.
    qp_solver: str = "auto"
    qp_iter_max: int = 40               # HPIPM, PIQP: interior-point iterations
    # hpipm-ocp: start each QP from the previous one's primal-dual solution (cold after a
    # failure or a reset). 3 interior-point iterations instead of 8 on the ideal-state
    # bench flight, but 9 through the flight stack (noisy state): off (docs/controller.md)
    qp_warm_start: bool = False
    qp_tol: float = 1e-6                # PIQP: absolute residual and duality-gap tolerance
    qp_active_set_iter_max: int = 400   # DAQP: active-set changes; then the sparse QP
    ipopt_max_iter: int = 200
    ipopt_tol: float = 1e-8
    # 'plain': the NLP expanded to one SX graph, evaluated by CasADi's virtual machine
    # (exact Hessian: the paper's configuration as first written); 'compiled': the same NLP
    # as a map of one stage function over the horizon, its derivatives (exact Hessian
    # included) generated to C and compiled once into the disk cache - a fair reference.
    ipopt_derivatives: str = "plain"
    compile: bool = True

    def __post_init__(self) -> None:
        if not 1 <= self.horizon <= 400:
            raise ValueError(f"horizon must be in [1, 400], got {self.horizon}")
        if not (math.isfinite(self.dt_s) and 0.001 <= self.dt_s <= 0.5):
            raise ValueError(f"dt_s must be in [0.001, 0.5] s, got {self.dt_s}")
        if len(self.q_diag) != NX or len(self.p_diag) != NU:
            raise ValueError("q_diag needs 12 and p_diag 4 weights")
        if min(self.q_diag) < 0 or min(self.p_diag) <= 0:
            raise ValueError("weights: Q >= 0, P > 0")
        if self.solver not in ("sqp", "ipopt"):
            raise ValueError(f"solver must be 'sqp' or 'ipopt', got {self.solver!r}")
        if self.qp_solver not in QP_SOLVERS:
            raise ValueError(f"qp_solver must be one of {QP_SOLVERS}, got {self.qp_solver!r}")
        if not (math.isfinite(self.qp_tol) and 1e-12 <= self.qp_tol <= 1e-2):
            raise ValueError(f"qp_tol must be in [1e-12, 1e-2], got {self.qp_tol}")
        if self.sqp_iter < 1:
            raise ValueError("sqp_iter must be >= 1")
        if self.ipopt_derivatives not in ("plain", "compiled"):
            raise ValueError("ipopt_derivatives must be 'plain' or 'compiled', got "
                             f"{self.ipopt_derivatives!r}")

    @property
    def horizon_s(self) -> float:
        return self.horizon * self.dt_s

    def contraction_bounds(self) -> np.ndarray:
        """Squared bound on ||e(t_l + k t_i)|| for k = 1..N; the last is the terminal set."""
        k = np.arange(1, self.horizon + 1)
        c = self.omega_contraction * self.horizon_s / (k * self.dt_s)
        c[-1] = min(c[-1], self.vartheta_terminal)
        if not self.use_contraction:
            c[:-1] = 1e6
        return c**2


@dataclass(frozen=True)
class MpcResult:
    success: bool
    status: str
    x_plan: np.ndarray        # (N+1, 12)
    u_plan: np.ndarray        # (N, 4)
    slack_max: float
    iterations: int
    solve_time_s: float
    cost: float


@dataclass
class _Warm:
    w: np.ndarray | None = None
    lam_g: np.ndarray | None = None
    lam_x: np.ndarray | None = None


class ProblemOne:
    """Builds Problem 1 once; ``solve`` takes new parameters without rebuilding."""

    builds = 0  # process-wide count of solver builds, so tests can prove reuse

    def __init__(self, config: MpcConfig, params: VehicleParams,
                 limits: ActuatorLimits | None = None,
                 discrepancy: Discrepancy | None = None) -> None:
        self.config = config
        # The QP solver this problem runs ('auto' resolved) and why.
        self.qp_solver, self.qp_solver_reason = resolve_qp_solver(config.qp_solver)
        self.params = params
        self.limits = limits or ActuatorLimits()
        self.discrepancy = discrepancy or NoDiscrepancy()
        self.n_coef = self.discrepancy.n_coef
        self.n = config.horizon
        self.nw = self.n * (NX + NUE) + NX
        # Where the stacked states and extended inputs sit in w (stage-major).
        self._x_idx = np.concatenate([np.arange(self._ix(k).start, self._ix(k).stop)
                                      for k in range(self.n + 1)])
        self._ue_idx = np.concatenate([np.arange(self._iu(k).start, self._iu(k).stop)
                                       for k in range(self.n)])
        self._c2 = config.contraction_bounds()
        self._u_lo, self._u_hi = input_bounds(params, self.limits)
        self._q = np.diag(config.q_diag)
        self._p = np.diag(config.p_diag)
        t0 = time.perf_counter()
        self._stage = self._stage_function()
        self.terminal_weight = self._terminal_weight()
        self.compiled = False
        self.cache_hit = False
        self.compile_reason = "not compiled (MpcConfig.compile is off)"
        if config.solver == "sqp":
            self._build_sqp()
        elif config.ipopt_derivatives == "compiled":
            self._build_ipopt_compiled()
        else:
            self._build_ipopt()
        self.build_time_s = time.perf_counter() - t0
        ProblemOne.builds += 1
        self._warm = _Warm()
        self.last_timing: dict[str, float] = {}
        self.qp_fallbacks = 0     # QPs the default solver failed and HPIPM answered instead

    # ------------------------------------------------------------------ model
    def _stage_function(self) -> ca.Function:
        """x_{k+1} = F(x_k, u_k; d, coef) and its Jacobians over one RK4 interval.

        The Jacobians follow by the chain rule through the four RK4 stages, written in MX
        over one SX function of the continuous model and its Jacobian, then expanded to
        one SX function of the interval. Expanded, the interval is flat code: the QP-data
        call (20 of them mapped, and the assembly) took 0.12-0.14 ms instead of 0.32-0.35
        (nominal) and 0.33-0.46 instead of 0.64 (learned-dob), the same numbers to 1e-15
        relative; the map keeps the generated code one interval long, so it compiles in
        about the same time (33 s against 32.5 nominal, 47 against 40 learned; the whole
        problem, a cold cache; docs/controller.md).
        """
        x = ca.SX.sym("x", NX)
        u = ca.SX.sym("u", NU)
        d = ca.SX.sym("d", 6)
        coef = ca.SX.sym("coef", self.n_coef)
        pv = ca.DM(self.params.to_vector())
        f = model_functions().f
        e = ca.DM.zeros(NX, 6)
        for j, r in enumerate(DYN_ROWS):
            e[r, j] = 1.0
        xdot = f(x, u, ca.DM.zeros(3), pv) + e @ d + self.discrepancy.xdot_correction(x, u, coef)
        self.fpred = ca.Function("fpred", [x, u, d, coef], [xdot])
        jf = ca.Function("fpred_jac", [x, u, d, coef],
                         [xdot, ca.jacobian(xdot, ca.vertcat(x, u))])
        self._next_sx = ca.Function(
            "stage_next", [x, u, d, coef],
            [rk4_step(lambda xx, uu, _w, _p: self.fpred(xx, uu, d, coef), x, u, None, None,
                      self.config.dt_s, self.config.rk4_substeps)])
        xm, um = ca.MX.sym("x", NX), ca.MX.sym("u", NU)
        dm, cm = ca.MX.sym("d", 6), ca.MX.sym("coef", self.n_coef)
        nz = NX + NU
        sel_x = ca.DM.eye(nz)[:NX, :]
        sel_u = ca.DM.eye(nz)[NX:, :]
        h = self.config.dt_s / self.config.rk4_substeps
        xc, dxc = xm, sel_x
        for _ in range(self.config.rk4_substeps):
            k1, j1 = jf(xc, um, dm, cm)
            dk1 = j1 @ ca.vertcat(dxc, sel_u)
            k2, j2 = jf(xc + h / 2 * k1, um, dm, cm)
            dk2 = j2 @ ca.vertcat(dxc + h / 2 * dk1, sel_u)
            k3, j3 = jf(xc + h / 2 * k2, um, dm, cm)
            dk3 = j3 @ ca.vertcat(dxc + h / 2 * dk2, sel_u)
            k4, j4 = jf(xc + h * k3, um, dm, cm)
            dk4 = j4 @ ca.vertcat(dxc + h * dk3, sel_u)
            xc = xc + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            dxc = dxc + h / 6 * (dk1 + 2 * dk2 + 2 * dk3 + dk4)
        return ca.Function("stage", [xm, um, dm, cm],
                           [xc, dxc[:, :NX], dxc[:, NX:]]).expand()

    def predict(self, x0: np.ndarray, u_seq: np.ndarray, d: np.ndarray | None = None,
                coef: np.ndarray | None = None) -> np.ndarray:
        """Roll the prediction model forward (for tests and diagnostics)."""
        d = np.zeros(6) if d is None else d
        coef = np.zeros(self.n_coef) if coef is None else coef
        xs = [np.asarray(x0, float)]
        for u in u_seq:
            xs.append(np.asarray(self._next_sx(xs[-1], u, d, coef)).ravel())
        return np.array(xs)

    def _terminal_weight(self) -> np.ndarray:
        """DARE cost-to-go of the hover linearisation: makes Eq. 27 hold near the origin."""
        tr = trim_hover(self.params, self.limits)
        _, a, b = (np.asarray(m) for m in self._stage(tr.x, tr.u, np.zeros(6),
                                                       np.zeros(self.n_coef)))
        q = self._q * self.config.dt_s
        p = self._p * self.config.dt_s
        pos = [0, 1, 2, 8]  # position and yaw are pure integrators: regularise DARE
        q_reg = q.copy()
        q_reg[pos, pos] = np.maximum(q_reg[pos, pos], 1e-6)
        s = scipy.linalg.solve_discrete_are(a, b, q_reg, p)
        # The linear law of Algorithm 1 (terminal region and fallback) gets its own, gentler
        # Bryson weights (1 / largest acceptable value^2): with the MPC's stage weights a 1 m
        # error already saturates the vanes and the hover linearisation no longer holds.
        _, u_hi = input_bounds(self.params, self.limits)
        qb = np.diag(1.0 / np.array([1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.3, 0.3, 0.5, 1.0, 1.0,
                                     1.0]) ** 2)
        rb = np.diag(1.0 / np.array([0.3 * self.params.mass_kg * self.params.g_m_s2,
                                     *(0.5 * u_hi[1:])]) ** 2)
        sb = scipy.linalg.solve_discrete_are(a, b, qb * self.config.dt_s, rb * self.config.dt_s)
        self.lqr_gain = np.linalg.solve(rb * self.config.dt_s + b.T @ sb @ b, b.T @ sb @ a)
        return self.config.terminal_scale * s

    # ------------------------------------------------------------------ layout
    def _ix(self, k: int) -> slice:
        o = k * (NX + NUE)
        return slice(o, o + NX)

    def _iu(self, k: int) -> slice:
        o = k * (NX + NUE) + NX
        return slice(o, o + NUE)

    def _hessian_gradient(self, xref: ca.SX, uref: ca.SX) -> tuple[ca.DM, ca.SX]:
        """Constant Gauss-Newton Hessian and the reference-dependent gradient."""
        dt = self.config.dt_s
        h = ca.DM.zeros(self.nw, self.nw)
        g = ca.SX.zeros(self.nw)
        for k in range(self.n):
            ix, iu = self._ix(k), self._iu(k)
            h[ix, ix] = 2 * dt * self._q
            h[iu.start:iu.start + NU, iu.start:iu.start + NU] = 2 * dt * self._p
            h[iu.start + NU:iu.stop, iu.start + NU:iu.stop] = 2e-6 * np.eye(NS)
            g[ix] = -2 * dt * self._q @ xref[:, k]
            g[iu.start:iu.start + NU] = -2 * dt * self._p @ uref[:, k]
            g[iu.start + NU] = self.config.rho_bounds
        ixn = self._ix(self.n)
        h[ixn, ixn] = 2 * self.terminal_weight
        g[ixn] = -2 * self.terminal_weight @ xref[:, self.n]
        return ca.sparsify(h), g

    def _alloc_rows(self, u: ca.SX) -> ca.SX:
        """|a| + |c| <= d_max and |b| + |c| <= d_max as four two-sided linear rows."""
        a = u[1] / (2 * self.params.l1_m)
        b = u[2] / (2 * self.params.l1_m)
        c = u[3] / (4 * self.params.l2_m)
        return ca.vertcat(a + c, a - c, b + c, b - c)

    def _stage_rows(self, xn: ca.SX, ue: ca.SX, xr_next: ca.SX, k: int,
                    xbar_next: ca.SX | None) -> tuple[ca.SX, list, list]:
        """Rows of stage k: allocation on u_k, soft bounds and contraction on x_{k+1}."""
        dmax = self.limits.delta_max_rad
        # One slack s >= 0 per stage (penalty rho_bounds s) for both kinds of softened rows;
        # the contraction row uses kappa s, so violating it alone costs rho_soft per m^2.
        s_b = ue[NU]
        s_c = self.config.rho_bounds / self.config.rho_soft * s_b
        sel = ca.vertcat(*[xn[i] for i in _BOUNDED])
        bnd = np.array([self.config.angle_max_rad] * 2 + [self.config.rate_max_rad_s] * 3)
        e = xn - xr_next
        if xbar_next is None:       # exact (IPOPT)
            contr = ca.sumsqr(e)
        else:                       # linearised about the previous plan (SQP)
            ebar = xbar_next - xr_next
            contr = ca.sumsqr(ebar) + 2 * ca.dot(ebar, xn - xbar_next)
        rows = ca.vertcat(self._alloc_rows(ue), sel - s_b, sel + s_b, contr - s_c)
        inf = np.inf
        lo = [-dmax] * 4 + [-inf] * 5 + list(-bnd) + [-inf]
        hi = [dmax] * 4 + list(bnd) + [inf] * 5 + [float(self._c2[k])]
        return rows, lo, hi

    def _var_bounds(self, x0: ca.SX) -> tuple[ca.SX, ca.SX]:
        lbx = ca.SX.zeros(self.nw) - np.inf
        ubx = ca.SX.zeros(self.nw) + np.inf
        lbx[self._ix(0)] = x0
        ubx[self._ix(0)] = x0
        for k in range(self.n):
            iu = self._iu(k)
            lbx[iu] = np.concatenate([self._u_lo, np.zeros(NS)])
            ubx[iu] = np.concatenate([self._u_hi, [np.inf] * NS])
        return lbx, ubx

    # ------------------------------------------------------------------ SQP + QP solvers
    def _build_sqp(self) -> None:
        """QP in deviations dw = w - wbar from the linearisation point (well scaled)."""
        self._h = self._hessian_gradient(ca.SX.sym("xr", NX, self.n + 1),
                                         ca.SX.sym("ur", NU, self.n))[0]
        if self.qp_solver == "daqp":
            self._build_condensed()
        n, nc = self.n, self.n_coef
        stage_map = self._stage.map(n)
        # Symbolic QP assembly in SX from the stage linearisations (linear in w).
        fb = ca.SX.sym("fb", NX, n)
        am = ca.SX.sym("am", NX, NX * n)
        bm = ca.SX.sym("bm", NX, NU * n)
        wbar = ca.SX.sym("wbar", self.nw)
        x0 = ca.SX.sym("x0", NX)
        xref = ca.SX.sym("xref", NX, n + 1)
        uref = ca.SX.sym("uref", NU, n)
        dw = ca.SX.sym("dw", self.nw)
        w = wbar + dw
        rows, lo, hi = [], [], []
        # The stage Jacobians' exact zeros (translation and yaw invariance: 1260 of the
        # QP's 7980 nonzeros at N = 20), which the MX chain rule through RK4 cannot see; the
        # SX step function can. Masked out, they leave the QP's pattern, so the sparse
        # solvers factorise less.
        mask_a = ca.DM(self._next_sx.sparsity_jac(0, 0), 1.0)
        mask_b = ca.DM(self._next_sx.sparsity_jac(1, 0), 1.0)
        for k in range(n):
            xk, uk = w[self._ix(k)], w[self._iu(k)]
            ak = am[:, k * NX:(k + 1) * NX] * mask_a
            bk = bm[:, k * NU:(k + 1) * NU] * mask_b
            xn_lin = fb[:, k] + ak @ (xk - wbar[self._ix(k)]) + bk @ (
                uk[:NU] - wbar[self._iu(k)][:NU])
            rows.append(xn_lin - w[self._ix(k + 1)])   # gap, linearised at wbar
            lo += [0.0] * NX
            hi += [0.0] * NX
            r, l_, h_ = self._stage_rows(xn_lin, uk, xref[:, k + 1], k,
                                         wbar[self._ix(k + 1)])
            rows.append(r)
            lo += l_
            hi += h_
        gfun = ca.vertcat(*rows)
        a_qp = ca.jacobian(gfun, dw)
        offset = ca.substitute(gfun, dw, ca.DM.zeros(self.nw))
        h, grad = self._hessian_gradient(xref, uref)
        lbx, ubx = self._var_bounds(x0)
        lo_dm, hi_dm = ca.DM(lo), ca.DM(hi)
        assemble = ca.Function("qp_assemble", [fb, am, bm, wbar, x0, xref, uref],
                               [a_qp, lo_dm - offset, hi_dm - offset, h @ wbar + grad,
                                lbx - wbar, ubx - wbar])
        # Compose: stage linearisation mapped over the horizon, then the assembly.
        mx = {k: ca.MX.sym(k, *s) for k, s in (
            ("wbar", (self.nw, 1)), ("x0", (NX, 1)), ("xref", (NX, n + 1)),
            ("uref", (NU, n)), ("d", (6, 1)), ("coef", (nc, 1)))}
        xb = ca.horzcat(*[mx["wbar"][self._ix(k)] for k in range(n)])
        ub = ca.horzcat(*[mx["wbar"][self._iu(k)][:NU] for k in range(n)])
        fbm, amm, bmm = stage_map(xb, ub, ca.repmat(mx["d"], 1, n),
                                  ca.repmat(mx["coef"], 1, n))
        outs = assemble(fbm, amm, bmm, mx["wbar"], mx["x0"], mx["xref"], mx["uref"])
        qp_data = ca.Function("dfav_qp_data", [mx[k] for k in
                                                ("wbar", "x0", "xref", "uref", "d", "coef")],
                              outs)
        if self.config.compile:
            comp = compile_function(qp_data, self.problem_key())
            self._sparse_data = comp.function
            if self.qp_solver != "daqp":
                self.compiled, self.cache_hit = comp.compiled, comp.cache_hit
                self.compile_reason = comp.reason
            else:
                self.compiled = self.compiled and comp.compiled
                self.compile_reason = self.compile_reason or comp.reason
        else:
            self._sparse_data = qp_data
        self._h = h
        if self.qp_solver == "piqp":
            from dfav_fc.core.sparse_qp import PiqpQp

            per_stage = len(lo) // n          # the dynamics' NX rows first, then the rest
            eq_rows = np.concatenate([np.arange(k * per_stage, k * per_stage + NX)
                                      for k in range(n)])
            self._piqp = PiqpQp(h, a_qp.sparsity(), eq_rows, self._x_idx[:NX],
                                self.config.qp_iter_max, self.config.qp_tol)
        self._sparse_buf = BufferedFunction(self._sparse_data, sparse_ok=True)
        # mu0 = 100: the interior point starts more central, and takes 7-8 iterations where
        # it took 14 (the study's helix, case 2, MPC-CFC); res_m 1e-6 keeps the tracking it
        # had (MAE 6.86 mm, against 6.92). One set of options for both HPIPM paths.
        hp = HpipmOptions(iter_max=self.config.qp_iter_max)
        with _quiet_stdout():  # the HPIPM interface prints its detected structure
            self._qp = ca.conic("dfav_qp", "hpipm", {"h": h.sparsity(), "a": a_qp.sparsity()},
                {"inf": 1e4,  # HPIPM boxes every variable; 1e8 stalls its IPM
                 "hpipm": {"iter_max": hp.iter_max, "mode": hp.mode, "mu0": hp.mu0,
                           "res_g_max": hp.tol_stat, "res_b_max": hp.tol_eq,
                           "res_d_max": hp.tol_ineq, "res_m_max": hp.tol_comp},
                 "error_on_fail": False, "print_problem": False, "print_time": False,
                 "verbose": False})
            self._qp(h=h, a=ca.DM(a_qp.sparsity(), 0.0))  # first call prints too
        self._hpipm = HpipmQp(self._qp, h, a_qp.sparsity())
        if self.qp_solver in ("hpipm-ocp", "hpipm-native"):
            per_stage = len(lo) // n          # the dynamics' NX rows first, then the rest
            self._ocp = HpipmOcpQp(
                h, a_qp.sparsity(), [np.arange(self._ix(k).start, self._ix(k).stop)
                                     for k in range(n + 1)],
                [np.arange(self._iu(k).start, self._iu(k).stop) for k in range(n)],
                [np.arange(k * per_stage, k * per_stage + NX) for k in range(n)],
                [np.arange(k * per_stage + NX, (k + 1) * per_stage) for k in range(n)],
                dataclasses.replace(hp, warm_start=self.config.qp_warm_start),
                lib="native" if self.qp_solver == "hpipm-native" else "casadi")

    def _build_condensed(self) -> None:
        from dfav_fc.core.condensing import VERSION, DaqpQp, build_condensed

        fn = build_condensed(self)[0]
        if self.config.compile:
            comp = compile_function(fn, f"{self.problem_key()}|{VERSION}")
            fn, self.compiled, self.cache_hit = comp.function, comp.compiled, comp.cache_hit
            self.compile_reason = comp.reason
        self._dense_data = BufferedFunction(fn)
        self._dense_qp = DaqpQp(self, self.config.qp_active_set_iter_max)

    def problem_key(self) -> str:
        c = self.config
        return "|".join(map(str, (
            _MODULE_VERSION, c.horizon, c.dt_s, c.rk4_substeps, c.q_diag, c.p_diag,
            c.terminal_scale, c.omega_contraction, c.vartheta_terminal, c.use_contraction,
            c.rho_soft, c.rho_bounds, c.angle_max_rad, c.rate_max_rad_s,
            tuple(self.params.to_vector()), self.limits, self.discrepancy.key, self.n_coef)))

    # ------------------------------------------------------------------ IPOPT reference
    def _build_ipopt(self) -> None:
        n, nc = self.n, self.n_coef
        w = ca.SX.sym("w", self.nw)
        x0 = ca.SX.sym("x0", NX)
        xref = ca.SX.sym("xref", NX, n + 1)
        uref = ca.SX.sym("uref", NU, n)
        d = ca.SX.sym("d", 6)
        coef = ca.SX.sym("coef", nc)
        rows, lo, hi = [], [], []
        for k in range(n):
            xk, uk = w[self._ix(k)], w[self._iu(k)]
            xn = self._next_sx(xk, uk[:NU], d, coef)
            rows.append(xn - w[self._ix(k + 1)])
            lo += [0.0] * NX
            hi += [0.0] * NX
            r, l_, h_ = self._stage_rows(w[self._ix(k + 1)], uk, xref[:, k + 1], k, None)
            rows.append(r)
            lo += l_
            hi += h_
        h, grad = self._hessian_gradient(xref, uref)
        cost = 0.5 * ca.bilin(h, w, w) + ca.dot(grad, w)
        p = ca.vertcat(x0, ca.vec(xref), ca.vec(uref), d, coef)
        nlp = {"x": w, "f": cost, "g": ca.vertcat(*rows), "p": p}
        self._nlp = ca.nlpsol("dfav_ipopt", "ipopt", nlp, {"expand": True,
                                                            **self._ipopt_options()})
        self._g_lo, self._g_hi = np.array(lo), np.array(hi)
        lbx, ubx = self._var_bounds(x0)
        self._bounds = ca.Function("bounds", [x0], [lbx, ubx])
        self._cost = ca.Function("cost", [w, xref, uref], [cost])

    def _ipopt_options(self) -> dict:
        return {"print_time": False, "error_on_fail": False,
                "ipopt": {"print_level": 0, "sb": "yes", "tol": self.config.ipopt_tol,
                          "max_iter": self.config.ipopt_max_iter,
                          "warm_start_init_point": "yes", "mu_init": 1e-3}}

    def _build_ipopt_compiled(self) -> None:
        """The NLP of :meth:`_build_ipopt`, built as a map of one SX stage function (its
        rows do not depend on the stage index; only their bounds do), so the generated
        derivative code is one stage's, not the horizon's expanded graph (35 MB of C at
        N = 20, which did not compile in minutes). The nlpsol's functions are generated
        and compiled once into the disk cache (``codegen.compile_dependencies``)."""
        from dfav_fc.core.codegen import compile_dependencies

        n, nc = self.n, self.n_coef
        xk, xk1, xr1 = (ca.SX.sym(nm, NX) for nm in ("xk", "xk1", "xr1"))
        uek = ca.SX.sym("uek", NUE)
        d, coef = ca.SX.sym("d", 6), ca.SX.sym("coef", nc)
        r, lo0, hi0 = self._stage_rows(xk1, uek, xr1, 0, None)
        rows = ca.vertcat(self._next_sx(xk, uek[:NU], d, coef) - xk1, r)
        stage = ca.Function("ipopt_stage", [xk, uek, xk1, xr1, d, coef], [rows])
        w = ca.MX.sym("w", self.nw)
        x0 = ca.MX.sym("x0", NX)
        xref = ca.MX.sym("xref", NX, n + 1)
        uref = ca.MX.sym("uref", NU, n)
        dm, cm = ca.MX.sym("d", 6), ca.MX.sym("coef", nc)
        z = ca.reshape(w[:n * (NX + NUE)], NX + NUE, n)
        xs, ues = z[:NX, :], z[NX:, :]
        xnext = ca.horzcat(z[:NX, 1:], w[n * (NX + NUE):]) if n > 1 else w[n * (NX + NUE):]
        g = stage.map(n)(xs, ues, xnext, xref[:, 1:], ca.repmat(dm, 1, n),
                         ca.repmat(cm, 1, n))
        lo, hi = [], []
        for k in range(n):
            lo += [0.0] * NX + lo0
            hi += [0.0] * NX + hi0[:-1] + [float(self._c2[k])]
        # The quadratic cost of the SQP path: constant Hessian, reference-dependent gradient.
        xr_s, ur_s = ca.SX.sym("xr", NX, n + 1), ca.SX.sym("ur", NU, n)
        h, grad_sx = self._hessian_gradient(xr_s, ur_s)
        grad = ca.Function("grad", [xr_s, ur_s], [grad_sx])(xref, uref)
        cost = 0.5 * ca.bilin(ca.DM(h), w, w) + ca.dot(grad, w)
        p = ca.vertcat(x0, ca.vec(xref), ca.vec(uref), dm, cm)
        nlp = {"x": w, "f": cost, "g": ca.vec(g), "p": p}
        opts = self._ipopt_options()
        plain = ca.nlpsol("dfav_ipopt_c", "ipopt", nlp, opts)
        so = compile_dependencies(plain, self.problem_key() + "|ipopt-compiled")
        if so is None:             # no compiler: the same NLP, uncompiled
            self._nlp, self.compiled = plain, False
        else:
            self._nlp = ca.nlpsol("dfav_ipopt_c", "ipopt", str(so.path), opts)
            self.compiled, self.cache_hit = True, so.cache_hit
        self._g_lo, self._g_hi = np.array(lo), np.array(hi)
        x0s = ca.SX.sym("x0", NX)
        lbx, ubx = self._var_bounds(x0s)
        self._bounds = ca.Function("bounds", [x0s], [lbx, ubx])

    # ------------------------------------------------------------------ solve
    def time_solve_ms(self, n: int = 10) -> float:
        """Median wall time of ``n`` solves (after one not counted) from a state 0.3 m off a
        hover reference, the warm start reset afterwards: what the MPC part of one control
        action costs on this machine."""
        x0 = np.zeros(NX)
        x0[0] = 0.3
        xref = np.zeros((self.n + 1, NX))
        uref = np.tile([self.params.mass_kg * self.params.g_m_s2, 0.0, 0.0, 0.0], (self.n, 1))
        times = []
        for _ in range(max(1, n) + 1):
            t0 = time.perf_counter()
            self.solve(x0, xref, uref)
            times.append((time.perf_counter() - t0) * 1e3)
        self.reset_warm_start()
        times = times[1:]
        return float(np.median(times))

    def uncompiled_notice(self, n: int = 10) -> str | None:
        """None when the default solver runs compiled; otherwise the one loud line a
        daemon or bench prints at start, with the cost measured here."""
        if self.config.solver != "sqp" or self.compiled:
            return None
        return (f"MPC uncompiled: about {self.time_solve_ms(n):.0f} ms per action "
                f"({self.compile_reason}; the figures of README.md assume the compiled MPC; "
                f"install gcc, or set CC, and restart)")

    def reset_warm_start(self) -> None:
        self._warm = _Warm()
        for qp in (getattr(self, "_dense_qp", None), getattr(self, "_piqp", None),
                   getattr(self, "_ocp", None)):
            if qp is not None:
                qp.reset()

    def _initial_guess(self, x0: np.ndarray, xref: np.ndarray, uref: np.ndarray) -> np.ndarray:
        """Shifted previous solution (primal); the reference when there is none."""
        w = np.empty(self.nw)
        prev = self._warm.w
        if prev is not None:
            xs = prev[self._x_idx].reshape(self.n + 1, NX)
            ue = prev[self._ue_idx].reshape(self.n, NUE)
            w[self._x_idx] = np.vstack([xs[1:], xs[-1:]]).ravel()
            w[self._ue_idx] = np.vstack([ue[1:], ue[-1:]]).ravel()
        else:
            w[self._x_idx] = np.asarray(xref, float).ravel()
            w[self._ue_idx] = np.hstack([uref, np.zeros((self.n, NS))]).ravel()
        w[self._ix(0)] = x0
        return w

    def _unpack(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
        xs = w[self._x_idx].reshape(self.n + 1, NX)
        ue = w[self._ue_idx].reshape(self.n, NUE)
        return xs, ue[:, :NU], float(np.max(ue[:, NU:])) if self.n else 0.0

    def solve(self, x0: np.ndarray, xref: np.ndarray, uref: np.ndarray,
              d: np.ndarray | None = None, coef: np.ndarray | None = None) -> MpcResult:
        """Solve for the current state and reference window ((N+1,12), (N,4))."""
        d = np.zeros(6) if d is None else np.asarray(d, float)
        coef = np.zeros(self.n_coef) if coef is None else np.asarray(coef, float)
        if coef.shape != (self.n_coef,):
            raise ValueError(f"coef must have shape ({self.n_coef},), got {coef.shape}")
        t0 = time.perf_counter()
        w = self._initial_guess(x0, xref, uref)
        if self.config.solver == "sqp":
            res = self._solve_sqp(w, x0, xref, uref, d, coef)
        else:
            res = self._solve_ipopt(w, x0, xref, uref, d, coef)
        success, status, w, iters, cost = res
        if success and np.all(np.isfinite(w)):
            self._warm.w = w
        else:
            success = False
            # The next solve starts cold, from the reference: re-shifting the last good
            # plan grows staler with every failure (the state moved on without it), and a
            # guess far from the state keeps the QP failing.
            self.reset_warm_start()
        xs, us, smax = self._unpack(w)
        return MpcResult(success, status, xs, us, smax, iters, time.perf_counter() - t0, cost)

    def _timed(self, t0: float, t1: float) -> None:
        """Accumulate linearise (t0..t1) and QP (t1..now) time into ``last_timing``."""
        lt = self.last_timing
        lt["linearise_s"] = lt.get("linearise_s", 0.0) + t1 - t0
        lt["qp_s"] = lt.get("qp_s", 0.0) + time.perf_counter() - t1

    def _qp_dense(self, args) -> tuple[bool, str, np.ndarray, float]:
        t0 = time.perf_counter()
        data = self._dense_data(*args)
        t1 = time.perf_counter()
        qp = self._dense_qp.solve(data)
        self._timed(t0, t1)
        return qp.success, qp.status, qp.dw, qp.cost

    def _qp_sparse(self, args, solver=None) -> tuple[bool, str, np.ndarray, float]:
        """The sparse QP (compiled data on buffers) by ``solver``: HPIPM through CasADi by
        default, or ``PiqpQp`` / ``HpipmOcpQp`` (the same ``solve`` signature)."""
        t0 = time.perf_counter()
        data = self._sparse_buf(*args)
        t1 = time.perf_counter()
        qp = (solver or self._hpipm).solve(*data)
        self._timed(t0, t1)
        return qp.success, qp.status, qp.dw, qp.cost

    def _solve_sqp(self, w, x0, xref, uref, d, coef):
        xr, ur = xref.T, uref.T
        status, success, it = "", False, 0
        cost = float("nan")
        self.last_timing = {}
        for it in range(1, self.config.sqp_iter + 1):
            args = (w, x0, xr, ur, d, coef)
            qp = self.qp_solver
            if qp == "hpipm":
                success, status, dw, cost = self._qp_sparse(args)
            else:
                success, status, dw, cost = (
                    self._qp_dense(args) if qp == "daqp" else
                    self._qp_sparse(args, self._piqp if qp == "piqp" else self._ocp))
                if not success:
                    # The hard QPs of a transient (a velocity step at a trajectory's end, a
                    # learned model whose prediction grows fast over the horizon) can stop
                    # PIQP at its iteration limit or make DAQP's condensed Hessian
                    # ill-conditioned; HPIPM's interior point, which stops at a looser
                    # tolerance, then answers the step (as it did before it was replaced).
                    self.qp_fallbacks += 1
                    failed = status
                    success, status, dw, cost = self._qp_sparse(args)
                    status = f"{failed}>hpipm:{status}"
            if not success:
                return False, status, w, it, cost
            w = w + dw
            if np.max(np.abs(dw)) < self.config.sqp_tol:
                break
        return success, status, w, it, cost

    def _solve_ipopt(self, w, x0, xref, uref, d, coef):
        p = np.concatenate([x0, xref.T.ravel(order="F"), uref.T.ravel(order="F"), d, coef])
        lbx, ubx = (np.asarray(v).ravel() for v in self._bounds(x0))
        kw = {}
        if self._warm.lam_g is not None:
            kw = {"lam_g0": self._warm.lam_g, "lam_x0": self._warm.lam_x}
        sol = self._nlp(x0=w, p=p, lbg=self._g_lo, ubg=self._g_hi, lbx=lbx, ubx=ubx, **kw)
        st = self._nlp.stats()
        success = bool(st.get("success", False))
        w_new = np.asarray(sol["x"]).ravel()
        if success:
            self._warm.lam_g = np.asarray(sol["lam_g"]).ravel()
            self._warm.lam_x = np.asarray(sol["lam_x"]).ravel()
        return (success, str(st.get("return_status", "")), w_new,
                int(st.get("iter_count", 0)), float(sol["f"]))


@dataclass
class ReferenceWindow:
    """Reference over the horizon: states (N+1, 12) and inputs (N, 4)."""

    x_ref: np.ndarray
    u_ref: np.ndarray
    t_s: float = 0.0
    meta: dict = field(default_factory=dict)
