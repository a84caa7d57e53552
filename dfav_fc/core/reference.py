"""Reference trajectories of the paper (Sec. 4.1) and their flat state/input references.

Why this module exists: the MPC tracks a full 12-state reference, but the paper only gives
positions. Position, yaw and their analytic derivatives (up to jerk) are the flat outputs of
the thrust-vectoring point mass, so attitude, body rates and thrust follow in closed form
(no numerical differentiation, so the preview over a horizon is exact and cheap).

The paper's altitude ``xi_z`` points up; everything here is NED (``down = -altitude``).
Each trajectory exists in two forms:

* ``printed``: the equations exactly as printed (Eqs. 65, 66 and the SLF description). They
  break the paper's own limits (|phi|, |theta| <= pi/4, thrust, speed): ``5 cos(2t)`` needs
  20 m/s^2 sideways (~64 deg bank or worse) and the helix climbs at 50 m/s.
  :func:`feasibility_report` shows this.
* ``feasible``: the same shapes with amplitudes/rates chosen so the flat thrust stays
  <= 1.5 m g and the tilt <= 25 deg with margin.

Flatness sign conventions (derived for NED/FRD with thrust along -z_body), see
:func:`flat_state_input`.
"""

from __future__ import annotations

import dataclasses
import math
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any, ClassVar, Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt

from dfav_fc.core.frames import GIMBAL_LOCK_COS_EPS

FloatArray = npt.NDArray[np.float64]

FORMS: tuple[str, ...] = ("printed", "feasible")
E3_NED = np.array([0.0, 0.0, 1.0])  # NED down axis, the direction of gravity

# Specific-force magnitude (m/s^2) below which thrust ~ 0: attitude is undefined (free fall).
_MIN_SPECIFIC_FORCE_M_S2 = 1e-6
# Minimum z_body . down: below it thrust has no upward component and ZYX yaw flips.
_MIN_Z_BODY_DOWN = 1e-6


# --------------------------------------------------------------------------- samples


@dataclass(frozen=True)
class TrajectorySample:
    """Flat outputs and their derivatives at one time (shape (3,)) or n times (shape (n, 3)).

    Arrays are copied and made read-only so a sample can be shared without defensive copies.
    ``yaw_rad`` / ``yaw_rate_rad_s`` are scalars (0-d) or shape (n,).
    """

    pos_ned_m: FloatArray
    vel_ned_m_s: FloatArray
    acc_ned_m_s2: FloatArray
    jerk_ned_m_s3: FloatArray
    yaw_rad: FloatArray
    yaw_rate_rad_s: FloatArray

    def __post_init__(self) -> None:
        vecs = ("pos_ned_m", "vel_ned_m_s", "acc_ned_m_s2", "jerk_ned_m_s3")
        shape = np.shape(self.pos_ned_m)
        if len(shape) not in (1, 2) or shape[-1] != 3:
            raise ValueError(f"pos_ned_m must have shape (3,) or (n, 3), got {shape}")
        for name in (*vecs, "yaw_rad", "yaw_rate_rad_s"):
            arr = np.array(getattr(self, name), dtype=float)
            expected = shape if name in vecs else shape[:-1]
            if arr.shape != expected:
                raise ValueError(f"{name} must have shape {expected}, got {arr.shape}")
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    @property
    def is_batch(self) -> bool:
        """True for samples produced by ``sample_many`` (leading time axis)."""
        return self.pos_ned_m.ndim == 2


# --------------------------------------------------------------------------- validation


def _finite(name: str, value: Any) -> float:
    try:
        out = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a real number, got {value!r}") from None
    if not math.isfinite(out):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return out


def _positive(name: str, value: Any) -> float:
    out = _finite(name, value)
    if out <= 0.0:
        raise ValueError(f"{name} must be > 0, got {value!r}")
    return out


def _non_negative(name: str, value: Any) -> float:
    out = _finite(name, value)
    if out < 0.0:
        raise ValueError(f"{name} must be >= 0, got {value!r}")
    return out


def _check_form(form: str) -> str:
    if form not in FORMS:
        raise ValueError(f"unknown form {form!r}; expected one of {FORMS}")
    return form


