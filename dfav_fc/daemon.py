"""``dfav-fc run``: the controller daemon, the composition root of the flight stack.

It wires the pure core (estimator, commander, the one ControlLoop of the tests) to two
MAVLink links and a clock, in one thread with one ``select`` loop, so nothing is shared
between threads and the order of events is the order of arrival:

* vehicle link (bind ``vehicle_bind``, default 127.0.0.1:14561; only datagrams from
  ``vehicle`` (127.0.0.1:14560) are used): HIGHRES_IMU, LOCAL_POSITION_NED and
  ATTITUDE_QUATERNION feed the estimator. Lockstep: a HIGHRES_IMU stamped on the control grid
  (``time_usec % period == 0``) is the trigger: one control step at that vehicle time, then
  HIL_ACTUATOR_CONTROLS echoing its stamp with the lockstep flag. A trigger re-sent by the
  vehicle (our answer was lost) gets the same answer again. Realtime: the step runs on the
  wall clock at ``rate`` Hz with the newest state;
* ground link (bind ``ground_bind``, default 127.0.0.1:14580, plus ``ground_out`` pushes):
  :class:`dfav_fc.ground.GroundServer`.

Every actuator message is checked in the send path: finite and inside [0, 1] (fan) and
[-1, 1] (other channels), zero when disarmed; a violation (a bug) is counted and replaced
by the last good command. Vehicle link datagrams are always read before ground ones and the
ground link is drained at most ``GROUND_BATCH`` datagrams per turn, so a ground flood delays
but never starves the control loop. ``docs/interfaces.md`` documents ports, modes, params.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import logging
import math
import select
import signal
import sys
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

from dfav_fc.adapters import sched
from dfav_fc.adapters.clock import VehicleClock, VehicleTimeMap, WallClock
from dfav_fc.adapters.mavlink_link import (
    LinkConfig,
    MavlinkLink,
    RateLimitedLog,
    ResolvedAddress,
    load_signing_key,
    mavlink2,
)
from dfav_fc.core import kinds
from dfav_fc.core.actuator_codec import (
    HIL_FLAG_HOLD,
    HIL_FLAG_LOCKSTEP,
    N_CONTROLS,
    encode_mode,
)
from dfav_fc.core.controller import ControllerConfig
from dfav_fc.core.estimator import EstimatorConfig
from dfav_fc.core.modes import CommanderConfig
from dfav_fc.ground import GroundConfig, GroundServer, Home, ParamDef, ParamTable, Telemetry
from dfav_fc.settings import SettingsError
from dfav_fc.stack import FlightStack, StackConfig

log = logging.getLogger("dfav_fc.daemon")

GROUND_BATCH = 32
VEHICLE_BATCH = 256
MAV_COMP_ID_IMU = 200
REFUSED_REPORT_S = 5.0     # gate/time-jump STATUSTEXT: at most one per this wall time


DaemonConfigError = SettingsError     # a bad ``dfav-fc run`` option (CLI, TOML, PARAM)


@dataclass(frozen=True)
class DaemonConfig:
    vehicle_bind: tuple[str, int] = ("127.0.0.1", 14561)
    vehicle_addr: tuple[str, int] = ("127.0.0.1", 14560)
    ground_bind: tuple[str, int] = ("127.0.0.1", 14580)
    ground_out: tuple[tuple[str, int], ...] = ()
    sysid: int = 1
    clock: str = "lockstep"
    rate_hz: float = 20.0
    controller: str = "learned-dob"     # dfav_fc/core/kinds.py; docs/results.md
    horizon: int = 20
    signing_key: bytes | None = None
    signing_link_id: int = 0
    signing_state_file: str | None = None   # persisted signing timestamps (MAVLink 2 spec)
    vehicle_timeout_s: float = 1.0      # wall time without vehicle data -> "link silent"
    # SCHED_FIFO priority of the control thread (1..99; 0: ordinary scheduling). Refused
    # without CAP_SYS_NICE: the daemon says so and runs on (dfav_fc/adapters/sched.py).
    rt_priority: int = 0
    idle_fan_fraction: float = 0.4      # ground idle: this fraction of the hover fan speed
    commander: CommanderConfig = field(default_factory=CommanderConfig)
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    home: Home = field(default_factory=Home)
    ground_hold: bool = True            # lockstep: vehicle time holds on the ground
    offboard_wall_grace: bool = True    # lockstep: offboard loss also needs wall-time staleness
    apply_models: bool = True           # False: learned models in shadow mode
    flight_log: str | None = None       # write the stack's flight log here (.npz) at exit
    # The controller as configured (kind and horizon above win; see dfav_fc/settings.py).
    controller_config: ControllerConfig = field(default_factory=ControllerConfig)
    # The built-in learner's settings (dfav_fc/settings.py); None = learner.STACK_LEARNER.
    learner_config: Any = None
    # Tests only (hidden --inject-controller-fault, dfav_fc/fault_injection.py).
    controller_fault: tuple = ()

    def __post_init__(self) -> None:
        if self.clock not in ("lockstep", "realtime"):
            raise DaemonConfigError(f"clock must be 'lockstep' or 'realtime', got {self.clock!r}")
        if not (math.isfinite(self.rate_hz) and 10.0 <= self.rate_hz <= 100.0):
            raise DaemonConfigError(f"rate must be in [10, 100] Hz, got {self.rate_hz}")
        if abs(1e6 / self.rate_hz - round(1e6 / self.rate_hz)) > 1e-6:
            raise DaemonConfigError(f"rate {self.rate_hz} Hz: the period must be whole us")
        if self.controller not in kinds.NAMES:
            raise DaemonConfigError(f"controller must be one of {kinds.NAMES}")
        if not 1 <= self.horizon <= 400:
            raise DaemonConfigError(f"horizon must be 1..400 steps, got {self.horizon}")
        if not 1 <= self.sysid <= 255:
            raise DaemonConfigError(f"sysid must be 1..255, got {self.sysid}")
        if not (0.0 < self.idle_fan_fraction < 1.0):
            raise DaemonConfigError("idle_fan_fraction must be in (0, 1)")
        if not (math.isfinite(self.vehicle_timeout_s) and self.vehicle_timeout_s > 0):
            raise DaemonConfigError("vehicle_timeout must be > 0 s")
        if not 0 <= self.rt_priority <= sched.MAX_PRIORITY:
            raise DaemonConfigError(f"rt_priority must be 0..{sched.MAX_PRIORITY}, got "
                                    f"{self.rt_priority}")

    @property
    def period_us(self) -> int:
        return int(round(1e6 / self.rate_hz))


def stack_config(cfg: DaemonConfig) -> StackConfig:
    """The flight stack a daemon of this configuration runs (the tests fly it in process)."""
    return StackConfig(
        period_us=cfg.period_us, controller=cfg.controller, horizon=cfg.horizon,
        lockstep=cfg.clock == "lockstep", ground_hold=cfg.ground_hold,
        idle_fan_fraction=cfg.idle_fan_fraction, commander=cfg.commander,
        estimator=cfg.estimator, apply_models=cfg.apply_models,
        controller_config=cfg.controller_config, controller_fault=cfg.controller_fault)


class Daemon:
    """The daemon; :meth:`open`, :meth:`build_controller`, then :meth:`run` until :meth:`stop`."""

    def __init__(self, config: DaemonConfig) -> None:
        self.config = cfg = config
        self.wall = WallClock()
        self.vehicle_clock = VehicleClock()
        self.stack = FlightStack(stack_config(cfg))
        self.lockstep = self.stack.config.lockstep
        self.estimator = self.stack.estimator
        self.commander = self.stack.commander
        if self.lockstep and cfg.offboard_wall_grace:   # offboard loss: stale in wall time
            self.commander.wall_clock = time.monotonic    # too (Commander.setpoint_live)
        self.limits, self.trim = self.stack.limits, self.stack.trim
        self.vehicle_link = MavlinkLink(LinkConfig("vehicle", cfg.vehicle_bind, cfg.sysid, 1))
        self.ground_link = MavlinkLink(LinkConfig("ground", cfg.ground_bind, cfg.sysid, 1,
                                                  cfg.signing_key, cfg.signing_link_id,
                                                  signing_state_file=cfg.signing_state_file))
        self.params = ParamTable(self._param_defs(), self._apply_param)
        # Names resolve here and again on failure; the source check compares resolved IPs.
        self.vehicle_peer = ResolvedAddress(cfg.vehicle_addr)
        if self.vehicle_peer.error:
            log.warning("vehicle link: %s (retrying)", self.vehicle_peer.error)
        ground_out = tuple(ResolvedAddress(a).resolved or a for a in cfg.ground_out)
        self.ground = GroundServer(GroundConfig(sysid=cfg.sysid, ground_out=ground_out,
                                                home=cfg.home),
                                   self.ground_link, self.commander, self.params,
                                   self._telemetry, self.control_now_s, self.wall.now_s)
        self.bus_link = None   # dfav_fc.bus_link.BusLink when the Zenoh bus is on
        self.counters: Counter[str] = Counter()
        self.rlog = RateLimitedLog(log)
        self._stop = False
        self._last_answer: mavlink2.MAVLink_message | None = None
        self._last_answer_wall = 0.0
        self._last_trigger_us: int | None = None
        self._back_trigger: tuple[int, int, float] | None = None   # stamp, count, first wall
        self._latest_imu_us: int | None = None
        self._vehicle_time = VehicleTimeMap()       # realtime: the vehicle's time now
        self._vehicle_seen_wall: float | None = None
        self._vehicle_silent = False
        self._refused_reported: tuple[int, float | None] = (0, None)
        self._gate_events_reported = 0      # the model gate's events told to the ground
        self._held = False                          # the last answer asked for a hold
        self.scheduling: sched.Scheduling | None = None     # set by run() (enter_realtime)
        self._hold_armed_wall: float | None = None  # armed idle while held, since (wall)
        self._ch_min = [math.inf] * N_CONTROLS
        self._ch_max = [-math.inf] * N_CONTROLS
        self._next_tick_wall = 0.0

    @property
    def loop(self):
        return self.stack.loop

    # ------------------------------------------------------------------ set-up
    def open(self) -> None:
        self.vehicle_link.open()
        self.ground_link.open()

    def close(self) -> None:
        self.ground_link.save_signing_state(time.monotonic(), clean=True)
        self.vehicle_link.close()
        self.ground_link.close()

    def build_controller(self) -> None:
        self.stack.build_controller()
        # A lockstep step that waits for the learner's fit (seconds) keeps the ground's
        # heartbeats and streams going (dfav_fc.handoff); realtime steps never wait.
        self.stack.handoff.while_waiting = self._send_due_while_waiting

    def _send_due_while_waiting(self) -> None:
        """Logged here, counted and contained by the hand-off (``wait_service_errors``)."""
        try:
            self.ground.send_due()
        except Exception as exc:
            self.rlog("service", f"ground telemetry during a learner wait failed: "
                                 f"{type(exc).__name__}: {exc}", logging.ERROR)
            raise

    def _param_defs(self) -> list[ParamDef]:
        """The PARAM table, generated from the settings registry (dfav_fc/settings.py)."""
        from dfav_fc import settings

        out = []
        for st in settings.SETTINGS:
            if st.param:
                lo, hi = settings.param_range(st)
                out.append(ParamDef(st.param, settings.param_value(st, self.config), lo, hi,
                                    settings.param_unit(st), settings.param_doc(st),
                                    not st.in_flight))
        return out

    def _apply_param(self, name: str, value: float) -> str:
        from dfav_fc import settings

        st = settings.BY_PARAM.get(name)
        if st is None or not st.in_flight:
            return f"{name} cannot be changed at runtime"
        if name == "NAV_DLL_ACT":
            from dfav_fc.core.modes import GROUND_LOSS_ACTIONS
            if value not in GROUND_LOSS_ACTIONS:
                return f"NAV_DLL_ACT must be one of {sorted(GROUND_LOSS_ACTIONS)}"
            value = int(value)
        sec, fld = st.target.split(".")
        v = value / st.param_scale
        if st.key == "deadline":
            v = v if v > 0 else None
        if sec == "commander":
            self.commander.replace_config(dataclasses.replace(self.commander.config,
                                                              **{fld: v}))
            return ""
        if sec == "controller":
            if self.loop is None:
                return "controller not built yet"
            ctrl = self.loop.controller
            ctrl.config = dataclasses.replace(ctrl.config, **{fld: v})
            return ""
        return f"{name} cannot be changed at runtime"

    # ------------------------------------------------------------------ clocks
    def control_now_s(self) -> float:
        return self.vehicle_clock.now_s() if self.lockstep else self.wall.now_s()

    def _telemetry(self) -> Telemetry:
        est = self.stack.estimate
        silent = self._vehicle_silent or self._vehicle_seen_wall is None
        imu_ok = est is not None and est.imu_age_s <= self.config.estimator.max_imu_age_s
        pos_ok = est is not None and est.position_age_s <= self.config.estimator.max_position_age_s
        errors = (self.vehicle_link.stats()["rejected_total"]
                  + self.ground_link.stats()["rejected_total"])
        return Telemetry(int(self.control_now_s() * 1000), self.stack.x_valid,
                         bool(est is not None and est.valid), imu_ok and not silent,
                         pos_ok and not silent, not silent, int(self.stack.load * 1000), errors)

    # ------------------------------------------------------------------ vehicle link
    def _on_vehicle(self, msg: mavlink2.MAVLink_message, addr: tuple[str, int]) -> None:
        if not self.vehicle_peer.matches(addr, time.monotonic()):
            self.counters["vehicle_foreign_source"] += 1
            self.rlog("foreign", f"vehicle link: ignoring {msg.get_type()} from {addr[0]}:"
                                 f"{addr[1]} (not the vehicle {self.config.vehicle_addr})")
            return
        name = msg.get_type()
        wall = time.monotonic()
        try:
            if name in ("HIGHRES_IMU", "LOCAL_POSITION_NED", "ATTITUDE_QUATERNION"):
                if self.stack.on_vehicle_message(msg):
                    self._vehicle_seen(wall)
                    if name == "HIGHRES_IMU":
                        self._latest_imu_us = int(msg.time_usec)
                        self._vehicle_time.observe(int(msg.time_usec), wall)
                elif self._held:
                    self._vehicle_seen(wall)     # a held step re-sent: the link is alive
                elif name == "LOCAL_POSITION_NED" or (
                        name == "HIGHRES_IMU" and self.estimator.rejected["imu_jump"]):
                    self._report_refused(wall)
                if name == "HIGHRES_IMU" and self.lockstep and \
                        int(msg.time_usec) % self.config.period_us == 0:
                    self._on_trigger(int(msg.time_usec), wall)
            elif name == "HEARTBEAT":
                self.counters["vehicle_heartbeats"] += 1
            else:
                self.counters["vehicle_ignored"] += 1
        except Exception as exc:   # never crash on input
            self.counters["vehicle_handler_errors"] += 1
            self.rlog("vehicle_handler", f"error handling {name}: {type(exc).__name__}: {exc}",
                      logging.ERROR)

    def _vehicle_seen(self, wall: float) -> None:
        self._vehicle_seen_wall = wall
        if self._vehicle_silent:
            self._vehicle_silent = False
            self.ground.statustext("notice", "vehicle link resumed")

    def _report_refused(self, wall: float) -> None:
        """STATUSTEXT for gate-refused samples and refused time jumps: the first at once,
        then at most one per ``REFUSED_REPORT_S`` with the count since the last one."""
        c = self.estimator.rejected
        n = (c["position_innovation"] + c["velocity_innovation"] + c["imu_jump"]
             + c["position_ahead"] + c["attitude_ahead"] + self.counters["trigger_out_of_sequence"])
        last_n, last_wall = self._refused_reported
        if n > last_n and (last_wall is None or wall - last_wall >= REFUSED_REPORT_S):
            why = self.estimator.last_rejection or "vehicle time jump"
            self.ground.statustext("warning", f"estimator gate: {n - last_n} vehicle sample(s) "
                                              f"refused ({why})")
            self._refused_reported = (n, wall)

    def _on_trigger(self, t_us: int, wall: float) -> None:
        last = self._last_trigger_us
        if last is not None and t_us == last and self._held:
            self.counters["held_steps"] += 1       # the vehicle re-sent a held step
            self._control_step(t_us, t_us)
            return
        if last is not None and t_us == last:
            self.counters["trigger_duplicates"] += 1
            if self._last_answer is not None and wall - self._last_answer_wall > 0.1:
                self._send_vehicle(self._last_answer)
                self._last_answer_wall = wall
                self.counters["trigger_reanswered"] += 1
            return
        # Lockstep: the vehicle waits for each answer, so the next trigger is exactly one
        # period later (a lost answer makes it re-send the same one). Any other stamp, ahead
        # or behind, is refused; only the restart rule below follows a new timeline.
        if last is not None and t_us - last != self.config.period_us:
            self.counters["trigger_out_of_sequence"] += 1
            self._report_refused(wall)
            self._maybe_vehicle_restart(t_us, wall)
            return
        self._back_trigger = None
        self._last_trigger_us = t_us
        self.vehicle_clock.advance_to(t_us)
        self._control_step(t_us, t_us)

    def _maybe_vehicle_restart(self, t_us: int, wall: float) -> None:
        """The vehicle re-sending one older trigger for 0.5 s: it restarted; follow it."""
        b = self._back_trigger
        if b is None or b[0] != t_us:
            self._back_trigger = (t_us, 1, wall)
            return
        self._back_trigger = (t_us, b[1] + 1, b[2])
        if b[1] + 1 >= 3 and wall - b[2] >= 0.5:
            self.counters["vehicle_restarts"] += 1
            self.ground.statustext("critical", "vehicle time went back (vehicle restarted): "
                                               "state reset, disarmed")
            self.stack.reset()
            self._last_trigger_us = None
            self._back_trigger = None

    # ------------------------------------------------------------------ control
    def _control_step(self, stamp_us: int, query_us: int, tick_wall: float | None = None
                      ) -> None:
        """``tick_wall`` (realtime): the wall instant the state was estimated for; the
        command's latency from it is the loop's to know (``ControlLoop``)."""
        now = self.control_now_s()
        cmd = self.stack.step(now, query_us)
        hold = cmd.hold and self.lockstep
        if hold:
            self._idle_disarm_while_held(now, time.monotonic())
        self._send_actuators(stamp_us, cmd, hold)
        if tick_wall is not None:
            self.stack.command_latency(time.monotonic() - tick_wall)
        self.stack.after_command()
        self._held = hold
        if cmd.out is not None and self.bus_link is not None:
            self.bus_link.after_step(now, cmd.estimate.x, cmd.out)
        self.ground.publish_events()
        self.counters["control_steps"] += 1

    def _idle_disarm_while_held(self, now: float, wall: float) -> None:
        """Held vehicle time does not pass, so the idle auto-disarm counts wall time."""
        c = self.commander
        if not c.armed:
            self._hold_armed_wall = None
            return
        if self._hold_armed_wall is None:
            self._hold_armed_wall = wall
        elif wall - self._hold_armed_wall >= c.config.idle_disarm_s:
            c.disarm(now)
            self.ground.statustext("info", f"auto-disarm: idle on the ground for "
                                           f"{c.config.idle_disarm_s:g} s (held vehicle time)")
            self._hold_armed_wall = None

    def _send_actuators(self, stamp_us: int, cmd, hold: bool = False) -> None:
        n_bad = self.stack.counters["actuator_bounds_violations"]
        controls, armed = self.stack.actuator_controls(cmd)
        if self.stack.counters["actuator_bounds_violations"] != n_bad:
            self.counters["actuator_bounds_violations"] += 1
        for i, v in enumerate(controls):
            self._ch_min[i] = min(self._ch_min[i], v)
            self._ch_max[i] = max(self._ch_max[i], v)
        msg = self.vehicle_link.mav.hil_actuator_controls_encode(
            int(stamp_us) & 0xFFFFFFFFFFFFFFFF, controls, encode_mode(armed),
            (HIL_FLAG_LOCKSTEP | (HIL_FLAG_HOLD if hold else 0)) if self.lockstep else 0)
        self._send_vehicle(msg)
        self._last_answer, self._last_answer_wall = msg, time.monotonic()
        self.counters["actuator_messages"] += 1
        if armed:
            self.counters["actuator_messages_armed"] += 1

    def _send_vehicle(self, msg: mavlink2.MAVLink_message) -> None:
        """To the vehicle's resolved address; a failed send resolves the name again."""
        now = time.monotonic()
        dest = self.vehicle_peer.get(now)
        if dest is None or self.vehicle_link.send(msg, [dest]) == 0:
            self.counters["vehicle_send_failures"] += 1
            self.vehicle_peer.refresh(now)

    def _realtime_tick(self, wall: float) -> None:
        stamp = self._latest_imu_us if self._latest_imu_us is not None else 0
        now_us = self._vehicle_time.now_us(wall)
        query = stamp if now_us is None else max(stamp, now_us)
        self._control_step(stamp, query, wall)

    # ------------------------------------------------------------------ housekeeping
    def _check_vehicle_silence(self, wall: float) -> None:
        seen = self._vehicle_seen_wall
        if seen is None or self._vehicle_silent:
            return
        if self.lockstep:
            # The vehicle waits for each answer: a step that took long (a lockstep wait for
            # the learner's fit) is not the vehicle's silence; count from the answer.
            seen = max(seen, self._last_answer_wall)
        if wall - seen > self.config.vehicle_timeout_s:
            self._vehicle_silent = True
            self.counters["vehicle_silences"] += 1
            what = ("the lockstep simulation is paused; no failsafe (its time does not pass)"
                    if self.lockstep else "state-loss failsafe applies")
            self.ground.statustext("warning", f"vehicle link silent for "
                                              f"{wall - seen:.1f} s ({what})")

    def _report_learner(self) -> None:
        try:
            reports = self.bus_link.learner_reports()
        except Exception as exc:  # noqa: BLE001 - a report must not stop the loop
            self.rlog("learner_report", f"learner report failed: {exc}", logging.WARNING)
            return
        for severity, text in reports:
            self.ground.statustext(severity, text)

    def _report_gate(self) -> None:
        """STATUSTEXT for each of the model gate's rollbacks: the ground is told that
        the vehicle stopped flying a learned model, and why."""
        gate = self.stack.gate
        if gate is None or gate.n_events == self._gate_events_reported:
            return
        for _, text in gate.events_since(self._gate_events_reported):
            self.ground.statustext("warning", text)
        self._gate_events_reported = gate.n_events

    def stop(self) -> None:
        self._stop = True

    def run(self, max_wall_s: float | None = None) -> int:
        if self.loop is None:
            self.build_controller()
        self.enter_realtime()
        period = self.config.period_us * 1e-6
        self._next_tick_wall = time.monotonic() + period
        t_end = None if max_wall_s is None else time.monotonic() + max_wall_s
        fds = [self.vehicle_link.fileno(), self.ground_link.fileno()]
        while not self._stop:
            wall = time.monotonic()
            if t_end is not None and wall >= t_end:
                break
            wait = min(0.05, max(0.0, self.ground.next_due_s() - self.wall.now_s()))
            if not self.lockstep:
                wait = min(wait, max(0.0, self._next_tick_wall - wall))
            with contextlib.suppress(InterruptedError, OSError, ValueError):
                select.select(fds, [], [], wait)
            for m, a in self.vehicle_link.poll(VEHICLE_BATCH):
                self._on_vehicle(m, a)
            for m, a in self.ground_link.poll(GROUND_BATCH):
                self.ground.on_message(m, a)
            wall = time.monotonic()
            if not self.lockstep and wall >= self._next_tick_wall:
                self._realtime_tick(wall)
                self._next_tick_wall += period
                if wall - self._next_tick_wall > period:
                    self.counters["realtime_overruns"] += 1
                    self._next_tick_wall = wall + period
            self._check_vehicle_silence(wall)
            self.ground_link.save_signing_state(wall)
            if self.bus_link is not None:
                self._report_learner()
            self._report_gate()
            try:
                self.ground.service()
            except Exception as exc:   # never let telemetry kill the loop
                self.counters["ground_service_errors"] += 1
                self.rlog("service", f"ground service failed: {type(exc).__name__}: {exc}",
                          logging.ERROR)
        return 0

    def enter_realtime(self) -> sched.Scheduling:
        """The calling thread (the one that runs the loop) at ``rt_priority``, if asked
        for; threads and processes started before keep their scheduling, later ones
        reset theirs (dfav_fc/adapters/sched.py). Once per daemon."""
        if self.scheduling is None:
            self.scheduling = s = sched.request_fifo(self.config.rt_priority)
            if s.requested and s.policy != "fifo":
                log.warning("control thread: %s", s.describe())
                self.ground.statustext("warning", f"real-time priority refused: {s.reason}")
        return self.scheduling

    def stats(self) -> dict:
        used = [i for i in range(N_CONTROLS) if math.isfinite(self._ch_min[i])]
        return {
            "clock": self.config.clock,
            "scheduling": None if self.scheduling is None else self.scheduling.as_dict(),
            "control_steps": self.counters.get("control_steps", 0),
            "actuator_messages": self.counters.get("actuator_messages", 0),
            "actuator_messages_armed": self.counters.get("actuator_messages_armed", 0),
            "actuator_bounds_violations": self.counters.get("actuator_bounds_violations", 0),
            "actuator_channel_min": [self._ch_min[i] for i in used],
            "actuator_channel_max": [self._ch_max[i] for i in used],
            **self.stack.stats(),
            "counters": {**dict(self.counters), **dict(self.stack.counters)},
            "vehicle_link": self.vehicle_link.stats(),
            "ground_link": self.ground_link.stats(),
            "ground": self.ground.stats(),
        }

    def summary(self) -> str:
        c = self.config
        out = ", ".join(f"{h}:{p}" for h, p in c.ground_out) or "none"
        return (f"vehicle link {_fmt(self.vehicle_link.address)} <-> {_fmt(c.vehicle_addr)}; "
                f"ground link {_fmt(self.ground_link.address)} (push to: {out}); "
                f"sysid {c.sysid}; clock {c.clock} {c.rate_hz:g} Hz; controller {c.controller} "
                f"N={c.horizon}; signing {'on' if c.signing_key else 'off'}"
                + (f"; CONTROLLER FAULT INJECTION (tests only): {c.controller_fault}"
                   if c.controller_fault else ""))


