"""Reference sources: what the controller is asked to track, as a horizon window.

A source maps the current time to a ``ReferenceWindow`` (N+1 states, N inputs) so the MPC
always sees the full preview: a named trajectory (flat states and inputs), or a position
to hold. The daemon switches sources on ground commands; tests and the evaluation use
the same classes.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from dfav_fc.core.model import NX
from dfav_fc.core.mpc import ReferenceWindow
from dfav_fc.core.params import VehicleParams
from dfav_fc.core.reference import Trajectory, reference_window


class ReferenceSource(Protocol):
    name: str

    def window(self, t_s: float, n: int, dt_s: float) -> ReferenceWindow: ...


@dataclass(frozen=True)
class HoldReference:
    """Hover at a point with a yaw."""

    pos_ned_m: tuple[float, float, float]
    yaw_rad: float = 0.0
    params: VehicleParams = field(default_factory=VehicleParams)
    name: str = "hold"

    def __post_init__(self) -> None:
        if not (np.all(np.isfinite(self.pos_ned_m)) and np.isfinite(self.yaw_rad)):
            raise ValueError(f"hold point must be finite, got {self.pos_ned_m}, {self.yaw_rad}")

    def window(self, t_s: float, n: int, dt_s: float) -> ReferenceWindow:
        x = np.zeros(NX)
        x[0:3] = self.pos_ned_m
        x[8] = self.yaw_rad
        u = np.array([self.params.mass_kg * self.params.g_m_s2, 0.0, 0.0, 0.0])
        return ReferenceWindow(np.tile(x, (n + 1, 1)), np.tile(u, (n, 1)), t_s,
                               {"source": self.name})


@dataclass(frozen=True)
class TrajectoryReference:
    """A trajectory started at ``t_start_s`` and shifted by ``offset_ned_m``."""

    trajectory: Trajectory
    params: VehicleParams = field(default_factory=VehicleParams)
    t_start_s: float = 0.0
    offset_ned_m: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @property
    def name(self) -> str:
        return f"{self.trajectory.name}:{self.trajectory.form}"

    def window(self, t_s: float, n: int, dt_s: float) -> ReferenceWindow:
        x_ref, u_ref = reference_window(self.trajectory, t_s - self.t_start_s, dt_s, n,
                                        self.params.mass_kg, self.params.g_m_s2)
        x_ref = np.array(x_ref)
        x_ref[:, 0:3] += np.asarray(self.offset_ned_m)
        return ReferenceWindow(x_ref, np.array(u_ref), t_s, {"source": self.name})

    def state_at(self, t_s: float) -> np.ndarray:
        return self.window(t_s, 1, 0.05).x_ref[0]
