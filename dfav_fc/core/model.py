"""The physics-informed DFAV model (paper Eqs. 1-9), written once with CasADi symbols.

Plant, controller and learner all call the same CasADi functions with their own parameter
vector (``VehicleParams.to_vector()``), so there is exactly one copy of the physics. Numeric
evaluation calls the compiled-in-memory SX function on numbers; MPC and learner embed the
same expressions symbolically.

Every deviation from the printed equations is listed, with its reason, in docs/model.md.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache

import casadi as ca
import numpy as np

from dfav_fc.core.params import VehicleParams

NX = 12
NU = 4
NW = 3
NP = len(VehicleParams.names())

# State layout: position NED, velocity NED, Euler ZYX, body rates FRD.
IDX_POS = slice(0, 3)
IDX_VEL = slice(3, 6)
IDX_EUL = slice(6, 9)
IDX_RATE = slice(9, 12)
STATE_NAMES = ("x_n_m", "y_e_m", "z_d_m", "vn_m_s", "ve_m_s", "vd_m_s",
               "phi_rad", "theta_rad", "psi_rad", "p_rad_s", "q_rad_s", "r_rad_s")
INPUT_NAMES = ("thrust_n", "u11", "u12", "u13")

# Smoothing of |v| so that gradients exist at zero airspeed; every aerodynamic term carries a
# factor of the relative velocity, so forces still vanish exactly at zero airspeed.
_EPS_SPEED_M_S = 1e-6
_EPS_SQRT = 1e-12


class _P:
    """Named view of a (symbolic or numeric) parameter vector."""

    def __init__(self, vec: ca.SX) -> None:
        for i, name in enumerate(VehicleParams.names()):
            setattr(self, name, vec[i])


def rotation_body_to_ned(phi: ca.SX, theta: ca.SX, psi: ca.SX) -> ca.SX:
    """Eq. (1): T_BI, body FRD -> NED, ZYX Euler angles."""
    cf, sf = ca.cos(phi), ca.sin(phi)
    ct, st = ca.cos(theta), ca.sin(theta)
    cp, sp = ca.cos(psi), ca.sin(psi)
    return ca.vertcat(
        ca.horzcat(cp * ct, cp * st * sf - sp * cf, cp * st * cf + sp * sf),
        ca.horzcat(sp * ct, sp * st * sf + cp * cf, sp * st * cf - cp * sf),
        ca.horzcat(-st, ct * sf, ct * cf),
    )


def euler_rate_matrix(phi: ca.SX, theta: ca.SX) -> ca.SX:
    """Eq. (2) corrected: the standard ZYX map Theta_dot = W omega_B (printed Omega is wrong)."""
    cf, sf = ca.cos(phi), ca.sin(phi)
    ct = ca.fmax(ca.cos(theta), 1e-6)  # |theta| < pi/2 is kept by the controller's bounds
    tt = ca.sin(theta) / ct
    return ca.vertcat(
        ca.horzcat(1, sf * tt, cf * tt),
        ca.horzcat(0, cf, -sf),
        ca.horzcat(0, sf / ct, cf / ct),
    )


def _wing(ux: ca.SX, uz: ca.SX, p: _P, eff: ca.SX) -> tuple[ca.SX, ca.SX, ca.SX]:
    """One half-wing in its x-z plane: (F_x, F_z, M_y) from the local relative air (ux, uz).

    Lift = A_Lw V^2 sin(a) cos(a) (slope A_Lw per rad at small a) perpendicular to the local
    wind, drag = A_Dw V^2 along it, moment = A_M V^2 sin(a) cos(a); a = atan2(uz, ux).
    """
    v = ca.sqrt(ux**2 + uz**2 + _EPS_SPEED_M_S**2)
    lift_coef = p.a_lw_kg_m * ux * uz / v  # = A_Lw V sin(a) cos(a)
    fx = eff * (lift_coef * uz - p.a_dw_kg_m * v * ux)
    fz = eff * (-lift_coef * ux - p.a_dw_kg_m * v * uz)
    my = eff * p.a_m_kg * ux * uz
    return fx, fz, my


@dataclass(frozen=True)
class Aero:
    """Symbolic intermediate quantities, exposed for the learner's physics-informed library."""

    va_frd: ca.SX       # relative air velocity in body axes (V_B - Delta_B)
    airspeed: ca.SX     # V_wind
    v_af: ca.SX         # fan exhaust velocity, Eq. 5
    omega_r: ca.SX      # fan speed from thrust
    force_frd: ca.SX    # F_B, Eq. 7
    moment_frd: ca.SX   # M_B, Eq. 9