# --------------------------------------------------------------------------- configs


@dataclass(frozen=True)
class TakeoffBankTurnConfig:
    """Eq. 65: x = A_n sin(w t), y = A_e cos(w t), altitude = h_final - dh exp(-t / tau).

    Printed (paper): A_n=1, A_e=5, w=2, h_final=50, dh=1, tau=1/3 s. Its ``5 cos(2t)`` needs
    20 m/s^2 sideways and ``exp(-3t)`` starts with 9 m/s^2 downward (near free fall), so the
    bank is ~88 deg at t=0. Feasible: A_e=2, w=0.8 (1.3 m/s^2) and tau=1 s (1 m/s^2).
    """

    amp_north_m: float
    amp_east_m: float
    omega_rad_s: float
    alt_final_m: float
    alt_rise_m: float
    tau_s: float
    yaw_rad: float = 0.0

    def __post_init__(self) -> None:
        _non_negative("amp_north_m", self.amp_north_m)
        _non_negative("amp_east_m", self.amp_east_m)
        _positive("omega_rad_s", self.omega_rad_s)
        _finite("alt_final_m", self.alt_final_m)
        _finite("alt_rise_m", self.alt_rise_m)
        _positive("tau_s", self.tau_s)
        _finite("yaw_rad", self.yaw_rad)

    @classmethod
    def printed(cls) -> TakeoffBankTurnConfig:
        return cls(1.0, 5.0, 2.0, 50.0, 1.0, 1.0 / 3.0)

    @classmethod
    def feasible(cls) -> TakeoffBankTurnConfig:
        return cls(1.0, 2.0, 0.8, 50.0, 1.0, 1.0)


@dataclass(frozen=True)
class HelixConfig:
    """Eq. 66: x = A_n sin(w t), y = A_e cos(w t), altitude = c t - c_z cos(w t) + h0.

    Printed (paper, ``cos(-2t) = cos(2t)``): A_n=1, A_e=5, w=2, c=50 m/s, c_z=1, h0=0, i.e. a
    50 m/s climb starting 1 m below the origin. Feasible: A=1.5, w=0.8, c=0.5 m/s and h0=1 m
    so the helix starts at altitude 0 and never goes below it.
    """

    amp_north_m: float
    amp_east_m: float
    omega_rad_s: float
    climb_rate_m_s: float
    alt_osc_m: float
    alt_offset_m: float
    yaw_rad: float = 0.0

    def __post_init__(self) -> None:
        _non_negative("amp_north_m", self.amp_north_m)
        _non_negative("amp_east_m", self.amp_east_m)
        _positive("omega_rad_s", self.omega_rad_s)
        _finite("climb_rate_m_s", self.climb_rate_m_s)
        _finite("alt_osc_m", self.alt_osc_m)
        _finite("alt_offset_m", self.alt_offset_m)
        _finite("yaw_rad", self.yaw_rad)

    @classmethod
    def printed(cls) -> HelixConfig:
        return cls(1.0, 5.0, 2.0, 50.0, 1.0, 0.0)

    @classmethod
    def feasible(cls) -> HelixConfig:
        return cls(1.5, 1.5, 0.8, 0.5, 1.0, 1.0)


@dataclass(frozen=True)
class StraightLevelConfig:
    """SLF: constant ``speed_m_s`` along ``heading_rad`` (0 = north, yaw = heading), altitude
    ``h_t - (h_t - h_0) exp(-t / tau)``.

    Printed (paper): the reference is a constant 40 m altitude (h_0 = h_t = 40); the vehicle
    itself starts at 39 m, so the MPC sees a 1 m step. Feasible: the reference starts at the
    vehicle's 39 m and approaches 40 m with tau = 1 s (1 m/s^2 peak). The paper's forward
    speed is not used here; 10 m/s is this project's choice for both forms.
    """

    speed_m_s: float
    heading_rad: float
    alt_target_m: float
    alt_initial_m: float
    tau_s: float

    def __post_init__(self) -> None:
        _non_negative("speed_m_s", self.speed_m_s)
        _finite("heading_rad", self.heading_rad)
        _finite("alt_target_m", self.alt_target_m)
        _finite("alt_initial_m", self.alt_initial_m)
        _positive("tau_s", self.tau_s)

    @classmethod
    def printed(cls) -> StraightLevelConfig:
        return cls(10.0, 0.0, 40.0, 40.0, 1.0)

    @classmethod
    def feasible(cls) -> StraightLevelConfig:
        return cls(10.0, 0.0, 40.0, 39.0, 1.0)


