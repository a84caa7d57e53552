"""The autopilot side of the ground link: what QGC, MAVSDK, MAVProxy and pymavlink talk to.

Why a thin adapter: every decision (may we arm, which mode, is this setpoint safe) is made by
the pure commander (:mod:`dfav_fc.core.modes`) and :mod:`dfav_fc.core.safety`; this module
only translates MAVLink into those calls and the results back (COMMAND_ACK, STATUSTEXT,
PARAM_VALUE, ...), and publishes telemetry. ``docs/interfaces.md`` is the reference.

* Identity: sysid configurable, compid 1 (MAV_COMP_ID_AUTOPILOT1), MAV_AUTOPILOT_PX4 with
  PX4's custom modes (``main_mode << 16 | sub_mode << 24``): ground stations decode these mode
  numbers only for a PX4 autopilot, so QGC, MAVProxy and MAVSDK name the modes (HOLD is PX4's
  AUTO_LOITER, shown "Hold"/"LOITER"). What they then ask of a PX4 vehicle (AUTOPILOT_VERSION,
  PROTOCOL_VERSION, the parameter list) is answered; see docs/interfaces.md.
* Health: SYS_STATUS bits with hysteresis (:mod:`dfav_fc.core.health`), so ground stations do
  not announce a flip on every sample.
* Peers: whoever sends us a valid (and, with a key, validly signed) message is answered and
  gets telemetry until silent for ``peer_timeout_s``; ``ground_out`` addresses always get it.
* Commands: COMMAND_LONG and COMMAND_INT always get a COMMAND_ACK; every refusal also gets a
  STATUSTEXT with the reason (identical texts at most once per ``statustext_repeat_s``).
  A retransmission (same command and params, ``confirmation`` > 0) gets the same ACK again
  without executing twice.
"""

from __future__ import annotations

# The ascii codec: names are decoded and encoded with it in flight (``_name``, PARAM_VALUE).
# Imported at start, so its first use never imports it on a flying daemon's threads (the
# demo's test caught that once CasADi's HPIPM, which had imported it at start, no longer
# ran every step: stack.imported_in_flight).
import encodings.ascii  # noqa: F401
import logging
import math
import struct
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from dfav_fc.adapters.mavlink_extra import MAVLINK_MSG_ID_PROTOCOL_VERSION, protocol_version
from dfav_fc.adapters.mavlink_link import MavlinkLink, RateLimitedLog, mavlink2
from dfav_fc.core.health import Debounced, FenceHealth, HealthConfig
from dfav_fc.core.modes import (
    ACCEPTED,
    DENIED,
    TEMPORARILY_REJECTED,
    UNSUPPORTED,
    Commander,
    Decision,
    Mode,
)
from dfav_fc.core.reference import make_trajectory
from dfav_fc.core.safety import OffboardSetpoint

log = logging.getLogger("dfav_fc.ground")

# ------------------------------------------------------------------ PX4 custom modes
PX4_MAIN_MANUAL, PX4_MAIN_ALTCTL, PX4_MAIN_POSCTL, PX4_MAIN_AUTO = 1, 2, 3, 4
PX4_MAIN_ACRO, PX4_MAIN_OFFBOARD, PX4_MAIN_STABILIZED, PX4_MAIN_RATTITUDE = 5, 6, 7, 8
PX4_AUTO_READY, PX4_AUTO_TAKEOFF, PX4_AUTO_LOITER, PX4_AUTO_MISSION = 1, 2, 3, 4
PX4_AUTO_RTL, PX4_AUTO_LAND, PX4_AUTO_PRECLAND = 5, 6, 9

MODE_TO_PX4: dict[Mode, tuple[int, int]] = {
    Mode.HOLD: (PX4_MAIN_AUTO, PX4_AUTO_LOITER),
    Mode.OFFBOARD: (PX4_MAIN_OFFBOARD, 0),
    Mode.TAKEOFF: (PX4_MAIN_AUTO, PX4_AUTO_TAKEOFF),
    Mode.LAND: (PX4_MAIN_AUTO, PX4_AUTO_LAND),
    Mode.TRAJECTORY: (PX4_MAIN_AUTO, PX4_AUTO_MISSION),
    Mode.FAILSAFE: (PX4_MAIN_AUTO, PX4_AUTO_LAND),   # reported as a descent, status CRITICAL
}


def px4_custom_mode(main: int, sub: int = 0) -> int:
    return (main << 16) | (sub << 24)


def px4_mode_request(main: int, sub: int) -> Mode | str:
    """A requested PX4 (main, sub) mode -> our Mode, or the reason it cannot be flown."""
    if main in (PX4_MAIN_POSCTL, PX4_MAIN_ALTCTL):
        return Mode.HOLD           # position/altitude hold without sticks = HOLD
    if main == PX4_MAIN_OFFBOARD:
        return Mode.OFFBOARD
    if main == PX4_MAIN_AUTO:
        if sub in (PX4_AUTO_LOITER, PX4_AUTO_READY, 0):
            return Mode.HOLD
        if sub == PX4_AUTO_TAKEOFF:
            return Mode.TAKEOFF
        if sub in (PX4_AUTO_LAND, PX4_AUTO_PRECLAND):
            return Mode.LAND
        if sub == PX4_AUTO_MISSION:
            return Mode.TRAJECTORY
        if sub == PX4_AUTO_RTL:
            return "RTL is not implemented (use LAND, or a reposition to home)"
        return f"AUTO sub-mode {sub} is not supported"
    if main in (PX4_MAIN_MANUAL, PX4_MAIN_ACRO, PX4_MAIN_STABILIZED, PX4_MAIN_RATTITUDE):
        return "manual modes need stick input, which this vehicle has not"
    return f"main mode {main} is not supported"


MAV_RESULT = {ACCEPTED: mavlink2.MAV_RESULT_ACCEPTED,
              TEMPORARILY_REJECTED: mavlink2.MAV_RESULT_TEMPORARILY_REJECTED,
              DENIED: mavlink2.MAV_RESULT_DENIED, UNSUPPORTED: mavlink2.MAV_RESULT_UNSUPPORTED,
              "failed": mavlink2.MAV_RESULT_FAILED}
SEVERITY = {"emergency": mavlink2.MAV_SEVERITY_EMERGENCY, "alert": mavlink2.MAV_SEVERITY_ALERT,
            "critical": mavlink2.MAV_SEVERITY_CRITICAL, "error": mavlink2.MAV_SEVERITY_ERROR,
            "warning": mavlink2.MAV_SEVERITY_WARNING, "notice": mavlink2.MAV_SEVERITY_NOTICE,
            "info": mavlink2.MAV_SEVERITY_INFO}
