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
import tomllib
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from dfav_fc.adapters.clock import VehicleClock, WallClock
from dfav_fc.adapters.mavlink_link import (
    LinkConfig,
    MavlinkLink,
    RateLimitedLog,
    ResolvedAddress,
    load_signing_key,
    mavlink2,
    parse_address,
    parse_addresses,
)
from dfav_fc.core.actuator_codec import (
    FAN_CHANNEL,
    HIL_FLAG_LOCKSTEP,
    N_CONTROLS,
    encode_controls,
    encode_mode,
)
from dfav_fc.core.estimator import Estimator, EstimatorConfig, StateEstimate
from dfav_fc.core.modes import (
    CONTROL,
    FAILSAFE_TRIM,
    GROUND_IDLE,
    OFF,
    Commander,
    CommanderConfig,
    Guidance,
    VehicleState,
)
from dfav_fc.core.safety import Envelope
from dfav_fc.ground import GroundConfig, GroundServer, Home, ParamDef, ParamTable, Telemetry

log = logging.getLogger("dfav_fc.daemon")

GROUND_BATCH = 32
VEHICLE_BATCH = 256
MAV_COMP_ID_IMU = 200
CONTROLLER_KINDS = ("nominal", "cfc", "proposed")
COMPUTE_RING = 20_000      # step times kept for the stats (the newest)
REFUSED_REPORT_S = 5.0     # gate/time-jump STATUSTEXT: at most one per this wall time


class DaemonConfigError(ValueError):
    """A bad ``dfav-fc run`` option (command line or TOML file)."""


@dataclass(frozen=True)
class DaemonConfig:
    vehicle_bind: tuple[str, int] = ("127.0.0.1", 14561)
    vehicle_addr: tuple[str, int] = ("127.0.0.1", 14560)
    ground_bind: tuple[str, int] = ("127.0.0.1", 14580)
    ground_out: tuple[tuple[str, int], ...] = ()
    sysid: int = 1
    clock: str = "lockstep"
    rate_hz: float = 20.0
    controller: str = "proposed"
    horizon: int = 20
    signing_key: bytes | None = None
    signing_link_id: int = 0
    signing_state_file: str | None = None   # persisted signing timestamps (MAVLink 2 spec)
    vehicle_timeout_s: float = 1.0      # wall time without vehicle data -> "link silent"
    idle_fan_fraction: float = 0.4      # ground idle: this fraction of the hover fan speed
    commander: CommanderConfig = field(default_factory=CommanderConfig)
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    home: Home = field(default_factory=Home)

    def __post_init__(self) -> None:
        if self.clock not in ("lockstep", "realtime"):
            raise DaemonConfigError(f"clock must be 'lockstep' or 'realtime', got {self.clock!r}")
        if not (math.isfinite(self.rate_hz) and 10.0 <= self.rate_hz <= 100.0):
            raise DaemonConfigError(f"rate must be in [10, 100] Hz, got {self.rate_hz}")
        if abs(1e6 / self.rate_hz - round(1e6 / self.rate_hz)) > 1e-6:
            raise DaemonConfigError(f"rate {self.rate_hz} Hz: the period must be whole us")
        if self.controller not in CONTROLLER_KINDS:
            raise DaemonConfigError(f"controller must be one of {CONTROLLER_KINDS}")
        if not 1 <= self.horizon <= 400:
            raise DaemonConfigError(f"horizon must be 1..400 steps, got {self.horizon}")
        if not 1 <= self.sysid <= 255:
            raise DaemonConfigError(f"sysid must be 1..255, got {self.sysid}")
        if not (0.0 < self.idle_fan_fraction < 1.0):
            raise DaemonConfigError("idle_fan_fraction must be in (0, 1)")
        if not (math.isfinite(self.vehicle_timeout_s) and self.vehicle_timeout_s > 0):
            raise DaemonConfigError("vehicle_timeout must be > 0 s")

    @property
    def period_us(self) -> int:
        return int(round(1e6 / self.rate_hz))


class ActuatorBoundsError(AssertionError):
    """An actuator message about to leave the daemon is not finite or not in range."""


def check_controls(controls: list[float]) -> None:
    """The send-path assertion: 16 finite channels, fan in [0, 1], the rest in [-1, 1]."""
    if len(controls) != N_CONTROLS:
        raise ActuatorBoundsError(f"{len(controls)} channels")
    for i, v in enumerate(controls):
        lo = 0.0 if i == FAN_CHANNEL else -1.0
        if not (math.isfinite(v) and lo <= v <= 1.0):
            raise ActuatorBoundsError(f"controls[{i}] = {v}")