def aero(x: ca.SX, u: ca.SX, wind_frd: ca.SX, pvec: ca.SX) -> Aero:
    """Forces and moments in body axes (Eqs. 3, 5-9 with the misprints resolved)."""
    p = _P(pvec)
    phi, theta, psi = x[6], x[7], x[8]
    rates = x[IDX_RATE]
    pr, qr, rr = rates[0], rates[1], rates[2]
    thrust = ca.fmax(u[0], 0.0)
    r_nb = rotation_body_to_ned(phi, theta, psi)
    v_b = r_nb.T @ x[IDX_VEL]
    va = v_b - wind_frd
    vax, vay, vaz = va[0], va[1], va[2]
    airspeed = ca.sqrt(ca.sumsqr(va) + _EPS_SPEED_M_S**2)

    # Eq. 5 (as printed): exhaust velocity through the disk, V_af = 12.52 m/s at hover.
    v_af = -vaz / 2 + ca.sqrt((vaz / 2) ** 2 + thrust / (2 * p.rho_kg_m3 * p.a_fd_m2) + _EPS_SQRT)
    omega_r = ca.sqrt(thrust / p.a_wt_n_s2 + _EPS_SQRT)

    # Eq. 7, duct body force: drag along -va; lift perpendicular to va, scaled by sin(alpha)
    # so it vanishes in axial flow (alpha = 0, pi) where its direction is undefined.
    f_duct = ca.vertcat(p.a_ld_kg_m * vaz * vax, p.a_ld_kg_m * vaz * vay,
                        -p.a_ld_kg_m * (vax**2 + vay**2)) - p.a_dd_kg_m * airspeed * va
    # Eq. 7, momentum drag: opposes the in-plane relative air velocity (printed sign is wrong).
    md = p.rho_kg_m3 * p.a_fd_m2 * v_af * p.zeta_ratio
    f_md = ca.vertcat(-md * vax, -md * vay, 0)
    # Eqs. 6-7, wings at y = -l_w (left) and +l_w (right); local air includes rotation.
    lw = p.l_w_m
    fxl, fzl, myl = _wing(vax + rr * lw, vaz - pr * lw, p, p.wing_left_eff)
    fxr, fzr, myr = _wing(vax - rr * lw, vaz + pr * lw, p, p.wing_right_eff)
    f_wing = ca.vertcat(fxl + fxr, 0, fzl + fzr)
    f_thrust = ca.vertcat(0, 0, -thrust)
    force = f_thrust + f_duct + f_md + f_wing

    # Eq. 9. Vanes: M = A_cs V_af^2 u_s2.
    m_cs = p.a_cs_kg_m * v_af**2 * u[1:4]
    # Fan torque and anti-rotation torque oppose each other about z (cancel at hover).
    m_fan = ca.vertcat(0, 0, p.k_ws_nm_s2 * omega_r**2 - p.a_ar_kg_m * v_af**2)
    # Gyroscopic moment of the fan (angular momentum I_f omega_r along +z_B): -omega x h.
    m_gyro = p.i_fan_kg_m2 * omega_r * ca.vertcat(-qr, pr, 0)
    # Lever-arm moments r x F (the printed vectors put F_x into M_x: dimensionally wrong).
    m_md = ca.cross(ca.vertcat(0, 0, -p.eps_drag_m), f_md)
    m_duct = ca.cross(ca.vertcat(0, 0, -p.eps_d_m), f_duct)
    m_wing = ca.vertcat(lw * (fzr - fzl), myl + myr, lw * (fxl - fxr))
    moment = m_cs + m_fan + m_gyro + m_md + m_duct + m_wing
    return Aero(va, airspeed, v_af, omega_r, force, moment)