LANDED_STATE = {"on_ground": mavlink2.MAV_LANDED_STATE_ON_GROUND,
                "in_air": mavlink2.MAV_LANDED_STATE_IN_AIR,
                "takeoff": mavlink2.MAV_LANDED_STATE_TAKEOFF,
                "landing": mavlink2.MAV_LANDED_STATE_LANDING}

# The named-trajectory command (user range 31000-31999; see docs/interfaces.md).
MAV_CMD_DFAV_FLY_TRAJECTORY = 31000
TRAJECTORY_IDS = {1: "takeoff_bank_turn", 2: "helix", 3: "straight_level"}
TRAJECTORY_FORMS = {0: "printed", 1: "feasible"}
DEFAULT_TRAJECTORY_DURATION_S = 20.0
FORCE_DISARM_MAGIC = 21196

CAPABILITIES = (mavlink2.MAV_PROTOCOL_CAPABILITY_MAVLINK2
                | mavlink2.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | mavlink2.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | mavlink2.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
                | mavlink2.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | mavlink2.MAV_PROTOCOL_CAPABILITY_MISSION_INT)
FLIGHT_SW_VERSION = (0 << 24) | (1 << 16) | (0 << 8) | 255   # 0.1.0 release

# SET_POSITION_TARGET_LOCAL_NED type_mask bits (POSITION_TARGET_TYPEMASK).
TM_POS, TM_VEL, TM_ACC = 0x007, 0x038, 0x1C0
TM_FORCE, TM_YAW, TM_YAW_RATE = 0x200, 0x400, 0x800

SENSORS = (mavlink2.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink2.MAV_SYS_STATUS_SENSOR_3D_ACCEL
           | mavlink2.MAV_SYS_STATUS_SENSOR_3D_MAG
           | mavlink2.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
           | mavlink2.MAV_SYS_STATUS_SENSOR_VISION_POSITION)
CONTROLLERS = (mavlink2.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
               | mavlink2.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
               | mavlink2.MAV_SYS_STATUS_SENSOR_YAW_POSITION
               | mavlink2.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
               | mavlink2.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
               | mavlink2.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS)

EARTH_RADIUS_M = 6_378_137.0

DEFAULT_STREAMS_HZ: dict[str, float] = {
    "HEARTBEAT": 1.0, "SYS_STATUS": 1.0, "EXTENDED_SYS_STATE": 1.0, "ATTITUDE": 10.0,
    "LOCAL_POSITION_NED": 10.0, "GLOBAL_POSITION_INT": 10.0, "HOME_POSITION": 0.5,
}
STREAM_IDS = {mavlink2.MAVLINK_MSG_ID_HEARTBEAT: "HEARTBEAT",
              mavlink2.MAVLINK_MSG_ID_SYS_STATUS: "SYS_STATUS",
              mavlink2.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: "EXTENDED_SYS_STATE",
              mavlink2.MAVLINK_MSG_ID_ATTITUDE: "ATTITUDE",
              mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED: "LOCAL_POSITION_NED",
              mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: "GLOBAL_POSITION_INT",
              mavlink2.MAVLINK_MSG_ID_HOME_POSITION: "HOME_POSITION"}
ONE_SHOT_IDS = {mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION: "AUTOPILOT_VERSION",
                MAVLINK_MSG_ID_PROTOCOL_VERSION: "PROTOCOL_VERSION"}
HEALTH_SAMPLE_S = 0.05   # how often (wall) the health bits are sampled


# ------------------------------------------------------------------ geodesy (flat earth)
@dataclass(frozen=True)
class Home:
    lat_deg: float = 47.397742
    lon_deg: float = 8.545594
    alt_amsl_m: float = 488.0
    ground_z_ned_m: float = 0.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.lat_deg) and -85 <= self.lat_deg <= 85
                and math.isfinite(self.lon_deg) and -180 <= self.lon_deg <= 180
                and math.isfinite(self.alt_amsl_m)):
            raise ValueError(f"bad home position {self}")

    def to_global(self, pos_ned_m: np.ndarray) -> tuple[float, float, float]:
        """NED (m) -> (lat deg, lon deg, alt AMSL m); flat earth, fine within the geofence."""
        n, e, d = (float(v) for v in pos_ned_m)
        lat = self.lat_deg + math.degrees(n / EARTH_RADIUS_M)
        lon = self.lon_deg + math.degrees(e / (EARTH_RADIUS_M * math.cos(
            math.radians(self.lat_deg))))
        return lat, lon, self.alt_amsl_m - (d - self.ground_z_ned_m)

    def to_ned(self, lat_deg: float, lon_deg: float, alt_amsl_m: float) -> np.ndarray:
        n = math.radians(lat_deg - self.lat_deg) * EARTH_RADIUS_M
        e = math.radians(lon_deg - self.lon_deg) * EARTH_RADIUS_M * math.cos(
            math.radians(self.lat_deg))
        return np.array([n, e, self.ground_z_ned_m - (alt_amsl_m - self.alt_amsl_m)])


# ------------------------------------------------------------------ parameters
@dataclass(frozen=True)
class ParamDef:
    name: str                 # <= 16 characters (MAVLink param_id)
    default: float
    min: float
    max: float
    unit: str
    doc: str
    read_only: bool = False


class ParamTable:
    """A small fixed table of REAL32 parameters; writes are range-checked and applied by a
    callback (which may refuse with a reason)."""

    def __init__(self, defs: list[ParamDef],
                 apply: Callable[[str, float], str] | None = None) -> None:
        for d in defs:
            if len(d.name) > 16 or not (d.min <= d.default <= d.max):
                raise ValueError(f"bad parameter definition {d}")
        self.defs = {d.name: d for d in defs}
        self.names = [d.name for d in defs]
        self.values = {d.name: float(d.default) for d in defs}
        self.apply = apply

    def __len__(self) -> int:
        return len(self.names)

    def set(self, name: str, value: float) -> str:
        """'' if accepted, else the reason (the value is then unchanged)."""
        d = self.defs.get(name)
        if d is None:
            return f"unknown parameter {name}"
        if d.read_only:
            return f"{name} is read-only at runtime"
        if not math.isfinite(value):
            return f"{name}: value not finite"
        v32 = struct.unpack("<f", struct.pack("<f", value))[0]
        tol = 1e-6 * max(1.0, abs(d.max), abs(d.min))
        if not (d.min - tol <= v32 <= d.max + tol):
            return f"{name}={value:g} out of range [{d.min:g}, {d.max:g}] {d.unit}"
        if self.apply is not None:
            why = self.apply(name, float(v32))
            if why:
                return why
        self.values[name] = float(v32)
        return ""


