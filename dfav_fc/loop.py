"""The control loop: the one place where reference, controller and allocation meet.

It is pure (no sockets, no clock): time and state come in, actuator commands go out. The
in-process lockstep harness and the MAVLink daemon drive the same class, so what the
tests measure is what flies.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dfav_fc.core.actuators import Allocation, allocate
from dfav_fc.core.controller import ControlAction, Controller
from dfav_fc.core.params import ActuatorLimits, VehicleParams
from dfav_fc.core.setpoints import ReferenceSource


@dataclass(frozen=True)
class LoopOutput:
    t_s: float
    omega_r_rad_s: float
    delta_rad: np.ndarray
    u_achieved: np.ndarray
    allocation: Allocation
    action: ControlAction
    x_ref: np.ndarray


class ControlLoop:
    def __init__(self, controller: Controller, reference: ReferenceSource,
                 params: VehicleParams, limits: ActuatorLimits, period_s: float = 0.05) -> None:
        if not (np.isfinite(period_s) and 0.01 <= period_s <= 0.1):
            raise ValueError(f"control period must be in [0.01, 0.1] s, got {period_s}")
        self.controller = controller
        self.reference = reference
        self.params = params
        self.limits = limits
        self.period_s = period_s
        self.u_applied = controller.hover_input()
        self._t_prev: float | None = None
        self.steps = 0

    def set_reference(self, reference: ReferenceSource) -> None:
        self.reference = reference
        self.controller.problem.reset_warm_start()

    def step(self, t_s: float, x_est: np.ndarray, hold_observer: bool = False) -> LoopOutput:
        """One control period at time t with the estimated state (``hold_observer``: near
        the ground, see ``Controller.observe``)."""
        if self._t_prev is not None:
            dt = t_s - self._t_prev
            if dt > 0:
                self.controller.observe(x_est, self.u_applied, dt, hold_observer)
        else:
            self.controller.observe(x_est, self.u_applied, self.period_s, hold_observer)
        self._t_prev = t_s
        mpc = self.controller.problem.config
        ref = self.reference.window(t_s, mpc.horizon, mpc.dt_s)
        action = self.controller.step(x_est, ref)
        alloc = allocate(action.u, self.params, self.limits)
        self.u_applied = alloc.u_achieved
        self.steps += 1
        return LoopOutput(t_s, alloc.omega_r_rad_s, alloc.delta_rad, alloc.u_achieved, alloc,
                          action, ref.x_ref[0])