class Daemon:
    """The daemon; :meth:`open`, :meth:`build_controller`, then :meth:`run` until :meth:`stop`."""

    def __init__(self, config: DaemonConfig) -> None:
        self.config = cfg = config
        self.lockstep = cfg.clock == "lockstep"
        self.wall = WallClock()
        self.vehicle_clock = VehicleClock()
        self.estimator = Estimator(cfg.estimator)
        self.commander = Commander(cfg.commander)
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
        from dfav_fc.core.params import ActuatorLimits
        from dfav_fc.core.trim import trim_hover

        self.limits = ActuatorLimits()
        self.trim = trim_hover(cfg.commander.params, self.limits)
        self.loop = None
        self.bus_link = None   # dfav_fc.bus_link.BusLink when the Zenoh bus is on
        self.counters: Counter[str] = Counter()
        self.modes: Counter[str] = Counter()
        self.actions: Counter[str] = Counter()
        self.fallback_reasons: Counter[str] = Counter()   # why the MPC was not used
        self.rlog = RateLimitedLog(log)
        self._stop = False
        self._ref_version = -1
        self._last_cmd: tuple[float, np.ndarray] | None = None
        self._last_answer: mavlink2.MAVLink_message | None = None
        self._last_answer_wall = 0.0
        self._last_trigger_us: int | None = None
        self._back_trigger: tuple[int, int, float] | None = None   # stamp, count, first wall
        self._latest_imu_us: int | None = None
        self._latest_imu_wall: float | None = None
        self._vehicle_seen_wall: float | None = None
        self._vehicle_silent = False
        self._refused_reported: tuple[int, float | None] = (0, None)
        self._est: StateEstimate | None = None
        self._x_valid: np.ndarray | None = None
        self._compute_ms = np.zeros(COMPUTE_RING)
        self._n_compute = 0
        self._load = 0.0
        self._ch_min = [math.inf] * N_CONTROLS
        self._ch_max = [-math.inf] * N_CONTROLS
        self._next_tick_wall = 0.0

    # ------------------------------------------------------------------ set-up
    def open(self) -> None:
        self.vehicle_link.open()
        self.ground_link.open()

    def close(self) -> None:
        self.ground_link.save_signing_state(time.monotonic(), clean=True)
        self.vehicle_link.close()
        self.ground_link.close()

    def build_controller(self) -> None:
        """The same ControlLoop class as every test; the library discrepancy makes the
        learner's coefficients fit (the first build compiles, later ones load the cache)."""
        from dfav_fc.core.controller import Controller, ControllerConfig
        from dfav_fc.core.learned import LibraryDiscrepancy
        from dfav_fc.core.library import default_library
        from dfav_fc.core.mpc import MpcConfig
        from dfav_fc.core.setpoints import HoldReference
        from dfav_fc.loop import ControlLoop

        params, limits = self.config.commander.params, self.limits
        ctrl = Controller(ControllerConfig(kind=self.config.controller,
                                           mpc=MpcConfig(horizon=self.config.horizon)),
                          params, limits, LibraryDiscrepancy(default_library(params)))
        self.loop = ControlLoop(ctrl, HoldReference((0.0, 0.0, 0.0), 0.0, params), params,
                                limits, self.config.period_us * 1e-6)

    def _param_defs(self) -> list[ParamDef]:
        c, cc, env = self.config, self.config.commander, self.config.commander.envelope
        kind = float(CONTROLLER_KINDS.index(c.controller))
        return [
            ParamDef("MAV_SYS_ID", c.sysid, 1, 255, "", "MAVLink system id", True),
            ParamDef("DFAV_CTRL_KIND", kind, 0, 2, "", "0 nominal, 1 cfc, 2 proposed", True),
            ParamDef("DFAV_LOOP_RATE", c.rate_hz, 10, 100, "Hz", "control rate", True),
            ParamDef("DFAV_HORIZON", c.horizon, 1, 400, "steps", "MPC horizon (compiled)", True),
            ParamDef("DFAV_MPC_DT", 0.05, 0.01, 0.2, "s", "MPC step (compiled)", True),
            ParamDef("DFAV_Q_POS", 40.0, 0, 1e4, "1/m^2", "MPC position weight (compiled)", True),
            ParamDef("DFAV_Q_VEL", 4.0, 0, 1e4, "s^2/m^2", "MPC velocity weight (compiled)", True),
            ParamDef("DFAV_Q_ATT", 2.0, 0, 1e4, "1/rad^2", "MPC roll/pitch weight (compiled)",
                     True),
            ParamDef("DFAV_TERM_RAD", 0.04, 0.0, 1.0, "", "terminal region radius (LQR inside)"),
            ParamDef("DFAV_DEADLINE", 0.0, 0.0, 100.0, "ms", "MPC solve deadline, 0 = none"),
            ParamDef("COM_OF_LOSS_T", cc.offboard_timeout_s, 0.2, 10.0, "s",
                     "offboard setpoint loss -> hold"),
            ParamDef("DFAV_OFB_LAND_T", cc.offboard_loss_land_s, 0.5, 60.0, "s",
                     "hold after offboard loss, then land"),
            ParamDef("DFAV_STATE_LOSS", cc.state_loss_timeout_s, 0.1, 5.0, "s",
                     "vehicle state loss -> failsafe"),
            ParamDef("DFAV_FS_TRIM_T", cc.failsafe_trim_s, 0.1, 10.0, "s",
                     "failsafe: hover trim this long, then cut"),
            ParamDef("COM_DL_LOSS_T", cc.ground_link_timeout_s, 1.0, 300.0, "s",
                     "ground link loss -> NAV_DLL_ACT"),
            ParamDef("NAV_DLL_ACT", cc.ground_loss_action, 0, 3, "",
                     "ground link loss: 0 none, 1 hold then land, 3 land"),
            ParamDef("DFAV_DLL_LAND_T", cc.ground_loss_land_s, 0.5, 300.0, "s",
                     "hold after ground link loss, then land"),
            ParamDef("MIS_TAKEOFF_ALT", cc.takeoff_alt_m, 0.5, 50.0, "m",
                     "default takeoff climb above the current altitude"),
            ParamDef("MPC_TKO_SPEED", cc.takeoff_speed_m_s, 0.2, 5.0, "m/s", "takeoff speed"),
            ParamDef("MPC_LAND_SPEED", cc.land_speed_m_s, 0.2, 3.0, "m/s", "landing speed"),
            ParamDef("DFAV_GOTO_SPEED", cc.goto_speed_m_s, 0.5, env.max_speed_m_s, "m/s",
                     "reposition speed"),
            ParamDef("COM_DISARM_LAND", cc.land_disarm_s, 0.1, 20.0, "s",
                     "landed this long -> disarm"),
            ParamDef("COM_DISARM_PRFLT", cc.idle_disarm_s, 1.0, 60.0, "s",
                     "armed idle on the ground this long -> disarm"),
            ParamDef("GF_MAX_HOR_DIST", env.max_horizontal_m, 1.0, 1e5, "m",
                     "geofence |north|, |east|", True),
            ParamDef("GF_MAX_VER_DIST", env.max_altitude_m, 1.0, 1e4, "m",
                     "geofence ceiling above home", True),
            ParamDef("DFAV_MAX_SPEED", env.max_speed_m_s, 0.1, 100.0, "m/s",
                     "setpoint speed limit", True),
        ]

    _COMMANDER_PARAMS = {"COM_OF_LOSS_T": "offboard_timeout_s",
                         "DFAV_OFB_LAND_T": "offboard_loss_land_s",
                         "DFAV_STATE_LOSS": "state_loss_timeout_s",
                         "DFAV_FS_TRIM_T": "failsafe_trim_s", "MIS_TAKEOFF_ALT": "takeoff_alt_m",
                         "MPC_TKO_SPEED": "takeoff_speed_m_s", "MPC_LAND_SPEED": "land_speed_m_s",
                         "DFAV_GOTO_SPEED": "goto_speed_m_s", "COM_DISARM_LAND": "land_disarm_s",
                         "COM_DL_LOSS_T": "ground_link_timeout_s",
                         "NAV_DLL_ACT": "ground_loss_action",
                         "DFAV_DLL_LAND_T": "ground_loss_land_s",
                         "COM_DISARM_PRFLT": "idle_disarm_s"}

    def _apply_param(self, name: str, value: float) -> str:
        if name == "NAV_DLL_ACT":
            from dfav_fc.core.modes import GROUND_LOSS_ACTIONS
            if value not in GROUND_LOSS_ACTIONS:
                return f"NAV_DLL_ACT must be one of {sorted(GROUND_LOSS_ACTIONS)}"
            value = int(value)
        if name in self._COMMANDER_PARAMS:
            self.commander.replace_config(dataclasses.replace(
                self.commander.config, **{self._COMMANDER_PARAMS[name]: value}))
            return ""
        if self.loop is None:
            return "controller not built yet"
        ctrl = self.loop.controller
        if name == "DFAV_TERM_RAD":
            ctrl.config = dataclasses.replace(ctrl.config, terminal_radius=value)
            return ""
        if name == "DFAV_DEADLINE":
            ctrl.config = dataclasses.replace(ctrl.config,
                                              deadline_s=value * 1e-3 if value > 0 else None)
            return ""
        return f"{name} cannot be changed at runtime"

    # ------------------------------------------------------------------ clocks
    def control_now_s(self) -> float:
        return self.vehicle_clock.now_s() if self.lockstep else self.wall.now_s()

    def _telemetry(self) -> Telemetry:
        est = self._est
        silent = self._vehicle_silent or self._vehicle_seen_wall is None
        imu_ok = est is not None and est.imu_age_s <= self.config.estimator.max_imu_age_s
        pos_ok = est is not None and est.position_age_s <= self.config.estimator.max_position_age_s
        errors = (self.vehicle_link.stats()["rejected_total"]
                  + self.ground_link.stats()["rejected_total"])
        return Telemetry(int(self.control_now_s() * 1000), self._x_valid,
                         bool(est is not None and est.valid), imu_ok and not silent,
                         pos_ok and not silent, not silent, int(self._load * 1000), errors)

    # ------------------------------------------------------------------ vehicle link
    def _on_vehicle(self, msg: mavlink2.MAVLink_message, addr: tuple[str, int]) -> None:
        if not self.vehicle_peer.matches(addr, time.monotonic()):
            self.counters["vehicle_foreign_source"] += 1
            self.rlog("foreign", f"vehicle link: ignoring {msg.get_type()} from {addr[0]}:"
                                 f"{addr[1]} (not the vehicle {self.config.vehicle_addr})")
            return
        name = msg.get_type()
        wall = time.monotonic()
        est = self.estimator
        try:
            if name == "HIGHRES_IMU":
                t_us = int(msg.time_usec)
                ok = est.on_highres_imu(t_us, (msg.xacc, msg.yacc, msg.zacc),
                                        (msg.xgyro, msg.ygyro, msg.zgyro),
                                        (msg.xmag, msg.ymag, msg.zmag))
                if ok:
                    self._vehicle_seen(wall)
                    self._latest_imu_us, self._latest_imu_wall = t_us, wall
                    if self.bus_link is not None and self._last_cmd is not None:
                        self._learner_sample(t_us, msg)
                elif est.rejected["imu_jump"]:
                    self._report_refused(wall)
                if self.lockstep and t_us % self.config.period_us == 0:
                    self._on_trigger(t_us, wall)
            elif name == "LOCAL_POSITION_NED":
                if est.on_local_position_ned(int(msg.time_boot_ms) * 1000,
                                             (msg.x, msg.y, msg.z), (msg.vx, msg.vy, msg.vz)):
                    self._vehicle_seen(wall)
                else:
                    self._report_refused(wall)
            elif name == "ATTITUDE_QUATERNION":
                if est.on_attitude_quaternion(int(msg.time_boot_ms) * 1000,
                                              (msg.q1, msg.q2, msg.q3, msg.q4),
                                              (msg.rollspeed, msg.pitchspeed, msg.yawspeed)):
                    self._vehicle_seen(wall)
            elif name == "HEARTBEAT":
                self.counters["vehicle_heartbeats"] += 1
            else:
                self.counters["vehicle_ignored"] += 1
        except Exception as exc:   # never crash on input
            self.counters["vehicle_handler_errors"] += 1
            self.rlog("vehicle_handler", f"error handling {name}: {type(exc).__name__}: {exc}",
                      logging.ERROR)

    def _learner_sample(self, t_us: int, msg: mavlink2.MAVLink_message) -> None:
        """The discrepancy data of Eq. 12 at the IMU rate, with the commanded input."""
        est = self.estimator.estimate(t_us)
        if not est.valid or self.loop is None:
            return
        from dfav_fc.core.discrepancy import Measurement
        self.bus_link.on_sample(Measurement(
            t_us, est.x, np.asarray(self.loop.u_applied, dtype=float),
            np.array([msg.xacc, msg.yacc, msg.zacc], dtype=float),
            np.array([msg.xgyro, msg.ygyro, msg.zgyro], dtype=float)))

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
            self.estimator.reset()
            self.commander.reset()
            self._ref_version = -1
            self._last_trigger_us = None
            self._back_trigger = None

    # ------------------------------------------------------------------ control
    def _control_step(self, stamp_us: int, query_us: int) -> None:
        t0 = time.perf_counter()
        now = self.control_now_s()
        est = self.estimator.estimate(query_us)
        self._est = est
        if est.valid:
            self._x_valid = est.x.copy()
        c = self.commander
        c.update_state(now, VehicleState.from_x(est.x, est.valid))
        c.tick(now)
        g = c.guidance(now)
        omega, delta, armed = self._command_for(g, now, est)
        self._send_actuators(stamp_us, omega, delta, armed)
        self.ground.publish_events()
        dt_ms = (time.perf_counter() - t0) * 1e3
        # Fixed-size ring of the newest step times: constant memory however long it runs.
        self._compute_ms[self._n_compute % COMPUTE_RING] = dt_ms
        self._n_compute += 1
        self._load += 0.05 * (dt_ms * 1e-3 / (self.config.period_us * 1e-6) - self._load)
        self.counters["control_steps"] += 1

    def _command_for(self, g: Guidance, now: float, est: StateEstimate
                     ) -> tuple[float, np.ndarray, bool]:
        self.actions[g.action] += 1
        zero = np.zeros(4)
        if g.action == OFF:
            self._last_cmd = None
            return 0.0, zero, False
        if g.action == FAILSAFE_TRIM:
            return float(self.trim.omega_r_rad_s), zero, True
        if g.action == GROUND_IDLE:
            self._last_cmd = None
            return self.config.idle_fan_fraction * float(self.trim.omega_r_rad_s), zero, True
        if g.action == CONTROL and self.loop is not None:
            try:
                if g.reference_version != self._ref_version:
                    self.loop.set_reference(g.reference)
                    self._ref_version = g.reference_version
                else:
                    self.loop.reference = g.reference
                if self.bus_link is not None:
                    self.bus_link.before_step(now)
                out = self.loop.step(now, est.x)
                if self.bus_link is not None:
                    self.bus_link.after_step(now, est.x, out)
                self.modes[out.action.mode] += 1
                if out.action.reason:
                    self.fallback_reasons[out.action.reason] += 1
                cmd = (float(out.omega_r_rad_s), np.asarray(out.delta_rad, dtype=float))
                if math.isfinite(cmd[0]) and np.all(np.isfinite(cmd[1])):
                    self._last_cmd = cmd
                    return cmd[0], cmd[1], True
                self.counters["control_non_finite"] += 1
            except Exception as exc:   # the controller must never stop the daemon
                self.counters["control_errors"] += 1
                self.rlog("control", f"control step failed, holding the last command: "
                                     f"{type(exc).__name__}: {exc}", logging.ERROR)
        # HOLD_LAST (state briefly missing) or a failed step: repeat the last good command.
        if self._last_cmd is not None:
            return self._last_cmd[0], self._last_cmd[1], True
        return float(self.trim.omega_r_rad_s), zero, True

    def _send_actuators(self, stamp_us: int, omega: float, delta: np.ndarray,
                        armed: bool) -> None:
        try:
            controls = encode_controls(omega, delta, self.limits) if armed else [0.0] * N_CONTROLS
            check_controls(controls)
        except (ValueError, ActuatorBoundsError) as exc:
            self.counters["actuator_bounds_violations"] += 1
            self.rlog("bounds", f"actuator command refused in the send path ({exc}); "
                                f"sending the last good one", logging.ERROR)
            if self._last_cmd is not None and armed:
                controls = encode_controls(self._last_cmd[0], self._last_cmd[1], self.limits)
            else:
                controls, armed = [0.0] * N_CONTROLS, False
        for i, v in enumerate(controls):
            self._ch_min[i] = min(self._ch_min[i], v)
            self._ch_max[i] = max(self._ch_max[i], v)
        msg = self.vehicle_link.mav.hil_actuator_controls_encode(
            int(stamp_us) & 0xFFFFFFFFFFFFFFFF, controls, encode_mode(armed),
            HIL_FLAG_LOCKSTEP if self.lockstep else 0)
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
        query = stamp
        if self._latest_imu_wall is not None:
            query = stamp + int((wall - self._latest_imu_wall) * 1e6)
        self._control_step(stamp, query)

    # ------------------------------------------------------------------ housekeeping
    def _check_vehicle_silence(self, wall: float) -> None:
        seen = self._vehicle_seen_wall
        if seen is None or self._vehicle_silent:
            return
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

    def stop(self) -> None:
        self._stop = True

    def run(self, max_wall_s: float | None = None) -> int:
        if self.loop is None:
            self.build_controller()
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
            try:
                self.ground.service()
            except Exception as exc:   # never let telemetry kill the loop
                self.counters["ground_service_errors"] += 1
                self.rlog("service", f"ground service failed: {type(exc).__name__}: {exc}",
                          logging.ERROR)
        return 0

    def stats(self) -> dict:
        ms = self._compute_ms[:min(self._n_compute, COMPUTE_RING)] if self._n_compute \
            else np.zeros(1)
        used = [i for i in range(N_CONTROLS) if math.isfinite(self._ch_min[i])]
        return {
            "clock": self.config.clock,
            "control_steps": self.counters.get("control_steps", 0),
            "actuator_messages": self.counters.get("actuator_messages", 0),
            "actuator_messages_armed": self.counters.get("actuator_messages_armed", 0),
            "actuator_bounds_violations": self.counters.get("actuator_bounds_violations", 0),
            "actuator_channel_min": [self._ch_min[i] for i in used],
            "actuator_channel_max": [self._ch_max[i] for i in used],
            "step_compute_ms_median": round(float(np.median(ms)), 3),
            "step_compute_ms_p99": round(float(np.percentile(ms, 99)), 3),
            "armed": self.commander.armed, "mode": self.commander.mode.value,
            "guidance_actions": dict(self.actions), "controller_modes": dict(self.modes),
            "fallback_reasons": dict(self.fallback_reasons),
            "commander": dict(self.commander.counters),
            "counters": dict(self.counters),
            "estimator": self.estimator.stats(),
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
                f"N={c.horizon}; signing {'on' if c.signing_key else 'off'}")