# ------------------------------------------------------------------ telemetry view
@dataclass(frozen=True)
class Telemetry:
    """What the daemon knows now, for the telemetry streams."""

    time_boot_ms: int
    x: np.ndarray | None            # last valid 12-state estimate, None before the first
    state_valid: bool
    imu_ok: bool
    position_ok: bool
    vehicle_link_ok: bool
    load_permille: int
    errors_comm: int


@dataclass(frozen=True)
class GroundConfig:
    sysid: int = 1
    compid: int = mavlink2.MAV_COMP_ID_AUTOPILOT1
    mav_type: int = mavlink2.MAV_TYPE_GENERIC
    autopilot: int = mavlink2.MAV_AUTOPILOT_PX4
    health: HealthConfig = field(default_factory=HealthConfig)
    ground_out: tuple[tuple[str, int], ...] = ()
    home: Home = field(default_factory=Home)
    peer_timeout_s: float = 5.0
    max_peers: int = 8
    statustext_repeat_s: float = 2.0
    streams_hz: dict[str, float] = field(default_factory=lambda: dict(DEFAULT_STREAMS_HZ))
    max_stream_hz: float = 100.0


@dataclass
class _Peer:
    sysid: int
    compid: int
    last_seen_s: float


def _name(raw: object) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", errors="replace")
    return str(raw).split("\x00", 1)[0]


