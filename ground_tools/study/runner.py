"""Flying the study: one run through the shipped flight stack, and the campaign's pool."""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import sys
import time
import traceback
from collections import Counter
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from multiprocessing import get_context
from typing import Any

import numpy as np

from ground_tools.metrics import AXES, mae, tracking_errors
from ground_tools.study.grid import (
    RunSpec,
    VehicleLost,
    initial_state,
    make_reference,
    resolve_variant,
    start_trim_speed_m_s,
)


def _controller_config(kind: str, horizon: int, solver: str,
                       settings: tuple[tuple[str, Any], ...] = ()):
    import dataclasses

    from dfav_fc.core.controller import ControllerConfig
    from dfav_fc.core.mpc import MpcConfig

    if not settings:
        return ControllerConfig(kind=kind, mpc=MpcConfig(horizon=horizon, solver=solver))
    from dfav_fc.settings import controller_config

    base = controller_config(dict(settings))
    return dataclasses.replace(base, kind=kind, mpc=dataclasses.replace(
        base.mpc, horizon=horizon, solver=solver))


def _stats_ms(v: np.ndarray) -> dict[str, float]:
    if v.size == 0:
        return {"mean_ms": math.nan, "median_ms": math.nan, "p99_ms": math.nan,
                "max_ms": math.nan}
    return {"mean_ms": float(np.mean(v)), "median_ms": float(np.median(v)),
            "p99_ms": float(np.percentile(v, 99)), "max_ms": float(np.max(v))}


def _rounded(a: np.ndarray, decimals: int = 5) -> list:
    return np.round(np.asarray(a, dtype=float), decimals).tolist()


@functools.lru_cache(maxsize=32)
def identified_baseline(seed: int, uncertainty: float, duration_s: float,
                        draw: str = "flyable") -> tuple[Any, dict[str, Any]]:
    """The identification flight of one vehicle (seed), once per worker process."""
    from sim_bridge.identification import IdentificationConfig, identification_flight
    from sim_bridge.scenario import plant_config

    return identification_flight(plant_config(1, seed=seed, uncertainty=uncertainty,
                                              draw=draw),
                                 config=IdentificationConfig(duration_s=duration_s))


def study_stack(spec: RunSpec, params):
    """The flight stack of one run, as the daemon builds it, with a study envelope: the
    printed forms break the product's speed and altitude limits, and the study flies them
    (the paper does) instead of having the commander refuse them."""
    from dfav_fc.core.modes import CommanderConfig
    from dfav_fc.core.safety import Envelope
    from dfav_fc.stack import FlightStack, StackConfig

    env = Envelope(max_horizontal_m=1e5, max_altitude_m=1e4, min_altitude_m=-1e4,
                   max_speed_m_s=100.0)
    cc = CommanderConfig(envelope=env, params=params)
    ctrl = (_controller_config(spec.controller, spec.horizon, spec.solver, spec.settings)
            if spec.settings else None)
    stack = FlightStack(StackConfig(controller=spec.controller, horizon=spec.horizon,
                                    solver=spec.solver, lockstep=True, ground_hold=False,
                                    commander=cc, apply_models=True,
                                    controller_config=ctrl))
    stack.build_controller()
    return stack


def needs_baseline(spec: RunSpec) -> bool:
    """Whether the run starts from an identification flight's baseline (a learner kind
    with a preflight)."""
    from dfav_fc.core.kinds import kind

    return kind(spec.controller).learner and spec.preflight_s > 0


def baseline_key(spec: RunSpec) -> tuple[int, float, float, str]:
    """What identifies one vehicle's identification flight (``identified_baseline``)."""
    return (spec.seed, spec.uncertainty, spec.preflight_s, spec.draw)


