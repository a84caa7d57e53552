"""The commander: arming checks, flight modes, failsafes and the reference each mode flies. Pure.

Why pure: every failsafe is a function of explicit times, so the tests drive it with made-up
clocks and the daemon with its control clock (vehicle time in lockstep, wall time in
realtime). Nothing here knows MAVLink; the ground adapter maps PX4 custom modes and
MAV_RESULT codes onto :class:`Mode` and :class:`Decision`.

Modes (PX4 name in brackets, as the ground link reports them):

* ``HOLD`` (AUTO_LOITER): hold a point; armed on the ground it is *ground idle* (fan at idle,
  vanes 0, the controller does not run) and auto-disarms after ``idle_disarm_s``.
* ``OFFBOARD``: track the live SET_POSITION_TARGET_LOCAL_NED stream. Entering needs a fresh
  setpoint; no setpoint for ``offboard_timeout_s`` -> HOLD at the current position, and after a
  further ``offboard_loss_land_s`` -> LAND (unless the operator picked a mode meanwhile).
* ``TAKEOFF`` (AUTO_TAKEOFF): climb along a trapezoidal ramp, then HOLD at the target.
* ``LAND`` (AUTO_LAND): descend along a ramp that ends below the ground; landed for
  ``land_disarm_s`` -> disarm.
* ``TRAJECTORY`` (AUTO_MISSION): a named trajectory (full MPC preview), shifted to start at
  the current position; progress at 25/50/75 %, then HOLD.
* ``FAILSAFE``: vehicle state lost for ``state_loss_timeout_s`` in the air. Without a state no
  controller can land, and cutting a hovering vehicle at once drops it: the fan goes to the
  hover trim with the vanes at 0 for ``failsafe_trim_s`` (a short open-loop bridge for a brief
  outage), then the motors are cut. State back in time -> HOLD where the vehicle is. Until
  the timeout the last good command is repeated (``hold_last``). On the ground: disarm at once.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np

from dfav_fc.core.model import NX
from dfav_fc.core.mpc import ReferenceWindow
from dfav_fc.core.params import VehicleParams
from dfav_fc.core.reference import LeadIn, Trajectory, lead_in_s
from dfav_fc.core.safety import (
    Envelope,
    OffboardSetpoint,
    check_position,
    check_setpoint,
    check_trajectory,
    check_yaw,
    clamp_to_geofence,
    wrap_yaw_near,
)
from dfav_fc.core.setpoints import HoldReference, ReferenceSource, TrajectoryReference


class Mode(StrEnum):
    HOLD = "hold"
    OFFBOARD = "offboard"
    TAKEOFF = "takeoff"
    LAND = "land"
    TRAJECTORY = "trajectory"
    FAILSAFE = "failsafe"


# NAV_DLL_ACT values we support (PX4's numbers): off, hold (then land), land.
GROUND_LOSS_ACTIONS = {0: "none", 1: "hold, then land", 3: "land"}

# Decision results (the ground link maps them to MAV_RESULT).
ACCEPTED, DENIED, TEMPORARILY_REJECTED, UNSUPPORTED = (
    "accepted", "denied", "temporarily_rejected", "unsupported")

# Guidance actions: what the control step does.
OFF, CONTROL, HOLD_LAST, FAILSAFE_TRIM, GROUND_IDLE = (
    "off", "control", "hold_last", "failsafe_trim", "ground_idle")


@dataclass(frozen=True)
class Decision:
    result: str
    reason: str = ""

    @property
    def accepted(self) -> bool:
        return self.result == ACCEPTED


@dataclass(frozen=True)
class Event:
    """Something the operator must be told (the ground link sends it as STATUSTEXT)."""

    severity: str   # 'emergency' | 'critical' | 'warning' | 'notice' | 'info'
    text: str


@dataclass(frozen=True)
class VehicleState:
    valid: bool
    pos_ned_m: np.ndarray
    vel_ned_m_s: np.ndarray
    yaw_rad: float

    @staticmethod
    def from_x(x: np.ndarray, valid: bool) -> VehicleState:
        x = np.asarray(x, dtype=float)
        return VehicleState(valid, x[0:3].copy(), x[3:6].copy(), float(x[8]))


@dataclass(frozen=True)
class Guidance:
    action: str
    reference: ReferenceSource | None = None
    reference_version: int = 0   # changes when the reference jumps (the loop resets warm start)


@dataclass(frozen=True)
class CommanderConfig:
    envelope: Envelope = field(default_factory=Envelope)
    params: VehicleParams = field(default_factory=VehicleParams)
    offboard_timeout_s: float = 1.0
    offboard_loss_land_s: float = 5.0
    state_loss_timeout_s: float = 0.5
    failsafe_trim_s: float = 2.0
    takeoff_alt_m: float = 2.5          # default climb above the current altitude
    takeoff_speed_m_s: float = 1.0
    land_speed_m_s: float = 0.7
    goto_speed_m_s: float = 3.0
    ramp_accel_m_s2: float = 1.0
    # A landing or hold entered while moving faster than brake_min_speed_m_s first brakes
    # to rest at brake_accel_m_s2 (PX4 brakes the same way), then lands or holds there.
    brake_accel_m_s2: float = 2.0
    brake_min_speed_m_s: float = 0.2
    ground_z_ned_m: float = 0.0         # the local frame's origin (home) is on the ground
    landed_height_m: float = 0.15
    landed_speed_m_s: float = 0.3
    land_disarm_s: float = 1.0
    idle_disarm_s: float = 10.0
    arrive_radius_m: float = 0.2
    land_target_below_m: float = 0.5    # the land ramp ends this far below the ground
    setpoint_horizon_s: float = 1.0     # how far a pos+vel(+acc) setpoint is extrapolated
    setpoint_step_m: float = 1.0        # a pos+vel setpoint farther away is ramped to
    # Ground-link loss (PX4 NAV_DLL_ACT / COM_DL_LOSS_T): the adapter judges the link on wall
    # time (ground_link_timeout_s); the commander acts: 0 nothing, 1 hold then land after
    # ground_loss_land_s, 3 land at once.
    ground_link_timeout_s: float = 10.0
    ground_loss_action: int = 1
    ground_loss_land_s: float = 10.0

    def __post_init__(self) -> None:
        for name in ("offboard_timeout_s", "offboard_loss_land_s", "state_loss_timeout_s",
                     "failsafe_trim_s", "takeoff_alt_m", "takeoff_speed_m_s", "land_speed_m_s",
                     "goto_speed_m_s", "ramp_accel_m_s2", "brake_accel_m_s2", "brake_min_speed_m_s",
                     "landed_height_m", "landed_speed_m_s", "land_disarm_s", "idle_disarm_s",
                     "arrive_radius_m", "land_target_below_m",
                     "setpoint_horizon_s", "setpoint_step_m", "ground_link_timeout_s",
                     "ground_loss_land_s"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"CommanderConfig.{name} must be finite and > 0, got {v!r}")
        if self.ground_loss_action not in GROUND_LOSS_ACTIONS:
            raise ValueError(f"CommanderConfig.ground_loss_action must be one of "
                             f"{sorted(GROUND_LOSS_ACTIONS)}, got {self.ground_loss_action!r}")
        if not math.isfinite(self.ground_z_ned_m):
            raise ValueError("CommanderConfig.ground_z_ned_m must be finite")


# ----------------------------------------------------------------------------- references
def _hover_input(params: VehicleParams, acc_ned: np.ndarray) -> np.ndarray:
    """Thrust that gives the reference acceleration (attitude left to the offset-free target)."""
    f = params.mass_kg * np.linalg.norm(acc_ned - np.array([0.0, 0.0, params.g_m_s2]), axis=-1)
    u = np.zeros((np.size(f), 4))
    u[:, 0] = f
    return u


def trapezoid(distance_m: float, v_max: float, a_max: float, tau_s: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Rest-to-rest profile over ``distance_m``: (s, v, a) at times tau and the duration."""
    tau = np.clip(np.asarray(tau_s, dtype=float), 0.0, None)
    if distance_m <= 0:
        z = np.zeros_like(tau)
        return z, z, z, 0.0
    t_acc = v_max / a_max
    if a_max * t_acc**2 >= distance_m:          # triangle: never reaches v_max
        t_acc = math.sqrt(distance_m / a_max)
        v_peak, t_cruise = a_max * t_acc, 0.0
    else:
        v_peak = v_max
        t_cruise = (distance_m - a_max * t_acc**2) / v_max
    total = 2 * t_acc + t_cruise
    s = np.empty_like(tau)
    v = np.empty_like(tau)
    a = np.empty_like(tau)
    p1 = tau < t_acc
    p2 = (tau >= t_acc) & (tau < t_acc + t_cruise)
    p3 = (tau >= t_acc + t_cruise) & (tau < total)
    p4 = tau >= total
    s[p1], v[p1], a[p1] = 0.5 * a_max * tau[p1]**2, a_max * tau[p1], a_max
    s1 = 0.5 * a_max * t_acc**2
    s[p2], v[p2], a[p2] = s1 + v_peak * (tau[p2] - t_acc), v_peak, 0.0
    td = total - tau[p3]
    s[p3], v[p3], a[p3] = distance_m - 0.5 * a_max * td**2, a_max * td, -a_max
    s[p4], v[p4], a[p4] = distance_m, 0.0, 0.0
    return s, v, a, total