def _fmt(addr: tuple[str, int]) -> str:
    return f"{addr[0]}:{addr[1]}"


# ---------------------------------------------------------------------- command line
# key (TOML key = argparse dest; '-' or '_' in TOML): type, default, help
RUN_OPTIONS: dict[str, tuple[str, Any, str]] = {
    "vehicle_bind": ("addr", "127.0.0.1:14561", "vehicle link: our UDP address"),
    "vehicle": ("addr", "127.0.0.1:14560", "vehicle link: the vehicle (only its data is used)"),
    "ground_bind": ("addr", "127.0.0.1:14580",
                    "ground link: our UDP address (clients: udpout://HOST:PORT)"),
    "ground_out": ("addrs", "", "comma-separated addresses always sent telemetry, e.g. "
                                "127.0.0.1:14550 (QGC) or 127.0.0.1:14540 (MAVSDK udpin)"),
    "sysid": ("int", 1, "MAVLink system id (component id is 1)"),
    "clock": ("str", "lockstep", "'lockstep' (step on each trigger IMU) or 'realtime'"),
    "rate": ("float", 20.0, "control rate, Hz (10..100; lockstep: = 1 / the vehicle's period)"),
    "controller": ("str", "proposed", "'proposed' | 'cfc' | 'nominal'"),
    "horizon": ("int", 20, "MPC horizon, steps"),
    "signing_key_file": ("str", None, "MAVLink 2 signing key for the ground link: 64 hex "
                                      "digits, or a passphrase (sha256)"),
    "signing_link_id": ("int", 0, "link id of our signed messages"),
    "signing_state_file": ("str", None, "signing timestamps, saved every 10 s and at exit "
                                        "(default: the key file + '.state.json')"),
    "offboard_timeout": ("float", 1.0, "offboard setpoint loss -> hold, s"),
    "offboard_land_after": ("float", 5.0, "hold after offboard loss, then land, s"),
    "state_loss_timeout": ("float", 0.5, "vehicle state loss -> failsafe, s"),
    "failsafe_trim_time": ("float", 2.0, "failsafe: hover trim this long, then cut, s"),
    "ground_loss_timeout": ("float", 10.0, "ground link silent this long (wall) -> "
                                           "ground_loss_action, s (COM_DL_LOSS_T)"),
    "ground_loss_action": ("int", 1, "ground link loss: 0 none, 1 hold then land, 3 land "
                                     "(NAV_DLL_ACT)"),
    "ground_loss_land_after": ("float", 10.0, "hold after ground link loss, then land, s"),
    "takeoff_alt": ("float", 2.5, "default takeoff climb above the current altitude, m"),
    "idle_disarm": ("float", 10.0, "armed but idle on the ground this long -> disarm, s"),
    "geofence_horizontal": ("float", 500.0, "geofence |north|, |east| around home, m"),
    "geofence_altitude": ("float", 120.0, "geofence ceiling above home, m"),
    "max_speed": ("float", 15.0, "setpoint speed limit, m/s"),
    "home_lat": ("float", 47.397742, "home latitude, deg"),
    "home_lon": ("float", 8.545594, "home longitude, deg"),
    "home_alt": ("float", 488.0, "home altitude AMSL, m"),
    "vehicle_timeout": ("float", 1.0, "wall time without vehicle data -> 'link silent', s"),
    "log_level": ("str", "info", "debug | info | warning | error"),
}
_UNSET = object()


