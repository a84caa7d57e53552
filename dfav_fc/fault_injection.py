"""Controller fault injection, for tests only: a controller that returns garbage on cue.

The flight stack guards what reaches the vehicle: a control-loop output that is not finite
or lies outside the actuator limits is refused, counted (``control_non_finite``,
``control_out_of_range``) and replaced by the last good command. A correct controller never
produces such an output (the allocation clips), so nothing would ever exercise that guard
in a real flight. This module makes the controller misbehave on purpose, so a test can
drive the real daemon process through the guard:

    dfav-fc run ... --inject-controller-fault 'nan@6,1e9@7,off@8'

From vehicle time 6 s on, every control-loop output (fan speed in rad/s and the four vane
angles in rad) is replaced by NaN; from 7 s on by 1e9; from 8 s on the controller's own
output flies again. The option is hidden from ``--help`` and is not a setting (no TOML key,
no PARAM): it is for tests, never for a flight.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

Schedule = tuple[tuple[float, float | None], ...]    # (from vehicle time s, value or None)


def parse_schedule(text: str) -> Schedule:
    """``'nan@6,1e9@7,off@8'`` -> ((6.0, nan), (7.0, 1e9), (8.0, None)); ValueError if
    malformed (times must be finite and increasing)."""
    out: list[tuple[float, float | None]] = []
    for item in (s.strip() for s in text.split(",") if s.strip()):
        value_text, sep, t_text = item.partition("@")
        if not sep:
            raise ValueError(f"controller fault {item!r}: expected VALUE@T_S")
        t_s = float(t_text)
        if not math.isfinite(t_s) or (out and t_s <= out[-1][0]):
            raise ValueError(f"controller fault {item!r}: times must be finite and increasing")
        value = None if value_text.strip().lower() == "off" else float(value_text)
        out.append((t_s, value))
    if not out:
        raise ValueError("controller fault: empty schedule")
    return tuple(out)


def value_at(schedule: Schedule, t_s: float) -> float | None:
    """The injected value at vehicle time ``t_s`` (None: no fault)."""
    value = None
    for start_s, v in schedule:
        if t_s >= start_s:
            value = v
    return value


def corrupt(output, value: float):
    """A control-loop output whose fan speed and vane angles are all ``value``."""
    return dataclasses.replace(output, omega_r_rad_s=float(value),
                               delta_rad=np.full(4, float(value)))
