"""Algorithm 1 of the paper, and the comparators behind the same interface.

Per control period: if the tracking error is inside the terminal region T_vartheta, apply
the LQR law u = u_t - K (x - x_t) (Assumption 2); otherwise solve Problem 1 warm-started
from the shifted previous solution. If the solver fails or misses its deadline, use the
previous plan shifted by one step, then the LQR law; the output is always finite and
inside the input bounds, and the mode says which path produced it.

The three controllers of the paper's study differ only in the parameters they give the
one compiled problem:

* ``nominal``: physics only (d = 0, coef = 0);
* ``cfc``: MPC-CFC, d = the disturbance observer's estimate, held over the horizon;
* ``proposed``: physics + the learned discrepancy coefficients (adaptive SINDy).

All three get the same offset-free target: the reference attitude and input are corrected
so that the prediction model balances the reference acceleration at the first stage (a
few Newton steps on (phi, theta, T, u_s2)). Without it the input weight would pull every
controller off a reference the model cannot hold with the flat-output feed-forward (for
instance level flight, which needs nose-down pitch against drag).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from dfav_fc.core.actuators import input_bounds
from dfav_fc.core.codegen import BufferedFunction, compile_function
from dfav_fc.core.dob import DisturbanceObserver, DobConfig
from dfav_fc.core.kinds import kind as controller_kind
from dfav_fc.core.model import NU, NX, rk4_step
from dfav_fc.core.mpc import DYN_ROWS, Discrepancy, MpcConfig, ProblemOne, ReferenceWindow
from dfav_fc.core.params import ActuatorLimits, VehicleParams
from dfav_fc.core.trim import trim_hover

MODES = ("lqr", "mpc", "fallback_plan", "fallback_lqr", "fallback_hover")


@dataclass(frozen=True)
class ControllerConfig:
    kind: str = "proposed"
    mpc: MpcConfig = field(default_factory=MpcConfig)
    terminal_radius: float = 0.04      # vartheta of T_vartheta = {||e|| <= vartheta}
    use_terminal_lqr: bool = True
    deadline_s: float | None = None    # wall-clock budget per solve; None = no deadline
    dob: DobConfig = field(default_factory=DobConfig)
    offset_free_target: bool = True
    target_newton_iter: int = 4
    max_target_tilt_change_rad: float = 0.5

    def __post_init__(self) -> None:
        controller_kind(self.kind)          # raises for an unknown kind
        if self.deadline_s is not None and not (math.isfinite(self.deadline_s)
                                                and self.deadline_s > 0):
            raise ValueError(f"deadline must be > 0 s or None, got {self.deadline_s}")
        if not self.terminal_radius >= 0:
            raise ValueError("terminal radius must be >= 0")


@dataclass(frozen=True)
class ControlAction:
    u: np.ndarray              # (T, u11, u12, u13), finite, inside the input box
    mode: str
    reason: str                # why a fallback was used ('' otherwise)
    solve_time_s: float        # time of the MPC solve (0 when not solved)
    compute_time_s: float      # time of the whole control action
    iterations: int
    cost: float
    slack_max: float
    error_norm: float          # ||x - x_target|| at this step
    x_target: np.ndarray
    u_target: np.ndarray
    x_plan: np.ndarray | None = None


def _saturated_error(e: np.ndarray, pos_m: float = 1.0) -> np.ndarray:
    """The error the linear fallback law may see: the position error clipped to ``pos_m``.

    The LQR gain comes from the hover linearisation; fed a 5 m position error it commands a
    tilt far outside the region where that linearisation holds (and loses the vehicle).
    With the position error bounded it flies towards the target at bounded tilt; velocity,
    attitude and rate errors stay whole, since they are what damps the motion.
    """
    out = e.copy()
    n = float(np.linalg.norm(out[0:3]))
    if n > pos_m:
        out[0:3] *= pos_m / n
    return out


class Controller:
    """Algorithm 1 around one ``ProblemOne``; the same object runs in tests and the daemon."""

    def __init__(self, config: ControllerConfig, params: VehicleParams,
                 limits: ActuatorLimits | None = None,
                 discrepancy: Discrepancy | None = None,
                 problem: ProblemOne | None = None) -> None:
        self.config = config
        self.params = params
        self.limits = limits or ActuatorLimits()
        self.problem = problem or ProblemOne(config.mpc, params, self.limits, discrepancy)
        self.n_coef = self.problem.n_coef
        self.coef = np.zeros(self.n_coef)
        self.model_version = 0
        self.kind = controller_kind(config.kind)
        self.dob = None
        if self.kind.observer:
            # With learned coefficients too (learned-dob), the observer's model is physics
            # plus the learned correction: it estimates only the residual.
            corr = self._learned_correction() if self.kind.coefficients else None
            self.dob = DisturbanceObserver(params, config.dob, corr)
        self._u_lo, self._u_hi = input_bounds(params, self.limits)
        self._hover = trim_hover(params, self.limits)
        self.K = self.problem.lqr_gain
        self._plan_u: np.ndarray | None = None
        self._plan_index = 0
        self._u_prev = self._hover.u.copy()
        self.counters = {m: 0 for m in MODES}
        self.observer_restarts = 0
        self._target_fns = self._build_target_functions()
        self._ahead = self._build_ahead_function()
        self._target_dx = np.zeros(2)
        self._target_du = np.zeros(NU)

    def _learned_correction(self):
        """x_dot correction of the learned model at the current coefficients (numeric)."""
        disc = self.problem.discrepancy
        if not hasattr(disc, "xdot_correction"):
            return None
        x, u = ca.SX.sym("x", NX), ca.SX.sym("u", NU)
        c = ca.SX.sym("c", self.n_coef)
        fn = BufferedFunction(ca.Function("learned_correction", [x, u, c],
                                          [ca.densify(disc.xdot_correction(x, u, c))]))

        def corr(xv: np.ndarray, uv: np.ndarray) -> np.ndarray:
            return fn(xv, uv, self.coef)[0].ravel().copy()

        return corr

    # ---------------------------------------------------------------- model updates
    def set_coefficients(self, coef: np.ndarray, version: int | None = None) -> None:
        """Take a learned model: only parameter values change, nothing is rebuilt."""
        coef = np.asarray(coef, dtype=float).ravel()
        if coef.shape != (self.n_coef,):
            raise ValueError(f"coefficients must have {self.n_coef} values, got {coef.size}")
        if not np.all(np.isfinite(coef)):
            raise ValueError("coefficients contain NaN or Inf")
        op = self.dob.operating_point() if (self.dob is not None
                                            and self.dob.correction is not None) else None
        before = self.dob.correction(*op) if op is not None else None
        self.coef = coef.copy()
        if op is not None:
            self.dob.model_changed(before, self.dob.correction(*op))
        self.model_version = self.model_version + 1 if version is None else int(version)

    def set_model_version(self, version: int) -> None:
        self.model_version = int(version)

    @property
    def disturbance_estimate(self) -> np.ndarray:
        return self.dob.estimate if self.dob is not None else np.zeros(6)

    def observe(self, x: np.ndarray, u_applied_prev: np.ndarray, dt_s: float,
                hold_observer: bool = False) -> None:
        """Feed the state measured now and the input applied over the last period.

        ``hold_observer``: the vehicle may touch the ground; the observer keeps its
        estimate instead of integrating the ground's reaction (``DisturbanceObserver.hold``)."""
        if self.dob is not None and hold_observer:
            self.dob.hold(x, u_applied_prev)
            return
        if self.dob is not None:
            if not 0 < self.dob.config.gain_1_s * dt_s < 2:
                # A gap the observer cannot integrate over (the state was lost for a
                # while): it starts again from here instead of failing every step after.
                self.dob.reset()
                self.observer_restarts += 1
            self.dob.update(x, u_applied_prev, dt_s)

    # ---------------------------------------------------------------- latency
    def _build_ahead_function(self) -> BufferedFunction:
        """x(t + tau) from x(t) under a held input, by the prediction model (RK4, 2 steps:
        tau is at most one control period)."""
        x, u = ca.SX.sym("x", NX), ca.SX.sym("u", NU)
        d, coef = ca.SX.sym("d", 6), ca.SX.sym("coef", self.n_coef)
        tau = ca.SX.sym("tau")
        xc = rk4_step(lambda xx, uu, _w, _p: self.problem.fpred(xx, uu, d, coef), x, u,
                      None, None, tau, 2)
        return BufferedFunction(ca.Function("dfav_ahead", [x, u, d, coef, tau],
                                            [ca.densify(xc)]))

    def predict_ahead(self, x: np.ndarray, u: np.ndarray, tau_s: float) -> np.ndarray:
        """Where the prediction model (with this controller's observer estimate and
        learned coefficients) puts the vehicle ``tau_s`` from now under the input ``u``.
        The state itself if that is not finite (a model that blows up must not stop the
        step)."""
        x = np.asarray(x, dtype=float)
        d = self.disturbance_estimate if self.kind.observer else np.zeros(6)
        coef = self.coef if self.kind.coefficients else np.zeros(self.n_coef)
        out = self._ahead(x, np.asarray(u, dtype=float), d, coef,
                          np.array([float(tau_s)]))[0].ravel().copy()
        return out if out.shape == x.shape and np.all(np.isfinite(out)) else x

    # ---------------------------------------------------------------- target
    def _build_target_functions(self) -> BufferedFunction:
        """The offset-free target's Newton iteration, unrolled in one compiled call.

        Unknowns: (phi, theta) and the four inputs; equations: the six accelerations of the
        prediction model at the reference's first state equal the reference's. Each of the
        ``target_newton_iter`` steps solves the 6 x 6 Newton system; once the residual is
        below 1e-4 (m/s^2, rad/s^2: far below what the MPC feels) the steps are zero, as
        the loop in Python that this replaces stopped there. One call instead of one to
        two calls and a numpy solve per action: ``_target`` took 0.14-0.17 ms instead of
        0.19-0.27 over bench mpc's flight (a loaded machine; docs/controller.md). A
        singular Newton matrix gives a non-finite result, and the target falls back to the
        reference (the loop took a least-squares step)."""
        x0 = ca.SX.sym("x", NX)
        u0 = ca.SX.sym("u", NU)
        d = ca.SX.sym("d", 6)
        coef = ca.SX.sym("coef", self.n_coef)
        acc_ref = ca.SX.sym("acc_ref", 6)
        z = ca.SX.sym("z", 6)                       # phi, theta, u
        xz = ca.vertcat(x0[:6], z[:2], x0[8:])
        r = self.problem.fpred(xz, z[2:], d, coef)[list(DYN_ROWS)] - acc_ref
        newton = ca.Function("dfav_target_newton", [z, x0, d, coef, acc_ref],
                             [ca.densify(r), ca.densify(ca.jacobian(r, z))])
        zk = ca.vertcat(x0[6:8], u0)
        for _ in range(self.config.target_newton_iter):
            rk, jk = newton(zk, x0, d, coef, acc_ref)
            step = -ca.solve(jk, rk)
            zk = zk + ca.if_else(ca.mmax(ca.fabs(rk)) < 1e-4, ca.DM.zeros(6), step)
        fn = ca.Function("dfav_target", [x0, u0, d, coef, acc_ref], [ca.densify(zk)])
        if self.config.mpc.compile:
            key = f"target-v3|{self.config.target_newton_iter}|" + self.problem.problem_key()
            fn = compile_function(fn, key).function
        return BufferedFunction(fn)

    def _target(self, ref: ReferenceWindow, d: np.ndarray, coef: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
        """Offset-free target: correct (phi, theta, u) of the whole window by one offset."""
        xr, ur = ref.x_ref, ref.u_ref
        if not self.config.offset_free_target:
            return xr, ur
        dt = self.config.mpc.dt_s
        acc_ref = np.concatenate([(xr[1, 3:6] - xr[0, 3:6]) / dt, np.zeros(3)])
        x_t, u_t = xr[0].copy(), ur[0].copy()
        # Start from the last offsets: they change slowly, so one Newton step usually does.
        x_t[6:8] += self._target_dx
        u_t += self._target_du
        z = self._target_fns(x_t, u_t, d, coef, acc_ref)[0].ravel()
        if not np.all(np.isfinite(z)):
            return xr, ur
        dx = z[:2] - xr[0, 6:8]           # finite: z is, and step() checked the reference
        du = z[2:] - ur[0]
        if np.max(np.abs(dx)) > self.config.max_target_tilt_change_rad:
            return xr, ur
        self._target_dx, self._target_du = dx, du
        xr2 = xr.copy()
        xr2[:, 6:8] += dx
        ur2 = np.clip(ur + du, self._u_lo, self._u_hi)
        return xr2, ur2

    # ---------------------------------------------------------------- Algorithm 1
    def step(self, x: np.ndarray, ref: ReferenceWindow) -> ControlAction:
        t0 = time.perf_counter()
        x = np.asarray(x, dtype=float)
        if x.shape != (NX,) or not np.all(np.isfinite(x)):
            raise ValueError(f"state must be 12 finite values, got {x}")
        n = self.problem.n
        if ref.x_ref.shape != (n + 1, NX) or ref.u_ref.shape != (n, NU):
            raise ValueError(f"reference window must be ({n + 1},12)/({n},4), got "
                             f"{ref.x_ref.shape}/{ref.u_ref.shape}")
        if not (np.all(np.isfinite(ref.x_ref)) and np.all(np.isfinite(ref.u_ref))):
            raise ValueError("reference contains NaN or Inf")
        xr = ref.x_ref.copy()
        xr[:, 8] += 2 * np.pi * np.round((x[8] - xr[0, 8]) / (2 * np.pi))  # yaw near x
        d = self.disturbance_estimate if self.kind.observer else np.zeros(6)
        coef = self.coef if self.kind.coefficients else np.zeros(self.n_coef)
        xr, ur = self._target(ReferenceWindow(xr, ref.u_ref), d, coef)
        e = x - xr[0]
        enorm = float(np.linalg.norm(e))
        lqr_u = ur[0] - self.K @ _saturated_error(e)
        mode, reason, u = "", "", None
        solve_t, iters, cost, slack, plan = 0.0, 0, float("nan"), 0.0, None
        if self.config.use_terminal_lqr and enorm <= self.config.terminal_radius:
            mode, u = "lqr", lqr_u
            self._plan_u = None
        else:
            res = self.problem.solve(x, xr, ur, d, coef)
            solve_t, iters, cost, slack = (res.solve_time_s, res.iterations, res.cost,
                                           res.slack_max)
            dl = self.config.deadline_s
            late = dl is not None and res.solve_time_s > dl
            if res.success and not late and np.all(np.isfinite(res.u_plan[0])):
                mode, u, plan = "mpc", res.u_plan[0], res.x_plan
                self._plan_u, self._plan_index = res.u_plan.copy(), 0
            else:
                reason = "deadline" if (res.success and late) else f"solver:{res.status}"
                if self._plan_u is not None and self._plan_index + 1 < len(self._plan_u):
                    self._plan_index += 1
                    mode, u = "fallback_plan", self._plan_u[self._plan_index]
                else:
                    mode, u = "fallback_lqr", lqr_u
                    self._plan_u = None
        u = np.clip(u, self._u_lo, self._u_hi)
        if not np.all(np.isfinite(u)):
            mode, reason, u = "fallback_hover", reason or "non-finite action", self._hover.u
        self.counters[mode] += 1
        return ControlAction(u.copy(), mode, reason, solve_t, time.perf_counter() - t0, iters,
                             cost, slack, enorm, xr[0], ur[0], plan)

    def hover_input(self) -> np.ndarray:
        return self._hover.u.copy()
