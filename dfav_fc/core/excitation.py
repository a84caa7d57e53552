"""Excitation trajectory of an identification flight (multisine in north, east, altitude).

A baseline discrepancy model is only as good as the states its data cover. Closed-loop
hover or a slow helix barely moves velocity, attitude and thrust, so only the constant
offsets are identifiable from them (see docs/learner.md). An identification flight sweeps
the three axes with sines at incommensurate frequencies, so velocities, tilts and thrust
vary independently (the columns of the library decorrelate) while staying inside the
paper's limits. Defaults: up to ~4.5 m/s north, ~2.7 m/s east, ~1.8 m/s vertical, peak
accelerations ~2.5 m/s^2 (tilt <= ~15 deg), thrust 0.75..1.25 m g.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

from dfav_fc.core.reference import (
    Derivs,
    FloatArray,
    _AnalyticTrajectory,
    _const_yaw,
    _positive,
    _sin_derivs,
)


@dataclass(frozen=True)
class MultisineConfig:
    amp_north_m: float = 20.0
    omega_north_rad_s: float = 0.5
    amp_east_m: float = 3.0
    omega_east_rad_s: float = 0.9
    amp_alt_m: float = 1.4
    omega_alt_rad_s: float = 1.3
    alt_m: float = 50.0

    def __post_init__(self) -> None:
        for name in ("omega_north_rad_s", "omega_east_rad_s", "omega_alt_rad_s"):
            _positive(name, getattr(self, name))


@dataclass(frozen=True)
class Multisine(_AnalyticTrajectory):
    """north = A_n sin(w_n t), east = A_e sin(w_e t), altitude = h + A_h sin(w_h t)."""

    name: ClassVar[str] = "multisine"
    config: MultisineConfig = field(default_factory=MultisineConfig)

    def _north_east_alt(self, t: FloatArray) -> tuple[Derivs, Derivs, Derivs]:
        c = self.config
        alt = _sin_derivs(c.amp_alt_m, c.omega_alt_rad_s, t)
        return (_sin_derivs(c.amp_north_m, c.omega_north_rad_s, t),
                _sin_derivs(c.amp_east_m, c.omega_east_rad_s, t),
                (alt[0] + c.alt_m, alt[1], alt[2], alt[3]))

    def _yaw(self, t: FloatArray) -> tuple[FloatArray, FloatArray]:
        return _const_yaw(0.0, t)