def brake_distance(vel_ned_m_s: np.ndarray, accel_m_s2: float) -> np.ndarray:
    """Where a constant deceleration ``accel_m_s2`` from ``vel_ned_m_s`` comes to rest,
    relative to the start (m, NED)."""
    v = np.asarray(vel_ned_m_s, dtype=float)
    return v * (float(np.linalg.norm(v)) / (2.0 * accel_m_s2))


@dataclass(frozen=True)
class RampReference:
    """Straight line start -> end, rest to rest (take-off, landing, go-to).

    With ``vel0_ned_m_s`` the reference starts at that velocity and first brakes to rest
    at ``brake_accel_m_s2`` (default ``accel_m_s2``) along it; the line then starts where it stopped
    (``start + brake_distance``; give ``end`` from there). A landing or hold entered at
    the end of a trajectory flown at 1.2 m/s is then no velocity step: a step made the
    MPC saturate the fan (0 <-> full thrust) and once spun the vehicle out of control.
    """

    start_ned_m: tuple[float, float, float]
    end_ned_m: tuple[float, float, float]
    t_start_s: float
    speed_m_s: float
    accel_m_s2: float
    yaw_rad: float
    params: VehicleParams
    name: str = "ramp"
    vel0_ned_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    brake_accel_m_s2: float | None = None

    @property
    def _brake_accel(self) -> float:
        return self.accel_m_s2 if self.brake_accel_m_s2 is None else self.brake_accel_m_s2

    @property
    def brake_s(self) -> float:
        return float(np.linalg.norm(self.vel0_ned_m_s)) / self._brake_accel

    @property
    def stop_ned_m(self) -> np.ndarray:
        return np.asarray(self.start_ned_m, dtype=float) + brake_distance(
            np.asarray(self.vel0_ned_m_s, dtype=float), self._brake_accel)

    @property
    def duration_s(self) -> float:
        d = float(np.linalg.norm(np.subtract(self.end_ned_m, self.stop_ned_m)))
        return self.brake_s + trapezoid(d, self.speed_m_s, self.accel_m_s2, np.zeros(1))[3]

    def window(self, t_s: float, n: int, dt_s: float) -> ReferenceWindow:
        p0 = self.stop_ned_m
        delta = np.asarray(self.end_ned_m, dtype=float) - p0
        dist = float(np.linalg.norm(delta))
        unit = delta / dist if dist > 0 else np.zeros(3)
        tau = t_s + dt_s * np.arange(n + 1) - self.t_start_s
        tb = self.brake_s
        s, v, a, _ = trapezoid(dist, self.speed_m_s, self.accel_m_s2, tau - tb)
        x = np.zeros((n + 1, NX))
        x[:, 0:3] = p0 + s[:, None] * unit
        x[:, 3:6] = v[:, None] * unit
        acc = a[:, None] * unit
        if tb > 0:
            braking = tau < tb
            v0 = np.asarray(self.vel0_ned_m_s, dtype=float)
            dec = -v0 / tb                   # constant deceleration to rest in tb
            tt = np.clip(tau[braking], 0.0, None)[:, None]
            x[braking, 0:3] = (np.asarray(self.start_ned_m, dtype=float) + v0 * tt
                               + 0.5 * dec * tt**2)
            x[braking, 3:6] = v0 + dec * tt
            acc[braking] = dec
        x[:, 8] = self.yaw_rad
        u = _hover_input(self.params, acc[:-1])
        return ReferenceWindow(x, u, t_s, {"source": self.name})


