"""In-process lockstep flight of the shipped flight stack, no sockets.

The virtual vehicle (:class:`sim_bridge.vehicle.VirtualVehicle`: true plant, sensors with
their noise, rates, order and timestamps) sends its MAVLink messages; each is packed to
bytes and parsed back, exactly as it would cross the UDP link, and handed to
:meth:`dfav_fc.stack.FlightStack.on_vehicle_message`. At every trigger the stack steps
and its actuator command goes back as a packed HIL_ACTUATOR_CONTROLS. The learner (when
attached) runs in its background thread behind the deterministic hand-off, as in the
daemon. This is what the study (``ground_tools.evaluation``) flies; the ideal-state loop
(``sim_bridge.lockstep.run_lockstep``) stays for unit tests only.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass

os.environ["MAVLINK20"] = "1"

import numpy as np  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

from dfav_fc.core.actuator_codec import HIL_FLAG_LOCKSTEP, encode_mode  # noqa: E402
from dfav_fc.core.trim import TrimError, trim_level  # noqa: E402
from dfav_fc.stack import FlightStack, StackCommand  # noqa: E402
from sim_bridge.vehicle import VehicleConfig, VirtualVehicle  # noqa: E402


class InProcessVehicle(VirtualVehicle):
    """A virtual vehicle whose link is a function call (same bytes as on the wire)."""

    def __init__(self, *a, x0: np.ndarray | None = None, level_trim_m_s: float | None = None,
                 **kw) -> None:
        self._x0_override = None if x0 is None else np.asarray(x0, dtype=float).copy()
        self._level_trim_m_s = level_trim_m_s
        super().__init__(*a, **kw)
        self.deliver: Callable[[mavlink2.MAVLink_message], None] | None = None
        self.controller_mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
        self._rx = mavlink2.MAVLink(None)
        self._rx.robust_parsing = True

    def _initial_state(self):
        if self._level_trim_m_s is None or self._x0_override is None:
            x0, omega0, delta0 = super()._initial_state()
            return (x0 if self._x0_override is None else self._x0_override.copy(),
                    omega0, delta0)
        # In steady level flight: the TRUE plant's trim attitude and actuators at that
        # speed (an equilibrium of what is simulated), at x0's position and velocity.
        x0, pc = self._x0_override.copy(), self.plant.config
        try:
            tr = trim_level(pc.params, self._level_trim_m_s, pc.limits, psi_rad=float(x0[8]))
        except TrimError as exc:
            raise ValueError(f"cannot start in level flight: {exc}") from exc
        x0[6:8] = tr.x[6:8]
        x0[9:12] = 0.0
        return x0, float(tr.omega_r_rad_s), np.asarray(tr.delta_rad, dtype=float)

    def _send(self, msg: mavlink2.MAVLink_message) -> None:
        buf = msg.pack(self._mav)
        self._mav.seq = (self._mav.seq + 1) % 256
        if self.deliver is None:
            return
        for m in self._rx.parse_buffer(buf) or []:
            self.deliver(m)

    def receive(self, msg: mavlink2.MAVLink_message) -> None:
        """An actuator message from the controller, through the vehicle's own parser."""
        buf = msg.pack(self.controller_mav)
        for m in self._parser.parse_buffer(buf) or []:
            self._on_message(m, ("in-process", 0))


@dataclass
class HarnessResult:
    steps: int
    t_s: np.ndarray         # step times
    x_true: np.ndarray      # (n, 12) true state at each step
    wind_frd_m_s: np.ndarray


class StopFlight(Exception):
    """Raised by an ``on_step`` callback to end the flight (e.g. a lost vehicle)."""