def run_one(spec: RunSpec, baseline: tuple[Any, dict[str, Any]] | None = None
            ) -> dict[str, Any]:
    """Fly one run through the shipped flight stack (virtual vehicle's sensors, estimator,
    commander, learner thread behind the hand-off); never raises for a lost vehicle.

    ``baseline``: the identification flight's result when the caller already has it (the
    Ray backend computes it once per vehicle and shares it); None = compute it here."""
    from dfav_fc.core.kinds import kind
    from dfav_fc.core.params import VehicleParams
    from dfav_fc.core.reference import make_trajectory
    from dfav_fc.learner import STACK_LEARNER, LearnerThread
    from sim_bridge import harness
    from sim_bridge.plant import PlantInputError
    from sim_bridge.scenario import plant_config
    from sim_bridge.sensors import SensorConfig
    from sim_bridge.wind import Wind

    wall0 = time.perf_counter()
    params = VehicleParams()
    ref = make_reference(spec.trajectory, spec.form, spec.duration_s, params)
    pcfg = plant_config(spec.case, seed=spec.seed, uncertainty=spec.uncertainty,
                        fault_time_s=spec.fault_time_s, draw=spec.draw)
    # The oracle row flies the true plant's parameters (before any fault); every other
    # controller the nominal ones. The reference is the same for all.
    stack = study_stack(spec, pcfg.params if kind(spec.controller).true_params else params)
    loop = stack.loop
    x0 = initial_state(spec.trajectory, spec.form, ref)
    if x0 is None:
        x0 = np.asarray(ref.window(0.0, 1, loop.period_s).x_ref[0], dtype=float).copy()
    vehicle = harness.study_vehicle(pcfg, x0, SensorConfig(seed=spec.seed),
                                    start_trim_speed_m_s(spec.trajectory, spec.form, ref))
    rec: dict[str, list] = {k: [] for k in ("t", "x", "x_ref", "x_target", "mode",
                                            "compute_ms", "solve_ms", "iterations",
                                            "model_version")}
    learner, preflight = None, None
    if stack.wants_learner:
        initial = None
        if spec.preflight_s > 0:
            initial, preflight = baseline or identified_baseline(*baseline_key(spec))
        library = loop.controller.problem.discrepancy.library
        lcfg = STACK_LEARNER
        if spec.settings:
            from dfav_fc.settings import learner_config

            lcfg = learner_config(dict(spec.settings))
        learner = LearnerThread(params, lcfg, library=library)
        if initial is not None:
            # Identified on another flight (its own sensor noise): recalibrate the
            # detector on this one's, as the daemon does for a registry model.
            learner.adopt(initial, calibrate=True)
        stack.attach_learner(learner, initial=initial)
        learner.start()
    base, overrides = resolve_variant(spec.trajectory)
    traj = make_trajectory(base, spec.form, duration_s=spec.duration_s, **overrides)

    def start(st, t_s: float) -> None:
        for what, d in (("arm", st.commander.arm(t_s)),
                        ("trajectory", st.commander.fly_trajectory(t_s, traj,
                                                                   spec.duration_s))):
            if not d.accepted:
                raise RuntimeError(f"{what} refused: {d.reason}")

    def record(t_s: float, cmd, x_true: np.ndarray) -> None:
        out = cmd.out
        if out is not None:
            a = out.action
            x_ref = np.asarray(out.x_ref, float).copy()
            rec["x_target"].append(np.asarray(a.x_target, float).copy())
            rec["mode"].append(str(a.mode))
            rec["compute_ms"].append(a.compute_time_s * 1e3)
            rec["solve_ms"].append(a.solve_time_s * 1e3)
            rec["iterations"].append(int(a.iterations))
        else:
            # The stack's own fallback flies this step (state lost: the last command, or
            # the failsafe); the reference goes on, and so does the flight.
            x_ref = np.asarray(loop.reference.window(t_s, 1, loop.period_s).x_ref[0],
                               dtype=float)
            rec["x_target"].append(x_ref.copy())
            rec["mode"].append("stack_" + str(stack.commander.guidance(t_s).action))
            rec["compute_ms"].append(0.0)
            rec["solve_ms"].append(0.0)
            rec["iterations"].append(0)
        rec["t"].append(t_s)
        rec["x"].append(x_true)
        rec["x_ref"].append(x_ref)
        rec["model_version"].append(int(loop.controller.model_version))
        err = float(np.linalg.norm(x_true[0:3] - x_ref[0:3]))
        if not math.isfinite(err) or err > spec.diverge_m:
            raise VehicleLost(f"position error {err:.1f} m > {spec.diverge_m:g} m "
                              f"at t={t_s:.2f} s")

    status, reason, tb, log = "ok", "", "", None
    try:
        log = harness.fly(stack, vehicle, spec.duration_s, on_step=record,
                          before_first_step=start)
    except VehicleLost as exc:
        status, reason = "diverged", str(exc)
    except (FloatingPointError, PlantInputError, ValueError, ArithmeticError) as exc:
        status, reason = "diverged", f"{type(exc).__name__}: {exc}"
    except Exception as exc:  # noqa: BLE001 - a harness error must not end the campaign
        status, reason, tb = "error", f"{type(exc).__name__}: {exc}", traceback.format_exc()
    finally:
        if learner is not None:
            learner.stop()

    n = len(rec["t"])
    t = np.asarray(rec["t"], float)
    x = np.asarray(rec["x"], float).reshape(n, 12)
    xr = np.asarray(rec["x_ref"], float).reshape(n, 12)
    xt = np.asarray(rec["x_target"], float).reshape(n, 12)
    cms = np.asarray(rec["compute_ms"], float)
    errs = tracking_errors(x, xr, xt) if n else {a: np.zeros(0) for a in AXES}
    flat = tracking_errors(x, xr) if n else {a: np.zeros(0) for a in AXES}
    late = t >= spec.late_from_s
    pos_err = np.linalg.norm(x[:, 0:3] - xr[:, 0:3], axis=1) if n else np.zeros(0)
    modes = Counter(rec["mode"])
    # The plant's wind log (FlightLog.wind_frd_m_s: the wind of the last plant sub-step of
    # each period); for a lost run the same seeded wind model gives identical values.
    dt = pcfg.dt_s
    t_wind = np.where(t > 0, t - dt, 0.0)
    if log is not None:
        wind = np.asarray(log.wind_frd_m_s, float).reshape(-1, 3)[:n]
    else:
        w = Wind(pcfg.wind, pcfg.seed)
        wind = np.array([w.at(float(tw)) for tw in t_wind]).reshape(n, 3)
    mv = np.asarray(rec["model_version"], int)
    result: dict[str, Any] = {
        "id": spec.run_id,
        "spec": dataclasses.asdict(spec),
        "status": status,
        "diverged": status != "ok",
        "reason": reason,
        "traceback": tb,
        "steps": n,
        "t_flown_s": float(t[-1] + loop.period_s) if n else 0.0,
        "mae": {a: float(mae(errs[a])) for a in AXES},
        "mae_late": {a: float(mae(errs[a][late])) for a in AXES},
        "mae_flat_reference": {a: float(mae(flat[a])) for a in ("theta", "alpha")},
        "max_pos_err_m": float(pos_err.max()) if n else math.nan,
        "timing": _stats_ms(cms),
        "timing_mpc": _stats_ms(cms[np.asarray(rec["mode"]) == "mpc"] if n else cms),
        "compute_ms": _rounded(cms, 4),
        "modes": dict(modes),
        "qp_solver": loop.controller.problem.qp_solver,   # 'auto' as it resolved
        "wall_s": time.perf_counter() - wall0,
        "learner": None,
        "trace": None,
    }
    if learner is not None:
        st = learner.status()
        gate = stack.gate
        applied = mv > mv[0] if mv.size else mv > 0      # an update over the start model
        result["learner"] = {
            "applied": int(gate.counters["applied"]),
            "rollbacks": int(gate.counters["rollbacks"]),
            "sink_counters": dict(gate.counters),
            "handoff": stack.handoff.status(),
            "events": [list(e) for e in gate.events][:50],   # the first 50 of those kept
            "n_events": int(gate.n_events),
            "first_model_t_s": float(t[np.argmax(applied)]) if applied.any() else None,
            "counters": st.get("counters", {}),
            "last_gate_reason": st.get("last_gate_reason"),
            "preflight": None if preflight is None else {
                k: preflight[k] for k in ("duration_s", "gate", "max_speed_m_s",
                                          "active_terms")},
        }
    if spec.keep_trace:
        # The reference is analytic (trace_arrays recomputes it) and the target differs from
        # it only in (phi, theta): the trace stores those two.
        result["trace"] = {
            "t": _rounded(t, 3), "x": _rounded(x, 4),
            "target_phi_theta": _rounded(xt[:, 6:8], 4), "mode": rec["mode"],
            "model_version": mv.tolist(), "wind_frd_m_s": _rounded(wind, 4),
            "wind_t_s": _rounded(t_wind, 4),
        }
    return result


