"""Identification flight: the baseline discrepancy model of one vehicle, before its mission.

The paper identifies its baseline SINDy model (Eqs. 18-21) from data and adapts it online
(Sec. 2.2.3). Here the data come from a flight on the same true plant (its seeded
parametric uncertainty, calm air: Case 1), flown by nominal MPC along the multisine of
``dfav_fc.core.excitation``, with the learner collecting the IMU-rate samples inline. At the
end the learner fits its baseline once on the whole flight (grid search, model-order tiers,
gate against physics alone on the newest part). The accepted model is returned as a
``ModelRecord`` that a mission starts from (``attach_learner(initial=...)``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from dfav_fc.core.excitation import Multisine, MultisineConfig
from dfav_fc.core.params import VehicleParams
from dfav_fc.core.registry import ModelRecord
from dfav_fc.core.setpoints import TrajectoryReference
from sim_bridge.lockstep import attach_learner, make_loop, run_lockstep
from sim_bridge.plant import PlantConfig

IMU_RATE_HZ = 100


@dataclass(frozen=True)
class IdentificationConfig:
    duration_s: float = 30.0
    excitation: MultisineConfig = field(default_factory=MultisineConfig)
    controller: str = "nominal"

    def __post_init__(self) -> None:
        if not self.duration_s >= 5.0:
            raise ValueError("an identification flight needs at least 5 s")


def identification_flight(plant_config: PlantConfig, params: VehicleParams | None = None,
                          config: IdentificationConfig | None = None
                          ) -> tuple[ModelRecord | None, dict[str, Any]]:
    """Fly the excitation on ``plant_config``; (accepted baseline or None, report)."""
    from dfav_fc.learner import LearnerConfig

    cfg = config or IdentificationConfig()
    params = params or VehicleParams()
    traj = Multisine(duration_s=cfg.duration_s, config=cfg.excitation)
    loop = make_loop(cfg.controller, TrajectoryReference(traj, params), params)
    n = int(cfg.duration_s * IMU_RATE_HZ)
    # One baseline fit, on (nearly) the whole flight: the estimator's first samples warm
    # its filters, so the threshold sits a little below the sample count.
    lcfg = LearnerConfig(baseline_samples=int(0.95 * n))
    il = attach_learner(loop, lcfg)
    log = run_lockstep(loop, plant_config, cfg.duration_s,
                       measurement_rate_hz=IMU_RATE_HZ, on_measurement=il.on_measurement)
    st = il.learner.status()
    rec = il.learner.current
    report = {"duration_s": cfg.duration_s, "samples": st["buffer"],
              "gate": st["last_gate_reason"], "counters": st["counters"],
              "excitation": dataclasses.asdict(cfg.excitation),
              "max_speed_m_s": float(max((sum(v * v for v in x[3:6]) ** 0.5
                                          for x in log.x), default=0.0)),
              "active_terms": None if rec is None else
              {o: list(t) for o, t in rec.model.active_terms().items()}}
    return rec, report