def _fmt(addr: tuple[str, int]) -> str:
    return f"{addr[0]}:{addr[1]}"


# ---------------------------------------------------------------------- command line
def resolve_options(args: argparse.Namespace) -> dict[str, Any]:
    """Defaults (the config dataclasses) <- TOML file (--config) <- command line."""
    from dfav_fc import settings

    return settings.resolve(args)


def build_config(opts: dict[str, Any]) -> DaemonConfig:
    from dfav_fc import settings

    try:
        key = None
        if opts["signing_key_file"]:
            try:
                key = load_signing_key(opts["signing_key_file"])
            except OSError as exc:
                raise DaemonConfigError(f"cannot read signing key: {exc}") from None
        return settings.build(opts, key)
    except DaemonConfigError:
        raise
    except (TypeError, ValueError) as exc:
        raise DaemonConfigError(str(exc)) from None


def add_arguments(p: argparse.ArgumentParser) -> None:
    """``--config`` and the Zenoh options, then one option per setting (dfav_fc/settings.py);
    every setting is also a key of the TOML file."""
    from dfav_fc import settings
    from dfav_fc.adapters.zenoh_bus import add_bus_arguments

    p.add_argument("--config", metavar="TOML", default=None,
                   help="config file; its keys are the settings below (the command line wins)")
    add_bus_arguments(p, role="hub")
    # Tests only, hidden: the controller returns garbage on cue (dfav_fc/fault_injection.py).
    p.add_argument("--inject-controller-fault", metavar="SCHEDULE", default=None,
                   help=argparse.SUPPRESS)
    settings.add_arguments(p)