# --------------------------------------------------------------------------- trajectories

def _sample_times(t_s: npt.ArrayLike) -> FloatArray:
    """Sample times as a finite 1-D array (what every ``sample_many`` accepts)."""
    t = np.atleast_1d(np.asarray(t_s, dtype=float))
    if t.ndim != 1 or not np.all(np.isfinite(t)):
        raise ValueError("t_s must be a finite scalar or 1-D array")
    return t


def _one_sample(traj: Trajectory, t_s: float) -> TrajectorySample:
    """``traj.sample(t_s)`` from its ``sample_many``: vectors (3,), scalar yaw."""
    many = traj.sample_many(np.array([_finite("t_s", t_s)]))
    return TrajectorySample(
        *(getattr(many, f.name)[0] for f in dataclasses.fields(TrajectorySample))
    )


@runtime_checkable
class Trajectory(Protocol):
    """What the MPC and the reports need from a reference: analytic flat outputs vs time."""

    name: str
    form: str
    duration_s: float

    def sample(self, t_s: float) -> TrajectorySample: ...

    def sample_many(self, t_s: npt.ArrayLike) -> TrajectorySample: ...


Derivs = tuple[FloatArray, FloatArray, FloatArray, FloatArray]


def _sin_derivs(amp: float, omega: float, t: FloatArray) -> Derivs:
    """amp sin(w t) and its first three time derivatives."""
    s, c = np.sin(omega * t), np.cos(omega * t)
    return amp * s, amp * omega * c, -amp * omega**2 * s, -amp * omega**3 * c


def _cos_derivs(amp: float, omega: float, t: FloatArray) -> Derivs:
    """amp cos(w t) and its first three time derivatives."""
    s, c = np.sin(omega * t), np.cos(omega * t)
    return amp * c, -amp * omega * s, -amp * omega**2 * c, amp * omega**3 * s


def _exp_approach_derivs(final: float, delta: float, tau: float, t: FloatArray) -> Derivs:
    """final - delta exp(-t / tau) and its first three time derivatives."""
    e = np.exp(-t / tau)
    return final - delta * e, delta / tau * e, -delta / tau**2 * e, delta / tau**3 * e