def _convert(key: str, kind: str, value: Any, where: str) -> Any:
    ok = {"int": isinstance(value, int) and not isinstance(value, bool),
          "float": isinstance(value, int | float) and not isinstance(value, bool)
          }.get(kind, isinstance(value, str))
    if not ok:
        raise DaemonConfigError(f"{where}: '{key}' must be {kind}, got {value!r}")
    try:
        if kind == "addr":
            return parse_address(value)
        if kind == "addrs":
            return parse_addresses(value)
    except ValueError as exc:
        raise DaemonConfigError(f"{where}: '{key}': {exc}") from None
    return float(value) if kind == "float" else value


def resolve_options(args: argparse.Namespace) -> dict[str, Any]:
    """Defaults <- TOML file (--config) <- command line (flags actually given)."""
    opts = {k: (_convert(k, kind, d, "default") if d is not None else None)
            for k, (kind, d, _) in RUN_OPTIONS.items()}
    path = getattr(args, "config", None)
    if path:
        try:
            with open(path, "rb") as fh:
                raw = tomllib.load(fh)
        except OSError as exc:
            raise DaemonConfigError(f"cannot read config {path}: {exc}") from None
        except tomllib.TOMLDecodeError as exc:
            raise DaemonConfigError(f"{path}: invalid TOML: {exc}") from None
        for key, value in raw.items():
            k = key.replace("-", "_")
            if k not in RUN_OPTIONS:
                raise DaemonConfigError(f"{path}: unknown key {key!r}; valid: "
                                        f"{sorted(RUN_OPTIONS)}")
            opts[k] = _convert(key, RUN_OPTIONS[k][0], value, str(path))
    for k in RUN_OPTIONS:
        v = getattr(args, k, _UNSET)
        if v is not _UNSET:
            opts[k] = v
    return opts