def main(args: argparse.Namespace) -> int:
    try:
        opts = resolve_options(args)
        level = getattr(logging, str(opts["log_level"]).upper(), None)
        if not isinstance(level, int):
            raise DaemonConfigError(f"unknown log_level {opts['log_level']!r}")
        cfg = build_config(opts)
        fault = getattr(args, "inject_controller_fault", None)
        if fault:
            from dfav_fc.fault_injection import parse_schedule
            try:
                cfg = dataclasses.replace(cfg, controller_fault=parse_schedule(fault))
            except ValueError as exc:
                raise DaemonConfigError(str(exc)) from None
        args = argparse.Namespace(**{**vars(args), **opts})   # resolved (TOML included)
    except DaemonConfigError as exc:
        print(f"dfav-fc run: {exc}", file=sys.stderr)
        return 2
    logging.basicConfig(level=level, stream=sys.stderr,
                        format="dfav-fc %(levelname)s: %(message)s")
    daemon = Daemon(cfg)
    try:
        daemon.open()
    except OSError as exc:
        print(f"dfav-fc run: cannot bind: {exc}", file=sys.stderr)
        daemon.close()
        return 1
    previous = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(ValueError):   # not the main thread
            previous[sig] = signal.signal(sig, lambda *_: daemon.stop())
    try:
        t0 = time.monotonic()
        try:
            daemon.build_controller()
            learner = _attach_learner(daemon, args)
            if args.bus:
                _attach_bus(daemon, args, learner)
            if learner is not None:
                learner.start()     # after the bus registered its publisher
        except Exception as exc:   # noqa: BLE001 - start-up failed: say why and exit
            print(f"dfav-fc run: start-up failed: {type(exc).__name__}: {exc}",
                  file=sys.stderr, flush=True)
            return 1
        scheduling = daemon.enter_realtime()   # after the learner's threads started
        problem = daemon.loop.controller.problem
        notice = problem.uncompiled_notice()
        if notice:
            bar = "!" * 78
            print(f"{bar}\ndfav-fc run: {notice}\n{bar}", file=sys.stderr, flush=True)
        print(f"dfav-fc run: ready in {time.monotonic() - t0:.1f} s; {daemon.summary()}; "
              f"MPC {'compiled' if problem.compiled else 'UNCOMPILED'}, QP "
              f"{problem.qp_solver} ({problem.qp_solver_reason}); "
              f"{_learner_summary(daemon, args, learner)}; control thread: "
              f"{scheduling.describe()}", flush=True)
        code = daemon.run()
        print(f"dfav-fc stats: {json.dumps(daemon.stats(), sort_keys=True, default=str)}",
              flush=True)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        if daemon.bus_link is not None:
            print(f"dfav-fc bus: {json.dumps(daemon.bus_link.status(), default=str)}",
                  flush=True)
            daemon.bus_link.close()
        daemon.stack.close()
        if cfg.flight_log:
            with contextlib.suppress(OSError):
                daemon.stack.flight_log.save(cfg.flight_log)
        daemon.close()
    return code