def _error_result(spec: RunSpec, reason: str, tb: str = "") -> dict[str, Any]:
    """The result of a run that could not be flown at all (counted as lost)."""
    nan = {a: math.nan for a in AXES}
    return {"id": spec.run_id, "spec": dataclasses.asdict(spec), "status": "error",
            "diverged": True, "reason": reason, "traceback": tb, "steps": 0,
            "t_flown_s": 0.0, "mae": dict(nan), "mae_late": dict(nan),
            "mae_flat_reference": {"theta": math.nan, "alpha": math.nan},
            "max_pos_err_m": math.nan, "timing": _stats_ms(np.zeros(0)),
            "timing_mpc": _stats_ms(np.zeros(0)), "compute_ms": [], "modes": {},
            "wall_s": 0.0, "learner": None, "trace": None}


def _safe_run(spec: RunSpec, baseline: tuple[Any, dict[str, Any]] | None = None
              ) -> dict[str, Any]:
    """Worker entry: whatever happens, a result comes back."""
    try:
        return run_one(spec, baseline)
    except Exception as exc:  # noqa: BLE001 - set-up failures are reported, not raised
        return _error_result(spec, f"{type(exc).__name__}: {exc}", traceback.format_exc())


def warm_up(horizon: int, solver: str, settings: tuple[tuple[str, Any], ...] = ()
            ) -> dict[str, Any]:
    """Build (or load from the cache) the one compiled problem before workers start."""
    from dfav_fc.core.params import VehicleParams
    from dfav_fc.core.setpoints import HoldReference
    from sim_bridge.lockstep import make_loop

    t0 = time.perf_counter()
    p = VehicleParams()
    loop = make_loop("cfc", HoldReference((0.0, 0.0, -50.0), params=p), p,
                     config=_controller_config("cfc", horizon, solver, settings))
    prob = loop.controller.problem
    return {"setup_s": time.perf_counter() - t0, "compiled": bool(prob.compiled),
            "cache_hit": bool(prob.cache_hit), "qp_solver": prob.qp_solver,
            "qp_solver_reason": prob.qp_solver_reason}