def build_config(opts: dict[str, Any]) -> DaemonConfig:
    try:
        key = None
        if opts["signing_key_file"]:
            try:
                key = load_signing_key(opts["signing_key_file"])
            except OSError as exc:
                raise DaemonConfigError(f"cannot read signing key: {exc}") from None
        env = Envelope(max_horizontal_m=opts["geofence_horizontal"],
                       max_altitude_m=opts["geofence_altitude"], max_speed_m_s=opts["max_speed"])
        cc = CommanderConfig(envelope=env, offboard_timeout_s=opts["offboard_timeout"],
                             offboard_loss_land_s=opts["offboard_land_after"],
                             state_loss_timeout_s=opts["state_loss_timeout"],
                             failsafe_trim_s=opts["failsafe_trim_time"],
                             ground_link_timeout_s=opts["ground_loss_timeout"],
                             ground_loss_action=opts["ground_loss_action"],
                             ground_loss_land_s=opts["ground_loss_land_after"],
                             takeoff_alt_m=opts["takeoff_alt"],
                             idle_disarm_s=opts["idle_disarm"])
        return DaemonConfig(
            vehicle_bind=opts["vehicle_bind"], vehicle_addr=opts["vehicle"],
            ground_bind=opts["ground_bind"], ground_out=opts["ground_out"], sysid=opts["sysid"],
            clock=opts["clock"], rate_hz=opts["rate"], controller=opts["controller"],
            horizon=opts["horizon"], signing_key=key, signing_link_id=opts["signing_link_id"],
            signing_state_file=(opts["signing_state_file"] or (
                f"{opts['signing_key_file']}.state.json" if key is not None else None)),
            vehicle_timeout_s=opts["vehicle_timeout"], commander=cc,
            home=Home(opts["home_lat"], opts["home_lon"], opts["home_alt"]))
    except DaemonConfigError:
        raise
    except (TypeError, ValueError) as exc:
        raise DaemonConfigError(str(exc)) from None


