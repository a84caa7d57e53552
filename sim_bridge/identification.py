"""Identification flight: the baseline discrepancy model of one vehicle, before its mission.

The paper identifies its baseline SINDy model (Eqs. 18-21) from data and adapts it online
(Sec. 2.2.3). Here the data come from a flight on the same true plant (its seeded
parametric uncertainty, calm air: Case 1), flown by nominal MPC along the multisine of
``dfav_fc.core.excitation``, with the learner collecting the IMU-rate samples inline. At the
end the learner fits its baseline once on the whole flight (grid search, model-order tiers,
gate against physics alone on the newest part). The accepted model is returned as a
``ModelRecord`` that a mission starts from (``attach_learner(initial=...)``). A flight that
departs from the excitation (position error above ``abort_error_m``) is aborted and flown
again with smaller amplitudes; if every attempt departs there is no baseline (the mission
then learns online from physics alone).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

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
    # A flight whose position error exceeds this is aborted (as a safety pilot would) and
    # flown again with the excitation amplitudes scaled by the next factor: the data of a
    # vehicle that has departed describe nothing it will fly.
    abort_error_m: float = 1.0
    amplitude_scales: tuple[float, ...] = (1.0, 0.5, 0.25)

    def __post_init__(self) -> None:
        if not self.duration_s >= 5.0:
            raise ValueError("an identification flight needs at least 5 s")
        if not self.abort_error_m > 0 or not self.amplitude_scales or any(
                not 0 < a <= 1 for a in self.amplitude_scales):
            raise ValueError("abort error must be > 0 and amplitude scales in (0, 1]")


class _Departed(RuntimeError):
    pass


def _scaled(c: MultisineConfig, k: float) -> MultisineConfig:
    return dataclasses.replace(c, amp_north_m=k * c.amp_north_m, amp_east_m=k * c.amp_east_m,
                               amp_alt_m=k * c.amp_alt_m)


def identification_flight(plant_config: PlantConfig, params: VehicleParams | None = None,
                          config: IdentificationConfig | None = None
                          ) -> tuple[ModelRecord | None, dict[str, Any]]:
    """Fly the excitation on ``plant_config``; (accepted baseline or None, report)."""
    cfg = config or IdentificationConfig()
    params = params or VehicleParams()
    attempts: list[dict[str, Any]] = []
    for k in cfg.amplitude_scales:
        rec, report = _fly(plant_config, params, cfg, _scaled(cfg.excitation, k))
        attempts.append({"amplitude_scale": k, "aborted": report["aborted"],
                         "max_pos_err_m": report["max_pos_err_m"]})
        if not report["aborted"]:
            return rec, {**report, "amplitude_scale": k, "attempts": attempts}
    return None, {**report, "amplitude_scale": None, "attempts": attempts,
                  "gate": "every attempt departed from the excitation"}


def _fly(plant_config: PlantConfig, params: VehicleParams, cfg: IdentificationConfig,
         excitation: MultisineConfig) -> tuple[ModelRecord | None, dict[str, Any]]:
    from dfav_fc.learner import LearnerConfig

    traj = Multisine(duration_s=cfg.duration_s, config=excitation)
    loop = make_loop(cfg.controller, TrajectoryReference(traj, params), params)
    n = int(cfg.duration_s * IMU_RATE_HZ)
    # One baseline fit, on (nearly) the whole flight: the estimator's first samples warm
    # its filters, so the threshold sits a little below the sample count.
    lcfg = LearnerConfig(baseline_samples=int(0.95 * n))
    il = attach_learner(loop, lcfg)
    worst = [0.0]

    def watch(m, out) -> None:
        err = math.dist(m.x[:3], out.x_ref[:3])
        worst[0] = max(worst[0], err)
        if not err <= cfg.abort_error_m:
            raise _Departed(f"position error {err:.2f} m at t = {out.t_s:.2f} s")

    aborted, log = None, None
    try:
        log = run_lockstep(loop, plant_config, cfg.duration_s, step_hook=watch,
                           measurement_rate_hz=IMU_RATE_HZ, on_measurement=il.on_measurement)
    except _Departed as exc:
        aborted = str(exc)
    st = il.learner.status()
    rec = il.learner.current if aborted is None else None
    report = {"duration_s": cfg.duration_s, "samples": st["buffer"], "aborted": aborted,
              "gate": st["last_gate_reason"], "counters": st["counters"],
              "excitation": dataclasses.asdict(excitation),
              "max_speed_m_s": float(np.max(np.linalg.norm(np.asarray(log.x)[:, 3:6], axis=1)))
              if log is not None else 0.0,
              "max_pos_err_m": worst[0],
              "active_terms": None if rec is None else
              {o: list(t) for o, t in rec.model.active_terms().items()}}
    return rec, report