def state_derivative(x: ca.SX, u: ca.SX, wind_frd: ca.SX, pvec: ca.SX) -> ca.SX:
    """Eqs. (2), (4): x_dot = f(x, u; wind, params)."""
    p = _P(pvec)
    a = aero(x, u, wind_frd, pvec)
    phi, theta, psi = x[6], x[7], x[8]
    rates = x[IDX_RATE]
    r_nb = rotation_body_to_ned(phi, theta, psi)
    vel_dot = r_nb @ a.force_frd / p.mass_kg + ca.vertcat(0, 0, p.g_m_s2)
    inertia = ca.diag(ca.vertcat(p.ixx_kg_m2, p.iyy_kg_m2, p.izz_kg_m2))
    rate_dot = ca.solve(inertia, a.moment_frd - ca.cross(rates, inertia @ rates))
    eul_dot = euler_rate_matrix(phi, theta) @ rates
    return ca.vertcat(x[IDX_VEL], vel_dot, eul_dot, rate_dot)


def rk4_step(f: ca.Function, x: ca.SX, u: ca.SX, w: ca.SX, p: ca.SX, dt: float | ca.SX,
             n_sub: int = 1) -> ca.SX:
    """Fixed-step RK4 with ``n_sub`` sub-steps, zero-order hold on u and wind."""
    h = dt / n_sub
    for _ in range(n_sub):
        k1 = f(x, u, w, p)
        k2 = f(x + h / 2 * k1, u, w, p)
        k3 = f(x + h / 2 * k2, u, w, p)
        k4 = f(x + h * k3, u, w, p)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


@dataclass(frozen=True)
class ModelFunctions:
    """CasADi functions of the model, built once per process (SX, expanded)."""

    f: ca.Function             # (x, u, wind_frd, p) -> x_dot
    forces: ca.Function        # (x, u, wind_frd, p) -> (F_B, M_B, V_af, airspeed)
    jac: ca.Function           # (x, u, wind_frd, p) -> (df/dx, df/du)
    rk4: ca.Function           # (x, u, wind_frd, p, dt) -> x_next (one RK4 step)


@cache
def model_functions() -> ModelFunctions:
    x = ca.SX.sym("x", NX)
    u = ca.SX.sym("u", NU)
    w = ca.SX.sym("wind_frd", NW)
    p = ca.SX.sym("p", NP)
    dt = ca.SX.sym("dt")
    xdot = state_derivative(x, u, w, p)
    f = ca.Function("dfav_f", [x, u, w, p], [xdot], ["x", "u", "wind_frd", "p"], ["xdot"])
    a = aero(x, u, w, p)
    forces = ca.Function("dfav_forces", [x, u, w, p],
                         [a.force_frd, a.moment_frd, a.v_af, a.airspeed],
                         ["x", "u", "wind_frd", "p"], ["force_frd_n", "moment_frd_nm",
                                                       "v_af_m_s", "airspeed_m_s"])
    jac = ca.Function("dfav_jac", [x, u, w, p],
                      [ca.jacobian(xdot, x), ca.jacobian(xdot, u)],
                      ["x", "u", "wind_frd", "p"], ["A", "B"])
    rk4 = ca.Function("dfav_rk4", [x, u, w, p, dt], [rk4_step(f, x, u, w, p, dt)],
                      ["x", "u", "wind_frd", "p", "dt"], ["x_next"])
    return ModelFunctions(f, forces, jac, rk4)


_ZERO_WIND = np.zeros(NW)


def xdot(x: np.ndarray, u: np.ndarray, params: VehicleParams,
         wind_frd_m_s: np.ndarray = _ZERO_WIND) -> np.ndarray:
    """Numeric x_dot from the same CasADi expressions."""
    return np.asarray(model_functions().f(x, u, wind_frd_m_s, params.to_vector())).ravel()


def linearize(x: np.ndarray, u: np.ndarray, params: VehicleParams,
              wind_frd_m_s: np.ndarray = _ZERO_WIND) -> tuple[np.ndarray, np.ndarray]:
    """Jacobian linearisation (A, B) of the continuous dynamics at (x, u)."""
    a, b = model_functions().jac(x, u, wind_frd_m_s, params.to_vector())
    return np.asarray(a), np.asarray(b)
