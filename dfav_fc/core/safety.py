"""Setpoint validation against the flight envelope and geofence. Pure.

Why here and not in the MAVLink adapter: every way of asking the vehicle to go somewhere
(offboard setpoints, take-off altitude, go-to, named trajectories) must pass the same checks,
and the commander must be testable without sockets. A refusal carries a human-readable
reason, which the ground link sends back as STATUSTEXT.

Geofence: a box around home in the local NED frame, |north|, |east| <= max_horizontal_m,
altitude above home (-down) in [min_altitude_m, max_altitude_m]. Envelope: speed (norm of
the NED velocity), acceleration and yaw rate limits.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from dfav_fc.core.reference import Trajectory


@dataclass(frozen=True)
class Envelope:
    max_horizontal_m: float = 500.0
    max_altitude_m: float = 120.0
    min_altitude_m: float = 0.0          # home is on the ground; setpoints below it refused
    max_speed_m_s: float = 15.0
    max_accel_m_s2: float = 10.0
    max_yaw_rate_rad_s: float = 3.0

    def __post_init__(self) -> None:
        for name in ("max_horizontal_m", "max_altitude_m", "max_speed_m_s", "max_accel_m_s2",
                     "max_yaw_rate_rad_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"Envelope.{name} must be finite and > 0, got {v}")
        if not (math.isfinite(self.min_altitude_m) and self.min_altitude_m < self.max_altitude_m):
            raise ValueError("Envelope.min_altitude_m must be finite and < max_altitude_m")


@dataclass(frozen=True)
class OffboardSetpoint:
    """One decoded SET_POSITION_TARGET_LOCAL_NED (None = field ignored by its type_mask)."""

    pos_ned_m: tuple[float, float, float] | None = None
    vel_ned_m_s: tuple[float, float, float] | None = None
    acc_ned_m_s2: tuple[float, float, float] | None = None
    yaw_rad: float | None = None
    yaw_rate_rad_s: float | None = None

    @property
    def kind(self) -> str:
        parts = [n for n, v in (("pos", self.pos_ned_m), ("vel", self.vel_ned_m_s),
                                ("acc", self.acc_ned_m_s2)) if v is not None]
        return "+".join(parts) or "none"


def _vec_finite(v: tuple[float, ...]) -> bool:
    return len(v) == 3 and all(isinstance(c, int | float) and math.isfinite(c) for c in v)


def check_position(pos_ned_m: tuple[float, float, float], env: Envelope) -> str:
    """'' if inside the geofence, else the reason."""
    if not _vec_finite(tuple(pos_ned_m)):
        return f"position {pos_ned_m} is not finite"
    n, e, d = (float(c) for c in pos_ned_m)
    if abs(n) > env.max_horizontal_m or abs(e) > env.max_horizontal_m:
        return (f"position N {n:.1f} E {e:.1f} m outside the geofence "
                f"(|N|, |E| <= {env.max_horizontal_m:g} m)")
    alt = -d
    if alt > env.max_altitude_m:
        return f"altitude {alt:.1f} m above the geofence ceiling {env.max_altitude_m:g} m"
    if alt < env.min_altitude_m - 1e-6:
        return f"altitude {alt:.1f} m below the floor {env.min_altitude_m:g} m"
    return ""


def fence_excess_m(pos_ned_m: tuple[float, float, float], env: Envelope) -> float:
    """How far (m) the position is beyond the fence's sides or ceiling; negative = inside by
    that much. The floor does not count: at or below it the vehicle is on the ground."""
    n, e, d = (float(c) for c in pos_ned_m)
    return max(abs(n) - env.max_horizontal_m, abs(e) - env.max_horizontal_m,
               -d - env.max_altitude_m)


MAX_ABS_YAW_RAD = 1.0e3    # a yaw beyond this is garbage, not a heading (wrapped otherwise)


def check_yaw(yaw_rad: float) -> str:
    """'' if ``yaw_rad`` is a usable heading (finite, within +-MAX_ABS_YAW_RAD), else why."""
    if not (isinstance(yaw_rad, int | float) and math.isfinite(yaw_rad)):
        return "yaw is not finite"
    if abs(yaw_rad) > MAX_ABS_YAW_RAD:
        return f"yaw {yaw_rad:.3g} rad outside +-{MAX_ABS_YAW_RAD:g} rad"
    return ""


def wrap_yaw_near(yaw_rad: float, ref_rad: float) -> float:
    """``yaw_rad`` moved by whole turns to within pi of ``ref_rad``: the short way round."""
    return ref_rad + (yaw_rad - ref_rad + math.pi) % (2 * math.pi) - math.pi


def check_setpoint(sp: OffboardSetpoint, env: Envelope) -> str:
    """'' if the setpoint may be flown, else the reason."""
    if sp.pos_ned_m is None and sp.vel_ned_m_s is None:
        return "setpoint has neither position nor velocity"
    if sp.pos_ned_m is not None:
        why = check_position(sp.pos_ned_m, env)
        if why:
            return why
    for name, v, lim, unit in (("velocity", sp.vel_ned_m_s, env.max_speed_m_s, "m/s"),
                               ("acceleration", sp.acc_ned_m_s2, env.max_accel_m_s2, "m/s^2")):
        if v is None:
            continue
        if not _vec_finite(tuple(v)):
            return f"{name} {v} is not finite"
        mag = math.sqrt(sum(c * c for c in v))
        if mag > lim:
            return f"{name} {mag:.1f} {unit} above the limit {lim:g} {unit}"
    if sp.yaw_rad is not None:
        why = check_yaw(sp.yaw_rad)
        if why:
            return why
    if sp.yaw_rate_rad_s is not None:
        if not math.isfinite(sp.yaw_rate_rad_s):
            return "yaw rate is not finite"
        if abs(sp.yaw_rate_rad_s) > env.max_yaw_rate_rad_s:
            return (f"yaw rate {sp.yaw_rate_rad_s:.2f} rad/s above the limit "
                    f"{env.max_yaw_rate_rad_s:g} rad/s")
    return ""


def check_trajectory(traj: Trajectory, offset_ned_m: np.ndarray, duration_s: float,
                     env: Envelope, dt_s: float = 0.1) -> str:
    """'' if every sample of the shifted trajectory is inside the geofence and speed limit."""
    t = np.arange(0.0, duration_s + 1e-9, dt_s)
    s = traj.sample_many(t)   # type: ignore[attr-defined]
    pos = np.asarray(s.pos_ned_m) + np.asarray(offset_ned_m, dtype=float)
    for k in range(len(t)):
        why = check_position((float(pos[k, 0]), float(pos[k, 1]), float(pos[k, 2])), env)
        if why:
            return f"trajectory leaves the geofence at t={t[k]:.1f} s: {why}"
    speed = np.linalg.norm(np.asarray(s.vel_ned_m_s), axis=1)
    if not np.all(np.isfinite(speed)):
        return "trajectory has non-finite velocity"
    k = int(np.argmax(speed))
    if speed[k] > env.max_speed_m_s:
        return (f"trajectory speed {speed[k]:.1f} m/s at t={t[k]:.1f} s above the limit "
                f"{env.max_speed_m_s:g} m/s")
    return ""


def clamp_to_geofence(pos_ned_m: np.ndarray, env: Envelope) -> np.ndarray:
    """Extrapolated references (velocity setpoints) stop at the fence instead of leaving it."""
    p = np.array(pos_ned_m, dtype=float)
    p[..., 0] = np.clip(p[..., 0], -env.max_horizontal_m, env.max_horizontal_m)
    p[..., 1] = np.clip(p[..., 1], -env.max_horizontal_m, env.max_horizontal_m)
    p[..., 2] = np.clip(p[..., 2], -env.max_altitude_m, -env.min_altitude_m)
    return p
