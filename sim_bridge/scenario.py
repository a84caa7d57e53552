"""The paper's three cases (Sec. 4.1) as plant configurations, plus the nominal case 0."""

from __future__ import annotations

import numpy as np

from dfav_fc.core.params import ActuatorLimits, VehicleParams
from sim_bridge.plant import FaultConfig, PlantConfig
from sim_bridge.wind import DrydenConfig, WindConfig

CASES = {
    0: "nominal: plant equals the controller's model",
    1: "parametric uncertainty",
    2: "parametric uncertainty + Dryden turbulence + sinusoidal wind",
    3: "parametric uncertainty + wind + wing fault",
}


DRAWS = ("flyable", "any")
FLYABLE_VANE_FRACTION = 0.8     # a trim may need at most this share of each actuator's range
FLYABLE_THRUST_MARGIN = 1.3     # T_max / T_hover at least this
FLYABLE_SPEEDS_M_S = (6.0, 10.0)
MAX_REDRAWS = 200


def flyable(params: VehicleParams, limits: ActuatorLimits | None = None,
            fault_wing: str = "right") -> str:
    """'' if the true plant can trim hover and level flight at 6 and 10 m/s, with and
    without the wing fault, inside 80 % of each actuator's range, with a thrust margin of
    at least 1.3; otherwise the first reason it cannot."""
    from dfav_fc.core.trim import trim_hover, trim_level

    lim = limits or ActuatorLimits()
    eff = "wing_right_eff" if fault_wing == "right" else "wing_left_eff"
    for faulted in (False, True):
        q = params.replace(**{eff: 0.0}) if faulted else params
        tag = " with the wing fault" if faulted else ""
        for speed in (0.0, *FLYABLE_SPEEDS_M_S):
            what = "hover" if speed == 0 else f"level flight at {speed:g} m/s"
            try:
                tr = trim_hover(q, lim) if speed == 0 else trim_level(q, speed, lim)
            except Exception as exc:  # noqa: BLE001 - TrimError or no convergence
                return f"no trim for {what}{tag} ({type(exc).__name__})"
            vane = float(np.max(np.abs(tr.delta_rad))) / lim.delta_max_rad
            fan = float(tr.omega_r_rad_s) / lim.omega_r_max_rad_s
            if max(vane, fan) > FLYABLE_VANE_FRACTION:
                return (f"{what}{tag} needs {100 * max(vane, fan):.0f} % of an actuator's "
                        f"range")
            if speed == 0 and not faulted:
                margin = lim.thrust_max_n(q) / float(tr.u[0])
                if margin < FLYABLE_THRUST_MARGIN:
                    return f"thrust margin {margin:.2f} < {FLYABLE_THRUST_MARGIN}"
    return ""


def draw_params(nominal: VehicleParams, uncertainty: float, seed: int,
                draw: str = "flyable", fault_wing: str = "right",
                limits: ActuatorLimits | None = None) -> tuple[VehicleParams, int]:
    """The seed's parametric-uncertainty draw and how many draws were refused before it.

    ``flyable``: a draw whose true plant cannot fly (:func:`flyable`) is redrawn from the
    same seeded stream, so a seed always means the same vehicle; ``any``: the raw draw."""
    if draw not in DRAWS:
        raise ValueError(f"draw must be one of {DRAWS}, got {draw!r}")
    rng = np.random.default_rng(seed)
    for refused in range(MAX_REDRAWS):
        params = nominal.perturbed(uncertainty, rng)
        if draw == "any" or not flyable(params, limits, fault_wing):
            return params, refused
    raise ValueError(f"seed {seed}: no flyable draw in {MAX_REDRAWS} at {uncertainty:.0%}")


def plant_config(case: int, seed: int = 0, uncertainty: float = 0.3,
                 fault_time_s: float = 3.0, fault_wing: str = "right",
                 nominal: VehicleParams | None = None, limits: ActuatorLimits | None = None,
                 dryden: DrydenConfig | None = None, dt_s: float = 0.002,
                 ground_z_ned_m: float | None = None, draw: str = "flyable") -> PlantConfig:
    """True-plant configuration for a case; the seed fixes uncertainty draw and turbulence
    (``draw``: 'flyable' redraws a vehicle that cannot fly, 'any' keeps the raw draw)."""
    if case not in CASES:
        raise ValueError(f"unknown case {case}; choose from {sorted(CASES)}")
    nominal = nominal or VehicleParams()
    params = nominal
    if case >= 1 and uncertainty > 0:
        params, _ = draw_params(nominal, uncertainty, seed, draw, fault_wing, limits)
    wind = WindConfig(dryden=None, sinusoid=False)
    if case >= 2:
        wind = WindConfig(dryden=dryden or DrydenConfig(), sinusoid=True)
    fault = FaultConfig(time_s=fault_time_s, wing=fault_wing) if case == 3 else None
    return PlantConfig(params=params, limits=limits or ActuatorLimits(), wind=wind, fault=fault,
                       dt_s=dt_s, seed=seed, ground_z_ned_m=ground_z_ned_m)
