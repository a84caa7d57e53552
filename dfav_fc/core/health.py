"""Health bits with hysteresis, for SYS_STATUS. Pure: the caller passes the time.

Why: a health bit that follows a raw check on every sample chatters whenever the quantity sits
at its threshold. A vehicle standing on the ground has its altitude a few mm either side of the
fence floor (position noise), and ground stations announce every flip (MAVProxy: "fence
breach" / "fence OK" once a second). A reported bit therefore changes only on a *real* change:

* :class:`Debounced`: a boolean that must hold its new value for ``hold_s`` before it is
  reported (sensor and link health; a short dropout is not a fault, a fault that lasts is);
* :class:`FenceHealth`: the geofence bit. Breached only when the vehicle is beyond the fence
  (by more than ``enter_margin_m``) for ``hold_s``; healthy again only when it is back inside by
  ``exit_margin_m`` for ``hold_s``. The floor is not part of it: the ground is where the vehicle
  stands, not a breach (setpoints below it are still refused by :mod:`dfav_fc.core.safety`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from dfav_fc.core.safety import Envelope, fence_excess_m


@dataclass(frozen=True)
class HealthConfig:
    sensor_hold_s: float = 0.5        # wall time a sensor/link bit must hold a new value
    fence_hold_s: float = 1.0         # control time beyond / back inside the fence
    fence_enter_margin_m: float = 0.2  # beyond the fence by more than this counts
    fence_exit_margin_m: float = 0.3   # back inside by at least this clears

    def __post_init__(self) -> None:
        for name in ("sensor_hold_s", "fence_hold_s", "fence_enter_margin_m",
                     "fence_exit_margin_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"HealthConfig.{name} must be finite and >= 0, got {v}")


class Debounced:
    """A reported boolean that follows the raw one only after it held for ``hold_s``."""

    def __init__(self, hold_s: float, initial: bool) -> None:
        self.hold_s = hold_s
        self.value = initial
        self.changes = 0
        self._pending_since: float | None = None

    def update(self, now_s: float, raw: bool) -> bool:
        if raw == self.value:
            self._pending_since = None
        elif self._pending_since is None or now_s < self._pending_since:
            self._pending_since = now_s        # (a clock that went back restarts the wait)
            if self.hold_s <= 0:
                self._flip()
        elif now_s - self._pending_since >= self.hold_s:
            self._flip()
        return self.value

    def _flip(self) -> None:
        self.value = not self.value
        self.changes += 1
        self._pending_since = None


class FenceHealth:
    """The geofence health bit: a margin each way and a minimum time (module docstring)."""

    def __init__(self, envelope: Envelope, config: HealthConfig) -> None:
        self.envelope = envelope
        self.config = config
        self._healthy = Debounced(config.fence_hold_s, True)

    @property
    def healthy(self) -> bool:
        return self._healthy.value

    @property
    def changes(self) -> int:
        return self._healthy.changes

    def update(self, now_s: float, pos_ned_m: tuple[float, float, float] | None) -> bool:
        """The reported bit after one sample; no position (yet) keeps the current value."""
        if pos_ned_m is None or not all(math.isfinite(float(v)) for v in pos_ned_m):
            return self._healthy.value
        excess = fence_excess_m(pos_ned_m, self.envelope)
        if self._healthy.value:
            raw_healthy = excess <= self.config.fence_enter_margin_m
        else:
            raw_healthy = excess <= -self.config.fence_exit_margin_m
        return self._healthy.update(now_s, raw_healthy)
