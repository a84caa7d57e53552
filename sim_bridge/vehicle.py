"""The virtual vehicle: the true plant behind a MAVLink 2 endpoint over UDP.

Link protocol (what a controller, e.g. the dfav-fc daemon, has to speak)
=======================================================================

The vehicle binds one UDP socket (default 127.0.0.1:14560) and talks to one peer (default
127.0.0.1:14561; with ``learn_peer`` the source of the first valid MAVLink message becomes
the peer, and with ``peer=None`` nothing is sent until then). MAVLink 2, common dialect,
sysid 1, compid 200 (MAV_COMP_ID_IMU: the component that produces sensor data).

Vehicle -> controller, each on a fixed grid of SIMULATION time, sample k of a stream with rate
f at t = k / f quantised to the plant step (2 ms), starting at t = 0:

* HEARTBEAT (1 Hz): type MAV_TYPE_GENERIC (there is no ducted-fan type, and this is not a
  multirotor), autopilot MAV_AUTOPILOT_INVALID (a simulator, not a flight controller),
  base_mode MAV_MODE_FLAG_HIL_ENABLED | SAFETY_ARMED while the last accepted command was
  armed, system_status ACTIVE (armed) / STANDBY.
* LOCAL_POSITION_NED (50 Hz), ATTITUDE_QUATERNION (50 Hz): time_boot_ms = sim time in ms.
* HIGHRES_IMU (100 Hz): time_usec = sim time in us.

When several streams are due at the same instant they go out in the order HEARTBEAT,
LOCAL_POSITION_NED, ATTITUDE_QUATERNION, HIGHRES_IMU; the IMU is always last.

Controller -> vehicle: HIL_ACTUATOR_CONTROLS with the channel convention of
:mod:`dfav_fc.core.actuator_codec` (controls[0] fan 0..1, controls[1..4] vanes -1..1),
``mode`` bit MAV_MODE_FLAG_SAFETY_ARMED = armed, ``flags`` bit HIL_FLAG_LOCKSTEP in lockstep.
Disarmed: fan 0 and vanes 0, whatever the channels say. Armed but invalid (wrong length,
NaN/Inf, out of range, or refused by the plant): rejected and counted; the last good command
stays in force. Other messages are counted and ignored.

Lockstep clock (``clock='lockstep'``, control period T = 0.05 s by default)
-------------------------------------------------------------------------
1. At t = 0 the vehicle sends the samples due at t = 0; the HIGHRES_IMU with time_usec = 0 is
   the first *trigger*.
2. It waits for a HIL_ACTUATOR_CONTROLS with ``time_usec >= trigger.time_usec`` (the
   controller echoes the trigger's time_usec). Older ones are *stale*: counted, ignored.
   Further ones for an already answered trigger are *duplicates*: counted, ignored.
3. It holds that command for one period [t_k, t_k + T), stopping at every sample instant
   inside to send what is due; the last message of the period is the HIGHRES_IMU stamped
   t_k + T, the next trigger (T * rate_imu must be an integer). Go to 2.

So the command answering the trigger at t_k acts on [t_k, t_k + T). A controller configured
with the same T recognises a trigger as the HIGHRES_IMU with ``time_usec % (T in us) == 0``
(answering every IMU works too; the extra answers are counted as stale). An answer that is
rejected (NaN, out of range) still completes the step, with the last good command.
LOCAL_POSITION_NED / ATTITUDE_QUATERNION arrive at a trigger with the trigger's stamp only if
T * rate is an integer; at the default 50 Hz with T = 0.05 s the newest one is 0 or 10 ms old
(alternating). Use e.g. 20 or 100 Hz to have the state at every trigger instant.

Watchdog: the timer
starts when the trigger has been sent and the socket is always drained before it is checked,
so a slow vehicle never counts as a stall. No answer within ``watchdog_timeout_s`` (wall):
the vehicle logs once "lockstep stalled: waiting for actuators from <peer> for step t=...",
counts a stall, and re-sends HEARTBEAT and the trigger set (last LOCAL_POSITION_NED,
ATTITUDE_QUATERNION, then the trigger HIGHRES_IMU, same contents and stamps) every
``resend_interval_s``; the first answer resumes the loop (logged). Before the very first
answer this is "waiting for the controller", not a stall (re-sent every resend interval).
With ``exit_when_idle`` a stall after the first answer ends the run instead.

Realtime clock (``clock='realtime'``)
-------------------------------------
The plant follows the wall clock in steps of at most ``realtime_step_s`` (and to every sample
instant), applying the latest accepted command from the instant it arrives (the plant step
is split there); messages go out on the same sim-time grids.
Before the first command the initial actuator state (hover trim, or off on the ground) is held.
No command for ``watchdog_timeout_s`` after the first: logged once and counted as a stall, the
last command stays (or, with ``exit_when_idle``, the run ends).
A command flagged HIL_FLAG_LOCKSTEP (a controller running lockstep, which may pause for its
learner while this vehicle flies on) is flown, warned about once and counted
(``lockstep_controller_commands``).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import select
import socket
import threading
import time
from collections import Counter
from dataclasses import dataclass

os.environ["MAVLINK20"] = "1"

import numpy as np  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

from dfav_fc.adapters.mavlink_link import open_udp  # noqa: E402
from dfav_fc.core.actuator_codec import (  # noqa: E402
    HIL_FLAG_HOLD,
    HIL_FLAG_LOCKSTEP,
    decode_controls,
    is_armed,
)
from dfav_fc.core.model import NX  # noqa: E402
from dfav_fc.core.trim import TrimError, trim_hover  # noqa: E402
from sim_bridge.plant import ActuatorCommand, Plant, PlantConfig, PlantInputError  # noqa: E402
from sim_bridge.sensors import SensorConfig, SensorModel  # noqa: E402

log = logging.getLogger("sim_bridge.vehicle")

HEARTBEAT = "HEARTBEAT"
LOCAL_POSITION_NED = "LOCAL_POSITION_NED"
ATTITUDE_QUATERNION = "ATTITUDE_QUATERNION"
HIGHRES_IMU = "HIGHRES_IMU"
HIL_ACTUATOR_CONTROLS = "HIL_ACTUATOR_CONTROLS"
# Send order of streams due at the same instant: the IMU (the lockstep trigger) last.
STREAM_ORDER = (HEARTBEAT, LOCAL_POSITION_NED, ATTITUDE_QUATERNION, HIGHRES_IMU)

MAV_COMP_ID_SIMULATOR = mavlink2.MAV_COMP_ID_IMU   # 200
CLOCKS = ("lockstep", "realtime")
STARTS = ("hover", "ground")

EXIT_OK = 0
EXIT_PLANT_FAILED = 3

_OFF = ActuatorCommand(0.0, (0.0, 0.0, 0.0, 0.0))


def _address(name: str, value: object, allow_none: bool) -> tuple[str, int] | None:
    if value is None and allow_none:
        return None
    try:
        host, port = value  # type: ignore[misc]
        port = int(port)
    except (TypeError, ValueError):
        raise ValueError(f"VehicleConfig.{name} must be (host, port), got {value!r}") from None
    if not isinstance(host, str) or not host or not 0 <= port <= 65535:
        raise ValueError(f"VehicleConfig.{name} must be (host, port 0..65535), got {value!r}")
    return (host, port)


@dataclass(frozen=True)
class VehicleConfig:
    """Link, clock and start of the virtual vehicle (rates in Hz of simulation time)."""

    bind: tuple[str, int] = ("127.0.0.1", 14560)
    peer: tuple[str, int] | None = ("127.0.0.1", 14561)
    learn_peer: bool = True          # source of the first valid MAVLink message becomes peer
    sysid: int = 1
    compid: int = MAV_COMP_ID_SIMULATOR
    rate_heartbeat_hz: float = 1.0
    rate_highres_imu_hz: float = 100.0
    rate_local_position_ned_hz: float = 50.0
    rate_attitude_quaternion_hz: float = 50.0
    clock: str = "lockstep"
    control_period_s: float = 0.05   # lockstep period
    watchdog_timeout_s: float = 2.0  # wall time
    resend_interval_s: float = 0.5   # wall time between re-sent triggers while waiting
    hold_interval_s: float = 0.02    # wall time between held steps (controller asks to hold)
    realtime_step_s: float = 0.01    # largest plant step of the realtime clock
    start: str = "hover"             # 'hover': trim at hover_z_ned_m; 'ground': fan off at z=0
    hover_z_ned_m: float = -50.0
    max_sim_time_s: float | None = None
    exit_when_idle: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(self, "bind", _address("bind", self.bind, False))
        object.__setattr__(self, "peer", _address("peer", self.peer, True))
        if self.peer is None and not self.learn_peer:
            raise ValueError("peer=None needs learn_peer=True (nothing to send to otherwise)")
        if self.clock not in CLOCKS:
            raise ValueError(f"clock must be one of {CLOCKS}, got {self.clock!r}")
        if self.start not in STARTS:
            raise ValueError(f"start must be one of {STARTS}, got {self.start!r}")
        if not (isinstance(self.sysid, int) and 1 <= self.sysid <= 255):
            raise ValueError(f"sysid must be 1..255, got {self.sysid!r}")
        if not (isinstance(self.compid, int) and 1 <= self.compid <= 255):
            raise ValueError(f"compid must be 1..255, got {self.compid!r}")
        for name in ("rate_heartbeat_hz", "rate_local_position_ned_hz",
                     "rate_attitude_quaternion_hz", "rate_highres_imu_hz"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0 <= v <= 1000):
                raise ValueError(f"{name} must be in [0, 1000] Hz (0: off), got {v}")
        if self.rate_highres_imu_hz <= 0:
            raise ValueError("rate_highres_imu_hz must be > 0 (the IMU is the lockstep trigger)")
        for name in ("control_period_s", "watchdog_timeout_s", "resend_interval_s",
                     "realtime_step_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be finite and > 0, got {v}")
        if not math.isfinite(self.hover_z_ned_m) or self.hover_z_ned_m > 0:
            raise ValueError(f"hover_z_ned_m must be <= 0 (NED, up is negative), "
                             f"got {self.hover_z_ned_m}")
        if self.max_sim_time_s is not None and not (
                math.isfinite(self.max_sim_time_s) and self.max_sim_time_s > 0):
            raise ValueError(f"max_sim_time_s must be > 0 or None, got {self.max_sim_time_s}")

    def rate_hz(self, stream: str) -> float:
        return {HEARTBEAT: self.rate_heartbeat_hz, LOCAL_POSITION_NED:
                self.rate_local_position_ned_hz, ATTITUDE_QUATERNION:
                self.rate_attitude_quaternion_hz, HIGHRES_IMU: self.rate_highres_imu_hz}[stream]


def _fmt_addr(addr: tuple[str, int] | None) -> str:
    return "<unknown>" if addr is None else f"{addr[0]}:{addr[1]}"


def _bad_data_category(reason: str) -> str:
    low = reason.lower()
    for key, cat in (("crc", "bad CRC"), ("prefix", "bad prefix"), ("length", "bad length"),
                     ("signature", "bad signature"), ("incompat", "bad incompat_flags")):
        if key in low:
            return cat
    return "bad data"


class _Stream:
    """Sample k of a stream at plant tick round(k / (rate dt)): exact average rate."""

    def __init__(self, name: str, rate_hz: float, dt_s: float) -> None:
        self.name = name
        self.ticks_per_sample = 1.0 / (rate_hz * dt_s) if rate_hz > 0 else math.inf
        self.k = 0

    @property
    def next_tick(self) -> float:
        return math.inf if math.isinf(self.ticks_per_sample) else round(
            self.k * self.ticks_per_sample)


class VirtualVehicle:
    """The plant, its sensors and a MAVLink 2 UDP endpoint (see the module docstring)."""

    def __init__(self, config: VehicleConfig | None = None,
                 plant_config: PlantConfig | None = None,
                 sensor_config: SensorConfig | None = None) -> None:
        self.config = cfg = config or VehicleConfig()
        plant_config = plant_config or PlantConfig()
        if cfg.start == "ground" and plant_config.ground_z_ned_m is None:
            plant_config = dataclasses.replace(plant_config, ground_z_ned_m=0.0)
        self.plant = Plant(plant_config)
        self.sensors = SensorModel(sensor_config)
        dt = plant_config.dt_s
        self._dt_us = round(dt * 1e6)
        if abs(self._dt_us - dt * 1e6) > 1e-6:
            raise ValueError(f"plant step {dt} s must be a whole number of microseconds")
        self._period_ticks = round(cfg.control_period_s / dt)
        if self._period_ticks < 1 or abs(self._period_ticks * dt - cfg.control_period_s) > 1e-9:
            raise ValueError(f"control period {cfg.control_period_s} s must be a multiple of "
                             f"the plant step {dt} s")
        self._rt_step_ticks = max(1, round(cfg.realtime_step_s / dt))
        if cfg.clock == "lockstep":
            n_imu = cfg.control_period_s * cfg.rate_highres_imu_hz
            if abs(n_imu - round(n_imu)) > 1e-6 or round(n_imu) < 1:
                raise ValueError(
                    f"lockstep needs a HIGHRES_IMU sample at every period end: period "
                    f"{cfg.control_period_s} s x {cfg.rate_highres_imu_hz} Hz must be an integer")
            for name in (LOCAL_POSITION_NED, ATTITUDE_QUATERNION):
                n = cfg.control_period_s * cfg.rate_hz(name)
                if n > 0 and abs(n - round(n)) > 1e-6:
                    log.info("%s at %g Hz does not hit every period end (T=%g s): the newest "
                             "one at a trigger can be up to %.1f ms old", name,
                             cfg.rate_hz(name), cfg.control_period_s, 1e3 / cfg.rate_hz(name))
        self._x0, self._omega0, self._delta0 = self._initial_state()
        self._cmd0 = ActuatorCommand(self._omega0, tuple(float(d) for d in self._delta0))
        self._mav = mavlink2.MAVLink(None, srcSystem=cfg.sysid, srcComponent=cfg.compid)
        self._parser = mavlink2.MAVLink(None, srcSystem=cfg.sysid, srcComponent=cfg.compid)
        self._parser.robust_parsing = True
        self._sock: socket.socket | None = None
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self.peer: tuple[str, int] | None = cfg.peer
        self._peer_learned = False
        self.exit_reason = ""
        # (t_us, true state) at the start of every lockstep step, when asked for
        # (``record_truth``): what a flight's tracking error is measured against.
        self.truth: list[tuple[int, np.ndarray]] | None = None
        self._reset_run_state()

    # ----------------------------------------------------------------- set-up
    def _initial_state(self) -> tuple[np.ndarray, float, np.ndarray]:
        cfg, pc = self.config, self.plant.config
        if cfg.start == "ground":
            x0 = np.zeros(NX)
            x0[2] = pc.ground_z_ned_m if pc.ground_z_ned_m is not None else 0.0
            return x0, 0.0, np.zeros(4)
        try:   # the TRUE plant's trim, so the start is an equilibrium of what is simulated
            tr = trim_hover(pc.params, pc.limits)
        except TrimError as exc:
            raise ValueError(f"cannot start in hover: {exc}") from exc
        x0 = tr.x.copy()
        x0[2] = cfg.hover_z_ned_m
        return x0, float(tr.omega_r_rad_s), np.asarray(tr.delta_rad, dtype=float)

    def _reset_run_state(self) -> None:
        self.plant.reset(self._x0, self._omega0, self._delta0)
        self.sensors.reset()
        self._tick = 0
        self._cmd = self._cmd0
        self._armed = self.config.start == "hover"
        self._streams = {name: _Stream(name, self.config.rate_hz(name), self.plant.config.dt_s)
                         for name in STREAM_ORDER}
        self._last_sent: dict[str, object] = {}
        self._sent: Counter[str] = Counter()
        self._received: Counter[str] = Counter()
        self._rejected: Counter[str] = Counter()
        self._parse_reasons: Counter[str] = Counter()
        self._n = Counter()   # scalar counters
        self._trigger_us: int | None = None
        self._hold = False
        self._last_imu_us = 0
        self._answered = True
        self._ever_answered = False
        self._stalled = False
        self._stall_since = 0.0
        self._last_reject_reason = ""
        self._wall_start = time.monotonic()
        self._last_actuator_wall: float | None = None
        self._max_lag_s = 0.0
        self._rt_wall0: float | None = None     # realtime: wall time of tick 0
        self._rt_next_tick = 0                  # realtime: the plant step being waited for
        self._rt_failed = False

    @property
    def dt_s(self) -> float:
        return self.plant.config.dt_s

    @property
    def sim_time_s(self) -> float:
        return self._tick * self._dt_us * 1e-6

    @property
    def sim_time_us(self) -> int:
        return self._tick * self._dt_us

    @property
    def initial_command(self) -> ActuatorCommand:
        """The actuator state the vehicle starts with (hover trim, or off on the ground)."""
        return self._cmd0

    def open(self) -> tuple[str, int]:
        """Bind the UDP socket (port 0 picks a free one); returns the bound address."""
        if self._sock is None:
            self._sock = open_udp(self.config.bind)
        return self.address

    @property
    def address(self) -> tuple[str, int]:
        if self._sock is None:
            raise RuntimeError("vehicle socket not open")
        host, port = self._sock.getsockname()[:2]
        return (host, port)

    def save_truth(self, path: str) -> None:
        """The recorded true states as .npz (t_us, x)."""
        rows = self.truth or []
        np.savez_compressed(path, t_us=np.array([t for t, _ in rows], dtype=np.int64),
                            x=np.array([x for _, x in rows]).reshape(len(rows), -1))

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def __enter__(self) -> VirtualVehicle:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def stop(self) -> None:
        """Ask the run loop to end (thread- and signal-safe)."""
        self._stop.set()

    def summary(self) -> str:
        cfg, pc = self.config, self.plant.config
        bind = _fmt_addr(self.address) if self._sock is not None else _fmt_addr(cfg.bind)
        peer = _fmt_addr(self.peer) + (" (learn)" if cfg.learn_peer else "")
        start = (f"hover z={cfg.hover_z_ned_m:g} m omega_r={self._omega0:.1f} rad/s"
                 if cfg.start == "hover" else "ground")
        clock = (f"lockstep T={cfg.control_period_s:g} s" if cfg.clock == "lockstep"
                 else "realtime")
        fault = f" fault {pc.fault.wing} wing at {pc.fault.time_s:g} s" if pc.fault else ""
        return (f"clock {clock}; bind {bind} peer {peer}; sysid {cfg.sysid} compid {cfg.compid}; "
                f"rates imu {cfg.rate_highres_imu_hz:g} pos {cfg.rate_local_position_ned_hz:g} "
                f"att {cfg.rate_attitude_quaternion_hz:g} hb {cfg.rate_heartbeat_hz:g} Hz; "
                f"start {start}; plant dt {pc.dt_s:g} s seed {pc.seed}{fault}")

    # ------------------------------------------------------------------ stats
    def stats(self) -> dict:
        """Counters of the current/last run (a snapshot; safe to call from another thread)."""
        with self._lock:
            n = dict(self._n)
            return {
                "clock": self.config.clock,
                "sim_time_s": round(self.sim_time_s, 6),
                "wall_time_s": round(time.monotonic() - self._wall_start, 3),
                "peer": _fmt_addr(self.peer),
                "sent": dict(self._sent),
                "received": dict(self._received),
                "actuators_accepted": n.get("accepted", 0),
                "actuators_rejected": sum(self._rejected.values()),
                "rejected_by_reason": dict(self._rejected),
                "last_reject_reason": self._last_reject_reason,
                "disarmed_commands": n.get("disarmed", 0),
                "stale": n.get("stale", 0),
                "duplicate": n.get("duplicate", 0),
                "no_lockstep_flag": n.get("no_lockstep_flag", 0),
                # realtime: answers flagged lockstep (a controller on another clock)
                "lockstep_controller_commands": n.get("lockstep_controller", 0),
                "parse_errors": sum(self._parse_reasons.values()),
                "parse_errors_by_reason": dict(self._parse_reasons),
                "send_errors": n.get("send_errors", 0),
                "socket_errors": n.get("socket_errors", 0),
                "not_sent_no_peer": n.get("not_sent_no_peer", 0),
                "lockstep_steps": n.get("steps", 0),
                "stalls": n.get("stalls", 0),
                "stalled": self._stalled,
                "trigger_resends": n.get("resends", 0),
                "held_steps": n.get("held_steps", 0),
                "plant_errors": n.get("plant_errors", 0),
                "realtime_overruns": n.get("overruns", 0),
                "realtime_max_lag_s": round(self._max_lag_s, 4),
                "armed": self._armed,
                "exit_reason": self.exit_reason,
            }

    def _count(self, key: str, k: int = 1) -> None:
        with self._lock:
            self._n[key] += k

    # ---------------------------------------------------------------- sending
    def _send(self, msg: mavlink2.MAVLink_message) -> None:
        buf = msg.pack(self._mav)
        self._mav.seq = (self._mav.seq + 1) % 256
        name = msg.get_type()
        if self.peer is None:
            self._count("not_sent_no_peer")
            return
        try:
            self._sock.sendto(buf, self.peer)  # type: ignore[union-attr]
        except OSError as exc:   # ICMP refused from an earlier datagram, full buffer, ...
            self._count("send_errors")
            log.debug("send %s to %s failed: %s", name, _fmt_addr(self.peer), exc)
            return
        with self._lock:
            self._sent[name] += 1

    def _heartbeat(self) -> mavlink2.MAVLink_message:
        base = mavlink2.MAV_MODE_FLAG_HIL_ENABLED | (
            mavlink2.MAV_MODE_FLAG_SAFETY_ARMED if self._armed else 0)
        status = mavlink2.MAV_STATE_ACTIVE if self._armed else mavlink2.MAV_STATE_STANDBY
        return self._mav.heartbeat_encode(mavlink2.MAV_TYPE_GENERIC,
                                          mavlink2.MAV_AUTOPILOT_INVALID, base, 0, status)

    def _sample(self, name: str) -> mavlink2.MAVLink_message:
        t_us, x = self.sim_time_us, self.plant.x
        if name == HEARTBEAT:
            return self._heartbeat()
        if name == LOCAL_POSITION_NED:
            return self._mav.local_position_ned_encode(
                **self.sensors.local_position_ned(t_us, x).as_mavlink())
        if name == ATTITUDE_QUATERNION:
            return self._mav.attitude_quaternion_encode(
                **self.sensors.attitude_quaternion(t_us, x).as_mavlink())
        sample = self.sensors.highres_imu(t_us, x, self.plant.specific_force_frd_m_s2())
        return self._mav.highres_imu_encode(**sample.as_mavlink())

    def _send_due(self) -> None:
        """Send every stream sample due at the current tick, in STREAM_ORDER."""
        for name in STREAM_ORDER:
            st = self._streams[name]
            if st.next_tick <= self._tick:
                while st.next_tick <= self._tick:   # never more than one in practice
                    st.k += 1
                msg = self._sample(name)
                self._last_sent[name] = msg
                self._send(msg)
                if name == HIGHRES_IMU:
                    self._last_imu_us = self.sim_time_us

    def _next_event_tick(self, limit: int) -> int:
        nxt = min(st.next_tick for st in self._streams.values())
        return int(min(nxt, limit))

    def _resend_trigger(self) -> None:
        """HEARTBEAT, then the last LOCAL_POSITION_NED, ATTITUDE_QUATERNION and the trigger."""
        self._send(self._heartbeat())
        for name in (LOCAL_POSITION_NED, ATTITUDE_QUATERNION, HIGHRES_IMU):
            msg = self._last_sent.get(name)
            if msg is not None:
                self._send(msg)
        self._count("resends")

    # -------------------------------------------------------------- receiving
    def _poll(self, timeout_s: float) -> None:
        """Wait up to timeout_s for data, then drain the socket."""
        sock = self._sock
        if sock is None:
            return
        try:
            readable, _, _ = select.select([sock], [], [], max(0.0, timeout_s))
        except (OSError, ValueError):
            return
        if not readable:
            return
        for _ in range(1024):
            try:
                data, addr = sock.recvfrom(65535)
            except BlockingIOError:
                return
            except OSError as exc:   # e.g. ECONNREFUSED reported for an earlier send
                self._count("socket_errors")
                log.debug("recv error: %s", exc)
                continue
            self.handle_datagram(data, (addr[0], addr[1]))

    def handle_datagram(self, data: bytes, addr: tuple[str, int]) -> None:
        """Parse one datagram (a fresh parse per datagram: garbage cannot eat the next one)."""
        p = self._parser
        p.buf, p.buf_index = bytearray(), 0
        p.expected_length = mavlink2.HEADER_LEN_V1 + 2
        p.have_prefix_error = False
        msgs: list = []
        try:
            msgs = p.parse_buffer(data) or []
        except Exception as exc:   # robust parsing should not raise; never crash on input
            self._parse_error(f"exception: {type(exc).__name__}")
        if p.buf_len() > 0:
            self._parse_error("truncated frame")
        p.buf, p.buf_index = bytearray(), 0
        for m in msgs:
            name = m.get_type()
            if name == "BAD_DATA":
                self._parse_error(_bad_data_category(str(getattr(m, "reason", ""))))
                continue
            if name.startswith("UNKNOWN_"):
                self._parse_error("unknown message id")
                continue
            self._on_message(m, addr)

    def _parse_error(self, reason: str) -> None:
        with self._lock:
            self._parse_reasons[reason] += 1

    def _on_message(self, m: mavlink2.MAVLink_message, addr: tuple[str, int]) -> None:
        name = m.get_type()
        with self._lock:
            self._received[name] += 1
        if self.config.learn_peer and not self._peer_learned:
            self._peer_learned = True
            if addr != self.peer:
                log.info("peer learned from first MAVLink message: %s (was %s)",
                         _fmt_addr(addr), _fmt_addr(self.peer))
                self.peer = addr
        if name == HIL_ACTUATOR_CONTROLS:
            self._on_actuators(m)

    def _reject(self, category: str, reason: str) -> None:
        with self._lock:
            self._rejected[category] += 1
            total = sum(self._rejected.values())
            self._last_reject_reason = reason
        if total <= 5 or total % 100 == 0:
            log.warning("actuator command rejected (%d so far), keeping the last good one: %s",
                        total, reason)

    def _on_actuators(self, m: mavlink2.MAVLink_message) -> None:
        lockstep = self.config.clock == "lockstep"
        if lockstep:
            trig = self._trigger_us
            if trig is None or m.time_usec < trig:
                self._count("stale")
                return
            if self._answered:
                self._count("duplicate")
                return
            if not int(m.flags) & HIL_FLAG_LOCKSTEP:
                self._count("no_lockstep_flag")
            self._hold = bool(int(m.flags) & HIL_FLAG_HOLD)
        else:
            if int(m.flags) & HIL_FLAG_LOCKSTEP:
                self._lockstep_controller()
            self._catch_up()
        # Any answer (even a rejected one) means the controller is alive and took the step.
        self._answered = True
        self._ever_answered = True
        self._last_actuator_wall = time.monotonic()
        if not is_armed(m.mode):
            self._cmd, self._armed = _OFF, False
            self._count("disarmed")
            self._count("accepted")
            return
        try:
            omega, delta = decode_controls(m.controls, self.plant.config.limits)
            cmd = ActuatorCommand(omega, delta)
            self.plant.validate(cmd)
        except PlantInputError as exc:
            self._count("plant_errors")
            self._reject("plant", str(exc))
            return
        except ValueError as exc:
            text = str(exc)
            cat = ("non_finite" if "not finite" in text else
                   "out_of_range" if "outside" in text else "malformed")
            self._reject(cat, text)
            return
        self._cmd, self._armed = cmd, True
        self._count("accepted")

    def _lockstep_controller(self) -> None:
        """A lockstep controller (HIL_FLAG_LOCKSTEP) flying this realtime vehicle: said once.
        Such a controller may pause (a lockstep daemon waits for its learner's fit, ~0.2 s)
        and this vehicle flies on meanwhile with the last command: measured, hovers of the
        nominal vehicle tilted 20-178 deg (docs/controller.md, "The step in realtime")."""
        with self._lock:
            first = self._n["lockstep_controller"] == 0
            self._n["lockstep_controller"] += 1
        if first:
            log.warning("the controller runs in lockstep (HIL_FLAG_LOCKSTEP) but this vehicle "
                        "runs on the wall clock: it will not wait for commands; run both on "
                        "one clock (dfav-fc run --clock realtime, or dfav-sim run --clock "
                        "lockstep)")

    def _catch_up(self) -> None:
        """Realtime: integrate to the command's arrival with the command before it, so a
        command acts from when it arrives, as on a vehicle, not from the start of the
        plant step it arrives in (up to ``realtime_step_s`` earlier, which hid up to 10 ms
        of the controller's latency)."""
        if self._rt_wall0 is None or self._rt_failed:
            return
        tick = min(int((time.monotonic() - self._rt_wall0) / self.dt_s), self._rt_next_tick)
        if tick > self._tick and not self._advance_to(tick):
            self._rt_failed = True

    # ---------------------------------------------------------------- running
    def _advance_to(self, tick: int) -> bool:
        """Integrate with the current command up to ``tick``; False if the plant failed."""
        n = tick - self._tick
        if n <= 0:
            return True
        try:
            self.plant.step(self._cmd, n * self.dt_s)
        except PlantInputError as exc:   # validated on receipt, so a bug: never crash
            self._count("plant_errors")
            self._reject("plant", str(exc))
            self._cmd = _OFF
            self.plant.step(_OFF, n * self.dt_s)
        except FloatingPointError as exc:
            self._count("plant_errors")
            log.error("plant failed, stopping the vehicle: %s", exc)
            self.exit_reason = f"plant failed: {exc}"
            return False
        self._tick = tick
        return True

    def _max_tick(self) -> float:
        m = self.config.max_sim_time_s
        return math.inf if m is None else math.ceil(m / self.dt_s - 1e-9)

    def run(self) -> int:
        """Run until stop(), max_sim_time_s, idle exit or a plant failure; returns exit code."""
        self.open()
        self._stop.clear()
        with self._lock:
            self._reset_run_state()
        self.exit_reason = ""
        lockstep = self.config.clock == "lockstep"
        ok = self._run_lockstep() if lockstep else self._run_realtime()
        if not self.exit_reason:
            self.exit_reason = "stopped"
        return EXIT_OK if ok else EXIT_PLANT_FAILED

    def _wait_for_answer(self) -> bool:
        """Lockstep step 2 with the watchdog. False: stop requested or idle exit."""
        cfg = self.config
        t_trigger = self.sim_time_s
        sent_wall = time.monotonic()
        first = not self._ever_answered
        next_resend = sent_wall + (cfg.resend_interval_s if first else cfg.watchdog_timeout_s)
        waiting_logged = False
        while not self._answered:
            if self._stop.is_set():
                return False
            self._poll(min(0.1, next_resend - time.monotonic()))
            if self._answered:
                break
            now = time.monotonic()
            if now < next_resend:
                continue
            if first and not self._ever_answered:
                if not waiting_logged:
                    waiting_logged = True
                    log.info("lockstep waiting for the first actuator message from %s for "
                             "step t=%.3f s; re-sending sensors every %.2f s",
                             _fmt_addr(self.peer), t_trigger, cfg.resend_interval_s)
            else:
                if cfg.exit_when_idle:
                    self.exit_reason = (f"idle: no actuators for {now - sent_wall:.2f} s "
                                        f"at t={t_trigger:.3f} s")
                    log.info("lockstep: controller idle, exiting (%s)", self.exit_reason)
                    return False
                if not self._stalled:
                    with self._lock:
                        self._stalled = True
                        self._n["stalls"] += 1
                    self._stall_since = sent_wall
                    log.warning("lockstep stalled: waiting for actuators from %s for step "
                                "t=%.3f s (no answer for %.2f s; the controller side stalled); "
                                "re-sending sensors every %.2f s", _fmt_addr(self.peer),
                                t_trigger, now - sent_wall, cfg.resend_interval_s)
            self._resend_trigger()
            next_resend = now + cfg.resend_interval_s
        if self._stalled:
            with self._lock:
                self._stalled = False
            log.warning("lockstep resumed: actuators from %s for step t=%.3f s after %.2f s",
                        _fmt_addr(self.peer), t_trigger, time.monotonic() - self._stall_since)
        return True

    def _held_step(self) -> None:
        """Answer with HIL_FLAG_HOLD: no time passes; the same trigger set goes out again
        after ``hold_interval_s`` (wall), so the controller's next step sees the same time."""
        self._hold = False
        self._poll(self.config.hold_interval_s)
        for name in (LOCAL_POSITION_NED, ATTITUDE_QUATERNION, HIGHRES_IMU):
            msg = self._last_sent.get(name)
            if msg is not None:
                self._send(msg)
        self._count("held_steps")

    def fly_period(self, cmd: ActuatorCommand | None = None) -> bool:
        """One lockstep control period: the plant with the current command (or ``cmd``,
        checked as on receipt) to the period's end, every stream sample sent as it falls
        due. False if the plant failed. What ``dfav-fc bench sim`` times."""
        if cmd is not None:
            self.plant.validate(cmd)
            self._cmd = cmd
        end = self._tick + self._period_ticks
        while self._tick < end:
            if not self._advance_to(self._next_event_tick(end)):
                return False
            self._send_due()
        return True

    def _run_lockstep(self) -> bool:
        max_tick = self._max_tick()
        self._send_due()            # samples at t = 0, the IMU last: the first trigger
        while True:
            self._trigger_us, self._answered = self._last_imu_us, False
            if self._tick >= max_tick:
                self.exit_reason = f"max sim time {self.config.max_sim_time_s:g} s reached"
                return True
            if not self._wait_for_answer():
                return True
            if self._hold:       # the controller holds vehicle time (on the ground)
                self._held_step()
                continue
            if self.truth is not None:
                self.truth.append((self.sim_time_us, self.plant.x.copy()))
            if not self.fly_period():
                return False
            self._count("steps")

    def _run_realtime(self) -> bool:
        cfg = self.config
        max_tick = self._max_tick()
        wall0 = self._rt_wall0 = time.monotonic()
        behind = False
        self._send_due()
        while not self._stop.is_set():
            if self._tick >= max_tick:
                self.exit_reason = f"max sim time {cfg.max_sim_time_s:g} s reached"
                return True
            nxt = self._rt_next_tick = self._next_event_tick(self._tick + self._rt_step_ticks)
            deadline = wall0 + nxt * self.dt_s
            while True:
                rem = deadline - time.monotonic()
                self._poll(min(max(rem, 0.0), 0.1))
                if rem <= 0 or self._stop.is_set():
                    break
            if self._rt_failed:
                return False
            lag = time.monotonic() - deadline
            self._max_lag_s = max(self._max_lag_s, lag)
            if lag > 0.25 and not behind:
                self._count("overruns")
                log.warning("realtime: the vehicle is %.2f s behind the wall clock", lag)
            behind = lag > 0.25
            if not self._advance_to(nxt):
                return False
            self._send_due()
            last = self._last_actuator_wall
            if last is not None:
                idle = time.monotonic() - last
                if idle > cfg.watchdog_timeout_s:
                    if cfg.exit_when_idle:
                        self.exit_reason = f"idle: no actuators for {idle:.2f} s"
                        log.info("realtime: controller idle, exiting (%s)", self.exit_reason)
                        return True
                    if not self._stalled:
                        with self._lock:
                            self._stalled = True
                            self._n["stalls"] += 1
                        log.warning("realtime: no actuators from %s for %.2f s; holding the "
                                    "last command", _fmt_addr(self.peer), idle)
                elif self._stalled:
                    with self._lock:
                        self._stalled = False
                    log.warning("realtime: actuators from %s resumed", _fmt_addr(self.peer))
        return True
