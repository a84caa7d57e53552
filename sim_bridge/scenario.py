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


def plant_config(case: int, seed: int = 0, uncertainty: float = 0.3,
                 fault_time_s: float = 3.0, fault_wing: str = "right",
                 nominal: VehicleParams | None = None, limits: ActuatorLimits | None = None,
                 dryden: DrydenConfig | None = None, dt_s: float = 0.002,
                 ground_z_ned_m: float | None = None) -> PlantConfig:
    """True-plant configuration for a case; the seed fixes uncertainty draw and turbulence."""
    if case not in CASES:
        raise ValueError(f"unknown case {case}; choose from {sorted(CASES)}")
    nominal = nominal or VehicleParams()
    params = nominal
    if case >= 1 and uncertainty > 0:
        params = nominal.perturbed(uncertainty, np.random.default_rng(seed))
    wind = WindConfig(dryden=None, sinusoid=False)
    if case >= 2:
        wind = WindConfig(dryden=dryden or DrydenConfig(), sinusoid=True)
    fault = FaultConfig(time_s=fault_time_s, wing=fault_wing) if case == 3 else None
    return PlantConfig(params=params, limits=limits or ActuatorLimits(), wind=wind, fault=fault,
                       dt_s=dt_s, seed=seed, ground_z_ned_m=ground_z_ned_m)
