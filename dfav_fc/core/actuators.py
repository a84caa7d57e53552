"""Actuator mapping: fan speed and four vane deflections <-> model input (T, u11, u12, u13).

The paper's u_s2 map (Sec. 2.1) is linear in the deflections; the vanes pair up so that
(delta_1, delta_3) make roll, (delta_2, delta_4) make pitch and all four make yaw. With
a = u11/(2 l1), b = u12/(2 l1), c = u13/(4 l2) the minimum-norm allocation is
delta = (c - a, c - b, c + a, c + b); it fits the box |delta| <= delta_max iff
|a| + |c| <= delta_max and |b| + |c| <= delta_max. Saturation keeps roll and pitch first
(attitude is what keeps the vehicle up) and gives yaw what is left; it is reported.
"""

from __future__ import annotations

import functools
import math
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


@functools.lru_cache(maxsize=64)
def _vane_matrix_of(l1_m: float, l2_m: float) -> np.ndarray:
    m = vane_matrix(VehicleParams(l1_m=l1_m, l2_m=l2_m))
    m.setflags(write=False)
    return m


def inputs_from_actuators(omega_r_rad_s: float, delta_rad: np.ndarray,
                          params: VehicleParams) -> np.ndarray:
    """Forward map: (omega_r, delta) -> u = (T, u11, u12, u13).

    Called at every plant sub-step (25 per control period) and every IMU sample: the vane
    matrix is built once per geometry and the result written in place, the same
    arithmetic as before (20 us a call -> 9)."""
    delta = np.asarray(delta_rad, dtype=float)
    if delta.shape != (4,) or not np.isfinite(delta).all() or not math.isfinite(
            omega_r_rad_s):
        raise ValueError(f"actuators must be finite, omega_r={omega_r_rad_s}, delta={delta}")
    return _forward(np.empty(4), params.a_wt_n_s2, _vane_matrix_of(params.l1_m, params.l2_m),
                    omega_r_rad_s, delta)


def _forward(out: np.ndarray, a_wt: float, vanes: np.ndarray, omega_r_rad_s: float,
             delta: np.ndarray) -> np.ndarray:
    out[0] = a_wt * float(omega_r_rad_s) ** 2
    np.matmul(vanes, delta, out=out[1:])
    return out


class ForwardMap:
    """:func:`inputs_from_actuators` without its checks, written into a given buffer.

    For a loop whose actuator positions are already known finite (the plant's sub-steps,
    25 per control period): the same arithmetic, so the same bits, at ~1/4 the cost."""

    def __init__(self, params: VehicleParams) -> None:
        self._a_wt = params.a_wt_n_s2
        self._m = _vane_matrix_of(params.l1_m, params.l2_m)

    def __call__(self, out: np.ndarray, omega_r_rad_s: float, delta: np.ndarray
                 ) -> np.ndarray:
        return _forward(out, self._a_wt, self._m, omega_r_rad_s, delta)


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


class ActuatorLag:
    """Where the actuators are: the commanded input through the fan's and vanes' first-order
    lags (``ActuatorLimits.tau_*``), in actuator space as the plant integrates them.

    Why: the fan lags its command by 50 ms, a whole control period. Eq. 12's discrepancy,
    taken with the command, holds the lag's ``B (u_actuators - u_command)``; in closed loop
    the command follows the state, so the learner fits the lag as state and thrust terms
    (a thrust effectiveness cut by a quarter to a half, rate 'damping' of either sign, from
    flight to flight: realtime and lockstep alike, docs/learner.md). The lags are known
    physics, so the discrepancy is taken with the input the actuators have reached.
    ``update`` advances it to a sample's time with the command flown since the last one;
    a first sample, a time that does not increase, or a gap over ``max_gap_us`` restarts
    it at the command."""

    def __init__(self, params: VehicleParams, limits: ActuatorLimits,
                 max_gap_us: int = 200_000) -> None:
        self.params, self.limits, self.max_gap_us = params, limits, int(max_gap_us)
        self.reset()

    def reset(self) -> None:
        self._t_us: int | None = None
        self._omega = 0.0
        self._delta = np.zeros(4)
        self._alloc: tuple[np.ndarray, Allocation] | None = None

    def _actuators(self, u_command: np.ndarray) -> Allocation:
        """The command's actuators; allocated once per command (5 samples share one)."""
        u = np.asarray(u_command, dtype=float)
        if self._alloc is None or not np.array_equal(u, self._alloc[0]):
            self._alloc = (u.copy(), allocate(u, self.params, self.limits))
        return self._alloc[1]

    def update(self, t_us: int, u_command: np.ndarray) -> np.ndarray:
        alloc = self._actuators(u_command)
        t_us = int(t_us)
        if self._t_us is None or not 0 < t_us - self._t_us <= self.max_gap_us:
            self._omega, self._delta = alloc.omega_r_rad_s, alloc.delta_rad.copy()
        else:
            dt = (t_us - self._t_us) * 1e-6
            lim = self.limits
            a_fan = 1.0 - np.exp(-dt / lim.tau_fan_s) if lim.tau_fan_s > 0 else 1.0
            a_vane = 1.0 - np.exp(-dt / lim.tau_vane_s) if lim.tau_vane_s > 0 else 1.0
            self._omega += a_fan * (alloc.omega_r_rad_s - self._omega)
            self._delta = self._delta + a_vane * (alloc.delta_rad - self._delta)
        self._t_us = t_us
        return inputs_from_actuators(self._omega, self._delta, self.params)
