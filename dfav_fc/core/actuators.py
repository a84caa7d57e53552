"""Actuator mapping: fan speed and four vane deflections <-> model input (T, u11, u12, u13).

The paper's u_s2 map (Sec. 2.1) is linear in the deflections; the vanes pair up so that
(delta_1, delta_3) make roll, (delta_2, delta_4) make pitch and all four make yaw. With
a = u11/(2 l1), b = u12/(2 l1), c = u13/(4 l2) the minimum-norm allocation is
delta = (c - a, c - b, c + a, c + b); it fits the box |delta| <= delta_max iff
|a| + |c| <= delta_max and |b| + |c| <= delta_max. Saturation keeps roll and pitch first
(attitude is what keeps the vehicle up) and gives yaw what is left; it is reported.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dfav_fc.core.params import ActuatorLimits, VehicleParams


def vane_matrix(params: VehicleParams) -> np.ndarray:
    """u_s2 = M delta (paper Sec. 2.1, below Eq. 10)."""
    l1, l2 = params.l1_m, params.l2_m
    return np.array([[-l1, 0.0, l1, 0.0],
                     [0.0, -l1, 0.0, l1],
                     [l2, l2, l2, l2]])


@dataclass(frozen=True)
class Allocation:
    """Actuator commands for a requested input, what they achieve, and what saturated."""

    omega_r_rad_s: float
    delta_rad: np.ndarray
    u_achieved: np.ndarray
    saturated: tuple[str, ...]

    @property
    def is_saturated(self) -> bool:
        return bool(self.saturated)


def inputs_from_actuators(omega_r_rad_s: float, delta_rad: np.ndarray,
                          params: VehicleParams) -> np.ndarray:
    """Forward map: (omega_r, delta) -> u = (T, u11, u12, u13)."""
    delta = np.asarray(delta_rad, dtype=float)
    if delta.shape != (4,) or not np.all(np.isfinite(delta)) or not np.isfinite(omega_r_rad_s):
        raise ValueError(f"actuators must be finite, omega_r={omega_r_rad_s}, delta={delta}")
    thrust = params.a_wt_n_s2 * float(omega_r_rad_s) ** 2
    return np.concatenate(([thrust], vane_matrix(params) @ delta))


def allocate(u: np.ndarray, params: VehicleParams, limits: ActuatorLimits) -> Allocation:
    """Inverse map with saturation: u -> (omega_r, delta) inside the actuator limits."""
    u = np.asarray(u, dtype=float)
    if u.shape != (4,) or not np.all(np.isfinite(u)):
        raise ValueError(f"input to allocate must be 4 finite values, got {u}")
    saturated: list[str] = []
    thrust_max = limits.thrust_max_n(params)
    thrust = float(u[0])
    if thrust < 0.0:
        thrust, saturated = 0.0, [*saturated, "thrust_low"]
    elif thrust > thrust_max:
        thrust, saturated = thrust_max, [*saturated, "thrust_high"]
    omega_r = float(np.sqrt(thrust / params.a_wt_n_s2))

    dmax = limits.delta_max_rad
    a = u[1] / (2 * params.l1_m)
    b = u[2] / (2 * params.l1_m)
    c = u[3] / (4 * params.l2_m)
    if abs(a) > dmax:
        a, saturated = np.sign(a) * dmax, [*saturated, "roll"]
    if abs(b) > dmax:
        b, saturated = np.sign(b) * dmax, [*saturated, "pitch"]
    c_room = dmax - max(abs(a), abs(b))
    if abs(c) > c_room + 1e-15:
        c, saturated = np.sign(c) * c_room, [*saturated, "yaw"]
    delta = np.clip(np.array([c - a, c - b, c + a, c + b]), -dmax, dmax)
    achieved = inputs_from_actuators(omega_r, delta, params)
    return Allocation(omega_r, delta, achieved, tuple(saturated))


def input_bounds(params: VehicleParams, limits: ActuatorLimits) -> tuple[np.ndarray, np.ndarray]:
    """Box bounds on u implied by the actuators (the yaw bound assumes no roll/pitch use)."""
    dmax = limits.delta_max_rad
    hi = np.array([limits.thrust_max_n(params), 2 * params.l1_m * dmax,
                   2 * params.l1_m * dmax, 4 * params.l2_m * dmax])
    lo = -hi
    lo[0] = 0.0
    return lo, hi