@dataclass(frozen=True)
class _AnalyticTrajectory(ABC):
    """Shared sampling: subclasses give north/east/altitude derivatives and yaw."""

    name: ClassVar[str]
    form: str = "feasible"
    duration_s: float = 10.0

    def __post_init__(self) -> None:
        _check_form(self.form)
        _positive("duration_s", self.duration_s)

    @abstractmethod
    def _north_east_alt(self, t: FloatArray) -> tuple[Derivs, Derivs, Derivs]:
        """(value, d1, d2, d3) for north, east and altitude at times ``t`` (shape (n,))."""

    @abstractmethod
    def _yaw(self, t: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Yaw (rad) and yaw rate (rad/s) at times ``t``."""

    def sample_many(self, t_s: npt.ArrayLike) -> TrajectorySample:
        """Samples at times ``t_s`` (any 1-D array, s): vectors (n, 3), yaw (n,).

        Times beyond ``duration_s`` (or before 0) evaluate the same analytic expression;
        ``duration_s`` only bounds reports and demos.
        """
        t = _sample_times(t_s)
        north, east, alt = self._north_east_alt(t)
        # NED: down = -altitude, for the value and every derivative.
        derivs = [np.stack([north[k], east[k], -alt[k]], axis=-1) for k in range(4)]
        yaw, yaw_rate = self._yaw(t)
        return TrajectorySample(*derivs, yaw_rad=yaw, yaw_rate_rad_s=yaw_rate)

    def sample(self, t_s: float) -> TrajectorySample:
        """Sample at one time ``t_s`` (s): vectors (3,), scalar yaw."""
        return _one_sample(self, t_s)


def _const_yaw(yaw_rad: float, t: FloatArray) -> tuple[FloatArray, FloatArray]:
    return np.full_like(t, yaw_rad), np.zeros_like(t)


@dataclass(frozen=True)
class TakeoffBankTurn(_AnalyticTrajectory):
    """Paper Eq. 65, take-off with a bank turn; see :class:`TakeoffBankTurnConfig`."""

    name: ClassVar[str] = "takeoff_bank_turn"
    config: TakeoffBankTurnConfig = field(default_factory=TakeoffBankTurnConfig.feasible)

    def _north_east_alt(self, t: FloatArray) -> tuple[Derivs, Derivs, Derivs]:
        c = self.config
        return (
            _sin_derivs(c.amp_north_m, c.omega_rad_s, t),
            _cos_derivs(c.amp_east_m, c.omega_rad_s, t),
            _exp_approach_derivs(c.alt_final_m, c.alt_rise_m, c.tau_s, t),
        )

    def _yaw(self, t: FloatArray) -> tuple[FloatArray, FloatArray]:
        return _const_yaw(self.config.yaw_rad, t)


@dataclass(frozen=True)
class Helix(_AnalyticTrajectory):
    """Paper Eq. 66, climbing helix; see :class:`HelixConfig`."""

    name: ClassVar[str] = "helix"
    config: HelixConfig = field(default_factory=HelixConfig.feasible)

    def _north_east_alt(self, t: FloatArray) -> tuple[Derivs, Derivs, Derivs]:
        c = self.config
        osc = _cos_derivs(c.alt_osc_m, c.omega_rad_s, t)
        alt = (
            c.climb_rate_m_s * t - osc[0] + c.alt_offset_m,
            c.climb_rate_m_s - osc[1],
            -osc[2],
            -osc[3],
        )
        return (
            _sin_derivs(c.amp_north_m, c.omega_rad_s, t),
            _cos_derivs(c.amp_east_m, c.omega_rad_s, t),
            alt,
        )

    def _yaw(self, t: FloatArray) -> tuple[FloatArray, FloatArray]:
        return _const_yaw(self.config.yaw_rad, t)


@dataclass(frozen=True)
class StraightLevel(_AnalyticTrajectory):
    """Straight-and-level flight (SLF); see :class:`StraightLevelConfig`."""

    name: ClassVar[str] = "straight_level"
    config: StraightLevelConfig = field(default_factory=StraightLevelConfig.feasible)

    def _north_east_alt(self, t: FloatArray) -> tuple[Derivs, Derivs, Derivs]:
        c = self.config
        zero = np.zeros_like(t)
        v_north = c.speed_m_s * math.cos(c.heading_rad)
        v_east = c.speed_m_s * math.sin(c.heading_rad)
        return (
            (v_north * t, np.full_like(t, v_north), zero, zero),
            (v_east * t, np.full_like(t, v_east), zero, zero),
            _exp_approach_derivs(c.alt_target_m, c.alt_target_m - c.alt_initial_m, c.tau_s, t),
        )

    def _yaw(self, t: FloatArray) -> tuple[FloatArray, FloatArray]:
        return _const_yaw(self.config.heading_rad, t)


_REGISTRY: dict[str, tuple[type[_AnalyticTrajectory], Any]] = {
    TakeoffBankTurn.name: (TakeoffBankTurn, TakeoffBankTurnConfig),
    Helix.name: (Helix, HelixConfig),
    StraightLevel.name: (StraightLevel, StraightLevelConfig),
}
TRAJECTORY_NAMES: tuple[str, ...] = tuple(_REGISTRY)


def make_trajectory(
    name: str, form: str, duration_s: float = 10.0, **overrides: float
) -> Trajectory:
    """Build a named trajectory from its ``printed`` or ``feasible`` defaults.

    ``overrides`` replace fields of the matching config (e.g. ``omega_rad_s=0.5``); the
    ``form`` label then still names the defaults they were applied to.
    """
    if name not in _REGISTRY:
        raise ValueError(f"unknown trajectory {name!r}; expected one of {TRAJECTORY_NAMES}")
    _check_form(form)
    traj_cls, config_cls = _REGISTRY[name]
    config = getattr(config_cls, form)()
    valid = {f.name for f in dataclasses.fields(config_cls)}
    unknown = sorted(set(overrides) - valid)
    if unknown:
        raise ValueError(f"unknown parameter(s) {unknown} for {name!r}; valid: {sorted(valid)}")
    config = dataclasses.replace(config, **overrides)
    return traj_cls(form=form, duration_s=duration_s, config=config)  # type: ignore[call-arg]


@dataclass(frozen=True)
class LeadIn:
    """``inner`` entered from rest, for a vehicle that starts it hovering.

    Why: the feasible helix starts at 1.3 m/s; begun from a hover its reference steps in
    velocity, and every controller answered with a 25-30 cm transient (docs/results.md).
    The inner trajectory's time runs through a smooth warp ``tau(t)``: ``tau' = 3u^2 - 2u^3``
    (``u = t / lead_s``), so the reference starts at rest with zero acceleration and reaches
    the inner trajectory's speed at ``lead_s`` with no acceleration step; from then on it is
    the inner trajectory delayed by ``lead_s / 2``. The warp adds at most
    ``1.5 |v(0)| / lead_s`` of acceleration. Positions are the inner trajectory's (the path
    is the same, only its timing changes).
    """

    inner: Trajectory
    lead_s: float

    def __post_init__(self) -> None:
        _positive("lead_s", self.lead_s)

    @property
    def name(self) -> str:
        return self.inner.name

    @property
    def form(self) -> str:
        return self.inner.form

    @property
    def duration_s(self) -> float:
        """The inner trajectory's duration plus the lead-in's delay."""
        return self.inner.duration_s + 0.5 * self.lead_s

    def warp(self, t: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """``tau`` and its first three time derivatives at times ``t`` (rest before 0)."""
        T = self.lead_s
        u = np.clip(t / T, 0.0, 1.0)
        lead = t < T
        tau = np.where(lead, T * (u**3 - 0.5 * u**4), t - 0.5 * T)
        d1 = np.where(lead, 3 * u**2 - 2 * u**3, 1.0)
        d2 = np.where(lead, 6 * u * (1 - u) / T, 0.0)
        d3 = np.where(lead & (t >= 0), (6 - 12 * u) / T**2, 0.0)
        return tau, d1, d2, d3

    def sample_many(self, t_s: npt.ArrayLike) -> TrajectorySample:
        tau, d1, d2, d3 = (w[:, None] for w in self.warp(_sample_times(t_s)))
        s = self.inner.sample_many(tau[:, 0])
        v, a, j = s.vel_ned_m_s, s.acc_ned_m_s2, s.jerk_ned_m_s3
        return TrajectorySample(
            s.pos_ned_m, v * d1, a * d1**2 + v * d2, j * d1**3 + 3 * a * d1 * d2 + v * d3,
            yaw_rad=s.yaw_rad, yaw_rate_rad_s=s.yaw_rate_rad_s * d1[:, 0])

    def sample(self, t_s: float) -> TrajectorySample:
        return _one_sample(self, t_s)


def lead_in_s(speed_m_s: float, accel_m_s2: float, min_s: float = 1.0) -> float:
    """The lead-in whose warp adds at most ``accel_m_s2`` to a start at ``speed_m_s``."""
    return max(min_s, 1.5 * _non_negative("speed_m_s", speed_m_s)
               / _positive("accel_m_s2", accel_m_s2))


# --------------------------------------------------------------------------- flatness


@dataclass(frozen=True)
class _FlatAttitude:
    thrust_per_mass_m_s2: FloatArray  # (n,)
    euler_rad: FloatArray  # (n, 3) phi, theta, psi
    rates_frd_rad_s: FloatArray  # (n, 3) p, q, r
    valid: npt.NDArray[np.bool_]  # (n,) False where thrust ~ 0 or not upward


def _flat_attitude(
    acc_ned_m_s2: FloatArray,
    jerk_ned_m_s3: FloatArray,
    yaw_rad: FloatArray,
    yaw_rate_rad_s: FloatArray,
    g_m_s2: float,
) -> _FlatAttitude:
    """Vectorised flatness map; invalid rows get NaN instead of raising (reports need that).

    Derivation (NED, FRD, thrust along -z_b, R = R_nb):
      m a = R [0, 0, -T] + m g e3  =>  f := a - g e3 = -(T/m) z_b,  z_b = R e3.
      So T = m |f| and z_b = -f / |f|.
      ZYX yaw: x_b = R e1 = [c_psi c_th, s_psi c_th, -s_th] is orthogonal to
      y_c = [-s_psi, c_psi, 0], hence x_b = (y_c x z_b)/|.|, y_b = z_b x x_b. (Building
      y_b from z_b x x_c instead is the ZXY convention and would not give ZYX yaw = psi.)
      R_dot = R [w]x gives z_b_dot = R (w x e3) = q x_b - p y_b, and differentiating
      z_b = -f/|f| gives z_b_dot = -h, h = (m/T)(j - (z_b . j) z_b). Therefore
      p = +h . y_b,  q = -h . x_b   (opposite signs to the thrust-along-+z_b ENU form).
      r from the ZYX yaw-rate row of W: psi_dot = (s_phi q + c_phi r) / c_th.
    """
    # Component by component on (n,) arrays, bit-identical to the vector form (np.cross,
    # np.stack and a rotation matrix per row): a 21-point reference window took 0.49 ms
    # instead of 0.58, a one-point one 0.21 instead of 0.54, and the loop asks for both
    # every step. The rotation's ZYX angles need only its last row.
    ax, ay, az = (np.asarray(acc_ned_m_s2[:, k], dtype=float) for k in range(3))
    fz = az - g_m_s2
    f_norm = np.sqrt(ax * ax + ay * ay + fz * fz)
    with np.errstate(divide="ignore", invalid="ignore"):
        zx, zy, zz = -ax / f_norm, -ay / f_norm, -fz / f_norm
        ycx, ycy = -np.sin(yaw_rad), np.cos(yaw_rad)          # y_c = (ycx, ycy, 0)
        xx, xy, xz = ycy * zz, -ycx * zz, ycx * zy - ycy * zx   # y_c x z_b
        x_norm = np.sqrt(xx * xx + xy * xy + xz * xz)
        xx, xy, xz = xx / x_norm, xy / x_norm, xz / x_norm
        yz = zx * xy - zy * xx                                  # (z_b x x_b)_z
        yx, yy = zy * xz - zz * xy, zz * xx - zx * xz
        valid = (f_norm > _MIN_SPECIFIC_FORCE_M_S2) & (zz > _MIN_Z_BODY_DOWN)
        theta = np.where(valid, np.arcsin(np.clip(-xz, -1.0, 1.0)), np.nan)
        locked = np.sqrt(xx * xx + xy * xy) < GIMBAL_LOCK_COS_EPS
        phi = np.where(valid, np.where(locked, 0.0, np.arctan2(yz, zz)), np.nan)
        jx, jy, jz = (np.asarray(jerk_ned_m_s3[:, k], dtype=float) for k in range(3))
        zj = zx * jx + zy * jy + zz * jz
        hx, hy, hz = ((jx - zj * zx) / f_norm, (jy - zj * zy) / f_norm,
                      (jz - zj * zz) / f_norm)
        p = hx * yx + hy * yy + hz * yz
        q = -(hx * xx + hy * xy + hz * xz)
        r = (yaw_rate_rad_s * np.cos(theta) - q * np.sin(phi)) / np.cos(phi)
    # Keep the commanded (unwrapped) yaw so horizon previews never jump at +-pi.
    euler = np.column_stack([phi, theta, np.where(valid, yaw_rad, np.nan)])
    rates = np.where(valid[:, None], np.column_stack([p, q, r]), np.nan)
    return _FlatAttitude(np.where(valid, f_norm, np.nan), euler, rates, valid)


def _check_mass_g(mass_kg: float, g_m_s2: float) -> tuple[float, float]:
    return _positive("mass_kg", mass_kg), _positive("g_m_s2", g_m_s2)


def _flat_many(
    sample: TrajectorySample, mass_kg: float, g_m_s2: float
) -> tuple[FloatArray, FloatArray]:
    mass_kg, g_m_s2 = _check_mass_g(mass_kg, g_m_s2)
    pos, vel = np.atleast_2d(sample.pos_ned_m), np.atleast_2d(sample.vel_ned_m_s)
    acc, jerk = np.atleast_2d(sample.acc_ned_m_s2), np.atleast_2d(sample.jerk_ned_m_s3)
    yaw, yaw_rate = np.atleast_1d(sample.yaw_rad), np.atleast_1d(sample.yaw_rate_rad_s)
    att = _flat_attitude(acc, jerk, yaw, yaw_rate, g_m_s2)
    if not np.all(att.valid):
        k = int(np.argmin(att.valid))
        raise ValueError(
            f"flatness singular at sample {k}: acc_ned={acc[k]} needs zero or non-upward "
            "thrust (free fall / inverted), attitude is undefined"
        )
    x_ref = np.concatenate([pos, vel, att.euler_rad, att.rates_frd_rad_s], axis=-1)
    u_ref = np.zeros((acc.shape[0], 4))
    u_ref[:, 0] = mass_kg * att.thrust_per_mass_m_s2
    return x_ref, u_ref


def flat_state_input(
    sample: TrajectorySample, mass_kg: float, g_m_s2: float
) -> tuple[FloatArray, FloatArray]:
    """State and input that make the rigid body follow ``sample`` exactly (aero ignored).

    Returns ``x_ref`` = [pos_ned, vel_ned, (phi, theta, psi), (p, q, r)_frd] and
    ``u_ref`` = [thrust_n, 0, 0, 0] (vanes at trim): shapes (12,), (4,) for a single
    sample, (n, 12), (n, 4) for a ``sample_many`` batch. Signs (NED/FRD, thrust along
    -z_b): T = m |a - g e3|, z_b = -(a - g e3)/|a - g e3|, p = h.y_b, q = -h.x_b with
    h = (m/T)(j - (z_b.j) z_b), r = (psi_dot cos(theta) - q sin(phi)) / cos(phi).
    psi is the commanded yaw itself (not wrapped). Raises ValueError where thrust would
    be ~0 or point downward (no attitude solves it).
    """
    x_ref, u_ref = _flat_many(sample, mass_kg, g_m_s2)
    if sample.is_batch:
        return x_ref, u_ref
    return x_ref[0], u_ref[0]


def reference_window(
    traj: Trajectory, t0_s: float, dt_s: float, n: int, mass_kg: float, g_m_s2: float
) -> tuple[FloatArray, FloatArray]:
    """MPC horizon preview: ``X_ref`` (n+1, 12) at t0 + k dt (k = 0..n), ``U_ref`` (n, 4).

    Past ``traj.duration_s`` the analytic expressions are simply evaluated further (no
    hold/clamp): every trajectory here is defined for all t, and holding a position with
    zero velocity would itself be an infeasible step for a moving vehicle.
    """
    t0_s = _finite("t0_s", t0_s)
    dt_s = _positive("dt_s", dt_s)
    if isinstance(n, bool) or not isinstance(n, int | np.integer) or n < 1:
        raise ValueError(f"n must be an integer >= 1, got {n!r}")
    times = t0_s + dt_s * np.arange(n + 1)
    x_ref, u_ref = _flat_many(traj.sample_many(times), mass_kg, g_m_s2)
    return x_ref, u_ref[:-1]


# --------------------------------------------------------------------------- feasibility


def feasibility_report(
    traj: Trajectory,
    mass_kg: float,
    g_m_s2: float,
    thrust_max_n: float,
    tilt_max_rad: float,
    dt_s: float,
    speed_max_m_s: float | None = None,
    thrust_min_n: float = 0.0,
) -> dict[str, Any]:
    """Check a reference against vehicle limits on a grid 0..duration_s (step dt_s).

    Tilt is the angle between z_body and down, acos(cos(phi) cos(theta)), which bounds both
    |phi| and |theta|, so ``tilt <= tilt_max`` implies the paper's per-axis limit. Never
    raises for infeasible trajectories: singular points (free fall, inverted) are reported
    as violations. Speed is only checked when ``speed_max_m_s`` is given.
    """
    mass_kg, g_m_s2 = _check_mass_g(mass_kg, g_m_s2)
    thrust_max_n = _positive("thrust_max_n", thrust_max_n)
    thrust_min_n = _non_negative("thrust_min_n", thrust_min_n)
    tilt_max_rad = _positive("tilt_max_rad", tilt_max_rad)
    dt_s = _positive("dt_s", dt_s)
    if speed_max_m_s is not None:
        speed_max_m_s = _positive("speed_max_m_s", speed_max_m_s)
    n_steps = max(1, math.ceil(traj.duration_s / dt_s - 1e-9))
    times = np.linspace(0.0, traj.duration_s, n_steps + 1)
    s = traj.sample_many(times)

    f = s.acc_ned_m_s2 - g_m_s2 * E3_NED
    f_norm = np.linalg.norm(f, axis=-1)
    thrust_n = mass_kg * f_norm
    with np.errstate(divide="ignore", invalid="ignore"):
        cos_tilt = np.where(f_norm > 0.0, -f[:, 2] / f_norm, -1.0)
    tilt_rad = np.arccos(np.clip(cos_tilt, -1.0, 1.0))
    speed = np.linalg.norm(s.vel_ned_m_s, axis=-1)
    acc = np.linalg.norm(s.acc_ned_m_s2, axis=-1)
    att = _flat_attitude(s.acc_ned_m_s2, s.jerk_ned_m_s3, s.yaw_rad, s.yaw_rate_rad_s, g_m_s2)

    def nanmax_abs(a: FloatArray) -> float:
        return float(np.nanmax(np.abs(a))) if np.any(np.isfinite(a)) else math.nan

    report: dict[str, Any] = {
        "name": traj.name,
        "form": traj.form,
        "duration_s": float(traj.duration_s),
        "max_speed_m_s": float(speed.max()),
        "max_acc_m_s2": float(acc.max()),
        "max_tilt_rad": float(tilt_rad.max()),
        "max_abs_roll_rad": nanmax_abs(att.euler_rad[:, 0]),
        "max_abs_pitch_rad": nanmax_abs(att.euler_rad[:, 1]),
        "max_body_rate_rad_s": nanmax_abs(np.linalg.norm(att.rates_frd_rad_s, axis=-1)),
        "max_thrust_n": float(thrust_n.max()),
        "min_thrust_n": float(thrust_n.min()),
        "violations": [],
    }
    violations: list[str] = report["violations"]

    def at(k: int) -> str:
        return f"at t={times[k]:.2f} s"

    k = int(np.argmax(thrust_n))
    if thrust_n[k] > thrust_max_n:
        violations.append(f"thrust {thrust_n[k]:.2f} N > {thrust_max_n:.2f} N {at(k)}")
    k = int(np.argmin(thrust_n))
    if thrust_n[k] < thrust_min_n:
        violations.append(f"thrust {thrust_n[k]:.3f} N < {thrust_min_n:.2f} N {at(k)}")
    if not att.valid.all():
        k = int(np.argmin(att.valid))
        violations.append(f"thrust ~0 or not upward (attitude undefined) {at(k)}")
    k = int(np.argmax(tilt_rad))
    if tilt_rad[k] > tilt_max_rad:
        violations.append(
            f"tilt {math.degrees(tilt_rad[k]):.1f} deg > {math.degrees(tilt_max_rad):.1f} deg "
            f"{at(k)}"
        )
    k = int(np.argmax(speed))
    if speed_max_m_s is not None and speed[k] > speed_max_m_s:
        violations.append(f"speed {speed[k]:.2f} m/s > {speed_max_m_s:.2f} m/s {at(k)}")
    return report