@dataclass(frozen=True)
class SetpointReference:
    """An offboard setpoint as a horizon: a position approached along a rest-to-rest ramp
    (a step of metres would make the MPC's real-time iteration fail), a velocity integrated
    from an anchor, or position + velocity (+ acceleration) extrapolated up to
    ``horizon_cap_s`` (the sender is then the trajectory generator)."""

    setpoint: OffboardSetpoint
    t_setpoint_s: float
    anchor_ned_m: tuple[float, float, float]   # where the reference is at t_setpoint_s
    yaw0_rad: float                            # yaw when neither yaw nor yaw rate is given
    envelope: Envelope
    params: VehicleParams
    horizon_cap_s: float = 1.0
    ramp_speed_m_s: float = 3.0
    ramp_accel_m_s2: float = 1.0
    name: str = "offboard"
    anchor_vel_ned_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)   # reference velocity
    max_step_m: float = 1.0      # a pos+vel setpoint farther than this is ramped to

    def _ramp(self) -> RampReference | None:
        """Rest-to-rest ramp to the setpoint position: for position-only setpoints, and for
        pos+vel(+acc) ones farther than ``max_step_m`` from the reference (a step the MPC
        must not see; PX4 smooths it the same way), whose feed-forward is used once the
        reference has caught up (``Commander`` keeps the ramp while the target moves less
        than ``max_step_m``)."""
        sp = self.setpoint
        if sp.pos_ned_m is None:
            return None
        if sp.vel_ned_m_s is not None and self.step_m() <= self.max_step_m:
            return None
        return RampReference(self.anchor_ned_m, sp.pos_ned_m, self.t_setpoint_s,
                             self.ramp_speed_m_s, self.ramp_accel_m_s2, self.yaw0_rad,
                             self.params, self.name)

    def step_m(self) -> float:
        """Distance from the reference to the setpoint position when it arrived (0: none)."""
        if self.setpoint.pos_ned_m is None:
            return 0.0
        return float(np.linalg.norm(np.subtract(self.setpoint.pos_ned_m, self.anchor_ned_m)))

    def yaw_ref_rad(self) -> float | None:
        """The setpoint's yaw, wrapped to within pi of the current one (None: not given)."""
        sp = self.setpoint
        return None if sp.yaw_rad is None else wrap_yaw_near(sp.yaw_rad, self.yaw0_rad)

    def position_at(self, t_s: float) -> np.ndarray:
        return self.window(t_s, 1, 0.05).x_ref[0, 0:3]

    def window(self, t_s: float, n: int, dt_s: float) -> ReferenceWindow:
        sp = self.setpoint
        tau = np.clip(t_s + dt_s * np.arange(n + 1) - self.t_setpoint_s, 0.0, None)
        x = np.zeros((n + 1, NX))
        acc = np.zeros((n + 1, 3))
        ramp = self._ramp()
        u_ramp = None
        if ramp is not None:
            w = ramp.window(t_s, n, dt_s)
            x[:, 0:6] = w.x_ref[:, 0:6]
            u_ramp = w.u_ref
        elif sp.pos_ned_m is not None:
            tc = np.minimum(tau, self.horizon_cap_s)[:, None]
            vel = np.asarray(sp.vel_ned_m_s or (0.0, 0.0, 0.0))
            a = np.asarray(sp.acc_ned_m_s2 or (0.0, 0.0, 0.0))
            x[:, 0:3] = np.asarray(sp.pos_ned_m) + vel * tc + 0.5 * a * tc**2
            moving = (tau < self.horizon_cap_s)[:, None]
            x[:, 3:6] = np.where(moving, vel + a * tc, 0.0)
            acc = np.where(moving, a, 0.0)
        else:
            # Velocity only: from the reference velocity to the setpoint's at the ramp
            # acceleration (no velocity step), integrated from the anchor for at most 2 cap
            # lengths.
            tc = np.minimum(tau, 2 * self.horizon_cap_s)[:, None]
            v0 = np.asarray(self.anchor_vel_ned_m_s, dtype=float)
            dv = np.asarray(sp.vel_ned_m_s, dtype=float) - v0
            t_r = float(np.linalg.norm(dv)) / self.ramp_accel_m_s2
            if t_r > 0:
                tr = np.minimum(tc, t_r)
                x[:, 0:3] = (np.asarray(self.anchor_ned_m) + v0 * tc + dv * tr**2 / (2 * t_r)
                             + dv * (tc - tr))
                x[:, 3:6] = v0 + dv * tr / t_r
                acc = np.where(tc < t_r, dv / t_r, 0.0)
            else:
                x[:, 0:3] = np.asarray(self.anchor_ned_m) + v0 * tc
                x[:, 3:6] = v0
        clamped = clamp_to_geofence(x[:, 0:3], self.envelope)
        x[:, 3:6] = np.where(np.abs(clamped - x[:, 0:3]) > 1e-9, 0.0, x[:, 3:6])
        x[:, 0:3] = clamped
        if sp.yaw_rad is not None:
            x[:, 8] = self.yaw_ref_rad()
        elif sp.yaw_rate_rad_s is not None:
            x[:, 8] = self.yaw0_rad + sp.yaw_rate_rad_s * np.minimum(tau, 2 * self.horizon_cap_s)
            x[:, 11] = sp.yaw_rate_rad_s
        else:
            x[:, 8] = self.yaw0_rad
        u = u_ramp if u_ramp is not None else _hover_input(self.params, acc[:-1])
        return ReferenceWindow(x, u, t_s, {"source": self.name})