def _learner_summary(daemon: Daemon, args: argparse.Namespace, learner) -> str:
    """Which learner runs and whether its models fly (for the ready line)."""
    mode = getattr(args, "learner", "builtin")
    models = "apply" if daemon.stack.config.apply_models else "shadow"
    if mode != "builtin":
        return f"learner {mode}" + (f" (models {models})" if mode == "external" else "")
    if learner is None:
        return f"learner none (controller {daemon.config.controller} takes no learned model)"
    v = learner.status()["current_version"]
    where = getattr(args, "learner_worker", "process")
    return (f"learner builtin in a {where} (models {models}"
            + (f"; resumed v{v})" if v else ")"))


def _attach_learner(daemon: Daemon, args: argparse.Namespace):
    """The built-in learner thread, handing its models to the stack in-process."""
    from pathlib import Path

    from dfav_fc.core.registry import ModelRegistry
    from dfav_fc.learner import STACK_LEARNER, LearnerThread

    if getattr(args, "learner", "builtin") != "builtin" or not daemon.stack.wants_learner:
        return None
    registry_dir = getattr(args, "registry", None)
    ctrl = daemon.loop.controller
    params = daemon.config.commander.params
    config = daemon.config.learner_config or STACK_LEARNER
    if getattr(args, "learner_worker", "process") == "process":
        from dfav_fc.learner_worker import LearnerWorker

        # Its own process: the control loop keeps the interpreter to itself
        # (dfav_fc.learner_worker). The worker builds the same library from the params.
        learner = LearnerWorker(params, config, registry_dir,
                                library_names=tuple(ctrl.problem.discrepancy.library.names))
    else:
        registry = ModelRegistry(Path(registry_dir)) if registry_dir else None
        learner = LearnerThread(params, config, registry=registry,
                                library=ctrl.problem.discrepancy.library)
    # Resumed from the registry: the controller starts on it (when models are applied).
    daemon.stack.attach_learner(learner, initial=learner.current)
    return learner


def _attach_bus(daemon: Daemon, args: argparse.Namespace, learner=None) -> None:
    """Zenoh telemetry, a copy of the learner's models, external models; flies without."""
    from dfav_fc import schema
    from dfav_fc.adapters.zenoh_bus import Bus, bus_config_from_args
    from dfav_fc.bus_link import BusLink

    try:
        schema.validate_vehicle_id(args.vehicle_id)
        bus = Bus(bus_config_from_args(args), args.vehicle_id)
    except Exception as exc:   # noqa: BLE001 - fly without the bus, loudly
        log.warning("Zenoh bus unavailable (%s: %s): flying without telemetry and learning",
                    type(exc).__name__, exc)
        return
    try:
        daemon.bus_link = BusLink(bus, args.vehicle_id, daemon.stack,
                                  learner_mode=args.learner, learner=learner,
                                  adopt_from=getattr(args, "adopt_from", ()))
    except BaseException:
        # The session's threads would keep a process that failed to start alive.
        with contextlib.suppress(Exception):
            bus.close()
        raise


if __name__ == "__main__":   # python -m dfav_fc.daemon [flags]
    _p = argparse.ArgumentParser(prog="dfav-fc run")
    add_arguments(_p)
    sys.exit(main(_p.parse_args()))