class Progress:
    """Campaign progress (tqdm on stderr): runs done, lost so far, ETA, the last run."""

    def __init__(self, total: int, stream=None) -> None:
        from tqdm import tqdm

        self.total, self.done, self.lost = total, 0, 0
        stream = stream or sys.stderr
        tty = hasattr(stream, "isatty") and stream.isatty()
        # Not a terminal (a log file, CI): a line per ~5 % instead of a redrawn bar.
        self.bar = tqdm(total=total, unit="run", file=stream, dynamic_ncols=tty,
                        mininterval=0.5 if tty else 30.0,
                        miniters=1 if tty else max(1, total // 20))

    def update(self, result: dict[str, Any]) -> None:
        self.done += 1
        self.lost += bool(result.get("diverged"))
        self.bar.set_postfix_str(f"lost {self.lost}, last {result['id']}", refresh=False)
        self.bar.update(1)
        if self.done == self.total:
            self.bar.close()


def _mmss(s: float) -> str:
    s = max(0, int(round(s)))
    return f"{s // 60}:{s % 60:02d}"


def run_campaign(specs: list[RunSpec], jobs: int,
                 on_result: Callable[[dict[str, Any]], None] | None = None
                 ) -> list[dict[str, Any]]:
    """All runs, in worker processes when ``jobs > 1``; results in spec order."""
    # Slowest first (the proposed runs carry the inline learner) for a balanced pool.
    order = sorted(range(len(specs)), key=lambda i: (specs[i].controller != "proposed",
                                                     specs[i].form == "printed"))
    results: dict[int, dict[str, Any]] = {}
    if jobs <= 1:
        for i in order:
            results[i] = _safe_run(specs[i])
            if on_result:
                on_result(results[i])
    else:
        for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
            os.environ.setdefault(var, "1")  # one core per worker
        with ProcessPoolExecutor(max_workers=jobs, mp_context=get_context("spawn")) as ex:
            futs = {ex.submit(_safe_run, specs[i]): i for i in order}
            for fut in as_completed(futs):
                i = futs[fut]
                try:
                    results[i] = fut.result()
                except Exception as exc:  # noqa: BLE001 - a dead worker is a result too
                    results[i] = _error_result(specs[i], f"worker failed: "
                                                         f"{type(exc).__name__}: {exc}")
                if on_result:
                    on_result(results[i])
    return [results[i] for i in range(len(specs))]
