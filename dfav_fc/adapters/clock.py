"""Clocks of the daemon: the control clock (what the commander's timeouts run on) and wall time.

Why two: in lockstep the vehicle's time only advances when the daemon answers, so "how long
has the vehicle flown without a setpoint / a state" must be counted in vehicle time; the
ground stations live in wall time (heartbeats, telemetry rates, peer expiry). In realtime
both are the wall clock.
"""

from __future__ import annotations

import time


class WallClock:
    """Monotonic seconds since the daemon started."""

    def __init__(self) -> None:
        self._t0 = time.monotonic()

    def now_s(self) -> float:
        return time.monotonic() - self._t0


class VehicleClock:
    """Vehicle time of the latest lockstep trigger; frozen while the vehicle is silent."""

    def __init__(self) -> None:
        self._t_us = 0

    def advance_to(self, t_us: int) -> None:
        self._t_us = int(t_us)

    def now_s(self) -> float:
        return self._t_us * 1e-6

    def now_us(self) -> int:
        return self._t_us
