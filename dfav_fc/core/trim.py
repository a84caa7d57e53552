"""Trim: equilibria of the six dynamic rows (hover, straight-and-level flight).

A trim fixes the kinematic part (position, velocity, yaw, zero rates) and solves the
dynamic rows V_I_dot = 0, omega_dot = 0 for six unknowns with Newton's method on the same
CasADi expressions the plant and controller use. Level flight at a given pitch solves for
the speed instead of the pitch (paper Sec. 4.1 asks for flight "at the desired angles").
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache

import casadi as ca
import numpy as np

from dfav_fc.core.actuators import allocate
from dfav_fc.core.model import NU, NW, NX, model_functions, rotation_body_to_ned
from dfav_fc.core.params import ActuatorLimits, VehicleParams

_DYN_ROWS = [3, 4, 5, 9, 10, 11]


@dataclass(frozen=True)
class TrimResult:
    x: np.ndarray
    u: np.ndarray
    omega_r_rad_s: float
    delta_rad: np.ndarray
    v_af_m_s: float
    residual: float            # max |dynamic row of x_dot| at the solution
    iterations: int
    speed_m_s: float
    alpha_paper_rad: float     # Eq. 3: arccos(-(V_z - Delta_z)/V_wind), NaN at zero airspeed
    alpha_body_x_rad: float    # conventional atan2(w, u) angle of attack
    saturated: tuple[str, ...]

    def as_dict(self) -> dict:
        return {
            "omega_r_rad_s": self.omega_r_rad_s,
            "thrust_n": float(self.u[0]),
            "u_s2": [float(v) for v in self.u[1:]],
            "delta_rad": [float(d) for d in self.delta_rad],
            "v_af_m_s": self.v_af_m_s,
            "phi_rad": float(self.x[6]),
            "theta_rad": float(self.x[7]),
            "speed_m_s": self.speed_m_s,
            "alpha_paper_rad": None if np.isnan(self.alpha_paper_rad) else self.alpha_paper_rad,
            "alpha_body_x_rad": None if np.isnan(self.alpha_body_x_rad) else self.alpha_body_x_rad,
            "residual": self.residual,
            "iterations": self.iterations,
            "saturated": list(self.saturated),
        }


class TrimError(RuntimeError):
    """No equilibrium found (or one outside the actuator limits)."""


@cache
def _residual_functions(mode: str) -> tuple[ca.Function, ca.Function]:
    """r(z; speed_or_theta, psi, p) and its Jacobian; z are the six trim unknowns."""
    mf = model_functions()
    z = ca.SX.sym("z", 6)
    given = ca.SX.sym("given")
    psi = ca.SX.sym("psi")
    p = ca.SX.sym("p", mf.f.size1_in(3))
    thrust, us2, phi = z[0], z[1:4], z[4]
    if mode == "speed":      # unknown pitch, given speed
        theta, speed = z[5], given
    elif mode == "pitch":    # unknown speed, given pitch
        theta, speed = given, z[5]
    else:
        raise ValueError(mode)
    vel = speed * ca.vertcat(ca.cos(psi), ca.sin(psi), 0)
    x = ca.vertcat(0, 0, 0, vel, phi, theta, psi, 0, 0, 0)
    u = ca.vertcat(thrust, us2)
    xd = mf.f(x, u, ca.DM.zeros(NW), p)
    r = xd[_DYN_ROWS]
    args = [z, given, psi, p]
    return ca.Function("r", args, [r]), ca.Function("J", args, [ca.jacobian(r, z)])


def _solve(mode: str, given: float, psi: float, params: VehicleParams, z0: np.ndarray,
           tol: float = 1e-12, max_iter: int = 60) -> tuple[np.ndarray, float, int]:
    rf, jf = _residual_functions(mode)
    pv = params.to_vector()
    z = z0.astype(float).copy()

    def res(zz: np.ndarray) -> np.ndarray:
        return np.asarray(rf(zz, given, psi, pv)).ravel()

    r = res(z)
    for it in range(1, max_iter + 1):
        if np.max(np.abs(r)) < tol:
            return z, float(np.max(np.abs(r))), it - 1
        jac = np.asarray(jf(z, given, psi, pv))
        step = np.linalg.lstsq(jac, -r, rcond=None)[0]
        # Backtracking keeps Newton from jumping across the branch of a sqrt/arccos.
        t = 1.0
        while t > 1e-6:
            zn = z + t * step
            rn = res(zn)
            if np.all(np.isfinite(rn)) and np.linalg.norm(rn) < (1 - 1e-4 * t) * np.linalg.norm(r):
                break
            t *= 0.5
        else:
            break
        z, r = zn, rn
    return z, float(np.max(np.abs(r))), max_iter


def _result(mode: str, z: np.ndarray, given: float, psi: float, resid: float, iters: int,
            params: VehicleParams, limits: ActuatorLimits) -> TrimResult:
    theta, speed = (z[5], given) if mode == "speed" else (given, z[5])
    vel = speed * np.array([np.cos(psi), np.sin(psi), 0.0])
    x = np.concatenate(([0.0, 0.0, 0.0], vel, [z[4], theta, psi], [0.0, 0.0, 0.0]))
    u = z[:NU].copy()
    alloc = allocate(u, params, limits)
    _, _, v_af, _ = model_functions().forces(x, u, np.zeros(NW), params.to_vector())
    # Airspeed components in body axes for the two angle-of-attack conventions.
    r_nb = np.asarray(ca.DM(rotation_body_to_ned(z[4], theta, psi)))
    vb = r_nb.T @ vel
    vmag = float(np.linalg.norm(vb))
    alpha_paper = float(np.arccos(np.clip(-vb[2] / vmag, -1, 1))) if vmag > 1e-9 else np.nan
    alpha_bx = float(np.arctan2(vb[2], vb[0])) if vmag > 1e-9 else np.nan
    return TrimResult(x, u, alloc.omega_r_rad_s, alloc.delta_rad, float(v_af), resid, iters,
                      float(speed), alpha_paper, alpha_bx, alloc.saturated)


def _check(tr: TrimResult, what: str, tol: float) -> TrimResult:
    if not tr.residual <= tol:
        raise TrimError(f"{what}: Newton did not converge (residual {tr.residual:.3e})")
    if tr.saturated:
        raise TrimError(f"{what}: trim needs saturated actuators {tr.saturated}")
    if abs(tr.x[7]) > np.pi / 2 - 1e-3 or abs(tr.x[6]) > np.pi / 2 - 1e-3:
        raise TrimError(f"{what}: attitude out of range (phi={tr.x[6]:.3f}, "
                        f"theta={tr.x[7]:.3f})")
    return tr


def trim_hover(params: VehicleParams, limits: ActuatorLimits | None = None,
               psi_rad: float = 0.0, tol: float = 1e-10) -> TrimResult:
    """Hover: zero velocity; unknowns T, u11, u12, u13, phi, theta."""
    limits = limits or ActuatorLimits()
    z0 = np.array([params.mass_kg * params.g_m_s2, 0, 0, 0, 0, 0])
    z, res, it = _solve("speed", 0.0, psi_rad, params, z0)
    return _check(_result("speed", z, 0.0, psi_rad, res, it, params, limits), "hover trim", tol)


def trim_level(params: VehicleParams, speed_m_s: float, limits: ActuatorLimits | None = None,
               psi_rad: float = 0.0, tol: float = 1e-10) -> TrimResult:
    """Straight-and-level flight at a given ground speed (calm air); solves for the pitch.

    Continuation in speed from hover keeps Newton on the physical branch.
    """
    if not np.isfinite(speed_m_s) or speed_m_s < 0:
        raise ValueError(f"speed must be finite and >= 0, got {speed_m_s}")
    limits = limits or ActuatorLimits()
    z = np.array([params.mass_kg * params.g_m_s2, 0, 0, 0, 0, 0])
    res, it = np.inf, 0
    for v in np.linspace(0.0, speed_m_s, max(2, int(np.ceil(speed_m_s / 1.0)) + 1))[1:]:
        z, res, it = _solve("speed", float(v), psi_rad, params, z)
    tr = _result("speed", z, speed_m_s, psi_rad, res, it, params, limits)
    return _check(tr, f"level trim at {speed_m_s} m/s", tol)


def trim_level_at_pitch(params: VehicleParams, theta_rad: float,
                        limits: ActuatorLimits | None = None, psi_rad: float = 0.0,
                        speed_guess_m_s: float = 5.0, tol: float = 1e-10) -> TrimResult:
    """Straight-and-level flight at a given pitch (= body-x angle of attack in calm air)."""
    limits = limits or ActuatorLimits()
    guess = trim_level(params, speed_guess_m_s, limits, psi_rad, tol=1e-6)
    z0 = guess.u.tolist() + [guess.x[6], speed_guess_m_s]
    z, res, it = _solve("pitch", theta_rad, psi_rad, params, np.array(z0))
    tr = _result("pitch", z, theta_rad, psi_rad, res, it, params, limits)
    if tr.speed_m_s < 0:
        raise TrimError(f"level trim at pitch {theta_rad} rad needs negative speed")
    return _check(tr, f"level trim at pitch {theta_rad:.4f} rad", tol)


def linearize_trim(tr: TrimResult, params: VehicleParams) -> tuple[np.ndarray, np.ndarray]:
    """Jacobian linearisation (A, B) about a trim point (Assumption 2 of the paper)."""
    a, b = model_functions().jac(tr.x, tr.u, np.zeros(NW), params.to_vector())
    return np.asarray(a).reshape(NX, NX), np.asarray(b).reshape(NX, NU)