def add_arguments(p: argparse.ArgumentParser) -> None:
    from dfav_fc.adapters.zenoh_bus import add_bus_arguments
    from dfav_fc.bus_link import LEARNER_MODES

    p.add_argument("--vehicle-id", default="dfav1",
                   help="Zenoh namespace dfav/<id>/... of this vehicle (default: dfav1)")
    p.add_argument("--no-bus", action="store_true",
                   help="no Zenoh bus (no telemetry, no model updates, no learner)")
    p.add_argument("--learner", choices=LEARNER_MODES, default="builtin",
                   help="builtin thread (default), external (dfav-fc learner), or off")
    def adopt_list(text: str) -> tuple[str, ...]:
        from dfav_fc.adapters.zenoh_bus import parse_adopt_from
        try:
            return parse_adopt_from(text)
        except ValueError as exc:   # SchemaError: a malformed vehicle id
            raise argparse.ArgumentTypeError(str(exc)) from None

    p.add_argument("--adopt-from", type=adopt_list, default=(), metavar="ID,ID|*",
                   help="also accept model updates other vehicles publish (comma-separated "
                        "vehicle ids, or '*' for all), through the same checks as our own; "
                        "default: none (foreign updates are refused and counted)")
    p.add_argument("--learned-models", choices=("shadow", "apply"), default="shadow",
                   help="shadow (default): learn and publish, fly on physics; apply: the "
                        "controller takes the learned models (watchdog-guarded)")
    p.add_argument("--registry", default=None, metavar="DIR",
                   help="persist accepted models here; a restart resumes the last good one")
    add_bus_arguments(p, role="hub")
    p.add_argument("--config", metavar="TOML", default=None,
                   help="config file; its keys mirror these flags (the command line wins)")
    for k, (kind, default, text) in RUN_OPTIONS.items():
        conv: Any = {"int": int, "float": float}.get(kind, str)
        if kind in ("addr", "addrs"):
            fn = parse_address if kind == "addr" else parse_addresses

            def conv(text: str, fn=fn) -> Any:
                try:
                    return fn(text)
                except ValueError as exc:
                    raise argparse.ArgumentTypeError(str(exc)) from None
        choices = {"clock": ["lockstep", "realtime"], "controller": list(CONTROLLER_KINDS)}.get(k)
        p.add_argument("--" + k.replace("_", "-"), dest=k, type=conv, default=argparse.SUPPRESS,
                       choices=choices, help=f"{text} (default: {default})")


def main(args: argparse.Namespace) -> int:
    try:
        opts = resolve_options(args)
        level = getattr(logging, str(opts["log_level"]).upper(), None)
        if not isinstance(level, int):
            raise DaemonConfigError(f"unknown log_level {opts['log_level']!r}")
        cfg = build_config(opts)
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
            if not getattr(args, "no_bus", False):
                _attach_bus(daemon, args)
        except Exception as exc:   # noqa: BLE001 - start-up failed: say why and exit
            print(f"dfav-fc run: start-up failed: {type(exc).__name__}: {exc}",
                  file=sys.stderr, flush=True)
            return 1
        print(f"dfav-fc run: ready in {time.monotonic() - t0:.1f} s; {daemon.summary()}",
              flush=True)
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
        daemon.close()
    return code


def _attach_bus(daemon: Daemon, args: argparse.Namespace) -> None:
    """Zenoh telemetry + model updates (+ the built-in learner); the daemon flies without."""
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
        daemon.bus_link = BusLink(bus, args.vehicle_id, daemon.loop.controller,
                                  daemon.config.commander.params, learner=args.learner,
                                  registry_dir=args.registry,
                                  apply_models=getattr(args, "learned_models", "") == "apply",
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