def fly(stack: FlightStack, vehicle: InProcessVehicle, duration_s: float,
        on_step: Callable[[float, StackCommand, np.ndarray], None] | None = None,
        before_first_step: Callable[[FlightStack, float], None] | None = None,
        latency_s: float = 0.0, clock_behind_s: float = 0.0) -> HarnessResult:
    """Fly ``duration_s`` of vehicle time in lockstep; ``on_step(t_s, cmd, x_true)`` sees
    each step, ``before_first_step`` (e.g. arm and start a trajectory) runs once the stack
    has the t = 0 sensors.

    ``latency_s`` (a multiple of the plant step, below one period): each command reaches
    the vehicle this long after the state it was computed for, which flies the previous
    one until then; the stack is told, as the realtime daemon tells it its compute time.
    Deterministic, so a realtime weakness can be tested at any machine speed.

    ``clock_behind_s``: the stack's clock runs this far behind vehicle time, as the
    realtime daemon's (seconds since it started) runs behind a vehicle's (since its boot);
    ``on_step`` still sees vehicle time."""
    if vehicle.config.clock != "lockstep":
        raise ValueError("the in-process harness runs in lockstep")
    period_us = stack.config.period_us
    if round(vehicle.config.control_period_s * 1e6) != period_us:
        raise ValueError("vehicle and stack control periods differ")
    vehicle.deliver = stack.on_vehicle_message
    vehicle._reset_run_state()
    ts, xs, winds = [], [], []
    n_steps = int(round(duration_s * 1e6 / period_us))
    lag_ticks = int(round(latency_s / vehicle.dt_s))
    if not (0 <= lag_ticks < vehicle._period_ticks
            and abs(lag_ticks * vehicle.dt_s - latency_s) < 1e-9):
        raise ValueError(f"latency must be a multiple of {vehicle.dt_s} s below one period, "
                         f"got {latency_s}")
    vehicle._send_due()                     # the samples at t = 0, the trigger IMU last
    started = False
    try:
        for _ in range(n_steps):
            t_us = vehicle._last_imu_us
            t_s = t_us * 1e-6
            t_loop_s = t_s - clock_behind_s
            if not started:
                if before_first_step is not None:
                    stack.observe(t_loop_s, t_us)
                    before_first_step(stack, t_loop_s)
                started = True
            vehicle._trigger_us, vehicle._answered = t_us, False
            x_true = vehicle.plant.x.copy()
            cmd = stack.step(t_loop_s, t_us)
            controls, armed = stack.actuator_controls(cmd)
            stack.after_command()     # as the daemon, once the command is out
            end = vehicle._tick + vehicle._period_ticks
            if lag_ticks:
                _advance(vehicle, vehicle._tick + lag_ticks)    # the previous command
                stack.command_latency(latency_s)
            vehicle.receive(vehicle.controller_mav.hil_actuator_controls_encode(
                t_us, controls, encode_mode(armed), HIL_FLAG_LOCKSTEP))
            ts.append(t_s)
            xs.append(x_true)
            winds.append(np.asarray(vehicle.plant.wind_frd_m_s, dtype=float))
            if on_step is not None:
                on_step(t_s, cmd, x_true)
            _advance(vehicle, end)
    except StopFlight:
        pass
    n = len(ts)
    return HarnessResult(n, np.asarray(ts), np.asarray(xs).reshape(n, 12),
                         np.asarray(winds).reshape(n, 3))


def _advance(vehicle: InProcessVehicle, end: int) -> None:
    """Integrate to tick ``end``, sending every sample due on the way."""
    while vehicle._tick < end:
        if not vehicle._advance_to(vehicle._next_event_tick(end)):
            raise FloatingPointError(vehicle.exit_reason)
        vehicle._send_due()


def study_vehicle(plant_config, x0: np.ndarray, sensor_config=None,
                  level_trim_m_s: float | None = None) -> InProcessVehicle:
    """The virtual vehicle of one study run: in the air at ``x0`` (the reference's start),
    actuators at the true plant's hover trim (with ``level_trim_m_s``: attitude and
    actuators at its level-flight trim at that speed), ``dfav-sim run``'s sensors and
    rates."""
    vc = VehicleConfig(bind=("127.0.0.1", 0), peer=None, clock="lockstep", start="hover")
    return InProcessVehicle(vc, plant_config, sensor_config, x0=x0,
                            level_trim_m_s=level_trim_m_s)


__all__ = ["HarnessResult", "InProcessVehicle", "StopFlight", "fly",
           "study_vehicle"]
