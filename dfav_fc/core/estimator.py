"""The 12-state estimate the control loop needs, from the vehicle's sensor messages. Pure.

Why a module of its own: the vehicle reports its state piecewise (position 50 Hz, attitude
50 Hz, IMU 100 Hz), each with its own stamp and possibly missing, late, repeated or garbage;
the controller wants one consistent ``x = [pos NED (m), vel NED (m/s), (phi, theta, psi) ZYX
(rad), (p, q, r) FRD (rad/s)]`` at the control instant, or an honest "no state".

Sources, per quantity (every stamp is vehicle time in microseconds):

* position and velocity: ``LOCAL_POSITION_NED``, predicted to the query time with its
  velocity and the newest accelerometer sample (rotated to NED, gravity added): the newest
  sample is up to one sample period old at a control instant (20 Hz control on 50 Hz
  positions: 10 ms old every other step). Holding the velocity instead gave the
  disturbance observer, whose estimate is its gain times the measured velocity plus an
  integral, a 10 Hz sawtooth (0.07 m/s^2 rms step to step, against 0.001 predicted), and
  cost the observer's controllers 9-16 % of their tracking error (docs/results.md);
* attitude: ``ATTITUDE_QUATERNION`` while one is fresh; otherwise a complementary filter
  (Mahony form): gyro integration, tilt pulled toward the gravity direction the accelerometer
  implies (acceleration-compensated with the derivative of the reported velocity, and used
  only while it is close to 1 g), heading pulled toward the magnetometer. The filter runs all
  the time and is re-seeded from every accepted quaternion, so losing the quaternion stream
  switches sources without a jump;
* body rates: the newest gyro, else the quaternion message's rates.

Input hygiene, per message kind: a sample is rejected and counted if a used field is NaN/Inf
or implausible (bounds in :class:`EstimatorConfig`), its stamp equals the last accepted one
(duplicate), is older (reordered) or jumps more than ``max_stamp_jump_s`` ahead (jump).

Innovation gates (in the spirit of PX4 EKF2's ``EKF2_GPS_P_GATE``/``_V_GATE``, with fixed
bounds instead of a covariance): a position sample is refused (``position_innovation``) when
it is farther than ``position_gate_m + 0.5 gate_accel_m_s2 dt^2`` from the last accepted one
predicted with its velocity, and a velocity sample (``velocity_innovation``) when it differs
by more than ``velocity_gate_m_s + gate_accel_m_s2 dt``. A refused sample does not refresh
the position, so gates that keep refusing make the state stale: the estimate turns invalid
after ``max_position_age_s`` and the commander's state-loss failsafe fires after its timeout.
Samples that are refused but consistent among themselves for ``gate_reanchor_s`` (longer than
the state-loss timeout: the vehicle's own estimate really moved, e.g. an EKF reset) re-anchor
the estimate on them (``position_reanchors``).

Vehicle time, and how a jump is told from a restart (the documented rule):

* a stamp more than ``max_stamp_jump_s`` (1 s) ahead of the last accepted one, or older than
  it, is refused; so is a position or attitude stamp more than ``max_lead_s`` ahead of the
  newest IMU stamp, and a gate-refused sample does not advance its stream's stamp. One such
  stamp (a glitch, a forgery) changes nothing;
* a restart is ``timeline_reset_count`` consecutive refused IMU stamps that advance
  consistently (each 0 < step <= 1 s after the previous): a restarted vehicle whose clock
  went back (or jumped) and then runs on. Then the estimator resets onto the new timeline.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass

import numpy as np

from dfav_fc.core.frames import (
    cross3,
    euler_zyx_from_quat,
    quat_from_euler_zyx,
    rotation_from_quat,
)

G_M_S2 = 9.80665
NX = 12


@dataclass(frozen=True)
class EstimatorConfig:
    max_position_age_s: float = 0.1       # older: no position, no state
    max_attitude_age_s: float = 0.1       # quaternion older: the filter takes over
    max_imu_age_s: float = 0.1            # gyro/filter older: no attitude from the IMU
    tilt_time_constant_s: float = 1.0     # accelerometer tilt correction (Mahony Kp = 1/tau)
    heading_time_constant_s: float = 3.0  # magnetometer heading correction
    accel_gate_m_s2: float = 2.0          # use the accelerometer only if | |g_body| - g | < gate
    accel_lowpass_s: float = 0.1          # low-pass of the velocity derivative (compensation)
    mag_earth_ned_gauss: tuple[float, float, float] = (0.21, 0.0, 0.43)
    max_stamp_jump_s: float = 1.0        # a stamp further ahead is a jump (refused)
    timeline_reset_count: int = 20
    max_accel_m_s2: float = 160.0         # plausibility bounds (per component)
    max_gyro_rad_s: float = 35.0
    max_mag_gauss: float = 16.0
    max_position_m: float = 1.0e5
    max_velocity_m_s: float = 200.0
    position_gate_m: float = 3.0          # innovation gates (see the module doc)
    velocity_gate_m_s: float = 3.0
    gate_accel_m_s2: float = 30.0         # gates grow with the time since the last sample
    gate_reanchor_s: float = 1.0          # consistent refused samples this long: re-anchor
    max_lead_s: float = 0.2               # position/attitude stamps ahead of the IMU: refused
    position_filter_s: float = 0.05       # velocity-aided position filter; 0 = raw samples

    def __post_init__(self) -> None:
        for name in ("max_position_age_s", "max_attitude_age_s", "max_imu_age_s",
                     "tilt_time_constant_s", "heading_time_constant_s", "accel_gate_m_s2",
                     "accel_lowpass_s", "max_stamp_jump_s", "max_accel_m_s2", "max_gyro_rad_s",
                     "max_mag_gauss", "max_position_m", "max_velocity_m_s",
                     "position_gate_m", "velocity_gate_m_s", "gate_accel_m_s2",
                     "gate_reanchor_s", "max_lead_s"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"EstimatorConfig.{name} must be finite and > 0, got {v!r}")
        if not (math.isfinite(self.position_filter_s) and 0 <= self.position_filter_s <= 1):
            raise ValueError(f"EstimatorConfig.position_filter_s must be in [0, 1] s, got "
                             f"{self.position_filter_s!r}")
        if self.timeline_reset_count < 2:
            raise ValueError("timeline_reset_count must be >= 2")
        if not np.isfinite(self.mag_earth_ned_gauss).all():
            raise ValueError("mag_earth_ned_gauss must be finite")


@dataclass(frozen=True)
class StateEstimate:
    t_us: int
    x: np.ndarray          # (12,), finite; meaningful only if valid
    valid: bool
    reason: str            # why not valid ('' if valid)
    attitude_source: str   # 'quaternion' | 'filter' | 'none'
    position_age_s: float
    imu_age_s: float


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array([aw * bw - ax * bx - ay * by - az * bz,
                     aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw])


def _finite(values: tuple[float, ...]) -> bool:
    return all(math.isfinite(v) for v in values)


class _Stamps:
    """Accept strictly increasing stamps; classify the others."""

    def __init__(self, max_jump_us: int) -> None:
        self.last: int | None = None
        self.max_jump_us = max_jump_us

    def check(self, t_us: int) -> str:
        if self.last is None:
            return ""
        if t_us == self.last:
            return "duplicate"
        if t_us < self.last:
            return "reordered"
        if t_us - self.last > self.max_jump_us:
            return "jump"
        return ""


class Estimator:
    """Feed it ``on_*`` with decoded message fields; ask ``estimate(t_us)``."""

    def __init__(self, config: EstimatorConfig | None = None) -> None:
        self.config = config or EstimatorConfig()
        self.rejected: Counter[str] = Counter()
        self.accepted: Counter[str] = Counter()
        self.timeline_resets = 0
        self.position_reanchors = 0
        self.last_innovation_m = 0.0     # of the last position sample checked by the gates
        self.last_rejection = ""         # e.g. "position innovation 1000.0 m > gate 3.0 m"
        b = np.asarray(self.config.mag_earth_ned_gauss, dtype=float)
        self._mag_declination_rad = math.atan2(b[1], b[0])
        self.reset()

    def reset(self) -> None:
        jump = int(self.config.max_stamp_jump_s * 1e6)
        self._stamps = {k: _Stamps(jump) for k in ("imu", "position", "attitude")}
        self._pos: tuple[int, np.ndarray, np.ndarray] | None = None   # (t, pos, vel)
        self._att: tuple[int, np.ndarray, np.ndarray] | None = None   # (t, quat, rates)
        self._att_euler: tuple[object, np.ndarray] = (None, np.zeros(3))  # (_att, its Euler)
        self._imu_t: int | None = None
        self._gyro = np.zeros(3)
        self._accel_frd = np.zeros(3)              # newest accepted specific force (FRD)
        self._q_filter: np.ndarray | None = None   # complementary filter, body->NED
        self._acc_ned = np.zeros(3)                # low-passed d/dt of the reported velocity
        self._acc_t: int | None = None
        self._candidate: tuple[int, int] | None = None   # (last stamp, count) of a new timeline
        # Gate-refused samples consistent among themselves: (first t, last t, pos, vel).
        self._gated: tuple[int, int, np.ndarray, np.ndarray] | None = None

    # ------------------------------------------------------------------ inputs
    def _stamp_ok(self, kind: str, t_us: int) -> bool:
        why = self._stamps[kind].check(t_us)
        imu = self._stamps["imu"].last
        if kind != "imu" and imu is not None and why in ("", "jump"):
            # The IMU timeline is the vehicle's clock: a position or attitude stamp is judged
            # against it (a gap in its own stream, e.g. while gated, is no jump).
            why = "ahead" if t_us - imu > self.config.max_lead_s * 1e6 else ""
        if why:
            self.rejected[f"{kind}_{why}"] += 1
            if kind == "imu":
                self._maybe_new_timeline(t_us)
            return False
        return True

    def _maybe_new_timeline(self, t_us: int) -> None:
        """A restarted vehicle: many rejected IMU stamps that advance consistently."""
        c = self._candidate
        step_max = int(1e6)
        if c is not None and 0 < t_us - c[0] <= step_max:
            self._candidate = (t_us, c[1] + 1)
        else:
            self._candidate = (t_us, 1)
        if self._candidate[1] >= self.config.timeline_reset_count:
            self.timeline_resets += 1
            self.reset()
            self._stamps["imu"].last = t_us

    def _reject(self, kind: str, why: str) -> bool:
        self.rejected[f"{kind}_{why}"] += 1
        return False

    def on_highres_imu(self, t_us: int, accel_frd_m_s2: tuple[float, float, float],
                       gyro_frd_rad_s: tuple[float, float, float],
                       mag_frd_gauss: tuple[float, float, float] | None = None) -> bool:
        cfg = self.config
        t_us = int(t_us)
        if not _finite(tuple(accel_frd_m_s2) + tuple(gyro_frd_rad_s)):
            return self._reject("imu", "non_finite")
        if (max(abs(v) for v in accel_frd_m_s2) > cfg.max_accel_m_s2
                or max(abs(v) for v in gyro_frd_rad_s) > cfg.max_gyro_rad_s):
            return self._reject("imu", "implausible")
        mag = None
        if mag_frd_gauss is not None and _finite(tuple(mag_frd_gauss)) and \
                max(abs(v) for v in mag_frd_gauss) <= cfg.max_mag_gauss and \
                any(v != 0.0 for v in mag_frd_gauss):
            mag = np.asarray(mag_frd_gauss, dtype=float)
        if not self._stamp_ok("imu", t_us):
            return False
        self._candidate = None
        acc = np.asarray(accel_frd_m_s2, dtype=float)
        gyro = np.asarray(gyro_frd_rad_s, dtype=float)
        prev_t = self._imu_t
        self._stamps["imu"].last = t_us
        self._imu_t = t_us
        self._gyro = gyro
        self._accel_frd = acc
        if self._q_filter is None:
            self._q_filter = self._initial_attitude(acc, mag)
        elif prev_t is not None:
            self._propagate(min((t_us - prev_t) * 1e-6, 0.1), gyro, acc, mag)
        self.accepted["imu"] += 1
        return True

    def on_local_position_ned(self, t_us: int, pos_ned_m: tuple[float, float, float],
                              vel_ned_m_s: tuple[float, float, float]) -> bool:
        cfg = self.config
        t_us = int(t_us)
        if not _finite(tuple(pos_ned_m) + tuple(vel_ned_m_s)):
            return self._reject("position", "non_finite")
        if (max(abs(v) for v in pos_ned_m) > cfg.max_position_m
                or max(abs(v) for v in vel_ned_m_s) > cfg.max_velocity_m_s):
            return self._reject("position", "implausible")
        if not self._stamp_ok("position", t_us):
            return False
        pos = np.asarray(pos_ned_m, dtype=float)
        vel = np.asarray(vel_ned_m_s, dtype=float)
        why = self._gate(t_us, pos, vel)
        if why:     # its stamp is not taken: a forged future stamp must not block the rest
            self.rejected[why] += 1
            return False
        self._stamps["position"].last = t_us
        if self._pos is not None and self._acc_t is not None:
            dt = (t_us - self._pos[0]) * 1e-6
            if 0 < dt <= 0.2:
                a = (vel - self._pos[2]) / dt
                k = dt / (cfg.accel_lowpass_s + dt)
                self._acc_ned = self._acc_ned + k * (a - self._acc_ned)
            else:
                self._acc_ned = np.zeros(3)
        self._acc_t = t_us
        self._pos = (t_us, self._filtered(t_us, pos, vel), vel)
        self.accepted["position"] += 1
        return True

    def _filtered(self, t_us: int, pos: np.ndarray, vel: np.ndarray) -> np.ndarray:
        """The position sample through a velocity-aided complementary filter: the last
        estimate carried forward with the mean of the two velocities (exact for a constant
        acceleration: no lag on a manoeuvre), pulled toward the sample with the time constant
        ``position_filter_s``. The samples' white noise (1 cm in the simulator) reaches the
        controller reduced to ~45 %; the velocities' noise, integrated, adds ~0.1 mm."""
        tau = self.config.position_filter_s
        if self._pos is None or tau <= 0:
            return pos
        dt = (t_us - self._pos[0]) * 1e-6
        if not 0 < dt <= self.config.max_position_age_s:
            return pos
        pred = self._pos[1] + 0.5 * (self._pos[2] + vel) * dt
        return pred + dt / (tau + dt) * (pos - pred)

    def _innovation(self, ref: tuple[int, np.ndarray, np.ndarray], t_us: int, pos: np.ndarray,
                    vel: np.ndarray) -> tuple[str, float]:
        """'' or the gate a sample fails against ``ref`` (t, pos, vel); and the innovation."""
        cfg = self.config
        dt = max(0.0, (t_us - ref[0]) * 1e-6)
        d_pos = float(np.linalg.norm(pos - (ref[1] + ref[2] * dt)))
        gate_pos = cfg.position_gate_m + 0.5 * cfg.gate_accel_m_s2 * dt * dt
        if d_pos > gate_pos:
            return f"position innovation {d_pos:.1f} m > gate {gate_pos:.1f} m", d_pos
        d_vel = float(np.linalg.norm(vel - ref[2]))
        gate_vel = cfg.velocity_gate_m_s + cfg.gate_accel_m_s2 * dt
        if d_vel > gate_vel:
            return f"velocity innovation {d_vel:.1f} m/s > gate {gate_vel:.1f} m/s", d_pos
        return "", d_pos

    def _gate(self, t_us: int, pos: np.ndarray, vel: np.ndarray) -> str:
        """'' to accept the sample, else the rejection counter name (see the module doc)."""
        if self._pos is None:
            return ""
        why, self.last_innovation_m = self._innovation(self._pos, t_us, pos, vel)
        if not why:
            self._gated = None
            return ""
        self.last_rejection = why
        g = self._gated
        if g is not None and not self._innovation((g[1], g[2], g[3]), t_us, pos, vel)[0]:
            self._gated = (g[0], t_us, pos, vel)
            if (t_us - g[0]) * 1e-6 >= self.config.gate_reanchor_s:
                self.position_reanchors += 1
                self._gated = None
                self._pos = None                     # the new track: accepted from here
                self._acc_ned = np.zeros(3)
                return ""
        else:
            self._gated = (t_us, t_us, pos, vel)
        return "position_innovation" if why.startswith("position") else "velocity_innovation"

    def on_attitude_quaternion(self, t_us: int, quat_wxyz: tuple[float, float, float, float],
                               rates_frd_rad_s: tuple[float, float, float]) -> bool:
        cfg = self.config
        t_us = int(t_us)
        if not _finite(tuple(quat_wxyz) + tuple(rates_frd_rad_s)):
            return self._reject("attitude", "non_finite")
        q = np.asarray(quat_wxyz, dtype=float)
        norm = float(np.linalg.norm(q))
        if not 0.5 <= norm <= 1.5 or max(abs(v) for v in rates_frd_rad_s) > cfg.max_gyro_rad_s:
            return self._reject("attitude", "implausible")
        if not self._stamp_ok("attitude", t_us):
            return False
        self._stamps["attitude"].last = t_us
        q = q / norm
        self._att = (t_us, q, np.asarray(rates_frd_rad_s, dtype=float))
        self._q_filter = q.copy()   # bumpless switch to the filter if quaternions stop
        self.accepted["attitude"] += 1
        return True

    # ------------------------------------------------------------------ filter
    def _initial_attitude(self, acc: np.ndarray, mag: np.ndarray | None) -> np.ndarray:
        g_body = -acc   # at rest the specific force is -g along body down
        phi = math.atan2(g_body[1], g_body[2])
        theta = math.atan2(-g_body[0], math.hypot(g_body[1], g_body[2]))
        psi = 0.0
        if mag is not None:
            q_tilt = quat_from_euler_zyx(phi, theta, 0.0)
            m_level = rotation_from_quat(q_tilt) @ mag
            psi = math.atan2(-m_level[1], m_level[0]) + self._mag_declination_rad
        return np.asarray(quat_from_euler_zyx(phi, theta, psi), dtype=float)

    def _propagate(self, dt: float, gyro: np.ndarray, acc: np.ndarray,
                   mag: np.ndarray | None) -> None:
        cfg = self.config
        q = self._q_filter
        assert q is not None
        r_nb = rotation_from_quat(q)
        omega = gyro.copy()
        # Tilt: gravity in the body from the accelerometer, compensated by the NED accel.
        g_body = r_nb.T @ self._acc_ned - acc
        g_norm = float(np.linalg.norm(g_body))
        if abs(g_norm - G_M_S2) < cfg.accel_gate_m_s2:
            d_meas = g_body / g_norm
            d_hat = r_nb.T @ np.array([0.0, 0.0, 1.0])
            omega += cross3(d_meas, d_hat) / cfg.tilt_time_constant_s
        if mag is not None:
            m_ned = r_nb @ mag
            heading_err = (math.atan2(m_ned[1], m_ned[0]) - self._mag_declination_rad)
            heading_err = (heading_err + math.pi) % (2 * math.pi) - math.pi
            # Rotate about NED down only, so the magnetometer never tilts the estimate.
            omega -= r_nb.T @ np.array([0.0, 0.0, heading_err]) / cfg.heading_time_constant_s
        half = 0.5 * omega * dt
        angle = float(np.linalg.norm(half))
        if angle > 1e-12:
            dq = np.concatenate([[math.cos(angle)], math.sin(angle) * half / angle])
        else:
            dq = np.array([1.0, *half])
        q = _quat_mul(q, dq)
        self._q_filter = q / np.linalg.norm(q)

    # ------------------------------------------------------------------ output
    @property
    def latest_stamp_us(self) -> int | None:
        """The newest accepted stamp of any kind (the vehicle's "now" as far as we know)."""
        stamps = [s.last for s in self._stamps.values() if s.last is not None]
        return max(stamps) if stamps else None

    def _accel_ned(self, quat_wxyz: np.ndarray | None, imu_fresh: bool) -> np.ndarray:
        """The vehicle's acceleration in NED from the newest accelerometer sample and the
        attitude (zero without a fresh IMU sample or an attitude: then the position is
        predicted with the velocity alone). Its norm is clipped to ``gate_accel_m_s2``, the
        estimator's bound on a real vehicle's acceleration: one glitched or forged IMU
        sample (up to the 160 m/s^2 plausibility bound) moves the predicted velocity by at
        most 30 m/s^2 x the sample's age (0.3 m/s at 10 ms), not 1.6 m/s."""
        if quat_wxyz is None or not imu_fresh:
            return np.zeros(3)
        a = rotation_from_quat(quat_wxyz) @ self._accel_frd
        a[2] += G_M_S2
        n = float(np.linalg.norm(a))
        bound = self.config.gate_accel_m_s2
        return a * (bound / n) if n > bound else a

    def estimate(self, t_us: int) -> StateEstimate:
        """The state at vehicle time ``t_us`` (position and velocity predicted with the
        newest acceleration, see the module doc)."""
        cfg = self.config
        t_us = int(t_us)
        x = np.zeros(NX)
        reasons = []
        pos_age = imu_age = math.inf
        if self._imu_t is not None:
            imu_age = (t_us - self._imu_t) * 1e-6
        imu_fresh = self._imu_t is not None and -cfg.max_imu_age_s <= imu_age <= cfg.max_imu_age_s
        att_fresh = self._att is not None and \
            abs(t_us - self._att[0]) * 1e-6 <= cfg.max_attitude_age_s
        if self._pos is None:
            reasons.append("no position")
        else:
            pos_age = (t_us - self._pos[0]) * 1e-6
            if pos_age > cfg.max_position_age_s or pos_age < -cfg.max_position_age_s:
                reasons.append(f"position {pos_age:.2f} s old")
            age = max(pos_age, 0.0)
            q = self._att[1] if att_fresh else self._q_filter
            a = self._accel_ned(q, imu_fresh) if age > 0 else np.zeros(3)
            x[0:3] = self._pos[1] + self._pos[2] * age + 0.5 * a * age * age
            x[3:6] = self._pos[2] + a * age
        source = "none"
        if att_fresh:
            source = "quaternion"
            if self._att_euler[0] is not self._att:   # once per attitude message: the
                # IMU's samples and the control step between two of them share it
                self._att_euler = (self._att, euler_zyx_from_quat(self._att[1]))
            x[6:9] = self._att_euler[1]
            x[9:12] = self._gyro if imu_fresh else self._att[2]
        elif self._q_filter is not None and imu_fresh:
            source = "filter"
            x[6:9] = euler_zyx_from_quat(self._q_filter)
            x[9:12] = self._gyro
        else:
            reasons.append("no attitude")
        if not np.isfinite(x).all():
            reasons.append("non-finite estimate")
            x = np.nan_to_num(x, nan=0.0, posinf=0.0, neginf=0.0)
        return StateEstimate(t_us, x, not reasons, "; ".join(reasons), source, pos_age, imu_age)

    def attitude_time_us(self) -> int | None:
        """The vehicle time the attitude part of ``estimate`` describes: the newest
        quaternion's, else (the filter) the newest IMU sample's. Attitude and rates are
        not predicted to a later query (position and velocity are), so a realtime
        controller that asks later gets them this old (``FlightStack._control_state``)."""
        if self._att is not None:
            return int(self._att[0])
        return None if self._imu_t is None else int(self._imu_t)

    def stats(self) -> dict:
        return {"accepted": dict(self.accepted), "rejected": dict(self.rejected),
                "rejected_total": sum(self.rejected.values()),
                "timeline_resets": self.timeline_resets,
                "position_reanchors": self.position_reanchors,
                "last_rejection": self.last_rejection}