class GroundServer:
    """Handle ground messages and publish telemetry (see the module docstring)."""

    def __init__(self, config: GroundConfig, link: MavlinkLink, commander: Commander,
                 params: ParamTable, telemetry: Callable[[], Telemetry],
                 control_now_s: Callable[[], float], wall_now_s: Callable[[], float]) -> None:
        self.config = config
        self.link = link
        self.commander = commander
        self.params = params
        self.telemetry = telemetry
        self.control_now_s = control_now_s
        self.wall_now_s = wall_now_s
        self.peers: dict[tuple[str, int], _Peer] = {}
        self.counters: Counter[str] = Counter()
        self.results: Counter[str] = Counter()
        self.log = RateLimitedLog(log)
        self._intervals_s = {k: (1.0 / v if v > 0 else math.inf)
                             for k, v in config.streams_hz.items()}
        self._next_due: dict[str, float] = dict.fromkeys(self._intervals_s, 0.0)
        self._last_text: dict[tuple[int, str], float] = {}
        self._statustext_id = 0
        self._last_cmd: dict[tuple[str, int], tuple[tuple, int, float]] = {}
        hc = config.health
        self._imu_health = Debounced(hc.sensor_hold_s, False)
        self._position_health = Debounced(hc.sensor_hold_s, False)
        self._link_health = Debounced(hc.sensor_hold_s, False)
        self._fence_health = FenceHealth(commander.config.envelope, hc)
        self._next_health_s = 0.0
        self._link_seen_s: float | None = None   # wall time of the last message from a peer
        self._link_alive = False

    def _check_link(self, now: float) -> None:
        """Ground-link loss (COM_DL_LOSS_T, wall time): no message from any peer for the
        commander's ``ground_link_timeout_s`` after one was connected. Edges only."""
        if self._link_seen_s is None:
            return
        alive = now - self._link_seen_s <= self.commander.config.ground_link_timeout_s
        if alive != self._link_alive:
            self._link_alive = alive
            if not alive:
                self.counters["ground_link_losses"] += 1
            self.commander.ground_link(self.control_now_s(), alive)
            self.publish_events()

    # ------------------------------------------------------------------ peers
    def recipients(self) -> list[tuple[str, int]]:
        out = list(self.config.ground_out)
        out.extend(a for a in self.peers if a not in out)
        return out

    def _touch_peer(self, msg: mavlink2.MAVLink_message, addr: tuple[str, int],
                    now: float) -> None:
        p = self.peers.get(addr)
        if p is not None:
            p.last_seen_s = now
            self._link_seen_s = now
            return
        if len(self.peers) >= self.config.max_peers:
            # Full: an established (live) peer is never evicted by an unauthenticated
            # newcomer (8 spoofed source ports would otherwise cut the real ground station
            # off). With signing, the newcomer proved the key: the oldest peer makes room.
            if self.link.signature is None:
                self.counters["peers_refused"] += 1
                self.log("peers_full", f"ground peer {addr[0]}:{addr[1]} refused: "
                                       f"{self.config.max_peers} live peers already")
                return
            oldest = min(self.peers, key=lambda a: self.peers[a].last_seen_s)
            del self.peers[oldest]
            self.counters["peers_evicted"] += 1
        self._link_seen_s = now
        self.peers[addr] = _Peer(msg.get_srcSystem(), msg.get_srcComponent(), now)
        self.counters["peers_connected"] += 1
        log.info("ground peer %s:%d connected (sysid %d compid %d)", addr[0], addr[1],
                 msg.get_srcSystem(), msg.get_srcComponent())
        self._send(self._heartbeat(), [addr])

    def _expire_peers(self, now: float) -> None:
        for addr in [a for a, p in self.peers.items()
                     if now - p.last_seen_s > self.config.peer_timeout_s]:
            del self.peers[addr]
            self.counters["peers_lost"] += 1
            log.info("ground peer %s:%d silent for %.1f s: no longer sent telemetry",
                     addr[0], addr[1], self.config.peer_timeout_s)

    # ------------------------------------------------------------------ sending
    def _send(self, msg: mavlink2.MAVLink_message, addrs: list[tuple[str, int]] | None = None
              ) -> None:
        self.link.send(msg, self.recipients() if addrs is None else addrs)

    def statustext(self, severity: str, text: str,
                   addrs: list[tuple[str, int]] | None = None) -> None:
        """STATUSTEXT (split into 50-byte chunks); the same text at most once per interval."""
        sev = SEVERITY.get(severity, mavlink2.MAV_SEVERITY_INFO)
        now = self.wall_now_s()
        key = (sev, text)
        last = self._last_text.get(key)
        if last is not None and now - last < self.config.statustext_repeat_s:
            self.counters["statustext_suppressed"] += 1
            return
        self._last_text[key] = now
        if len(self._last_text) > 256:
            self._last_text = {k: v for k, v in self._last_text.items()
                               if now - v < self.config.statustext_repeat_s}
        raw = text.encode("utf-8", errors="replace")[:50 * 8]
        chunks = [raw[i:i + 50] for i in range(0, len(raw), 50)] or [b""]
        ident = 0
        if len(chunks) > 1:
            self._statustext_id = self._statustext_id % 65535 + 1
            ident = self._statustext_id
        for seq, chunk in enumerate(chunks):
            self._send(self.link.mav.statustext_encode(sev, chunk, ident, seq), addrs)
        self.counters["statustext_sent"] += 1
        level = logging.WARNING if sev <= mavlink2.MAV_SEVERITY_WARNING else logging.INFO
        log.log(level, "STATUSTEXT %s: %s", severity, text)

    def publish_events(self) -> None:
        for ev in self.commander.drain_events():
            self.statustext(ev.severity, ev.text)

    # ------------------------------------------------------------------ telemetry
    def _heartbeat(self) -> mavlink2.MAVLink_message:
        c = self.commander
        main, sub = MODE_TO_PX4[c.mode]
        base = (mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
                | mavlink2.MAV_MODE_FLAG_STABILIZE_ENABLED | mavlink2.MAV_MODE_FLAG_GUIDED_ENABLED)
        if main == PX4_MAIN_AUTO:
            base |= mavlink2.MAV_MODE_FLAG_AUTO_ENABLED
        if c.armed:
            base |= mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
        if c.mode == Mode.FAILSAFE:
            status = mavlink2.MAV_STATE_EMERGENCY
        elif c.armed and not c.state_valid:
            status = mavlink2.MAV_STATE_CRITICAL
        elif c.armed:
            status = mavlink2.MAV_STATE_ACTIVE
        else:
            status = mavlink2.MAV_STATE_STANDBY
        return self.link.mav.heartbeat_encode(self.config.mav_type, self.config.autopilot,
                                              base, px4_custom_mode(main, sub), status)

    def update_health(self, tel: Telemetry) -> None:
        """Sample the raw health checks into the debounced bits (wall time for data flow,
        control time for the fence: the vehicle moves in control time)."""
        wall = self.wall_now_s()
        self._link_health.update(wall, tel.vehicle_link_ok)
        self._imu_health.update(wall, tel.imu_ok)
        self._position_health.update(wall, tel.position_ok)
        self._fence_health.envelope = self.commander.config.envelope
        pos = None if tel.x is None else tuple(float(v) for v in tel.x[0:3])
        self._fence_health.update(tel.time_boot_ms * 1e-3, pos)

    def health_changes(self) -> dict[str, int]:
        return {"vehicle_link": self._link_health.changes, "imu": self._imu_health.changes,
                "position": self._position_health.changes,
                "geofence": self._fence_health.changes}

    def _build(self, name: str, tel: Telemetry) -> mavlink2.MAVLink_message | None:
        mav, x = self.link.mav, tel.x
        if name == "HEARTBEAT":
            return self._heartbeat()
        if name == "SYS_STATUS":
            self.update_health(tel)
            health = CONTROLLERS | mavlink2.MAV_SYS_STATUS_SENSOR_3D_MAG \
                | mavlink2.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
            if self._imu_health.value:
                health |= (mavlink2.MAV_SYS_STATUS_SENSOR_3D_GYRO
                           | mavlink2.MAV_SYS_STATUS_SENSOR_3D_ACCEL)
            if self._position_health.value:
                health |= mavlink2.MAV_SYS_STATUS_SENSOR_VISION_POSITION
            if not self._link_health.value:
                health &= ~(SENSORS | CONTROLLERS)
            fence = mavlink2.MAV_SYS_STATUS_GEOFENCE
            if self._fence_health.healthy:
                health |= fence
            enabled = SENSORS | fence | (CONTROLLERS if self.commander.armed else 0)
            return mav.sys_status_encode(SENSORS | CONTROLLERS | fence, enabled, health,
                                         min(max(tel.load_permille, 0), 1000), 65535, -1, -1, 0,
                                         min(tel.errors_comm, 65535), 0, 0, 0, 0)
        if name == "EXTENDED_SYS_STATE":
            return mav.extended_sys_state_encode(
                mavlink2.MAV_VTOL_STATE_UNDEFINED, LANDED_STATE[self.commander.landed_state])
        if name == "HOME_POSITION":
            h = self.config.home
            return mav.home_position_encode(int(round(h.lat_deg * 1e7)),
                                            int(round(h.lon_deg * 1e7)),
                                            int(round(h.alt_amsl_m * 1000)), 0.0, 0.0,
                                            float(h.ground_z_ned_m), [1.0, 0.0, 0.0, 0.0],
                                            0.0, 0.0, 0.0, int(tel.time_boot_ms) * 1000)
        if name == "PROTOCOL_VERSION":
            # MAVLink 2 (200), also understands 1 (100); QGC falls back to MAVLink 1 without it
            return protocol_version()
        if name == "AUTOPILOT_VERSION":
            return mav.autopilot_version_encode(CAPABILITIES, FLIGHT_SW_VERSION, 0, 0, 0,
                                                [0] * 8, [0] * 8, [0] * 8, 0, 0,
                                                self.config.sysid)
        if x is None:
            return None
        t_ms = int(tel.time_boot_ms) & 0xFFFFFFFF
        if name == "ATTITUDE":
            return mav.attitude_encode(t_ms, *(float(v) for v in x[6:9]),
                                       *(float(v) for v in x[9:12]))
        if name == "LOCAL_POSITION_NED":
            return mav.local_position_ned_encode(t_ms, *(float(v) for v in x[0:6]))
        if name == "GLOBAL_POSITION_INT":
            lat, lon, alt = self.config.home.to_global(x[0:3])
            rel = -(float(x[2]) - self.config.home.ground_z_ned_m)

            def cm_s(v: float) -> int:
                return int(max(-32767, min(32767, round(v * 100))))

            hdg = int(round(math.degrees(float(x[8])) * 100)) % 36000
            return mav.global_position_int_encode(
                t_ms, int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000)),
                int(round(rel * 1000)), cm_s(x[3]), cm_s(x[4]), cm_s(x[5]), hdg)
        return None

    def service(self) -> None:
        """Send due telemetry, publish commander events, expire silent peers."""
        now = self.wall_now_s()
        self._expire_peers(now)
        self._check_link(now)
        self.publish_events()
        self.send_due(now)

    def send_due(self, now: float | None = None) -> None:
        """Only the due streams and heartbeats: what the daemon sends while a lockstep
        step waits for its learner. No peer expiry or link-loss check there: the ground's
        own datagrams are not read meanwhile, so their silence would be the daemon's."""
        now = self.wall_now_s() if now is None else now
        tel: Telemetry | None = None
        if now >= self._next_health_s:
            self._next_health_s = now + HEALTH_SAMPLE_S
            tel = self.telemetry()
            self.update_health(tel)
        for name, interval in self._intervals_s.items():
            if not math.isfinite(interval) or now < self._next_due[name]:
                continue
            self._next_due[name] = max(self._next_due[name] + interval, now)
            if not self.recipients():
                continue
            tel = tel or self.telemetry()
            msg = self._build(name, tel)
            if msg is not None:
                self._send(msg)

    def next_due_s(self) -> float:
        due = [t for name, t in self._next_due.items() if math.isfinite(self._intervals_s[name])]
        return min(due) if due else math.inf

    # ------------------------------------------------------------------ receiving
    def _for_us(self, target_system: int, target_component: int | None = None) -> bool:
        ok = target_system in (0, self.config.sysid) and (
            target_component is None or target_component in (0, self.config.compid))
        if not ok:
            self.counters["not_for_us"] += 1
        return ok

    def on_message(self, msg: mavlink2.MAVLink_message, addr: tuple[str, int]) -> None:
        """One accepted message from a ground peer; never raises."""
        now = self.wall_now_s()
        self._touch_peer(msg, addr, now)
        self._check_link(now)
        name = msg.get_type()
        handler = self._handlers.get(name)
        if handler is None:
            self.counters["ignored"] += 1
            return
        try:
            handler(self, msg, addr)
        except Exception as exc:   # a handler bug must never take the daemon down
            self.counters["handler_errors"] += 1
            self.log(f"handler_{name}", f"error handling {name} from {addr}: "
                                        f"{type(exc).__name__}: {exc}", logging.ERROR)
        self.publish_events()

    # ---------------------------------------------------------------- commands
    def _ack(self, msg: mavlink2.MAVLink_message, addr: tuple[str, int], command: int,
             decision: Decision) -> None:
        result = MAV_RESULT[decision.result]
        self.results[decision.result] += 1
        self._send(self.link.mav.command_ack_encode(command, result, 0, 0, msg.get_srcSystem(),
                                                    msg.get_srcComponent()), [addr])
        if not decision.accepted:
            sev = "info" if decision.result == UNSUPPORTED else "warning"
            self.statustext(sev, decision.reason or f"command {command} refused")

    def _on_command_long(self, msg: mavlink2.MAVLink_message, addr: tuple[str, int]) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        p = [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7]
        self._command(msg, addr, int(msg.command), p, None, int(msg.confirmation))

    def _on_command_int(self, msg: mavlink2.MAVLink_message, addr: tuple[str, int]) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        p = [msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z]
        self._command(msg, addr, int(msg.command), p, int(msg.frame), 0)

    def _command(self, msg: mavlink2.MAVLink_message, addr: tuple[str, int], command: int,
                 p: list[float], frame: int | None, confirmation: int) -> None:
        self.counters["commands"] += 1
        key = (command, frame, tuple(float(v) if math.isfinite(v) else str(v) for v in p))
        now = self.wall_now_s()
        last = self._last_cmd.get(addr)
        if confirmation > 0 and last is not None and last[0] == key and now - last[2] < 3.0:
            self.counters["command_retransmissions"] += 1
            result = last[1]
            self.results["retransmission"] += 1
            self._send(self.link.mav.command_ack_encode(command, result, 0, 0,
                                                        msg.get_srcSystem(),
                                                        msg.get_srcComponent()), [addr])
            return
        decision, after = self._execute(command, p, frame, addr)
        self._ack(msg, addr, command, decision)
        self._last_cmd[addr] = (key, MAV_RESULT[decision.result], now)
        if len(self._last_cmd) > 64:
            self._last_cmd.pop(next(iter(self._last_cmd)))
        if after is not None:
            after()

    def _execute(self, command: int, p: list[float], frame: int | None,
                 addr: tuple[str, int]) -> tuple[Decision, Callable[[], None] | None]:
        c, now = self.commander, self.control_now_s()
        if command == mavlink2.MAV_CMD_COMPONENT_ARM_DISARM:
            if p[0] == 1.0:
                return c.arm(now), None
            if p[0] == 0.0:
                return c.disarm(now, force=p[1] == FORCE_DISARM_MAGIC), None
            return Decision(DENIED, f"ARM_DISARM: param1 must be 0 or 1, got {p[0]}"), None
        if command == mavlink2.MAV_CMD_DO_SET_MODE:
            return self._set_mode(p[0], p[1], p[2]), None
        if command == mavlink2.MAV_CMD_NAV_TAKEOFF:
            return self._takeoff(p[6], frame), None
        if command == mavlink2.MAV_CMD_NAV_LAND:
            return c.land(now), None
        if command == mavlink2.MAV_CMD_DO_REPOSITION:
            return self._reposition(p, frame), None
        if command == MAV_CMD_DFAV_FLY_TRAJECTORY:
            return self._fly_trajectory(p), None
        if command == mavlink2.MAV_CMD_REQUEST_MESSAGE:
            return self._request_message(p[0], addr)
        if command == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL:
            return self._set_interval(p[0], p[1]), None
        if command == mavlink2.MAV_CMD_GET_MESSAGE_INTERVAL:
            return self._get_interval(p[0], addr)
        if command == mavlink2.MAV_CMD_GET_HOME_POSITION:   # deprecated, MAVProxy sends it
            return self._request_message(float(mavlink2.MAVLINK_MSG_ID_HOME_POSITION), addr)
        if command == mavlink2.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            return self._request_message(float(mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION), addr)
        if command == mavlink2.MAV_CMD_REQUEST_PROTOCOL_VERSION:
            return self._request_message(float(MAVLINK_MSG_ID_PROTOCOL_VERSION), addr)
        return Decision(UNSUPPORTED, f"command {command} is not supported"), None

    def _set_mode(self, base: float, main: float, sub: float) -> Decision:
        if not all(math.isfinite(v) for v in (base, main)):
            return Decision(DENIED, "DO_SET_MODE: mode not finite")
        if not int(base) & mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return Decision(DENIED, "DO_SET_MODE: only custom (PX4) modes are supported")
        sub_i = int(sub) if math.isfinite(sub) else 0
        want = px4_mode_request(int(main), sub_i)
        if not isinstance(want, Mode):
            return Decision(DENIED, f"mode refused: {want}")
        return self.commander.set_mode(self.control_now_s(), want)

    def _on_set_mode(self, msg: mavlink2.MAVLink_message, addr: tuple[str, int]) -> None:
        if not self._for_us(msg.target_system):
            return
        cm = int(msg.custom_mode)
        d = self._set_mode(float(msg.base_mode), float((cm >> 16) & 0xFF),
                           float((cm >> 24) & 0xFF))
        self._ack(msg, addr, mavlink2.MAVLINK_MSG_ID_SET_MODE, d)

    def _alt_above_home(self, z: float, frame: int | None) -> float | None | str:
        """Altitude of a command's z by its frame; None = not given (NaN)."""
        if not math.isfinite(z):
            return None
        h = self.config.home
        if frame is None or frame in (mavlink2.MAV_FRAME_GLOBAL, mavlink2.MAV_FRAME_GLOBAL_INT):
            return z - h.alt_amsl_m
        if frame in (mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                     mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
            return z
        if frame == mavlink2.MAV_FRAME_LOCAL_NED:
            return -(z - h.ground_z_ned_m)
        return f"frame {frame} is not supported"

    def _takeoff(self, z: float, frame: int | None) -> Decision:
        alt = self._alt_above_home(z, frame)
        if isinstance(alt, str):
            return Decision(DENIED, f"takeoff refused: {alt}")
        amsl = frame is None or frame in (mavlink2.MAV_FRAME_GLOBAL, mavlink2.MAV_FRAME_GLOBAL_INT)
        floor_m = self.commander.config.takeoff_alt_m
        if amsl and alt is not None and alt < 0:
            # An AMSL target below home (the ground) was meant relative: MAVProxy's `takeoff 3`
            # sends 3 m in this AMSL field. Like PX4 (which raises any target below home +
            # MIS_TAKEOFF_ALT), climb MIS_TAKEOFF_ALT; targets above home are flown as asked.
            self.statustext("warning", f"takeoff altitude {z:g} m AMSL is below home "
                                       f"({self.config.home.alt_amsl_m:g} m): using "
                                       f"MIS_TAKEOFF_ALT {floor_m:g} m")
            alt = floor_m
        # None: the commander climbs MIS_TAKEOFF_ALT above the current altitude
        return self.commander.takeoff(self.control_now_s(), alt)

    def _reposition(self, p: list[float], frame: int | None) -> Decision:
        h, st = self.config.home, self.commander.state
        if st is None:
            return Decision(TEMPORARILY_REJECTED, "reposition refused: no vehicle state")
        cur = st.pos_ned_m
        lat_c, lon_c, _ = h.to_global(cur)
        if frame is None:
            lat, lon = p[4], p[5]
        else:
            if frame not in (mavlink2.MAV_FRAME_GLOBAL, mavlink2.MAV_FRAME_GLOBAL_INT,
                             mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                             mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
                return Decision(DENIED, f"reposition refused: frame {frame} is not supported")
            lat, lon = p[4] * 1e-7, p[5] * 1e-7
        if frame is not None and p[4] == 0 and p[5] == 0:
            lat = lon = math.nan   # COMMAND_INT: 0/0 = "current position"
        lat = lat if math.isfinite(lat) else lat_c
        lon = lon if math.isfinite(lon) else lon_c
        alt = self._alt_above_home(p[6], frame)
        if isinstance(alt, str):
            return Decision(DENIED, f"reposition refused: {alt}")
        if alt is None:
            alt = -(float(cur[2]) - h.ground_z_ned_m)
        target = h.to_ned(lat, lon, h.alt_amsl_m + alt)
        yaw = math.radians(p[3]) if math.isfinite(p[3]) else None
        return self.commander.goto(self.control_now_s(), tuple(float(v) for v in target), yaw)

    def _fly_trajectory(self, p: list[float]) -> Decision:
        if not all(math.isfinite(v) for v in p[:2]):
            return Decision(DENIED, "DFAV_FLY_TRAJECTORY: trajectory id/form not finite")
        name = TRAJECTORY_IDS.get(int(p[0]))
        form = TRAJECTORY_FORMS.get(int(p[1]))
        if name is None or float(int(p[0])) != p[0]:
            return Decision(DENIED, f"DFAV_FLY_TRAJECTORY: unknown trajectory id {p[0]:g} "
                                    f"(1 takeoff_bank_turn, 2 helix, 3 straight_level)")
        if form is None or float(int(p[1])) != p[1]:
            return Decision(DENIED, f"DFAV_FLY_TRAJECTORY: unknown form {p[1]:g} "
                                    f"(0 printed, 1 feasible)")
        duration = p[2] if math.isfinite(p[2]) and p[2] > 0 else DEFAULT_TRAJECTORY_DURATION_S
        alt = p[3] if math.isfinite(p[3]) and p[3] > 0 else None   # take-off from the ground
        then = p[4] if math.isfinite(p[4]) else 0.0                 # NaN: the default (hold)
        if then not in (0.0, 1.0):
            return Decision(DENIED, f"DFAV_FLY_TRAJECTORY: param5 (at the end) must be 0 hold "
                                    f"or 1 land, got {then:g}")
        traj = make_trajectory(name, form, duration)
        return self.commander.fly_trajectory(self.control_now_s(), traj, duration, alt,
                                             then_land=then == 1.0)

    def _request_message(self, msg_id: float, addr: tuple[str, int]
                         ) -> tuple[Decision, Callable[[], None] | None]:
        if not math.isfinite(msg_id) or msg_id != int(msg_id):
            return Decision(DENIED, "REQUEST_MESSAGE: bad message id"), None
        mid = int(msg_id)
        name = STREAM_IDS.get(mid) or ONE_SHOT_IDS.get(mid)
        if name is None:
            return Decision(UNSUPPORTED, f"message {mid} is not available"), None
        msg = self._build(name, self.telemetry())
        if msg is None:
            return Decision(TEMPORARILY_REJECTED, f"{name}: no vehicle state yet"), None
        return Decision(ACCEPTED), lambda: self._send(msg, [addr])

    def _set_interval(self, msg_id: float, interval_us: float) -> Decision:
        if not (math.isfinite(msg_id) and math.isfinite(interval_us)):
            return Decision(DENIED, "SET_MESSAGE_INTERVAL: params not finite")
        name = STREAM_IDS.get(int(msg_id))
        if name is None:
            return Decision(UNSUPPORTED, f"message {int(msg_id)} cannot be streamed")
        if interval_us == -1:
            interval = math.inf
        elif interval_us == 0:
            hz = DEFAULT_STREAMS_HZ.get(name, 0.0)
            interval = 1.0 / hz if hz > 0 else math.inf
        elif interval_us > 0:
            interval = interval_us * 1e-6
            if interval < 1.0 / self.config.max_stream_hz or interval > 60.0:
                return Decision(DENIED, f"SET_MESSAGE_INTERVAL: {name} interval "
                                        f"{interval_us:g} us outside "
                                        f"[{1e6 / self.config.max_stream_hz:g}, 6e7] us")
        else:
            return Decision(DENIED, f"SET_MESSAGE_INTERVAL: bad interval {interval_us:g}")
        if name == "HEARTBEAT" and not math.isfinite(interval):
            return Decision(DENIED, "SET_MESSAGE_INTERVAL: the heartbeat cannot be disabled")
        self._intervals_s[name] = interval
        self._next_due[name] = self.wall_now_s()
        return Decision(ACCEPTED)

    def _get_interval(self, msg_id: float, addr: tuple[str, int]
                      ) -> tuple[Decision, Callable[[], None] | None]:
        if not math.isfinite(msg_id):
            return Decision(DENIED, "GET_MESSAGE_INTERVAL: bad id"), None
        name = STREAM_IDS.get(int(msg_id))
        if name is None:
            iv = 0
        else:
            s = self._intervals_s[name]
            iv = -1 if not math.isfinite(s) else int(round(s * 1e6))
        m = self.link.mav.message_interval_encode(int(msg_id) & 0xFFFF, iv)
        return Decision(ACCEPTED), lambda: self._send(m, [addr])

    # ---------------------------------------------------------------- setpoints
    def _on_position_target(self, msg: mavlink2.MAVLink_message, addr: tuple[str, int]) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        sp = self._decode_setpoint(msg)
        if isinstance(sp, str):
            self.counters["setpoints_refused"] += 1
            self.statustext("warning", f"setpoint refused: {sp}")
            return
        d = self.commander.offboard_setpoint(self.control_now_s(), sp)
        if not d.accepted:
            self.counters["setpoints_refused"] += 1
            self.statustext("warning", d.reason)
        else:
            self.counters["setpoints_accepted"] += 1

    def _decode_setpoint(self, msg: mavlink2.MAVLink_message) -> OffboardSetpoint | str:
        mask = int(msg.type_mask)
        frame = int(msg.coordinate_frame)
        if mask & TM_FORCE:
            return "force setpoints are not supported"
        parts = {}
        for name, bits in (("pos", TM_POS), ("vel", TM_VEL), ("acc", TM_ACC)):
            used = mask & bits
            if used not in (0, bits):
                return f"type_mask 0x{mask:04x} ignores only some {name} axes"
            parts[name] = used == 0
        if not parts["pos"] and not parts["vel"]:
            return f"type_mask 0x{mask:04x}: neither position nor velocity"
        if parts["acc"] and not (parts["pos"] and parts["vel"]):
            return f"type_mask 0x{mask:04x}: acceleration only with position and velocity"
        pos = (msg.x, msg.y, msg.z) if parts["pos"] else None
        vel = (msg.vx, msg.vy, msg.vz) if parts["vel"] else None
        acc = (msg.afx, msg.afy, msg.afz) if parts["acc"] else None
        if frame == mavlink2.MAV_FRAME_BODY_NED and acc is None:
            # MAVLink: BODY_NED positions are LOCAL_NED, velocities body-fixed (rotated by the
            # current yaw). MAVProxy's `position` and `velocity` commands send this frame.
            if vel is not None:
                st = self.commander.state
                yaw = 0.0 if st is None else st.yaw_rad
                if not all(math.isfinite(v) for v in vel):
                    return "velocity not finite"
                c, s = math.cos(yaw), math.sin(yaw)
                vel = (c * vel[0] - s * vel[1], s * vel[0] + c * vel[1], vel[2])
        elif frame != mavlink2.MAV_FRAME_LOCAL_NED:
            return (f"frame {frame} is not supported (MAV_FRAME_LOCAL_NED; BODY_NED without "
                    f"acceleration)")
        yaw_rad = None if mask & TM_YAW else float(msg.yaw)
        yaw_rate = None if (mask & TM_YAW_RATE or yaw_rad is not None) else float(msg.yaw_rate)
        return OffboardSetpoint(pos, vel, acc, yaw_rad, yaw_rate)

    # ---------------------------------------------------------------- params
    def _param_value(self, name: str) -> mavlink2.MAVLink_message:
        return self.link.mav.param_value_encode(name.encode("ascii"), self.params.values[name],
                                                mavlink2.MAV_PARAM_TYPE_REAL32,
                                                len(self.params), self.params.names.index(name))

    def _on_param_request_list(self, msg: mavlink2.MAVLink_message,
                               addr: tuple[str, int]) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        for name in self.params.names:
            self._send(self._param_value(name), [addr])

    def _on_param_request_read(self, msg: mavlink2.MAVLink_message,
                               addr: tuple[str, int]) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        idx = int(msg.param_index)
        if idx >= 0:
            if idx >= len(self.params):
                self.statustext("warning", f"parameter index {idx} does not exist")
                return
            name = self.params.names[idx]
        else:
            name = _name(msg.param_id)
            if name not in self.params.values:
                self.statustext("warning", f"unknown parameter {name}")
                return
        self._send(self._param_value(name), [addr])

    def _on_param_set(self, msg: mavlink2.MAVLink_message, addr: tuple[str, int]) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        name = _name(msg.param_id)
        if name not in self.params.values:
            self.statustext("warning", f"PARAM_SET refused: unknown parameter {name}")
            return
        why = ""
        if int(msg.param_type) != mavlink2.MAV_PARAM_TYPE_REAL32:
            why = f"{name} is REAL32 (param_type 9), got type {int(msg.param_type)}"
        else:
            why = self.params.set(name, float(msg.param_value))
        if why:
            self.counters["param_set_refused"] += 1
            self.statustext("warning", f"PARAM_SET refused: {why}")
        else:
            self.counters["param_set_accepted"] += 1
            log.info("parameter %s = %g", name, self.params.values[name])
        self._send(self._param_value(name), self.recipients())

    # ---------------------------------------------------------------- missions
    def _mission_ack(self, msg: mavlink2.MAVLink_message, addr: tuple[str, int],
                     result: int) -> None:
        self._send(self.link.mav.mission_ack_encode(msg.get_srcSystem(), msg.get_srcComponent(),
                                                    result, int(msg.mission_type)), [addr])

    def _on_mission_request_list(self, msg: mavlink2.MAVLink_message,
                                 addr: tuple[str, int]) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        self._send(self.link.mav.mission_count_encode(msg.get_srcSystem(), msg.get_srcComponent(),
                                                      0, int(msg.mission_type)), [addr])

    def _on_mission_count(self, msg: mavlink2.MAVLink_message, addr: tuple[str, int]) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        if int(msg.count) == 0:
            self._mission_ack(msg, addr, mavlink2.MAV_MISSION_ACCEPTED)
            return
        self._mission_ack(msg, addr, mavlink2.MAV_MISSION_NO_SPACE)
        self.statustext("warning", "mission upload refused: no mission storage (use "
                                   "DFAV_FLY_TRAJECTORY 31000 or offboard setpoints)")

    def _on_mission_clear_all(self, msg: mavlink2.MAVLink_message, addr: tuple[str, int]) -> None:
        if self._for_us(msg.target_system, msg.target_component):
            self._mission_ack(msg, addr, mavlink2.MAV_MISSION_ACCEPTED)

    def _on_mission_item_request(self, msg: mavlink2.MAVLink_message,
                                 addr: tuple[str, int]) -> None:
        if self._for_us(msg.target_system, msg.target_component):
            self._mission_ack(msg, addr, mavlink2.MAV_MISSION_INVALID_SEQUENCE)

    # ---------------------------------------------------------------- FTP, TIMESYNC
    def _on_ftp(self, msg: mavlink2.MAVLink_message, addr: tuple[str, int]) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        payload = bytes(msg.payload)
        if len(payload) < 12:
            return
        seq = int.from_bytes(payload[0:2], "little")
        session, opcode = payload[2], payload[3]
        if opcode in (mavlink2.MAV_FTP_OPCODE_ACK, mavlink2.MAV_FTP_OPCODE_NAK):
            return   # someone else's reply
        if opcode in (mavlink2.MAV_FTP_OPCODE_TERMINATESESSION,
                      mavlink2.MAV_FTP_OPCODE_RESETSESSION):
            reply_op, size, data = mavlink2.MAV_FTP_OPCODE_ACK, 0, b""
        else:
            if opcode in (mavlink2.MAV_FTP_OPCODE_LISTDIRECTORY, mavlink2.MAV_FTP_OPCODE_OPENFILERO,
                          mavlink2.MAV_FTP_OPCODE_CALCFILECRC):
                err = mavlink2.MAV_FTP_ERR_FILENOTFOUND
            elif opcode in (mavlink2.MAV_FTP_OPCODE_READFILE, mavlink2.MAV_FTP_OPCODE_WRITEFILE,
                            mavlink2.MAV_FTP_OPCODE_BURSTREADFILE):
                err = mavlink2.MAV_FTP_ERR_INVALIDSESSION
            elif opcode <= mavlink2.MAV_FTP_OPCODE_BURSTREADFILE:
                err = mavlink2.MAV_FTP_ERR_FILEPROTECTED
            else:
                err = mavlink2.MAV_FTP_ERR_UNKNOWNCOMMAND
            reply_op, size, data = mavlink2.MAV_FTP_OPCODE_NAK, 1, bytes([err])
        out = bytearray(251)
        out[0:2] = ((seq + 1) & 0xFFFF).to_bytes(2, "little")
        out[2], out[3], out[4], out[5] = session, reply_op, size, opcode
        out[12:12 + len(data)] = data
        self.counters["ftp_answered"] += 1
        self._send(self.link.mav.file_transfer_protocol_encode(
            0, msg.get_srcSystem(), msg.get_srcComponent(), list(out)), [addr])

    def _on_timesync(self, msg: mavlink2.MAVLink_message, addr: tuple[str, int]) -> None:
        if int(msg.tc1) != 0:
            return   # an answer to someone's request, not a request
        now_ns = int(self.wall_now_s() * 1e9)
        self._send(self.link.mav.timesync_encode(now_ns, int(msg.ts1)), [addr])
        self.counters["timesync_answered"] += 1

    def _on_heartbeat(self, msg: mavlink2.MAVLink_message, addr: tuple[str, int]) -> None:
        self.counters["heartbeats"] += 1

    def _on_ping(self, msg: mavlink2.MAVLink_message, addr: tuple[str, int]) -> None:
        if int(msg.target_system) != 0:
            return   # a reply to someone's ping, not a request
        self._send(self.link.mav.ping_encode(int(msg.time_usec), int(msg.seq),
                                             msg.get_srcSystem(), msg.get_srcComponent()), [addr])
        self.counters["pings_answered"] += 1

    _handlers: dict[str, Callable[[GroundServer, mavlink2.MAVLink_message, tuple[str, int]],
                                  None]] = {
        "HEARTBEAT": _on_heartbeat,
        "COMMAND_LONG": _on_command_long,
        "COMMAND_INT": _on_command_int,
        "SET_MODE": _on_set_mode,
        "SET_POSITION_TARGET_LOCAL_NED": _on_position_target,
        "PARAM_REQUEST_LIST": _on_param_request_list,
        "PARAM_REQUEST_READ": _on_param_request_read,
        "PARAM_SET": _on_param_set,
        "MISSION_REQUEST_LIST": _on_mission_request_list,
        "MISSION_COUNT": _on_mission_count,
        "MISSION_CLEAR_ALL": _on_mission_clear_all,
        "MISSION_REQUEST_INT": _on_mission_item_request,
        "MISSION_REQUEST": _on_mission_item_request,
        "MISSION_ITEM_INT": _on_mission_item_request,
        "MISSION_ITEM": _on_mission_item_request,
        "FILE_TRANSFER_PROTOCOL": _on_ftp,
        "TIMESYNC": _on_timesync,
        "PING": _on_ping,
    }

    def stats(self) -> dict:
        return {"peers": [f"{a[0]}:{a[1]}" for a in self.peers],
                "ground_out": [f"{a[0]}:{a[1]}" for a in self.config.ground_out],
                "counters": dict(self.counters), "command_results": dict(self.results),
                "health_changes": self.health_changes()}

