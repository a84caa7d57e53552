"""Clocks of the daemon: the control clock (what the commander's timeouts run on) and wall time.

Why two: in lockstep the vehicle's time only advances when the daemon answers, so "how long
has the vehicle flown without a setpoint / a state" must be counted in vehicle time; the
ground stations live in wall time (heartbeats, telemetry rates, peer expiry). In realtime
both are the wall clock.
"""

from __future__ import annotations

import time
from collections import deque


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


class VehicleTimeMap:
    """Realtime: the vehicle's time now, from its samples' stamps and when they were seen.

    A sample handled late (it waited in the socket while a control step ran, or the
    vehicle sent it late) would make "stamp + time since it was seen" lag the vehicle, and
    the state the controller gets would be older than it thinks: a latency nobody accounts
    for. The least-delayed sample of the last ``window_s`` gives the offset
    (wall - vehicle time, minimum filter as in clock synchronisation); a stamp going back
    (the vehicle restarted) starts over."""

    def __init__(self, window_s: float = 2.0) -> None:
        self.window_s = window_s
        self._mins: deque[tuple[float, float]] = deque()   # (wall, offset), offsets rising
        self._last_stamp_us: int | None = None

    def observe(self, stamp_us: int, wall_s: float) -> None:
        if self._last_stamp_us is not None and stamp_us < self._last_stamp_us:
            self._mins.clear()
        self._last_stamp_us = int(stamp_us)
        off = wall_s - stamp_us * 1e-6
        while self._mins and self._mins[-1][1] >= off:
            self._mins.pop()
        self._mins.append((wall_s, off))
        while self._mins[0][0] < wall_s - self.window_s:
            self._mins.popleft()

    def now_us(self, wall_s: float) -> int | None:
        """The vehicle time at ``wall_s`` (None before the first sample)."""
        if not self._mins:
            return None
        return int(round((wall_s - self._mins[0][1]) * 1e6))
