"""Candidate library of the discrepancy model (paper Eq. 16), written once for numpy and CasADi.

Every term is one small function of a ``LibraryVariables`` object. The variables are built
either from numpy columns (regression on logged data) or from CasADi SX symbols (the MPC's
prediction model), and carry a backend namespace (``sin``, ``cos``, ``sqrt``, ``fmax``), so the
learner and the controller evaluate literally the same definitions.

Variables (all body-frame, no wind: the controller does not know the wind):

* ``vb_x, vb_y, vb_z`` (m/s): body FRD velocity ``V_B = R_nb^T V_ned``;
* ``phi, theta`` (rad): roll and pitch; position and yaw are left out on purpose: the
  discrepancy of a vehicle in calm air does not depend on where it is or where it points
  (translation and yaw invariance), so such terms could only fit noise or the trajectory;
* ``p, q, r`` (rad/s): body rates; ``T`` (N), ``u11, u12, u13`` (m rad): the model inputs;
* physics-informed, computed with the NOMINAL parameters and zero wind: ``V_af`` (m/s, fan
  exhaust velocity, Eq. 5), ``omega_r = sqrt(T / A_wT)`` (rad/s), ``|V_B|`` (m/s).

The discrepancy has six outputs (``OUTPUT_NAMES``): the translational part as body-axis
specific force (what the accelerometer measures, so no differentiation is needed) and the
angular part as body angular acceleration. ``discrepancy_xdot`` turns them into a 12-row
state-derivative correction that the MPC adds to the nominal ``f``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property
from types import SimpleNamespace
from typing import Any

import casadi as ca
import numpy as np

from dfav_fc.core.codegen import BufferedFunction
from dfav_fc.core.model import NU, NX, model_functions, rotation_body_to_ned
from dfav_fc.core.params import VehicleParams

OUTPUT_NAMES = ("ax_frd_m_s2", "ay_frd_m_s2", "az_frd_m_s2",
                "p_dot_rad_s2", "q_dot_rad_s2", "r_dot_rad_s2")
N_OUT = len(OUTPUT_NAMES)

# Same smoothing constants as dfav_fc.core.model, so V_af and omega_r match it exactly.
_EPS_SQRT = 1e-12
_EPS_SPEED2_M2_S2 = 1e-12

NUMPY_OPS = SimpleNamespace(sin=np.sin, cos=np.cos, sqrt=np.sqrt, fmax=np.maximum)
CASADI_OPS = SimpleNamespace(sin=ca.sin, cos=ca.cos, sqrt=ca.sqrt, fmax=ca.fmax)


@dataclass(frozen=True)
class NominalConstants:
    """The few nominal parameters the physics-informed variables need."""

    rho_kg_m3: float
    a_fd_m2: float
    a_wt_n_s2: float

    @staticmethod
    def from_params(params: VehicleParams) -> NominalConstants:
        return NominalConstants(params.rho_kg_m3, params.a_fd_m2, params.a_wt_n_s2)


class LibraryVariables:
    """The variables the terms are written in; numpy columns (n,) or CasADi SX scalars."""

    def __init__(self, x: Any, u: Any, one: Any, ops: SimpleNamespace,
                 nominal: NominalConstants) -> None:
        self.ops = ops
        self.one = one
        vn, ve, vd = x[3], x[4], x[5]
        phi, theta, psi = x[6], x[7], x[8]
        cf, sf = ops.cos(phi), ops.sin(phi)
        ct, st = ops.cos(theta), ops.sin(theta)
        cp, sp = ops.cos(psi), ops.sin(psi)
        # V_B = R_nb^T V_ned, R_nb as in model.rotation_body_to_ned (ZYX).
        self.vb_x = cp * ct * vn + sp * ct * ve - st * vd
        self.vb_y = (cp * st * sf - sp * cf) * vn + (sp * st * sf + cp * cf) * ve + ct * sf * vd
        self.vb_z = (cp * st * cf + sp * sf) * vn + (sp * st * cf - cp * sf) * ve + ct * cf * vd
        self.phi, self.theta = phi, theta
        self.p, self.q, self.r = x[9], x[10], x[11]
        self.T, self.u11, self.u12, self.u13 = u[0], u[1], u[2], u[3]
        thrust = ops.fmax(self.T, 0.0)
        # Eq. 5 with zero wind (V_af = 12.52 m/s at hover) and omega_r = sqrt(T / A_wT).
        half_vz = self.vb_z / 2
        self.v_af = -half_vz + ops.sqrt(
            half_vz**2 + thrust / (2 * nominal.rho_kg_m3 * nominal.a_fd_m2) + _EPS_SQRT)
        self.omega_r = ops.sqrt(thrust / nominal.a_wt_n_s2 + _EPS_SQRT)
        self.speed = ops.sqrt(self.vb_x**2 + self.vb_y**2 + self.vb_z**2 + _EPS_SPEED2_M2_S2)


TermFn = Callable[[LibraryVariables], Any]


@dataclass(frozen=True)
class Term:
    """One library column: a readable name and its definition."""

    name: str
    fn: TermFn


def _attr(name: str) -> TermFn:
    return lambda v: getattr(v, name)


def _prod(a: str, b: str) -> TermFn:
    return lambda v: getattr(v, a) * getattr(v, b)


def _dyn_pressure_times(a: str) -> TermFn:
    return lambda v: v.v_af**2 * getattr(v, a)


_VB = ("vb_x", "vb_y", "vb_z")
_RATES = ("p", "q", "r")
_INPUTS = ("T", "u11", "u12", "u13")
_US2 = ("u11", "u12", "u13")


def default_terms() -> tuple[Term, ...]:
    """The terms of Eq. 16 for the DFAV: polynomial, trigonometric and physics-informed."""
    terms: list[Term] = [Term("1", lambda v: v.one)]
    # Linear.
    terms += [Term(n, _attr(n)) for n in _VB]
    terms += [Term("sin(phi)", lambda v: v.ops.sin(v.phi)),
              Term("cos(phi)", lambda v: v.ops.cos(v.phi)),
              Term("sin(theta)", lambda v: v.ops.sin(v.theta)),
              Term("cos(theta)", lambda v: v.ops.cos(v.theta))]
    terms += [Term(n, _attr(n)) for n in _RATES + _INPUTS]
    # Quadratic products of [V_B, rates] (i <= j).
    quad = _VB + _RATES
    for i, a in enumerate(quad):
        for b in quad[i:]:
            terms.append(Term(f"{a}^2" if a == b else f"{a}*{b}", _prod(a, b)))
    # [V_B, rates] x inputs.
    terms += [Term(f"{a}*{b}", _prod(a, b)) for a in quad for b in _INPUTS]
    # Physics-informed: exhaust dynamic pressure, momentum drag, quadratic drag,
    # gyroscopic coupling and vane effectiveness.
    terms.append(Term("V_af^2", lambda v: v.v_af**2))
    # V_af*vb_z is left out: Eq. 5 makes V_af^2 + vb_z V_af = T / (2 rho A_fd) an identity
    # (momentum theory), so it is an exact linear combination of V_af^2 and T.
    terms += [Term(f"V_af*{a}", _prod("v_af", a)) for a in _VB[:2]]
    terms += [Term(f"|V_B|*{a}", _prod("speed", a)) for a in _VB]
    terms += [Term(f"{a}*omega_r", _prod(a, "omega_r")) for a in _RATES]
    terms += [Term(f"V_af^2*{a}", _dyn_pressure_times(a)) for a in _US2]
    return tuple(terms)


class Library:
    """A fixed list of terms with numpy and CasADi evaluation of the same definitions.

    The compiled CasADi function is per instance: give each thread its own Library.
    """

    def __init__(self, terms: tuple[Term, ...], nominal: NominalConstants) -> None:
        names = tuple(t.name for t in terms)
        if len(set(names)) != len(names):
            raise ValueError("library term names must be unique")
        self.terms = terms
        self.nominal = nominal
        self.names: tuple[str, ...] = names

    @property
    def n_features(self) -> int:
        return len(self.terms)

    def evaluate(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Library matrix Theta (n, n_features) of states x (n, 12) and inputs u (n, 4)."""
        x = np.asarray(x, dtype=float)
        u = np.asarray(u, dtype=float)
        if x.ndim != 2 or x.shape[1] != NX or u.ndim != 2 or u.shape[1] != NU \
                or x.shape[0] != u.shape[0]:
            raise ValueError(f"expected x (n, {NX}) and u (n, {NU}), got {x.shape}, {u.shape}")
        n = x.shape[0]
        v = LibraryVariables(x.T, u.T, np.ones(n), NUMPY_OPS, self.nominal)
        out = np.empty((n, self.n_features))
        for j, term in enumerate(self.terms):
            out[:, j] = term.fn(v)
        return out

    def evaluate_one(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """One row of Theta through the compiled CasADi function (cheap per-sample path)."""
        return np.asarray(self.casadi_function()(x, u)).ravel()

    def row_function(self) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
        """``evaluate_one`` on buffers of its own, ~10x faster (no DM conversions): for
        a per-sample path. Not thread-safe: one per thread."""
        x, u = ca.SX.sym("x", NX), ca.SX.sym("u", NU)
        fn = BufferedFunction(ca.Function("library_row", [x, u], [
            ca.densify(self.casadi_function()(x, u))]))
        return lambda x, u: fn(x, u)[0].ravel().copy()

    def casadi(self, x: ca.SX, u: ca.SX) -> ca.SX:
        """Theta(x, u) as an SX column (n_features), for embedding in the MPC.

        For MX graphs call ``casadi_function()(x_mx, u_mx)`` instead.
        """
        v = LibraryVariables([x[i] for i in range(NX)], [u[i] for i in range(NU)],
                             ca.SX(1.0), CASADI_OPS, self.nominal)
        return ca.vertcat(*[ca.SX(term.fn(v)) for term in self.terms])

    def casadi_function(self) -> ca.Function:
        """ca.Function('library', [x, u], [theta]), built once per Library."""
        return self._casadi_function

    @cached_property
    def _casadi_function(self) -> ca.Function:
        x = ca.SX.sym("x", NX)
        u = ca.SX.sym("u", NU)
        return ca.Function("library", [x, u], [self.casadi(x, u)], ["x", "u"], ["theta"])


def default_library(params: VehicleParams) -> Library:
    """The DFAV library with physics-informed variables from the NOMINAL parameters."""
    return Library(default_terms(), NominalConstants.from_params(params))


def flatten_coefficients(coef: np.ndarray) -> np.ndarray:
    """(n_f, 6) coefficients -> the column-major vector ``discrepancy_xdot`` expects."""
    coef = np.asarray(coef, dtype=float)
    if coef.ndim != 2 or coef.shape[1] != N_OUT:
        raise ValueError(f"coefficients must be (n_features, {N_OUT}), got {coef.shape}")
    return coef.reshape(-1, order="F")


def discrepancy_xdot(x_sym: ca.SX, u_sym: ca.SX, coef_sym: ca.SX, library: Library) -> ca.SX:
    """State-derivative correction (12) of the learned discrepancy.

    ``coef_sym`` is (n_f, 6) or its column-major flattening (n_f * 6); the MPC passes it as
    an NLP parameter, so a model update is a parameter change, not a rebuild. Kinematic rows
    are exact (zeros); rows 3:6 get R_nb a_frd (NED acceleration); rows 9:12 get the body
    angular acceleration.
    """
    n_f = library.n_features
    if coef_sym.shape == (n_f * N_OUT, 1):
        coef = ca.reshape(coef_sym, n_f, N_OUT)  # CasADi reshape is column-major
    elif coef_sym.shape == (n_f, N_OUT):
        coef = coef_sym
    else:
        raise ValueError(f"coefficients must be ({n_f}, {N_OUT}) or ({n_f * N_OUT}, 1), "
                         f"got {coef_sym.shape}")
    out = coef.T @ library.casadi(x_sym, u_sym)
    r_nb = rotation_body_to_ned(x_sym[6], x_sym[7], x_sym[8])
    return ca.vertcat(ca.SX.zeros(3), r_nb @ out[0:3], ca.SX.zeros(3), out[3:6])


@dataclass(frozen=True)
class AugmentedDynamics:
    """Physics + learned discrepancy as CasADi functions of (x, u, p, coef_flat)."""

    f: ca.Function     # -> x_dot (12)
    jac: ca.Function   # -> df/dx (12 x 12)


def augmented_dynamics(library: Library) -> AugmentedDynamics:
    """Full model f_nom(x, u; p) + discrepancy_xdot(x, u; coef), zero wind, and its Jacobian.

    The learner uses the Jacobian's largest real eigenvalue as the model's own instability
    in divergence detection (Quade et al. 2018).
    """
    mf = model_functions()
    x = ca.SX.sym("x", NX)
    u = ca.SX.sym("u", NU)
    p = ca.SX.sym("p", mf.f.size1_in(3))
    c = ca.SX.sym("coef", library.n_features * N_OUT)
    xdot = mf.f(x, u, ca.SX.zeros(3), p) + discrepancy_xdot(x, u, c, library)
    names = ["x", "u", "p", "coef"]
    return AugmentedDynamics(
        ca.Function("augmented_f", [x, u, p, c], [xdot], names, ["xdot"]),
        ca.Function("augmented_jac", [x, u, p, c], [ca.jacobian(xdot, x)], names, ["A"]))


def largest_real_eigenvalue_1_s(jac_a: np.ndarray) -> float:
    """max Re(eig(A)) in 1/s: the fastest local growth rate of the model's own errors."""
    return float(np.max(np.linalg.eigvals(np.asarray(jac_a, dtype=float)).real))
