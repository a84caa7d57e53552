"""The ``HIL_ACTUATOR_CONTROLS`` channel convention shared by the daemon and the virtual vehicle.

Pure (no I/O, no pymavlink): the daemon encodes, the vehicle decodes, both with this module,
so the convention lives in exactly one place.

Channels of ``HIL_ACTUATOR_CONTROLS.controls`` (16 floats):

* ``controls[0]``: fan command in [0, 1]; ``omega_r_rad_s = controls[0] * omega_r_max_rad_s``.
* ``controls[1..4]``: vanes 1..4 in [-1, 1]; ``delta_i_rad = controls[i] * delta_max_rad``.
* ``controls[5..15]``: unused, sent as 0 (the decoder accepts any finite value in [-1, 1]
  there and ignores it).

``mode`` carries MAVLink's ``MAV_MODE_FLAG`` bits; only ``MAV_MODE_FLAG_SAFETY_ARMED`` (128)
matters here: disarmed means fan 0 and vanes 0 whatever the channels say. ``flags`` carries
``HIL_FLAG_LOCKSTEP`` (1) when the sender runs in lockstep with the simulator;
``HIL_FLAG_HOLD`` (2, dfav's) asks a lockstep vehicle to hold its time for this step.

MAVLink transports float32; the decoder therefore tolerates values up to ``RANGE_TOL`` beyond
the nominal range (float32 rounding of an exact limit) and clips them.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from dfav_fc.core.params import ActuatorLimits

N_CONTROLS = 16
FAN_CHANNEL = 0
VANE_CHANNELS = (1, 2, 3, 4)

HIL_FLAG_LOCKSTEP = 1                 # HIL_ACTUATOR_CONTROLS_FLAGS_LOCKSTEP
# dfav's own bit (unused by MAVLink): "hold vehicle time". The answered step is not
# integrated; the vehicle re-sends the same trigger and waits again (lockstep ground hold,
# dfav_fc.stack). A vehicle that does not know it simply steps: nothing breaks.
HIL_FLAG_HOLD = 2
MAV_MODE_FLAG_SAFETY_ARMED = 128      # bit of HIL_ACTUATOR_CONTROLS.mode
MAV_MODE_FLAG_HIL_ENABLED = 32

RANGE_TOL = 1e-6   # float32 rounding allowance on the normalised channel values


def is_armed(mode: int) -> bool:
    """True if the ``mode`` field has the MAV_MODE_FLAG_SAFETY_ARMED bit."""
    return bool(int(mode) & MAV_MODE_FLAG_SAFETY_ARMED)


def encode_mode(armed: bool) -> int:
    """``mode`` field for HIL_ACTUATOR_CONTROLS: HIL enabled, plus the armed bit."""
    return MAV_MODE_FLAG_HIL_ENABLED | (MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)


def encode_controls(omega_r_rad_s: float, delta_rad: Sequence[float],
                    limits: ActuatorLimits | None = None) -> list[float]:
    """Actuator targets -> the 16 normalised channels (clipped to the limits).

    Raises ValueError for non-finite values or a wrong number of vanes: clipping a NaN
    would hide a controller bug, so it is refused here, before it reaches the link.
    """
    limits = limits or ActuatorLimits()
    w = float(omega_r_rad_s)
    d = np.asarray(delta_rad, dtype=float).ravel()
    if d.shape != (4,):
        raise ValueError(f"need 4 vane deflections, got shape {d.shape}")
    if not math.isfinite(w):
        raise ValueError(f"fan speed is not finite: {w}")
    if not np.all(np.isfinite(d)):
        raise ValueError(f"vane deflections not finite: {d.tolist()}")
    controls = [0.0] * N_CONTROLS
    controls[FAN_CHANNEL] = min(max(w / limits.omega_r_max_rad_s, 0.0), 1.0)
    for ch, di in zip(VANE_CHANNELS, d, strict=True):
        controls[ch] = min(max(float(di) / limits.delta_max_rad, -1.0), 1.0)
    return controls


def decode_controls(controls: Sequence[float], limits: ActuatorLimits | None = None
                    ) -> tuple[float, tuple[float, float, float, float]]:
    """The 16 channels -> ``(omega_r_rad_s, (delta_1..4 rad))``.

    Raises ValueError, naming the channel, for a wrong length, NaN/Inf anywhere, a fan
    command outside [0, 1] or any other channel outside [-1, 1] (beyond ``RANGE_TOL``).
    """
    limits = limits or ActuatorLimits()
    try:
        c = [float(v) for v in controls]
    except (TypeError, ValueError) as exc:
        raise ValueError(f"controls must be {N_CONTROLS} numbers: {exc}") from None
    if len(c) != N_CONTROLS:
        raise ValueError(f"controls must have {N_CONTROLS} channels, got {len(c)}")
    for i, v in enumerate(c):
        if not math.isfinite(v):
            raise ValueError(f"controls[{i}] is not finite ({v})")
    fan = c[FAN_CHANNEL]
    if not -RANGE_TOL <= fan <= 1.0 + RANGE_TOL:
        raise ValueError(f"controls[{FAN_CHANNEL}] (fan) = {fan} outside [0, 1]")
    for i, v in enumerate(c):
        if i != FAN_CHANNEL and not -1.0 - RANGE_TOL <= v <= 1.0 + RANGE_TOL:
            what = "vane" if i in VANE_CHANNELS else "unused channel"
            raise ValueError(f"controls[{i}] ({what}) = {v} outside [-1, 1]")
    omega = min(max(fan, 0.0), 1.0) * limits.omega_r_max_rad_s
    d1, d2, d3, d4 = (min(max(c[ch], -1.0), 1.0) * limits.delta_max_rad for ch in VANE_CHANNELS)
    return omega, (d1, d2, d3, d4)


class ActuatorBoundsError(ValueError):
    """An actuator message about to leave the flight stack is not finite or not in range."""


def check_controls(controls: list[float]) -> None:
    """The send-path assertion: 16 finite channels, fan in [0, 1], the rest in [-1, 1]."""
    if len(controls) != N_CONTROLS:
        raise ActuatorBoundsError(f"{len(controls)} channels")
    for i, v in enumerate(controls):
        lo = 0.0 if i == FAN_CHANNEL else -1.0
        if not (math.isfinite(v) and lo <= v <= 1.0):
            raise ActuatorBoundsError(f"controls[{i}] = {v}")
