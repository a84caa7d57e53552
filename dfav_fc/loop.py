"""The control loop: the one place where reference, controller and allocation meet.

It is pure (no sockets, no clock): time and state come in, actuator commands go out. The
in-process lockstep harness and the MAVLink daemon drive the same class, so what the
tests measure is what flies.
"""

from __future__ import annotations

from collections import deque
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


# How many of the newest command latencies the expected latency is the median of.
LATENCY_WINDOW = 10


class ControlLoop:
    """``latency_aware``: use the command latencies the adapter reports
    (``command_latency``). A command reaches the vehicle some time after the state it was
    computed for (realtime: the compute time; lockstep: never, the vehicle waits). Two
    things then go wrong unless the loop knows it. The disturbance observer, told that the
    newest command acted over the whole last period, reads the difference as a
    disturbance and feeds it back. And the MPC plans from a state the vehicle has already
    left. Measured in process on the shipped stack (``harness.fly(..., latency_s=)``):
    20 ms of latency made learned-dob and MPC-CFC diverge (4.0 m off, 39 degrees of tilt),
    nominal MPC did not; with both corrected they fly as without latency, up to 40 ms in
    the ideal-state loop (docs/controller.md, "Command latency"). With no latency reported
    the loop is exactly as without it."""

    def __init__(self, controller: Controller, reference: ReferenceSource,
                 params: VehicleParams, limits: ActuatorLimits, period_s: float = 0.05,
                 latency_aware: bool = True) -> None:
        if not (np.isfinite(period_s) and 0.01 <= period_s <= 0.1):
            raise ValueError(f"control period must be in [0.01, 0.1] s, got {period_s}")
        self.controller = controller
        self.reference = reference
        self.params = params
        self.limits = limits
        self.period_s = period_s
        self.latency_aware = latency_aware
        self.u_applied = controller.hover_input()
        self._u_before = self.u_applied.copy()   # the command before u_applied
        self._latency_s = 0.0                    # of u_applied: its step -> sent
        self._latencies: deque[float] = deque(maxlen=LATENCY_WINDOW)
        self._t_prev: float | None = None        # the newest step's state instant
        self._t_step: float | None = None        # the newest step's instant (its command's)
        self.steps = 0

    def command_latency(self, latency_s: float) -> None:
        """The newest command left ``latency_s`` after its step's instant (``t_s`` of
        ``step``: the realtime daemon measures its compute time from the tick; its state
        may be older by ``state_age_s``); clipped to [0, one period], non-finite = 0.
        Until then the vehicle still flew the command before it."""
        lat = self._within_period(latency_s)
        self._latency_s = lat
        self._latencies.append(lat)

    def input_at(self, t_s: float) -> np.ndarray:
        """The input the vehicle flew at instant ``t_s`` (the loop's clock): the command
        before ``u_applied`` until ``u_applied`` reached it, its step's instant plus its
        latency (the latency is measured from the step, not from its state's older
        instant). Realtime, samples measured in that interval arrive after the step; paired
        with the newest command, they would teach the learner the command's change as a
        function of the state (docs/learner.md, "What a sample pairs with")."""
        if self._t_step is not None and t_s < self._t_step + self._latency_s:
            return self._u_before
        return self.u_applied

    def _within_period(self, v_s: float) -> float:
        """A reported time clipped to [0, one period]; non-finite counts as 0."""
        v = float(v_s)
        return min(max(v, 0.0), self.period_s) if np.isfinite(v) else 0.0

    def expected_latency_s(self) -> float:
        """What the next command's latency will be: the median of the newest ones."""
        if not (self.latency_aware and self._latencies):
            return 0.0
        return float(np.median(self._latencies))

    def _input_over_last_period(self, dt_s: float) -> np.ndarray:
        """The input the vehicle flew since the last step, as the observer must see it:
        the command before until the newest reached the vehicle (its step's instant plus
        its latency, from the last state's instant on), then the newest (the model is
        affine in u, so the time-weighted mean is exact for it)."""
        age = 0.0 if self._t_step is None or self._t_prev is None else \
            self._t_step - self._t_prev
        lag = min(age + self._latency_s, dt_s) if self.latency_aware else 0.0
        if lag <= 0.0:
            return self.u_applied
        w = lag / dt_s
        return w * self._u_before + (1.0 - w) * self.u_applied

    def set_reference(self, reference: ReferenceSource) -> None:
        self.reference = reference
        self.controller.problem.reset_warm_start()

    def step(self, t_s: float, x_est: np.ndarray, hold_observer: bool = False,
             state_age_s: float = 0.0) -> LoopOutput:
        """One control period at time t with the estimated state (``hold_observer``: near
        the ground, see ``Controller.observe``). ``state_age_s``: how long before ``t_s``
        the state was (realtime: its newest sample's age; ``FlightStack``)."""
        age = self._within_period(state_age_s) if self.latency_aware else 0.0
        t_state = t_s - age
        if self._t_prev is not None:
            dt = t_state - self._t_prev
            if dt > 0:
                self.controller.observe(x_est, self._input_over_last_period(dt), dt,
                                        hold_observer)
        else:
            self.controller.observe(x_est, self.u_applied, self.period_s, hold_observer)
        self._t_prev = t_state
        mpc = self.controller.problem.config
        lag = self.expected_latency_s() + age
        x_ctrl = x_est
        if lag > 0.0:
            # Plan from where the vehicle will be when this command reaches it, flying
            # the current one until then, and track the reference of that instant (the
            # reference reported is the one at t_s).
            x_ctrl = self.controller.predict_ahead(x_est, self.u_applied, lag)
            ref = self.reference.window(t_state + lag, mpc.horizon, mpc.dt_s)
            x_now_ref = self.reference.window(t_s, 1, mpc.dt_s).x_ref[0]
        else:
            ref = self.reference.window(t_s, mpc.horizon, mpc.dt_s)
            x_now_ref = ref.x_ref[0]
        action = self.controller.step(x_ctrl, ref)
        alloc = allocate(action.u, self.params, self.limits)
        self._u_before = self.u_applied
        self.u_applied = alloc.u_achieved
        self._t_step = t_s
        self._latency_s = 0.0            # until the adapter reports this command's latency
        self.steps += 1
        return LoopOutput(t_s, alloc.omega_r_rad_s, alloc.delta_rad, alloc.u_achieved, alloc,
                          action, x_now_ref)
