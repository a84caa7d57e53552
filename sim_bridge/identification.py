"""Identification flight: the baseline discrepancy model of one vehicle, before its mission.

The paper identifies its baseline SINDy model (Eqs. 18-21) from data and adapts it online
(Sec. 2.2.3). Here the data come from a flight on the same true plant (its seeded
parametric uncertainty, calm air: Case 1), flown by nominal MPC along the multisine of
``dfav_fc.core.excitation`` through the shipped flight stack (the virtual vehicle's sensor
messages, the estimator, the commander: ``sim_bridge.harness``), with the learner thread
collecting the stack's IMU-rate samples behind the deterministic hand-off, in shadow mode
(its models are never flown here). At the end the learner fits its baseline once on the
whole flight (grid search, model-order tiers,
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
    from dfav_fc.core.modes import CommanderConfig
    from dfav_fc.core.safety import Envelope
    from dfav_fc.learner import STACK_LEARNER, LearnerThread
    from dfav_fc.stack import FlightStack, StackConfig
    from sim_bridge import harness
    from sim_bridge.sensors import SensorConfig

    traj = Multisine(duration_s=cfg.duration_s, config=excitation)
    # The excitation sweeps +-20 m at 50 m: a wide envelope, as the study's.
    env = Envelope(max_horizontal_m=1e5, max_altitude_m=1e4, min_altitude_m=-1e4,
                   max_speed_m_s=100.0)
    stack = FlightStack(StackConfig(controller=cfg.controller, lockstep=True,
                                    ground_hold=False, apply_models=False,
                                    commander=CommanderConfig(envelope=env, params=params)))
    stack.build_controller()
    n = int(cfg.duration_s * IMU_RATE_HZ)
    # One baseline fit, on (nearly) the whole flight: the estimator's first samples warm
    # its filters, so the threshold sits a little below the sample count.
    lcfg = dataclasses.replace(STACK_LEARNER, baseline_samples=int(0.95 * n),
                               recovery_samples=max(STACK_LEARNER.recovery_samples,
                                                    int(0.95 * n)),
                               recovery_max_samples=max(STACK_LEARNER.recovery_max_samples,
                                                        int(0.95 * n)))
    learner = LearnerThread(params, lcfg, library=stack.loop.controller.problem.discrepancy
                            .library)
    stack.attach_learner(learner)
    learner.start()
    # In the air at the excitation's start (its state: 10 m/s north), as a study run.
    ref = TrajectoryReference(traj, params)
    x0 = np.asarray(ref.window(0.0, 1, stack.loop.period_s).x_ref[0], dtype=float).copy()
    vehicle = harness.study_vehicle(plant_config, x0, SensorConfig(seed=plant_config.seed))
    worst = [0.0]

    def start(st, t_s: float) -> None:
        for d in (st.commander.arm(t_s), st.commander.fly_trajectory(t_s, traj,
                                                                     cfg.duration_s)):
            if not d.accepted:
                raise _Departed(f"refused: {d.reason}")

    def watch(t_s: float, cmd, x_true: np.ndarray) -> None:
        if cmd.out is None:
            return
        err = math.dist(x_true[:3], cmd.out.x_ref[:3])
        worst[0] = max(worst[0], err)
        if not err <= cfg.abort_error_m:
            raise _Departed(f"position error {err:.2f} m at t = {t_s:.2f} s")

    aborted, log = None, None
    try:
        log = harness.fly(stack, vehicle, cfg.duration_s, on_step=watch,
                          before_first_step=start)
    except _Departed as exc:
        aborted = str(exc)
    finally:
        learner.wait_processed(learner.samples_queued, 60.0)   # the fit at the end
        learner.stop()
    st = learner.status()
    rec = learner.current if aborted is None else None
    report = {"duration_s": cfg.duration_s, "samples": st["buffer"], "aborted": aborted,
              "gate": st["last_gate_reason"], "counters": st["counters"],
              "excitation": dataclasses.asdict(excitation),
              "max_speed_m_s": float(np.max(np.linalg.norm(log.x_true[:, 3:6], axis=1)))
              if log is not None and len(log.x_true) else 0.0,
              "max_pos_err_m": worst[0],
              "active_terms": None if rec is None else
              {o: list(t) for o, t in rec.model.active_terms().items()}}
    return rec, report