# ----------------------------------------------------------------------------- commander
@dataclass
class _Trajectory:
    key: tuple
    ref: TrajectoryReference
    duration_s: float
    next_milestone: int = 25
    then_land: bool = False       # land at the end (vehicle time) instead of holding


class Commander:
    """Arming, modes and failsafes; ask :meth:`guidance` what the control step should do."""

    def __init__(self, config: CommanderConfig | None = None) -> None:
        self.config = config or CommanderConfig()
        self.counters: dict[str, int] = {}
        self.reset()

    def reset(self) -> None:
        """Forget everything but the configuration and counters (the vehicle restarted)."""
        self.armed = False
        self.mode = Mode.HOLD
        self._events: list[Event] = []
        self._state: VehicleState | None = None
        self._state_valid = False
        self._last_valid_s: float | None = None
        self._ref: ReferenceSource | None = None
        self._ref_version = 0
        self._hold_target: np.ndarray | None = None
        self._setpoint: OffboardSetpoint | None = None
        self._setpoint_s: float | None = None
        # Lockstep only (the daemon sets it): the ground station's wall clock, see
        # setpoint_live. None, as in every in-process flight: control time alone.
        self.wall_clock: Callable[[], float] | None = None
        self._setpoint_wall_s: float | None = None
        self._offboard_lost_s: float | None = None
        self._ground_lost_s: float | None = None     # control time the ground link was lost
        self._ground_land_pending = False
        self._failsafe_s: float | None = None
        self._landed_since_s: float | None = None
        self._takeoff: tuple[np.ndarray, float, float] | None = None  # target, t0, duration
        self._after_takeoff: tuple | None = None    # (traj, duration, alt, then_land)
        self._goto_target: np.ndarray | None = None
        self._traj: _Trajectory | None = None

    # ------------------------------------------------------------ bookkeeping
    def replace_config(self, config: CommanderConfig) -> None:
        """Parameters changed at runtime (PARAM_SET): timeouts, speeds, altitudes."""
        self.config = config

    def _event(self, severity: str, text: str) -> None:
        self._events.append(Event(severity, text))

    def drain_events(self) -> list[Event]:
        ev, self._events = self._events, []
        return ev

    def _count(self, key: str) -> None:
        self.counters[key] = self.counters.get(key, 0) + 1

    def _set_ref(self, ref: ReferenceSource, continuous: bool = False) -> None:
        self._ref = ref
        if not continuous:
            self._ref_version += 1

    @property
    def state(self) -> VehicleState | None:
        return self._state

    @property
    def state_valid(self) -> bool:
        return self._state_valid

    def _pos(self) -> np.ndarray:
        return self._state.pos_ned_m.copy() if self._state is not None else np.zeros(3)

    def _yaw(self) -> float:
        return self._state.yaw_rad if self._state is not None else 0.0

    def setpoint_live(self, now_s: float) -> bool:
        """A setpoint within ``offboard_timeout_s``. In lockstep control time runs several
        times faster than the ground station's wall clock: at 10x, a station starved for a
        tenth of a second on a loaded machine is a second of flight without setpoints. So
        there (``wall_clock`` set) the stream is lost only when it is stale on the wall
        clock too; a station that stops is still lost after the timeout of wall time."""
        if self._setpoint_s is None:
            return False
        timeout = self.config.offboard_timeout_s
        if 0 <= now_s - self._setpoint_s <= timeout:
            return True
        return (self.wall_clock is not None and self._setpoint_wall_s is not None
                and 0 <= self.wall_clock() - self._setpoint_wall_s <= timeout)

    @property
    def landed(self) -> bool:
        """Near the ground and slow (needs a valid state)."""
        st, cfg = self._state, self.config
        if st is None or not self._state_valid:
            return False
        return (st.pos_ned_m[2] >= cfg.ground_z_ned_m - cfg.landed_height_m
                and float(np.linalg.norm(st.vel_ned_m_s)) < cfg.landed_speed_m_s)

    @property
    def touching_down(self) -> bool:
        """Landing within ``landed_height_m`` of the ground, at any speed: the vehicle may
        touch it, so the ground's reaction may act on it. (Other modes fly where they are
        told; a study's trajectory may start at z = 0 with no ground.)"""
        st, cfg = self._state, self.config
        return (self.mode == Mode.LAND and st is not None
                and self._state_valid
                and st.pos_ned_m[2] >= cfg.ground_z_ned_m - cfg.landed_height_m)

    @property
    def landed_state(self) -> str:
        """'on_ground' | 'takeoff' | 'in_air' | 'landing' (EXTENDED_SYS_STATE)."""
        if not self.armed:
            return "on_ground" if (self.landed or self._state is None) else "in_air"
        if self.mode == Mode.TAKEOFF:
            return "takeoff"
        if self.mode == Mode.LAND:
            return "on_ground" if self.landed else "landing"
        if self.mode == Mode.HOLD and self._ground_idle():
            return "on_ground"
        return "in_air"

    def _ground_idle(self) -> bool:
        t = self._hold_target
        return (self.mode == Mode.HOLD and self.landed and t is not None
                and t[2] >= self.config.ground_z_ned_m - self.config.landed_height_m)

    # ------------------------------------------------------------ mode entries
    def _enter_hold(self, now_s: float, target: np.ndarray | None = None,
                    yaw: float | None = None) -> None:
        self.mode = Mode.HOLD
        self._takeoff = self._traj = None
        self._goto_target = None
        yaw = self._yaw() if yaw is None else yaw
        vel = self._moving_vel() if target is None else None
        if vel is not None:      # moving: brake to rest, then hold where it stopped
            ramp = self._ramp(now_s, None, self.config.goto_speed_m_s, "hold", yaw, vel)
            self._hold_target = ramp.stop_ned_m
            self._set_ref(ramp)
            return
        p = self._pos() if target is None else np.asarray(target, dtype=float)
        self._hold_target = p
        self._set_ref(HoldReference(tuple(float(v) for v in p), yaw, self.config.params))

    def _moving_vel(self) -> np.ndarray | None:
        """The vehicle's velocity when it moves faster than ``brake_min_speed_m_s`` (else
        None: at rest, or no valid state)."""
        st = self._state
        if st is None or not self._state_valid:
            return None
        v = np.asarray(st.vel_ned_m_s, dtype=float)
        if not np.all(np.isfinite(v)) or np.linalg.norm(v) <= self.config.brake_min_speed_m_s:
            return None
        return v

    def _ramp(self, now_s: float, end: np.ndarray | None, speed: float, name: str,
              yaw: float | None = None, vel0: np.ndarray | None = None) -> RampReference:
        """A ramp from here to ``end``; with ``vel0``, braked first (at
        ``brake_accel_m_s2``) and ``end=None`` meaning where it stops."""
        cfg = self.config
        pos = self._pos()
        v0 = (0.0, 0.0, 0.0) if vel0 is None else tuple(float(v) for v in vel0)
        if end is None:
            end = pos + brake_distance(np.asarray(v0), cfg.brake_accel_m_s2)
        return RampReference(tuple(float(v) for v in pos), tuple(float(v) for v in end),
                             now_s, speed, cfg.ramp_accel_m_s2,
                             self._yaw() if yaw is None else yaw, cfg.params, name, v0,
                             cfg.brake_accel_m_s2)

    def _offboard_reference(self, now_s: float, sp: OffboardSetpoint) -> SetpointReference:
        prev = self._ref if isinstance(self._ref, SetpointReference) else None
        anchor, vel, yaw0 = self._pos(), np.zeros(3), self._yaw()
        if prev is not None:
            x0 = prev.window(now_s, 1, 0.05).x_ref[0]
            anchor, vel, yaw0 = x0[0:3], x0[3:6], float(x0[8])
        return SetpointReference(sp, now_s, tuple(float(v) for v in anchor), yaw0,
                                 self.config.envelope, self.config.params,
                                 self.config.setpoint_horizon_s, self.config.goto_speed_m_s,
                                 self.config.ramp_accel_m_s2,
                                 anchor_vel_ned_m_s=tuple(float(v) for v in vel),
                                 max_step_m=self.config.setpoint_step_m)

    def _keeps_ramp(self, sp: OffboardSetpoint) -> bool:
        """A pos+vel setpoint while the current reference still ramps toward (about) it."""
        prev = self._ref
        if not (isinstance(prev, SetpointReference) and prev._ramp() is not None
                and prev.setpoint.vel_ned_m_s is not None and sp.pos_ned_m is not None
                and sp.vel_ned_m_s is not None):
            return False
        moved = float(np.linalg.norm(np.subtract(sp.pos_ned_m, prev.setpoint.pos_ned_m)))
        return moved <= self.config.setpoint_step_m

    # ------------------------------------------------------------ inputs
    def update_state(self, now_s: float, state: VehicleState) -> None:
        """The estimate at a control instant (valid or not)."""
        self._state_valid = bool(state.valid)
        if not state.valid:
            return
        self._state = state
        self._last_valid_s = now_s
        if self.mode == Mode.FAILSAFE:
            self._failsafe_s = None
            self._enter_hold(now_s)
            self._event("warning", "vehicle state recovered: holding position")
        if self.landed:
            if self._landed_since_s is None:
                self._landed_since_s = now_s
        else:
            self._landed_since_s = None

    def ground_link(self, now_s: float, alive: bool) -> None:
        """The ground link's state, as the adapter judges it (on wall time). On loss in the
        air: NAV_DLL_ACT (``ground_loss_action``); on regain the pending landing is off."""
        cfg = self.config
        if alive:
            if self._ground_lost_s is not None:
                self._ground_lost_s = None
                if self._ground_land_pending:
                    self._ground_land_pending = False
                    self._event("notice", "ground link regained: landing cancelled, holding")
                else:
                    self._event("notice", "ground link regained")
            return
        if self._ground_lost_s is not None:
            return
        self._ground_lost_s = now_s
        self._count("ground_link_losses")
        in_air = self.armed and not self.landed and self.mode not in (Mode.LAND, Mode.FAILSAFE)
        if cfg.ground_loss_action == 0 or not in_air:
            self._event("warning", "ground link lost")
            return
        if cfg.ground_loss_action == 3 and self._state_valid:
            self.land(now_s)
            self._event("warning", "ground link lost: landing")
            return
        if self.mode != Mode.HOLD or self._goto_target is not None or self._offboard_lost_s:
            self._enter_hold(now_s)
        self._offboard_lost_s = None
        self._ground_land_pending = True
        self._event("warning", f"ground link lost for {cfg.ground_link_timeout_s:g} s: "
                               f"holding, landing in {cfg.ground_loss_land_s:g} s")

    def offboard_setpoint(self, now_s: float, sp: OffboardSetpoint) -> Decision:
        why = check_setpoint(sp, self.config.envelope)
        if why:
            self._count("setpoints_refused")
            return Decision(DENIED, f"setpoint refused: {why}")
        same = self._setpoint == sp
        self._setpoint, self._setpoint_s = sp, now_s
        self._setpoint_wall_s = self.wall_clock() if self.wall_clock is not None else None
        self._count("setpoints_accepted")
        # A repeated position setpoint changes nothing; a velocity one re-anchors where the
        # reference is now, so the integration never jumps.
        if self.mode == Mode.OFFBOARD and (not same or sp.pos_ned_m is None):
            if self._keeps_ramp(sp):
                ref = self._ref
                ramp = ref._ramp()
                if ramp is not None and now_s - ramp.t_start_s < ramp.duration_s:
                    return Decision(ACCEPTED)      # still ramping to it: keep that ramp
            self._set_ref(self._offboard_reference(now_s, sp), continuous=True)
        return Decision(ACCEPTED)

    # ------------------------------------------------------------ commands
    def arm(self, now_s: float) -> Decision:
        if self.armed:
            return Decision(ACCEPTED, "already armed")
        if self._state is None or not self._state_valid:
            return Decision(DENIED, "arming refused: no vehicle state")
        if self.mode == Mode.FAILSAFE:
            return Decision(DENIED, "arming refused: failsafe active")
        why = check_position(tuple(self._pos()), self.config.envelope)
        if why and not self.landed:
            return Decision(DENIED, f"arming refused: {why}")
        if self.mode == Mode.OFFBOARD and not self.setpoint_live(now_s):
            return Decision(DENIED, "arming refused: OFFBOARD without a live setpoint stream")
        self.armed = True
        self._landed_since_s = now_s if self.landed else None
        if self.mode == Mode.OFFBOARD:
            self._set_ref(self._offboard_reference(now_s, self._setpoint))  # type: ignore[arg-type]
        else:
            self._enter_hold(now_s)
        self._event("info", "armed")
        return Decision(ACCEPTED)

    def disarm(self, now_s: float, force: bool = False) -> Decision:
        if not self.armed:
            return Decision(ACCEPTED, "already disarmed")
        if not force and not self.landed:
            return Decision(DENIED, "disarming refused: in the air (land first, or force "
                                    "with param2=21196)")
        self._disarm(now_s, "disarmed" + (" (forced)" if force else ""))
        return Decision(ACCEPTED)

    def _disarm(self, now_s: float, text: str, severity: str = "info") -> None:
        self.armed = False
        self._failsafe_s = None
        self._offboard_lost_s = None
        if self.mode in (Mode.TAKEOFF, Mode.LAND, Mode.TRAJECTORY, Mode.FAILSAFE):
            self._enter_hold(now_s)
        self._event(severity, text)

    def set_mode(self, now_s: float, mode: Mode) -> Decision:
        if mode == Mode.HOLD:
            self._offboard_lost_s = None
            if self.mode == Mode.HOLD:
                return Decision(ACCEPTED)
            if self.mode == Mode.FAILSAFE:
                return Decision(DENIED, "mode change refused: failsafe active (no state)")
            self._enter_hold(now_s)
            return Decision(ACCEPTED)
        if mode == self.mode:
            return Decision(ACCEPTED)
        if self.mode == Mode.FAILSAFE:
            return Decision(DENIED, "mode change refused: failsafe active (no state)")
        if mode == Mode.OFFBOARD:
            if not self.setpoint_live(now_s):
                return Decision(DENIED, "OFFBOARD refused: no live setpoint stream (send "
                                        "SET_POSITION_TARGET_LOCAL_NED first)")
            if self.armed and not self._state_valid:
                return Decision(TEMPORARILY_REJECTED, "OFFBOARD refused: no vehicle state")
            self.mode = Mode.OFFBOARD
            self._offboard_lost_s = None
            self._takeoff = self._traj = None
            self._hold_target = None
            self._set_ref(self._offboard_reference(now_s, self._setpoint))  # type: ignore[arg-type]
            return Decision(ACCEPTED)
        if mode == Mode.TAKEOFF:
            return self.takeoff(now_s, None)
        if mode == Mode.LAND:
            return self.land(now_s)
        if mode == Mode.TRAJECTORY:
            return Decision(DENIED, "use the DFAV_FLY_TRAJECTORY command (31000) to fly a "
                                    "named trajectory")
        return Decision(UNSUPPORTED, f"mode {mode.value} cannot be selected")

    def takeoff(self, now_s: float, alt_above_home_m: float | None) -> Decision:
        cfg = self.config
        if not self.armed:
            return Decision(DENIED, "takeoff refused: not armed")
        if not self._state_valid:
            return Decision(TEMPORARILY_REJECTED, "takeoff refused: no vehicle state")
        if self.mode == Mode.FAILSAFE:
            return Decision(DENIED, "takeoff refused: failsafe active")
        pos = self._pos()
        alt_now = -(pos[2] - cfg.ground_z_ned_m)
        alt = alt_now + cfg.takeoff_alt_m if alt_above_home_m is None else alt_above_home_m
        if not math.isfinite(alt):
            return Decision(DENIED, "takeoff refused: altitude not finite")
        target = np.array([pos[0], pos[1], cfg.ground_z_ned_m - alt])
        if self.mode == Mode.TAKEOFF and self._takeoff is not None and \
                abs(self._takeoff[0][2] - target[2]) < 0.05:
            return Decision(ACCEPTED, "already taking off")
        if alt < alt_now - 0.1:
            return Decision(DENIED, f"takeoff refused: altitude {alt:.1f} m below the current "
                                    f"{alt_now:.1f} m")
        why = check_position(tuple(target), cfg.envelope)
        if why:
            return Decision(DENIED, f"takeoff refused: {why}")
        ramp = self._ramp(now_s, target, cfg.takeoff_speed_m_s, "takeoff")
        self.mode = Mode.TAKEOFF
        self._offboard_lost_s = None
        self._traj = None
        self._hold_target = None
        self._takeoff = (target, now_s, ramp.duration_s)
        self._after_takeoff = None
        self._set_ref(ramp)
        self._event("info", f"takeoff to {alt:.1f} m")
        return Decision(ACCEPTED)

    def land(self, now_s: float) -> Decision:
        cfg = self.config
        if not self.armed:
            return Decision(ACCEPTED, "already disarmed")
        if self.mode == Mode.LAND:
            return Decision(ACCEPTED, "already landing")
        if self.mode == Mode.FAILSAFE:
            return Decision(DENIED, "land refused: failsafe active (no state)")
        if not self._state_valid:
            return Decision(TEMPORARILY_REJECTED, "land refused: no vehicle state")
        vel = self._moving_vel()     # moving (a trajectory's end): brake first
        pos = self._pos() + (0.0 if vel is None else brake_distance(vel, cfg.brake_accel_m_s2))
        end = np.array([pos[0], pos[1], cfg.ground_z_ned_m + cfg.land_target_below_m])
        self.mode = Mode.LAND
        self._offboard_lost_s = None
        self._takeoff = self._traj = None
        self._hold_target = None
        self._set_ref(self._ramp(now_s, end, cfg.land_speed_m_s, "land", vel0=vel))
        self._event("info", "landing")
        return Decision(ACCEPTED)

    def goto(self, now_s: float, pos_ned_m: tuple[float, float, float],
             yaw_rad: float | None = None) -> Decision:
        """Reposition (MAV_CMD_DO_REPOSITION): ramp to a point, then hold there."""
        cfg = self.config
        if not self.armed:
            return Decision(DENIED, "reposition refused: not armed")
        if not self._state_valid:
            return Decision(TEMPORARILY_REJECTED, "reposition refused: no vehicle state")
        if self.mode == Mode.FAILSAFE:
            return Decision(DENIED, "reposition refused: failsafe active")
        why = check_position(tuple(pos_ned_m), cfg.envelope)
        if why:
            return Decision(DENIED, f"reposition refused: {why}")
        if yaw_rad is not None:       # NaN: keep the current heading (as MAVLink says)
            if math.isnan(yaw_rad):
                yaw_rad = None
            elif check_yaw(yaw_rad):
                return Decision(DENIED, f"reposition refused: {check_yaw(yaw_rad)}")
            else:
                yaw_rad = wrap_yaw_near(yaw_rad, self._yaw())
        target = np.asarray(pos_ned_m, dtype=float)
        if self.mode == Mode.HOLD and self._goto_target is not None and \
                np.allclose(self._goto_target, target, atol=1e-3):
            return Decision(ACCEPTED, "already going there")
        ramp = self._ramp(now_s, target, cfg.goto_speed_m_s, "goto", yaw_rad)
        self.mode = Mode.HOLD
        self._offboard_lost_s = None
        self._takeoff = self._traj = None
        self._hold_target = target
        self._goto_target = target
        self._set_ref(ramp)
        return Decision(ACCEPTED)

    def fly_trajectory(self, now_s: float, traj: Trajectory, duration_s: float,
                       takeoff_alt_m: float | None = None, then_land: bool = False
                       ) -> Decision:
        """Fly ``traj`` from here. Armed on the ground: take off first (to
        ``takeoff_alt_m`` above home, default MIS_TAKEOFF_ALT above here), then fly it from
        the take-off point; ``then_land``: land where it ends. One command, so the whole
        flight (take-off, trajectory, landing) follows in vehicle time, not at the moments
        a ground station's messages happen to arrive."""
        cfg = self.config
        if not self.armed:
            return Decision(DENIED, "trajectory refused: not armed")
        if self._ground_idle() and self.mode != Mode.FAILSAFE:
            if not (math.isfinite(duration_s) and 0 < duration_s <= 600):
                return Decision(DENIED, f"trajectory refused: duration {duration_s} s not in "
                                        "(0, 600]")
            d = self.takeoff(now_s, takeoff_alt_m)
            if d.accepted:
                self._after_takeoff = (traj, duration_s, None, then_land)
                self._event("info", f"trajectory {traj.name} follows the take-off")
            return d
        if not self._state_valid:
            return Decision(TEMPORARILY_REJECTED, "trajectory refused: no vehicle state")
        if self.mode == Mode.FAILSAFE:
            return Decision(DENIED, "trajectory refused: failsafe active")
        if not (math.isfinite(duration_s) and 0 < duration_s <= 600):
            return Decision(DENIED, f"trajectory refused: duration {duration_s} s not in (0, 600]")
        key = (traj.name, traj.form, round(duration_s, 3))
        if self.mode == Mode.TRAJECTORY and self._traj is not None and self._traj.key == key:
            return Decision(ACCEPTED, "already flying it")
        start = np.asarray(traj.sample(0.0).pos_ned_m)   # type: ignore[attr-defined]
        offset = self._pos() - start
        why = check_trajectory(traj, offset, duration_s, cfg.envelope)
        if why:
            return Decision(DENIED, f"trajectory refused: {why}")
        # A trajectory that starts moving, begun by a vehicle at rest, is entered from rest
        # (LeadIn): its velocity would step, and the controller answers a step with a
        # transient. A vehicle already moving (the study starts each run on its
        # trajectory's initial state) flies it as it is.
        flown, fly_s, lead = traj, duration_s, ""
        speed0 = float(np.linalg.norm(traj.sample(0.0).vel_ned_m_s))  # type: ignore[attr-defined]
        if speed0 > cfg.brake_min_speed_m_s and self._moving_vel() is None:
            flown = LeadIn(traj, lead_in_s(speed0, cfg.ramp_accel_m_s2))
            fly_s = duration_s + 0.5 * flown.lead_s
            lead = f", entered from rest over {flown.lead_s:.1f} s"
        ref = TrajectoryReference(flown, cfg.params, now_s, tuple(float(v) for v in offset))
        self.mode = Mode.TRAJECTORY
        self._offboard_lost_s = None
        self._takeoff = None
        self._hold_target = None
        self._traj = _Trajectory(key, ref, fly_s, then_land=bool(then_land))
        self._set_ref(ref)
        self._event("info", f"trajectory {traj.name} ({traj.form}, {duration_s:g} s) started"
                            + lead + (", then land" if then_land else ""))
        return Decision(ACCEPTED)

    # ------------------------------------------------------------ time
    def tick(self, now_s: float) -> None:
        """Timeouts and mode completions at time ``now_s`` (same clock as every other call)."""
        cfg = self.config
        # State loss.
        if self.armed and not self._state_valid and self._last_valid_s is not None:
            age = now_s - self._last_valid_s
            if self.mode != Mode.FAILSAFE and age > cfg.state_loss_timeout_s:
                self._count("state_loss_failsafes")
                if self._landed_since_s is not None:
                    self._disarm(now_s, f"vehicle state lost for {age:.2f} s on the ground: "
                                        "disarmed", "critical")
                    return
                self.mode = Mode.FAILSAFE
                self._failsafe_s = now_s
                self._takeoff = self._traj = None
                self._event("critical", f"vehicle state lost for {age:.2f} s: failsafe, fan at "
                                        f"hover trim for {cfg.failsafe_trim_s:g} s then cut")
        if self.mode == Mode.FAILSAFE and self.armed and self._failsafe_s is not None and \
                now_s - self._failsafe_s > cfg.failsafe_trim_s:
            self._disarm(now_s, "failsafe: no vehicle state, motors cut", "emergency")
            return
        # Offboard loss -> hold -> land.
        if self.mode == Mode.OFFBOARD and not self.setpoint_live(now_s):
            self._count("offboard_losses")
            age = now_s - (self._setpoint_s if self._setpoint_s is not None else now_s)
            self._enter_hold(now_s)
            self._offboard_lost_s = now_s
            self._event("warning", f"offboard setpoints lost for {age:.2f} s: holding, landing "
                                   f"in {cfg.offboard_loss_land_s:g} s")
        if self._ground_land_pending and self._ground_lost_s is not None and \
                now_s - self._ground_lost_s > cfg.ground_loss_land_s:
            self._ground_land_pending = False
            if self.mode == Mode.HOLD and self.armed and self._state_valid:
                self.land(now_s)
                self._event("warning", "ground link loss: landing")
        if self.mode == Mode.HOLD and self._offboard_lost_s is not None and \
                now_s - self._offboard_lost_s > cfg.offboard_loss_land_s:
            self._offboard_lost_s = None
            if self.armed and self._state_valid:
                self.land(now_s)
                self._event("warning", "offboard loss: landing")
        if not self.armed:
            return
        # Completions.
        if self.mode == Mode.TAKEOFF and self._takeoff is not None:
            target, t0, dur = self._takeoff
            err = float(np.linalg.norm(self._pos() - target))
            if now_s - t0 >= dur and (err < cfg.arrive_radius_m or now_s - t0 > dur + 5.0):
                queued, self._after_takeoff = self._after_takeoff, None
                self._enter_hold(now_s, target)
                self._event("info", f"takeoff complete at {-(target[2] - cfg.ground_z_ned_m):.1f}"
                                    " m: holding")
                if queued is not None:
                    d = self.fly_trajectory(now_s, *queued)
                    if not d.accepted:
                        self._event("warning", d.reason)
        if self.mode == Mode.LAND and self._landed_since_s is not None and \
                now_s - self._landed_since_s >= cfg.land_disarm_s:
            self._disarm(now_s, "landed: disarmed")
            return
        if self.mode == Mode.TRAJECTORY and self._traj is not None:
            tr = self._traj
            frac = (now_s - tr.ref.t_start_s) / tr.duration_s
            while tr.next_milestone < 100 and frac * 100 >= tr.next_milestone:
                self._event("info", f"trajectory {tr.key[0]}: {tr.next_milestone} %")
                tr.next_milestone += 25
            if frac >= 1.0:
                if tr.then_land:
                    self._event("info", f"trajectory {tr.key[0]} finished: landing")
                    self.land(now_s)
                else:
                    self._event("info", f"trajectory {tr.key[0]} finished: holding")
                    self._enter_hold(now_s)
        if self._ground_idle() and self._landed_since_s is not None and \
                now_s - self._landed_since_s >= cfg.idle_disarm_s:
            self._disarm(now_s, f"auto-disarm: idle on the ground for {cfg.idle_disarm_s:g} s")

    def guidance(self, now_s: float) -> Guidance:
        if not self.armed:
            return Guidance(OFF)
        if self.mode == Mode.FAILSAFE:
            return Guidance(FAILSAFE_TRIM)
        if not self._state_valid or self._ref is None:
            return Guidance(HOLD_LAST)
        if self._ground_idle():
            return Guidance(GROUND_IDLE)
        return Guidance(CONTROL, self._ref, self._ref_version)
