"""``dfav-gcs eval``: the paper's study (Sec. 4, Table 2, Figs. 5-9), side by side.

Every run flies one (trajectory, form, case, controller, seed) in the in-process lockstep
harness (``sim_bridge.lockstep``: true plant at 500 Hz, control loop at 20 Hz, simulated
clock, faster than real time); the runs are spread over worker processes. Per run it
records the Eq. 67 MAE per Table 2 axis, the computation time of every control action, the
modes of Algorithm 1 and, for the proposed controller, the learner's activity. A run that
loses the vehicle (position error above ``--diverge-m``, a non-finite plant state, an input
the plant refuses) ends there and is recorded as lost with the MAE over the part flown.

Outputs in ``--out``: ``table2.md``/``table2.csv`` (Table 2 layout), ``timing.csv``, figures in
the spirit of Figs. 5-9, ``runs/*.json`` (one per run, traces for the figure seed) and
``campaign.json``; ``--docs`` writes the Markdown report with the discussion.
``--replot`` rebuilds every output from ``runs/`` without flying.

Definitions (also in the generated report):

* MAE over the whole flight (Eq. 67, every control period from t = 0).
* theta and alpha are compared with the attitude the controller is asked to hold: the flat
  reference attitude plus the controller's offset-free trim correction (``x_target``).
  The flat reference alone ignores aerodynamics (level flight at 10 m/s needs ~14 deg
  nose-down against drag, the flat theta is 0), so errors against it are dominated by that
  offset; they are kept in the run files as ``mae_flat_reference``.
* Statistics over seeds use the runs that kept the vehicle: ``n_seeds`` is their number,
  ``diverged`` the number of seeds lost (std: sample std, 0 for one seed).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import datetime as _dt
import functools
import itertools
import json
import math
import os
import platform
import shlex
import sys
import time
import traceback
from collections import Counter
from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np

from dfav_fc.core.kinds import KINDS
from ground_tools.metrics import AXES, POSITION_AXES, UNITS, mae, tracking_errors

PAPER_TRAJECTORIES: tuple[str, ...] = ("takeoff_bank_turn", "helix", "straight_level")
# Project variants: (base trajectory, config overrides, description).
VARIANTS: dict[str, tuple[str, dict[str, float], str]] = {
    "straight_level_6ms": ("straight_level", {"speed_m_s": 6.0},
                           "straight-and-level flight at 6 m/s instead of 10 m/s"),
}
TRAJECTORIES: tuple[str, ...] = PAPER_TRAJECTORIES + tuple(VARIANTS)
FORMS: tuple[str, ...] = ("printed", "feasible")
CASES: tuple[int, ...] = (1, 2, 3)
CONTROLLERS: tuple[str, ...] = ("proposed", "cfc", "nominal")     # the paper's study
LABELS = {k.name: k.label for k in KINDS.values()}
COLORS = {k.name: k.color for k in KINDS.values()}
STYLES = {"proposed": {"ls": "-", "lw": 1.6, "zorder": 4},
          "cfc": {"ls": "-", "lw": 1.1, "zorder": 3},
          "nominal": {"ls": (0, (5, 2, 1, 2)), "lw": 1.3, "zorder": 5}}
TRAJ_LABELS = {"takeoff_bank_turn": "take-off + bank turn (Eq. 65)",
               "helix": "helix (Eq. 66)", "straight_level": "SLF",
               "straight_level_6ms": "SLF 6 m/s (variant)"}
# The helix of Eq. 66 starts at altitude ~0; it is flown 50 m up like the other two (the
# plant has no ground here and nothing in the model depends on altitude).
OFFSETS_NED_M = {"helix": (0.0, 0.0, -50.0)}
# Paper Sec. 4.1, SLF: "xi_z(0) = 39 m" while the printed reference holds 40 m: the printed
# SLF starts the vehicle 1 m low (the feasible reference itself starts at 39 m).
PRINTED_SLF_START_ALT_M = 39.0
QUICK = {"trajectories": ["helix", "straight_level"], "forms": ["feasible"], "cases": [1, 3],
         "controllers": list(CONTROLLERS), "seeds": [0], "duration": 6.0}
FULL = {"trajectories": list(PAPER_TRAJECTORIES), "forms": list(FORMS), "cases": list(CASES),
        "controllers": list(CONTROLLERS), "seeds": [0, 1, 2], "duration": 10.0}

# Paper, Table 2 as printed: (axis, case, figure, MPC-CFC, proposed), rows in print order.
# For xi_x / xi_y each case has two Fig. 5a/7a/8a rows (the two 3-D trajectories, Eqs. 65
# and 66, in presentation order); xi_z has one SLF row (Fig. b) and one 3-D row.
PAPER_TABLE2: tuple[tuple[str, int, str, float, float], ...] = (
    ("xi_y", 1, "5a", 1.5752, 0.0016), ("xi_y", 1, "5a", 0.1569, 0.0157),
    ("xi_y", 2, "7a", 2.3279, 0.0141), ("xi_y", 2, "7a", 0.2357, 0.0235),
    ("xi_y", 3, "8a", 2.8687, 0.0157), ("xi_y", 3, "8a", 0.4729, 0.0314),
    ("xi_x", 1, "5a", 0.03066, 0.0003), ("xi_x", 1, "5a", 0.0325, 0.0033),
    ("xi_x", 2, "7a", 0.4429, 0.0029), ("xi_x", 2, "7a", 0.0486, 0.049),
    ("xi_x", 3, "8a", 0.5446, 0.0033), ("xi_x", 3, "8a", 0.0966, 0.0065),
    ("xi_z", 1, "5b", 0.1711, 0.1424), ("xi_z", 1, "5a", 0.0011, 1.09e-6),
    ("xi_z", 2, "7b", 0.0999, 0.0987), ("xi_z", 2, "7a", 0.0016, 9.82e-6),
    ("xi_z", 3, "8b", 0.122, 0.0782), ("xi_z", 3, "8a", 0.002, 1.091e-5),
    ("theta", 1, "5b", 0.0482, 0.0378), ("theta", 2, "7b", 0.0376, 0.0349),
    ("theta", 3, "8b", 0.0748, 0.0284),
    ("alpha", 1, "5b", 0.0466, 0.0460), ("alpha", 2, "7b", 0.0371, 0.0344),
    ("alpha", 3, "8b", 0.069, 0.0389),
)
PAPER_MEAN_MS = {"proposed": 18.62, "cfc": 19.51}
CSV_COLUMNS = ("trajectory", "form", "case", "controller", "axis", "mae_mean", "mae_std",
               "n_seeds", "diverged")
TIMING_COLUMNS = ("controller", "mean_ms", "median_ms", "p99_ms")


# =========================================================================== one run


@dataclass(frozen=True)
class RunSpec:
    trajectory: str
    form: str
    case: int
    controller: str
    seed: int
    duration_s: float = 10.0
    horizon: int = 20
    solver: str = "sqp"
    fault_time_s: float = 5.0
    uncertainty: float = 0.3
    diverge_m: float = 10.0
    late_from_s: float = 6.0
    keep_trace: bool = False
    # Proposed only: seconds of identification flight (sim_bridge.identification) on the
    # same vehicle before the run, whose baseline model the run starts from; 0 = learn
    # online from physics alone.
    preflight_s: float = 30.0
    draw: str = "flyable"          # sim_bridge.scenario.draw_params

    @property
    def run_id(self) -> str:
        return (f"{self.trajectory}__{self.form}__case{self.case}__{self.controller}"
                f"__seed{self.seed}")


class VehicleLost(RuntimeError):
    """Raised from the step hook to end a run whose vehicle is lost."""


def make_reference(trajectory: str, form: str, duration_s: float, params=None):
    """The reference source of a grid trajectory name (paper trajectory or variant)."""
    from dfav_fc.core.params import VehicleParams
    from dfav_fc.core.reference import make_trajectory
    from dfav_fc.core.setpoints import TrajectoryReference

    params = params or VehicleParams()
    base, overrides = trajectory, {}
    if trajectory in VARIANTS:
        base, overrides, _ = VARIANTS[trajectory]
    traj = make_trajectory(base, form, duration_s=duration_s, **overrides)
    return TrajectoryReference(traj, params, offset_ned_m=OFFSETS_NED_M.get(base, (0, 0, 0)))


def initial_state(trajectory: str, form: str, ref) -> np.ndarray | None:
    """Start state: on the reference (None), except the printed SLF's 1 m low start."""
    base = VARIANTS[trajectory][0] if trajectory in VARIANTS else trajectory
    if base == "straight_level" and form == "printed":
        x0 = np.array(ref.state_at(0.0), dtype=float)
        x0[2] = -PRINTED_SLF_START_ALT_M
        return x0
    return None


def _controller_config(kind: str, horizon: int, solver: str):
    from dfav_fc.core.controller import ControllerConfig
    from dfav_fc.core.mpc import MpcConfig

    return ControllerConfig(kind=kind, mpc=MpcConfig(horizon=horizon, solver=solver))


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
    stack = FlightStack(StackConfig(controller=spec.controller, horizon=spec.horizon,
                                    solver=spec.solver, lockstep=True, ground_hold=False,
                                    commander=cc, apply_models=True))
    stack.build_controller()
    return stack


def run_one(spec: RunSpec) -> dict[str, Any]:
    """Fly one run through the shipped flight stack (virtual vehicle's sensors, estimator,
    commander, learner thread behind the hand-off); never raises for a lost vehicle."""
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
    stack = study_stack(spec, params)
    loop = stack.loop
    pcfg = plant_config(spec.case, seed=spec.seed, uncertainty=spec.uncertainty,
                        fault_time_s=spec.fault_time_s, draw=spec.draw)
    x0 = initial_state(spec.trajectory, spec.form, ref)
    if x0 is None:
        x0 = np.asarray(ref.window(0.0, 1, loop.period_s).x_ref[0], dtype=float).copy()
    vehicle = harness.study_vehicle(pcfg, x0, SensorConfig(seed=spec.seed))
    rec: dict[str, list] = {k: [] for k in ("t", "x", "x_ref", "x_target", "mode",
                                            "compute_ms", "solve_ms", "iterations",
                                            "model_version")}
    learner, preflight = None, None
    if stack.wants_learner:
        initial = None
        if spec.preflight_s > 0:
            initial, preflight = identified_baseline(spec.seed, spec.uncertainty,
                                                     spec.preflight_s, spec.draw)
        library = loop.controller.problem.discrepancy.library
        learner = LearnerThread(params, STACK_LEARNER, library=library)
        if initial is not None:
            # Identified on ideal states: recalibrate the detector on the stack's sensors,
            # as the daemon does for a registry model.
            learner.adopt(initial, calibrate=True)
        stack.attach_learner(learner, initial=initial)
        learner.start()
    base = VARIANTS[spec.trajectory][0] if spec.trajectory in VARIANTS else spec.trajectory
    overrides = VARIANTS[spec.trajectory][1] if spec.trajectory in VARIANTS else {}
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
            "events": [list(e) for e in gate.events][:50],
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


def _safe_run(spec: RunSpec) -> dict[str, Any]:
    """Worker entry: whatever happens, a result comes back."""
    try:
        return run_one(spec)
    except Exception as exc:  # noqa: BLE001 - set-up failures are reported, not raised
        return _error_result(spec, f"{type(exc).__name__}: {exc}", traceback.format_exc())


# =========================================================================== campaign


def warm_up(horizon: int, solver: str) -> dict[str, Any]:
    """Build (or load from the cache) the one compiled problem before workers start."""
    from dfav_fc.core.params import VehicleParams
    from dfav_fc.core.setpoints import HoldReference
    from sim_bridge.lockstep import make_loop

    t0 = time.perf_counter()
    p = VehicleParams()
    loop = make_loop("cfc", HoldReference((0.0, 0.0, -50.0), params=p), p,
                     config=_controller_config("cfc", horizon, solver))
    prob = loop.controller.problem
    return {"setup_s": time.perf_counter() - t0, "compiled": bool(prob.compiled),
            "cache_hit": bool(prob.cache_hit)}


class Progress:
    """A plain-text progress bar on stderr (a line per ~5 % when stderr is not a terminal)."""

    def __init__(self, total: int, stream=None) -> None:
        self.total, self.done, self.lost = total, 0, 0
        self.stream = stream or sys.stderr
        self.t0 = time.monotonic()
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self._every = max(1, total // 20)

    def update(self, result: dict[str, Any]) -> None:
        self.done += 1
        self.lost += bool(result.get("diverged"))
        if not self.tty and self.done % self._every and self.done != self.total:
            return
        el = time.monotonic() - self.t0
        eta = el / self.done * (self.total - self.done)
        frac = self.done / self.total
        bar = "#" * int(30 * frac) + "." * (30 - int(30 * frac))
        msg = (f"[{bar}] {self.done}/{self.total} runs {frac * 100:5.1f} %  "
               f"{_mmss(el)} elapsed, ETA {_mmss(eta)}, lost {self.lost}  "
               f"(last: {result['id']})")
        if self.tty:
            print("\r" + msg[:160].ljust(160), end="", file=self.stream, flush=True)
            if self.done == self.total:
                print(file=self.stream)
        else:
            print(msg, file=self.stream, flush=True)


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


# =========================================================================== aggregation


def _std(v: list[float]) -> float:
    return float(np.std(v, ddof=1)) if len(v) >= 2 else 0.0 if v else math.nan


def index_results(results: Iterable[dict[str, Any]]) -> dict[tuple, list[dict[str, Any]]]:
    idx: dict[tuple, list[dict[str, Any]]] = {}
    for r in results:
        s = r["spec"]
        idx.setdefault((s["trajectory"], s["form"], s["case"], s["controller"]), []).append(r)
    for v in idx.values():
        v.sort(key=lambda r: r["spec"]["seed"])
    return idx


def aggregate(results: list[dict[str, Any]], trajectories: list[str], forms: list[str],
              cases: list[int], controllers: list[str], key: str = "mae"
              ) -> list[dict[str, Any]]:
    """Table 2 rows: every (trajectory, form, case, axis, controller) of the grid."""
    idx = index_results(results)
    rows = []
    for traj in trajectories:
        for form in forms:
            for case in cases:
                for axis in AXES:
                    for ctrl in controllers:
                        runs = idx.get((traj, form, case, ctrl), [])
                        vals = [r[key][axis] for r in runs if not r["diverged"]
                                and math.isfinite(r[key][axis])]
                        lost = [r for r in runs if r["diverged"]]
                        flown = [r[key][axis] for r in lost if math.isfinite(r[key][axis])]
                        rows.append({"trajectory": traj, "form": form, "case": case,
                                     "controller": ctrl, "axis": axis,
                                     "mae_mean": float(np.mean(vals)) if vals else math.nan,
                                     "mae_std": _std(vals), "n_seeds": len(vals),
                                     "diverged": len(lost),
                                     # Not in the CSV: the lost runs' MAE over the part flown.
                                     "lost_mae_mean": float(np.mean(flown)) if flown
                                     else math.nan,
                                     "lost_t_mean_s": float(np.mean([r["t_flown_s"]
                                                                     for r in lost]))
                                     if lost else math.nan})
    return rows


def timing_rows(results: list[dict[str, Any]], controllers: list[str],
                mode: str | None = None) -> list[dict[str, Any]]:
    """Time per control action pooled over every completed run of each controller."""
    rows = []
    for ctrl in controllers:
        v = []
        for r in results:
            if r["spec"]["controller"] != ctrl or r["diverged"]:
                continue
            v.extend(r["compute_ms"])
        a = np.asarray(v, float)
        st = _stats_ms(a)
        rows.append({"controller": ctrl, "mean_ms": st["mean_ms"],
                     "median_ms": st["median_ms"], "p99_ms": st["p99_ms"],
                     "max_ms": st["max_ms"], "actions": int(a.size)})
    return rows


def _fmt(v: float, digits: int = 3) -> str:
    if v is None or not math.isfinite(v):
        return "n/a"
    if v == 0:
        return "0"
    if abs(v) >= 1e-3 and abs(v) < 1e4:
        dec = max(0, digits - 1 - int(math.floor(math.log10(abs(v)))))
        return f"{v:.{dec}f}"
    return f"{v:.{digits - 1}e}"


def write_table_csv(rows: list[dict[str, Any]], path: Path) -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(CSV_COLUMNS)
        for r in rows:
            w.writerow([r["trajectory"], r["form"], r["case"], r["controller"], r["axis"],
                        repr(r["mae_mean"]), repr(r["mae_std"]), r["n_seeds"],
                        r["diverged"]])


def _cell(r: dict[str, Any]) -> str:
    total = r["n_seeds"] + r["diverged"]
    if r["n_seeds"] == 0:
        if not total:
            return "not run"
        flown = r.get("lost_mae_mean", math.nan)
        return (f"lost {r['diverged']}/{total}" + (
            f" ({_fmt(flown)} over the first {r['lost_t_mean_s']:.1f} s)"
            if math.isfinite(flown) else ""))
    s = f"{_fmt(r['mae_mean'])} ± {_fmt(r['mae_std'], 2)}"
    if r["diverged"]:
        s += f" (lost {r['diverged']}/{total})"
    return s


def table_markdown(rows: list[dict[str, Any]], controllers: list[str]) -> str:
    """Rows trajectory/form/case/axis, a column per controller: mean ± std over seeds."""
    head = ("| trajectory | form | case | axis (unit) | "
            + " | ".join(LABELS[c] for c in controllers) + " |")
    lines = [head, "|" + "---|" * (4 + len(controllers))]
    groups: dict[tuple, dict[str, dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault((r["trajectory"], r["form"], r["case"], r["axis"]), {})[
            r["controller"]] = r
    for (traj, form, case, axis), by in groups.items():
        lines.append(f"| {traj} | {form} | {case} | {axis} ({UNITS[axis]}) | "
                     + " | ".join(_cell(by[c]) if c in by else "" for c in controllers)
                     + " |")
    return "\n".join(lines) + "\n"


def write_timing_csv(rows: list[dict[str, Any]], path: Path) -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(TIMING_COLUMNS)
        for r in rows:
            w.writerow([r["controller"]] + [repr(r[c]) for c in TIMING_COLUMNS[1:]])


# =========================================================================== figures


def trace_arrays(r: dict[str, Any]) -> tuple[np.ndarray, ...]:
    """(t, x, x_ref, x_target) of a run's stored trace (the reference is recomputed)."""
    tr, sp = r["trace"], r["spec"]
    t = np.asarray(tr["t"], float)
    x = np.asarray(tr["x"], float).reshape(-1, 12)
    ref = make_reference(sp["trajectory"], sp["form"], sp["duration_s"])
    period = float(t[1] - t[0]) if t.size > 1 else 0.05
    xr = ref.window(float(t[0]) if t.size else 0.0, max(t.size - 1, 1), period).x_ref[:t.size]
    xt = xr.copy()
    xt[:, 6:8] = np.asarray(tr["target_phi_theta"], float).reshape(-1, 2)
    return t, x, xr, xt


def _trace(idx, traj, form, case, ctrl, seed) -> dict[str, Any] | None:
    for r in idx.get((traj, form, case, ctrl), []):
        if r["spec"]["seed"] == seed and r.get("trace"):
            return r
    return None


def _ref_path(traj: str, form: str, duration_s: float) -> tuple[np.ndarray, np.ndarray]:
    ref = make_reference(traj, form, duration_s)
    t = np.linspace(0.0, duration_s, 401)
    s = ref.trajectory.sample_many(t)
    return t, np.asarray(s.pos_ned_m) + np.asarray(ref.offset_ned_m)


def _fault_line(ax, case: int, fault_t: float, t_max: float) -> None:
    if case == 3 and fault_t <= t_max:
        ax.axvline(fault_t, color="red", ls=":", lw=1.2, label="wing fault")


def figure_3d(idx, case: int, form: str, seed: int, controllers: list[str],
              path: Path) -> bool:
    """Fig. 5a/7a/8a analogue: 3-D paths vs reference and position error over time."""
    import matplotlib.pyplot as plt

    trajs = [t for t in ("takeoff_bank_turn", "helix")
             if any(_trace(idx, t, form, case, c, seed) for c in controllers)]
    if not trajs:
        return False
    fig = plt.figure(figsize=(6.0 * len(trajs), 9.0))
    for j, traj in enumerate(trajs):
        ax = fig.add_subplot(2, len(trajs), j + 1, projection="3d")
        axe = fig.add_subplot(2, len(trajs), len(trajs) + j + 1)
        dur = fault = None
        for ctrl in controllers:
            r = _trace(idx, traj, form, case, ctrl, seed)
            if r is None:
                continue
            dur, fault = r["spec"]["duration_s"], r["spec"]["fault_time_s"]
            t, x, xr, _ = trace_arrays(r)
            lab = LABELS[ctrl] + (f" (lost at {r['t_flown_s']:.1f} s)" if r["diverged"]
                                  else "")
            ax.plot(x[:, 0], x[:, 1], -x[:, 2], color=COLORS[ctrl], label=lab,
                    **STYLES[ctrl])
            if r["diverged"]:
                ax.scatter([x[-1, 0]], [x[-1, 1]], [-x[-1, 2]], color=COLORS[ctrl],
                           marker="x", s=40)
            e = np.linalg.norm(x[:, :3] - xr[:, :3], axis=1)
            axe.semilogy(t, np.maximum(e, 1e-5), color=COLORS[ctrl], label=lab,
                         **STYLES[ctrl])
        if dur is None:
            continue
        _, p = _ref_path(traj, form, dur)
        ax.plot(p[:, 0], p[:, 1], -p[:, 2], "k--", lw=1.0, label="reference")
        ax.set_xlabel("north (m)")
        ax.set_ylabel("east (m)")
        ax.set_zlabel("altitude (m)")
        ax.set_title(f"{TRAJ_LABELS[traj]}, {form}")
        ax.legend(fontsize=7, loc="upper left")
        _fault_line(axe, case, fault, dur)
        axe.set_xlabel("t (s)")
        axe.set_ylabel("|position error| (m)")
        axe.grid(True, which="both", alpha=0.3)
        axe.legend(fontsize=7)
    fig.suptitle(f"Case {case}: 3-D tracking (seed {seed}) - cf. paper Fig. "
                 f"{ {1: '5a', 2: '7a', 3: '8a'}.get(case, '-') }")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return True


def figure_slf(idx, traj: str, case: int, form: str, seed: int, controllers: list[str],
               path: Path) -> bool:
    """Fig. 5b/7b/8b analogue: per-axis tracking (left) and errors (right), theta/alpha."""
    import matplotlib.pyplot as plt

    from ground_tools.metrics import alpha_body_x_rad

    runs = {c: _trace(idx, traj, form, case, c, seed) for c in controllers}
    runs = {c: r for c, r in runs.items() if r is not None}
    if not runs:
        return False
    fig, axs = plt.subplots(5, 2, figsize=(12, 13), sharex=True)
    names = ["north xi_x (m)", "east xi_y (m)", "altitude -xi_z (m)", "theta (deg)",
             "alpha (deg)"]
    dur = fault = 0.0
    ref_drawn = False
    for ctrl, r in runs.items():
        dur, fault = r["spec"]["duration_s"], r["spec"]["fault_time_s"]
        t, x, xr, xt = trace_arrays(r)
        xa = xt.copy()
        xa[:, 3:6] = xr[:, 3:6]
        vals = [x[:, 0], x[:, 1], -x[:, 2], np.degrees(x[:, 7]),
                np.degrees(alpha_body_x_rad(x))]
        refs = [xr[:, 0], xr[:, 1], -xr[:, 2], np.degrees(xt[:, 7]),
                np.degrees(alpha_body_x_rad(xa))]
        errs = tracking_errors(x, xr, xt)
        lab = LABELS[ctrl] + (f" (lost at {r['t_flown_s']:.1f} s)" if r["diverged"] else "")
        for i, ax_name in enumerate(AXES):
            axs[i, 0].plot(t, vals[i], color=COLORS[ctrl], label=lab, **STYLES[ctrl])
            if i < 3 and not ref_drawn:
                axs[i, 0].plot(t, refs[i], "k--", lw=1.0, label="reference")
            elif i >= 3:
                axs[i, 0].plot(t, refs[i], color=COLORS[ctrl], ls="--", lw=0.8,
                               label=f"{LABELS[ctrl]} trimmed target")
            axs[i, 1].plot(t, errs[ax_name], color=COLORS[ctrl], label=lab, **STYLES[ctrl])
        ref_drawn = ref_drawn or not r["diverged"]
    for i in range(5):
        axs[i, 0].set_ylabel(names[i])
        axs[i, 1].set_ylabel(f"error {AXES[i]} ({UNITS[AXES[i]]})")
        for j in range(2):
            _fault_line(axs[i, j], case, fault, dur)
            axs[i, j].grid(True, alpha=0.3)
    axs[0, 0].legend(fontsize=7)
    axs[3, 0].legend(fontsize=6)
    axs[0, 1].legend(fontsize=7)
    axs[4, 0].set_xlabel("t (s)")
    axs[4, 1].set_xlabel("t (s)")
    fig.suptitle(f"Case {case}: {TRAJ_LABELS[traj]}, {form} (seed {seed}) - cf. paper Fig. "
                 f"{ {1: '5b', 2: '7b', 3: '8b'}.get(case, '-') }")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return True


def figure_wind(results: list[dict[str, Any]], seed: int, path: Path) -> bool:
    """Fig. 6 analogue: the plant's wind log split into Dryden and sinusoid components."""
    import matplotlib.pyplot as plt

    from sim_bridge.scenario import plant_config
    from sim_bridge.wind import sinusoidal_wind_frd_m_s

    cands = [r for r in results if r.get("trace") and r["spec"]["case"] >= 2
             and r["spec"]["seed"] == seed]
    if not cands:
        return False
    cands.sort(key=lambda r: (r["spec"]["case"] != 2, r["diverged"], -r["steps"]))
    r = cands[0]
    s = r["spec"]
    wcfg = plant_config(s["case"], seed=s["seed"], draw=s.get("draw", "flyable")).wind
    tw = np.asarray(r["trace"]["wind_t_s"])
    total = np.asarray(r["trace"]["wind_frd_m_s"])
    sinus = (sinusoidal_wind_frd_m_s(tw, wcfg.sinusoid_amplitude_m_s) if wcfg.sinusoid
             else np.zeros_like(total))
    dryden = total - sinus - np.asarray(wcfg.steady_frd_m_s)
    fig, axs = plt.subplots(3, 1, figsize=(10, 8), sharex=True)
    for i, comp in enumerate(("forward u", "right v", "down w")):
        axs[i].plot(tw, total[:, i], "k", lw=1.3, label="total (plant log)")
        axs[i].plot(tw, dryden[:, i], color="tab:purple", lw=1.0,
                    label="Dryden turbulence (Delta_v, Delta_w)")
        axs[i].plot(tw, sinus[:, i], color="tab:cyan", lw=1.0,
                    label="sinusoid Delta_wind = sin(8t), sin(6.01t), sin(4.02t)")
        axs[i].set_ylabel(f"{comp} (m/s)")
        axs[i].grid(True, alpha=0.3)
        _fault_line(axs[i], s["case"], s["fault_time_s"], float(tw[-1]) if tw.size else 0)
    axs[0].legend(fontsize=7, loc="upper right")
    axs[2].set_xlabel("t (s)")
    fig.suptitle(f"Wind in body axes FRD, case {s['case']}, seed {s['seed']} "
                 f"(run {r['id']}) - cf. paper Fig. 6")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return True


def figure_timing(results: list[dict[str, Any]], seed: int, controllers: list[str],
                  path: Path, source: str) -> bool:
    """Fig. 9 analogue: time per control action over one flight, and over all flights."""
    import matplotlib.pyplot as plt

    idx = index_results(results)

    def run_of(key, ctrl):
        return next((r for r in idx.get((*key, ctrl), []) if r["spec"]["seed"] == seed
                     and not r["diverged"]), None)

    pick = None
    for key in [("helix", "feasible", 2), ("helix", "feasible", 1),
                ("takeoff_bank_turn", "feasible", 2), ("straight_level", "feasible", 2)]:
        if all(run_of(key, c) is not None for c in controllers):
            pick = key
            break
    if pick is None:
        for r in results:
            if not r["diverged"]:
                pick = (r["spec"]["trajectory"], r["spec"]["form"], r["spec"]["case"])
                break
    if pick is None:
        return False
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(10, 8))
    for ctrl in controllers:
        r = run_of(pick, ctrl)
        if r is None:
            continue
        ms = np.asarray(r["compute_ms"])
        t = np.arange(ms.size) * 0.05  # one action per control period
        a1.plot(t, ms, color=COLORS[ctrl], lw=1.0,
                label=f"{LABELS[ctrl]} (mean {r['timing']['mean_ms']:.2f} ms)")
    for c, ms in PAPER_MEAN_MS.items():
        a1.axhline(ms, color=COLORS[c], ls=":", lw=1.0,
                   label=f"paper mean {LABELS[c]} {ms} ms (IPOPT, MATLAB)")
    a1.set_yscale("log")
    a1.set_xlabel("t (s)")
    a1.set_ylabel("time per control action (ms)")
    a1.set_title(f"{pick[0]} {pick[1]} case {pick[2]}, seed {seed}")
    a1.grid(True, which="both", alpha=0.3)
    a1.legend(fontsize=7)
    data, labels = [], []
    for ctrl in controllers:
        v = [ms for r in results if r["spec"]["controller"] == ctrl and not r["diverged"]
             for ms in r["compute_ms"]]
        if v:
            data.append(np.asarray(v))
            labels.append(f"{LABELS[ctrl]}\n(n={len(v)})")
    if data:
        a2.boxplot(data, whis=(1, 99), showfliers=False, showmeans=True)
        a2.set_xticks(range(1, len(labels) + 1), labels)
    for c, ms in PAPER_MEAN_MS.items():
        a2.axhline(ms, color=COLORS[c], ls=":", lw=1.0)
    a2.set_yscale("log")
    a2.set_ylabel("time per control action (ms)")
    a2.set_title("every control action of the completed runs (box: quartiles, whiskers: "
                 "1-99 %, triangle: mean)", fontsize=10)
    a2.grid(True, which="both", alpha=0.3)
    fig.suptitle(f"Computation time per control action ({source}) - cf. paper Fig. 9")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return True


def make_figures(results: list[dict[str, Any]], out: Path, grid: dict[str, Any],
                 timing_results: list[dict[str, Any]] | None = None
                 ) -> list[tuple[str, str]]:
    """Write every figure the grid has data for; returns (file name, caption)."""
    import matplotlib

    matplotlib.use("Agg")
    idx = index_results(results)
    seed = grid["seeds"][0]
    ctrls = grid["controllers"]
    made: list[tuple[str, str]] = []
    fig_no = {1: 5, 2: 7, 3: 8}
    for form in grid["forms"]:
        for case in grid["cases"]:
            name = f"case{case}_3d_{form}.png"
            if figure_3d(idx, case, form, seed, ctrls, out / name):
                made.append((name, f"Case {case}, {form}: 3-D paths and position error "
                                   f"(cf. Fig. {fig_no.get(case, '-')}a)"))
            for traj in grid["trajectories"]:
                if not traj.startswith("straight_level"):
                    continue
                name = f"case{case}_{traj}_{form}.png"
                if figure_slf(idx, traj, case, form, seed, ctrls, out / name):
                    made.append((name, f"Case {case}, {TRAJ_LABELS[traj]}, {form}: per-axis "
                                       f"tracking and errors (cf. Fig. "
                                       f"{fig_no.get(case, '-')}b)"))
    if figure_wind(results, seed, out / "wind.png"):
        made.append(("wind.png", "Wind: Dryden turbulence and sinusoid (cf. Fig. 6)"))
    src = "sequential timing pass" if timing_results else "campaign runs"
    if figure_timing(timing_results or results, seed, ctrls, out / "timing.png", src):
        made.append(("timing.png", f"Computation time per control action, {src} "
                                   f"(cf. Fig. 9)"))
    return made


# =========================================================================== report


def _feasibility(trajectories: list[str], forms: list[str], duration_s: float
                 ) -> list[dict[str, Any]]:
    from dfav_fc.core.params import ActuatorLimits, VehicleParams
    from dfav_fc.core.reference import feasibility_report

    p, lim = VehicleParams(), ActuatorLimits()
    out = []
    for traj in trajectories:
        for form in forms:
            ref = make_reference(traj, form, duration_s, p)
            rep = feasibility_report(ref.trajectory, p.mass_kg, p.g_m_s2, lim.thrust_max_n(p),
                                     math.pi / 4, dt_s=0.01)
            rep["trajectory"] = traj
            rep["thrust_max_n_limit"] = lim.thrust_max_n(p)
            out.append(rep)
    return out


AUTHORITY_LIMIT = 0.8   # share of the vane range a trim may need for a seed to be "healthy"
THRUST_MARGIN_MIN = 1.3


def plant_authority(seeds: list[int], uncertainty: float,
                    speeds: tuple[float, ...] = (6.0, 10.0),
                    draw: str = "flyable") -> list[dict[str, Any]]:
    """What each seed's true plant can hold, from its own trims (calm air, no controller).

    Vane use = max |delta| / delta_max of the hover or level-flight trim (inf: no trim inside
    the actuator limits), healthy and with the case 3 wing fault; thrust margin =
    T_max / T_hover. A seed is *healthy* when the hover and the fastest level trim need at
    most AUTHORITY_LIMIT of the vane range and the thrust margin is >= THRUST_MARGIN_MIN.
    """
    from dfav_fc.core.params import ActuatorLimits
    from dfav_fc.core.trim import trim_hover, trim_level
    from sim_bridge.scenario import plant_config

    lim = ActuatorLimits()

    def use(fn) -> tuple[float, Any]:
        try:
            tr = fn()
        except Exception:  # noqa: BLE001 - TrimError or no convergence: not holdable
            return math.inf, None
        return float(np.max(np.abs(tr.delta_rad)) / lim.delta_max_rad), tr

    out = []
    for seed in seeds:
        pc = plant_config(3, seed=seed, uncertainty=uncertainty, draw=draw)
        q = pc.params
        eff = "wing_right_eff" if pc.fault.wing == "right" else "wing_left_eff"
        qf = q.replace(**{eff: 0.0})
        hover, tr = use(lambda q=q: trim_hover(q, lim))
        row: dict[str, Any] = {
            "seed": seed, "hover": hover,
            "thrust_margin": lim.thrust_max_n(q) / float(tr.u[0]) if tr else math.nan}
        for v in speeds:
            row[f"level_{v:g}"] = use(lambda q=q, v=v: trim_level(q, v, lim))[0]
            row[f"fault_{v:g}"] = use(lambda qf=qf, v=v: trim_level(qf, v, lim))[0]
        row["healthy"] = bool(hover <= AUTHORITY_LIMIT
                              and row[f"level_{max(speeds):g}"] <= AUTHORITY_LIMIT
                              and row["thrust_margin"] >= THRUST_MARGIN_MIN)
        out.append(row)
    return out


def _authority_table(auth: list[dict[str, Any]], results, speeds=(6.0, 10.0)) -> list[str]:
    def pct(v: float) -> str:
        return "no trim" if not math.isfinite(v) else f"{v * 100:.0f} %"

    lost: Counter = Counter()
    total: Counter = Counter()
    for r in results:
        if r["spec"]["form"] == "feasible":
            total[r["spec"]["seed"]] += 1
            lost[r["spec"]["seed"]] += bool(r["diverged"])
    head = ("| seed | thrust margin | vane use: hover | "
            + " | ".join(f"level {v:g} m/s | level {v:g} m/s, wing fault" for v in speeds)
            + " | healthy | feasible runs lost |")
    lines = [head, "|" + "---|" * (5 + 2 * len(speeds))]
    for a in auth:
        cells = [f"{a['thrust_margin']:.2f}", pct(a["hover"])]
        for v in speeds:
            cells += [pct(a[f"level_{v:g}"]), pct(a[f"fault_{v:g}"])]
        lines.append(f"| {a['seed']} | " + " | ".join(cells)
                     + f" | {'yes' if a['healthy'] else 'no'} | "
                     f"{lost[a['seed']]}/{total[a['seed']]} |")
    return lines


def _position_mae(r: dict[str, Any], key: str = "mae") -> float:
    return float(np.mean([r[key][a] for a in POSITION_AXES]))


def _paired(idx, trajs, forms, cases, a: str, b: str, key: str = "mae",
            seeds: set[int] | None = None) -> list[tuple[float, float]]:
    """(a, b) position MAE of the seeds both controllers completed."""
    pairs = []
    for traj in trajs:
        for form in forms:
            for case in cases:
                ra = {r["spec"]["seed"]: r for r in idx.get((traj, form, case, a), [])}
                rb = {r["spec"]["seed"]: r for r in idx.get((traj, form, case, b), [])}
                for s in sorted(set(ra) & set(rb)):
                    if seeds is not None and s not in seeds:
                        continue
                    if not ra[s]["diverged"] and not rb[s]["diverged"]:
                        pairs.append((_position_mae(ra[s], key), _position_mae(rb[s], key)))
    return pairs


def _change(pairs: list[tuple[float, float]]) -> str:
    if not pairs:
        return "no seed completed by both"
    a = np.mean([p[0] for p in pairs])
    b = np.mean([p[1] for p in pairs])
    ratio = float(np.median([p[0] / p[1] for p in pairs if p[1] > 0] or [math.nan]))
    wins = sum(p[0] < p[1] for p in pairs)
    return (f"{(a / b - 1) * 100:+.0f} % in the mean ({_fmt(a)} m vs {_fmt(b)} m), median "
            f"paired ratio {_fmt(ratio)}, lower in {wins} of {len(pairs)} paired runs")


def discussion(results, rows, timing, grid, campaign_timing=None,
               authority: list[dict[str, Any]] | None = None) -> list[str]:
    """Statements computed from the numbers (each one a Markdown bullet)."""
    idx = index_results(results)
    ctrls, cases = grid["controllers"], grid["cases"]
    trajs = [t for t in grid["trajectories"] if t in PAPER_TRAJECTORIES]
    out: list[str] = []
    feas = ["feasible"] if "feasible" in grid["forms"] else []
    have = set(ctrls)
    # Survival.
    for form in grid["forms"]:
        parts = []
        for c in ctrls:
            rs = [r for r in results if r["spec"]["controller"] == c
                  and r["spec"]["form"] == form]
            parts.append(f"{LABELS[c]} {sum(r['diverged'] for r in rs)}/{len(rs)}")
        out.append(f"Runs lost, {form} forms (all trajectories, cases, seeds): "
                   + ", ".join(parts) + ".")
    for traj in grid["trajectories"]:
        if "feasible" not in grid["forms"]:
            continue
        parts = []
        for case in cases:
            runs = {c: idx.get((traj, "feasible", case, c), []) for c in ctrls}
            lost = {c: sum(r["diverged"] for r in runs[c]) for c in ctrls}
            seeds = sorted({r["spec"]["seed"] for c in ctrls for r in runs[c]
                            if r["diverged"]})
            parts.append(f"case {case}: " + ", ".join(
                f"{LABELS[c]} {lost[c]}/{len(runs[c])}" for c in ctrls)
                + (f" (seeds {seeds})" if seeds else ""))
        out.append(f"Lost, {TRAJ_LABELS[traj]} feasible: " + "; ".join(parts) + ".")
    # Losses vs the plant's own authority.
    healthy: set[int] | None = None
    if authority:
        healthy = {a["seed"] for a in authority if a["healthy"]}
        feas_runs = [r for r in results if r["spec"]["form"] == "feasible"]
        on_h = [r for r in feas_runs if r["spec"]["seed"] in healthy]
        on_u = [r for r in feas_runs if r["spec"]["seed"] not in healthy]
        out.append(
            f"Losses follow the plant's authority (table above): feasible runs lost on the "
            f"healthy seeds {sorted(healthy)}: {sum(r['diverged'] for r in on_h)}/{len(on_h)}; "
            f"on the other seeds {sorted({a['seed'] for a in authority} - healthy)}: "
            f"{sum(r['diverged'] for r in on_u)}/{len(on_u)}. All three controllers lose "
            f"mostly the same runs: a seed whose true plant needs most of the vane range just "
            f"to hold hover or 10 m/s level flight leaves no margin for any of them.")
    # Proposed vs CFC vs nominal, position MAE, paired.
    if feas and {"proposed", "cfc"} <= have:
        for case in cases:
            out.append(f"Proposed vs MPC-CFC, position MAE (mean of xi_x, xi_y, xi_z), "
                       f"case {case}, feasible paper trajectories: "
                       f"{_change(_paired(idx, trajs, feas, [case], 'proposed', 'cfc'))}.")
    if feas and {"proposed", "nominal"} <= have:
        for case in cases:
            out.append(f"Proposed vs nominal MPC (what the learned model adds), case {case}: "
                       f"{_change(_paired(idx, trajs, feas, [case], 'proposed', 'nominal'))}"
                       ".")
    if feas and {"cfc", "nominal"} <= have:
        out.append("MPC-CFC vs nominal MPC (what the disturbance observer adds), all cases: "
                   f"{_change(_paired(idx, trajs, feas, cases, 'cfc', 'nominal'))}.")
    if healthy and feas and {"proposed", "cfc", "nominal"} <= have:
        for case in cases:
            vs_c = _paired(idx, trajs, feas, [case], "proposed", "cfc", seeds=healthy)
            vs_n = _paired(idx, trajs, feas, [case], "proposed", "nominal", seeds=healthy)
            out.append(f"Healthy seeds only, case {case}: proposed vs MPC-CFC {_change(vs_c)}; "
                       f"proposed vs nominal {_change(vs_n)}.")
    if feas and {"proposed", "cfc"} <= have:
        late = grid["late_from_s"]
        out.append(f"Late window only (t >= {late:g} s: start transients over and, "
                   f"learning online, the learner's baseline in): "
                   f"proposed vs MPC-CFC "
                   f"{_change(_paired(idx, trajs, feas, cases, 'proposed', 'cfc', 'mae_late'))}"
                   f"; proposed vs nominal "
                   f"{_change(_paired(idx, trajs, feas, cases, 'proposed', 'nominal', 'mae_late'))}"
                   ".")
        # Cells of the table where proposed < CFC, and the paper's ratios.
        by = {(r["trajectory"], r["form"], r["case"], r["axis"], r["controller"]): r
              for r in rows}
        cells = wins = 0
        ratios = []
        for traj in trajs:
            for case in cases:
                for axis in AXES:
                    p = by.get((traj, "feasible", case, axis, "proposed"))
                    c = by.get((traj, "feasible", case, axis, "cfc"))
                    if p and c and p["n_seeds"] and c["n_seeds"]:
                        cells += 1
                        wins += p["mae_mean"] < c["mae_mean"]
                        if p["mae_mean"] > 0:
                            ratios.append(c["mae_mean"] / p["mae_mean"])
        paper_ratios = [c / p for _, _, _, c, p in PAPER_TABLE2]
        ours_ratio = float(np.median(ratios)) if ratios else math.nan
        out.append(f"Table 2 cells (feasible paper trajectories, every case and axis) where the "
                   f"proposed mean MAE is below MPC-CFC's: {wins} of {cells}. Median ratio "
                   f"MPC-CFC / proposed: ours {_fmt(ours_ratio)}"
                   f", the paper's {_fmt(float(np.median(paper_ratios)))} (paper range "
                   f"{_fmt(min(paper_ratios))} to {_fmt(max(paper_ratios))}, i.e. the paper "
                   f"reports the proposed controller better in "
                   f"{sum(x > 1 for x in paper_ratios)} of {len(paper_ratios)} cells).")
    # Case 3 vs case 2 (the fault), per controller.
    if feas and {2, 3} <= set(cases):
        parts = []
        for c in ctrls:
            pr = []
            for traj in trajs:
                r2 = {r["spec"]["seed"]: r for r in idx.get((traj, "feasible", 2, c), [])}
                r3 = {r["spec"]["seed"]: r for r in idx.get((traj, "feasible", 3, c), [])}
                for s in set(r2) & set(r3):
                    if not r2[s]["diverged"] and not r3[s]["diverged"]:
                        pr.append((_position_mae(r3[s]), _position_mae(r2[s])))
            parts.append(f"{LABELS[c]} {_change(pr)}")
        out.append("Effect of the wing fault (case 3 vs case 2, seeds that survived both): "
                   + "; ".join(parts) + ".")
    # SLF angles.
    for traj in grid["trajectories"]:
        if not traj.startswith("straight_level") or not feas:
            continue
        for axis in ("theta", "alpha"):
            parts = []
            for case in cases:
                vals = []
                for c in ctrls:
                    r = next((x for x in rows if x["trajectory"] == traj
                              and x["form"] == "feasible" and x["case"] == case
                              and x["axis"] == axis and x["controller"] == c), None)
                    if r:
                        vals.append(f"{LABELS[c]} {_fmt(r['mae_mean'])}")
                parts.append(f"case {case}: " + ", ".join(vals))
            out.append(f"{TRAJ_LABELS[traj]} feasible, {axis} MAE (deg, vs trimmed target): "
                       + "; ".join(parts) + ".")
    # Learner.
    lr = [r for r in results if r["spec"]["controller"] == "proposed" and r.get("learner")]
    if lr:
        with_model = [r for r in lr if r["learner"]["applied"] > 0]
        first = [r["learner"]["first_model_t_s"] for r in with_model
                 if r["learner"]["first_model_t_s"] is not None]
        rb = sum(r["learner"]["rollbacks"] for r in lr)
        gates = Counter(_gate_kind(r["learner"]["last_gate_reason"]) for r in lr
                        if r["learner"]["applied"] == 0 and r["learner"]["last_gate_reason"])
        no_model = Counter(r["spec"]["trajectory"] for r in lr if r["learner"]["applied"] == 0)
        pre = [r for r in lr if (r["learner"].get("preflight") or {}).get("active_terms")]
        s = ""
        if pre:
            n_terms = [sum(len(v) for v in r["learner"]["preflight"]["active_terms"].values())
                       for r in pre]
            s = (f"Identification flights: {len(pre)} of {len(lr)} proposed runs started from "
                 f"an identified baseline (median {int(np.median(n_terms))} active terms over "
                 f"the six outputs). ")
        s += (f"Learner: an online update was applied in {len(with_model)} of {len(lr)} "
              f"proposed runs (median first update at t = "
              f"{_fmt(float(np.median(first)) if first else math.nan)} s; "
              f"{sum(r['learner']['applied'] for r in lr)} updates in all); {rb} watchdog "
              f"rollbacks in total.")
        if with_model and "nominal" in have:
            nom = {(r["spec"]["trajectory"], r["spec"]["form"], r["spec"]["case"],
                    r["spec"]["seed"]): r for r in results if r["spec"]["controller"] == "nominal"}
            twins = [nom.get((r["spec"]["trajectory"], r["spec"]["form"], r["spec"]["case"],
                              r["spec"]["seed"])) for r in with_model]
            rolled = [r for r in with_model if r["learner"]["rollbacks"]]
            n_lost = sum(r["diverged"] for r in with_model)
            pairs = [(_position_mae(r, "mae_late"), _position_mae(t, "mae_late"))
                     for r, t in zip(with_model, twins, strict=True)
                     if t is not None and not r["diverged"] and not t["diverged"]]
            s += (f" Late-window position MAE of the completed runs that flew a model vs "
                  f"nominal MPC on the same plant: {_change(pairs)}.")
            s += (f" Of the runs that flew a learned model, {n_lost}"
                  f" were lost (nominal MPC on the same plant and seed: "
                  f"{sum(bool(t and t['diverged']) for t in twins)}); "
                  f"{sum(r['diverged'] for r in rolled)} of the {len(rolled)} runs with a "
                  f"rollback were lost after it.")
        if no_model:
            s += (" Runs without any model, by trajectory: "
                  + ", ".join(f"{k} {v}" for k, v in sorted(no_model.items())) + ".")
        if gates:
            s += (" Last gate verdict in those runs: "
                  + ", ".join(f"'{k}' {v}x" for k, v in gates.most_common(3)) + ".")
        out.append(s)
    # Timing.
    tr = {t["controller"]: t for t in timing}
    parts = [f"{LABELS[c]} mean {_fmt(tr[c]['mean_ms'])} ms, median {_fmt(tr[c]['median_ms'])}"
             f" ms, p99 {_fmt(tr[c]['p99_ms'])} ms" for c in ctrls if c in tr]
    if "proposed" in tr and math.isfinite(tr["proposed"]["mean_ms"]):
        parts.append(f"the paper's 18.62 ms (proposed) is "
                     f"{18.62 / tr['proposed']['mean_ms']:.1f}x our proposed mean")
    s = "Time per control action: " + "; ".join(parts) + "."
    ct = {t["controller"]: t for t in campaign_timing or []}
    if ct and ct is not tr and all(c in ct and c in tr for c in ctrls):
        s += (" Inside the parallel campaign the same controllers took "
              + ", ".join(f"{LABELS[c]} {_fmt(ct[c]['mean_ms'])} ms" for c in ctrls)
              + " (mean; cores shared with the other worker).")
    out.append(s)
    return out


def _gate_kind(reason: str | None) -> str:
    if not reason:
        return ""
    return reason.split(":")[0].strip()


INFEASIBLE_TEXT = """\
The trajectories exactly as printed (Eqs. 65, 66 and the SLF description) cannot be flown
by this vehicle: with the paper's own limits (|phi|, |theta| <= pi/4) and the thrust limit of
the actuator model (T <= {tmax:.1f} N, about 2 m g), `feasibility_report` over the 10 s gives:

{table}

The printed take-off needs a bank of ~88 deg at t = 0 (20 m/s^2 sideways for `5 cos(2t)` while
`exp(-3t)` asks for almost free fall) and the printed helix climbs at 50 m/s; no controller
with bounded tilt can track them, so every printed 3-D run is expected to end lost (position
error > {div:g} m) and its MAE is only over the part flown. The printed SLF reference itself
is inside the limits (a constant 40 m), but the paper starts the vehicle at 39 m: a 1 m
altitude step at t = 0 on top of 10 m/s level flight, which the controllers must absorb (the
lost-runs table shows whether they do). The `feasible` forms keep the shapes with
amplitudes and rates inside the limits (`dfav_fc/core/reference.py`); they are the ones the
comparison with the paper's numbers rests on.
"""

WHY_TEXT = """\
Why the numbers differ from the paper's (context for the bullets above; the measured
statements are the bullets, these are our reading of them):

* **References.** The paper's MAEs are for the printed trajectories, which this vehicle model
  cannot fly (above); ours are for the feasible forms (smaller amplitudes and rates), so
  absolute values are not comparable, only orderings and ratios are.
* **MPC-CFC is strong here.** Our MPC-CFC has a nonlinear disturbance observer on all six
  dynamic rows and the same offset-free target as the other two (`docs/controller.md`); it
  removes slowly varying model error within a few tenths of a second. The paper's MPC-CFC
  errors (up to 2.9 m on xi_y) suggest a much weaker baseline than this one. Where the
  plant has little authority left, the observer's estimate can also push the vehicle over
  the edge (compare its lost runs with nominal MPC's).
* **What the learned model can and cannot know.** The proposed controller starts from the
  baseline identified on the same vehicle in calm air and adapts it online; against nominal
  MPC (same physics, no correction) that model is the whole difference, and it lowers the
  error in nearly every paired run of every case. Against MPC-CFC it is on par in calm air
  (Case 1) but about twice as large in the median paired run with wind (Cases 2 and 3): the
  discrepancy of the wind is not a function of the state the library sees (the controller
  knows no wind), so the model can only follow it through its online offset updates, which
  start after a detected divergence and need ~0.6 s of data each, while the observer tracks
  a gust continuously. The means are dominated by a few runs on vehicles with little
  authority left (lost or metres off), which is why the mean and the median paired ratio
  disagree; the healthy-seed bullets avoid them. A vehicle whose identification flight
  departed even at a quarter of the excitation gets no baseline and learns from physics
  alone (the identification bullet counts them).
* **Uncertainty draws.** 30 % independent uniform errors on every parameter produce vehicles
  that need most of their vane range just to trim (the authority table); all three
  controllers lose largely the same seeds, so these losses say little about the
  controllers. The paper reports no losses; its uncertainty evidently did not eat into the
  actuator margins like this. Compare the controllers on the healthy seeds.
* **Algorithm 1's terminal LQR.** Inside the terminal ball (||e|| <= 0.04) every controller
  applies the LQR law; MPC-CFC, whose observer brings it there, spends many steps in that
  cheap mode, which also lowers its mean time per action.
* **Timing.** Ours: compiled Gauss-Newton SQP-RTI + HPIPM (one QP per action, N = {horizon},
  C code) on {cores} vCPUs of this machine; the paper: MATLAB + CasADi 3.5.5 + IPOPT on a
  2.2 GHz dual core (18.62 ms proposed, 19.51 ms MPC-CFC). The learner's own time is not
  part of a control action (it runs in its own thread on the vehicle); the run files record
  it (`learner.learner_ms_total`). IPOPT timing of the identical problem is
  `dfav-fc bench mpc`'s job.
"""


def _timing_table(timing: list[dict[str, Any]], results: list[dict[str, Any]]) -> list[str]:
    lines = ["| controller | actions | mean (ms) | median (ms) | p99 (ms) | max (ms) | "
             "paper mean (ms) | MPC-mode share | MPC-mode mean (ms) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for t in timing:
        c = t["controller"]
        rs = [r for r in results if r["spec"]["controller"] == c and not r["diverged"]]
        n_all = sum(sum(r["modes"].values()) for r in rs)
        n_mpc = sum(r["modes"].get("mpc", 0) for r in rs)
        mpc_ms = sum(r["modes"]["mpc"] * r["timing_mpc"]["mean_ms"] for r in rs
                     if r["modes"].get("mpc", 0))
        share = f"{n_mpc / n_all * 100:.0f} %" if n_all else "n/a"
        lines.append(f"| {LABELS[c]} | {t['actions']} | {_fmt(t['mean_ms'])} | "
                     f"{_fmt(t['median_ms'])} | {_fmt(t['p99_ms'])} | {_fmt(t['max_ms'])} | "
                     f"{PAPER_MEAN_MS.get(c, 'n/a')} | {share} | "
                     f"{_fmt(mpc_ms / n_mpc if n_mpc else math.nan)} |")
    return lines


def _position_table(results, grid, key: str) -> list[str]:
    """Position MAE (mean of the three axes) per trajectory/form/case, mean over survivors."""
    idx = index_results(results)

    def cell(rs: list[dict[str, Any]]) -> str:
        v = [_position_mae(r, key) for r in rs if not r["diverged"]]
        lost = len(rs) - len(v)
        text = _fmt(float(np.mean(v))) if v else "lost"
        return text + (f" ({lost}/{len(rs)} lost)" if lost and v else "")

    return _grid_table(idx, grid, cell)


def _grid_table(idx, grid: dict[str, Any], cell: Callable[[list[dict[str, Any]]], str]
                ) -> list[str]:
    """Markdown rows trajectory x form x case, one column per controller: cell(runs)."""
    ctrls = grid["controllers"]
    lines = ["| trajectory | form | case | " + " | ".join(LABELS[c] for c in ctrls) + " |",
             "|" + "---|" * (3 + len(ctrls))]
    for traj, form, case in itertools.product(grid["trajectories"], grid["forms"],
                                              grid["cases"]):
        cells = [cell(idx.get((traj, form, case, c), [])) for c in ctrls]
        lines.append(f"| {traj} | {form} | {case} | " + " | ".join(cells) + " |")
    return lines


def draws_bullet(grid: dict[str, Any]) -> str:
    from dfav_fc.core.params import VehicleParams
    from sim_bridge.scenario import draw_params

    draw = grid.get("draw", "flyable")
    if draw != "flyable":
        return "* Vehicles: the raw 30 % draw of each seed (`--draw any`), flyable or not."
    refused = {s: draw_params(VehicleParams(), grid["uncertainty"], s)[1]
               for s in grid["seeds"]}
    total = sum(refused.values())
    per = ", ".join(f"seed {s}: {n}" for s, n in refused.items() if n)
    return (f"* Vehicles: flyable draws (`--draw flyable`, `sim_bridge/scenario.py`): a draw "
            f"whose true plant cannot trim hover and level flight at 6 and 10 m/s, with and "
            f"without the wing fault, inside 80 % of each actuator's range with a thrust "
            f"margin >= 1.3 is redrawn from the seed's stream. {total} draws refused for "
            f"{len(grid['seeds'])} vehicles" + (f" ({per})." if per else "."))


def write_docs(path: Path, out: Path, results, rows, timing, grid, meta,
               figures: list[tuple[str, str]], campaign_timing=None, timing_results=None,
               late_rows=None) -> None:
    idx = index_results(results)
    ctrls = grid["controllers"]
    rel = os.path.relpath(out, path.parent)
    run_s = sum(r.get("wall_s", 0.0) for r in results)
    par = run_s / meta["flying_wall_s"] if meta.get("flying_wall_s") else math.nan
    lines = ["# Results: the paper's study, reproduced (issue 7)", "",
             "Generated by", "", "```", meta["command"], "```", "",
             f"on {meta['date']} in {_mmss(meta['wall_s'])} (m:ss) wall time "
             f"({meta['n_runs']} runs, {meta['jobs']} worker processes on {meta['cores']} "
             f"cores, {meta['platform']}"
             + f"; the runs' own durations sum to {_mmss(run_s)}, i.e. {par:.2f} runs in "
             f"flight on average while flying"
             + (f"; load average at the end {meta['load_avg_end'][1]:.1f} (5 min), "
                f"{meta['load_avg_end'][2]:.1f} (15 min)" if meta.get("load_avg_end") else "")
             + "). Do not edit: rerun the command (or add `--replot` "
             f"to rebuild tables, figures and this page from `{rel}/runs/` without flying).",
             "", "## Set-up", "",
             f"* Grid: trajectories {', '.join(grid['trajectories'])}; forms "
             f"{', '.join(grid['forms'])}; cases {', '.join(map(str, grid['cases']))}; "
             f"controllers {', '.join(LABELS[c] for c in ctrls)}; seeds "
             f"{', '.join(map(str, grid['seeds']))}.",
             draws_bullet(grid),
             f"* {grid['duration']:g} s per flight"
             f"{' (as the paper)' if grid['duration'] == 10 else ''}; prediction horizon "
             f"N = {grid['horizon']} x 0.05 s; solver `{grid['solver']}`; 30 % parametric "
             f"uncertainty (the seed draws it, and the turbulence); case 3 wing fault at "
             f"t = {grid['fault_time']:g} s.",
             (f"* The proposed controller starts each run from the baseline model of a "
              f"{grid.get('preflight_s', 0):g} s identification flight on the same vehicle "
              "(its seeded parametric uncertainty, calm air, nominal MPC along a multisine "
              "reaching ~10 m/s: `sim_bridge/identification.py`, `docs/learner.md`), as the "
              "paper identifies its baseline from data, and adapts it online (divergence "
              "detection, recovery). MPC-CFC and nominal MPC get no such flight: MPC-CFC's "
              "observer needs none."
              if grid.get("preflight_s", 0) > 0 else
              "* The proposed controller learns online from physics alone (`--preflight 0`): "
              "it flies as nominal MPC until its first baseline (400 samples at 100 Hz, "
              "~4 s)."),
             "* The shipped flight stack (`dfav_fc/stack.py`) in the in-process lockstep "
             "harness (`sim_bridge/harness.py`): the virtual vehicle's own MAVLink sensor "
             "messages (noise, rates, timestamps of `dfav-sim run`; true plant RK4 at 500 Hz) "
             "into the estimator and commander, control at 20 Hz; the proposed controller's "
             "learner runs in its background thread behind the deterministic hand-off "
             "(`dfav_fc/handoff.py`), with the gate's watchdog. The MAE is of the true state.",
             "* MAE (Eq. 67) over the whole flight, per axis: xi_x north, xi_y east, xi_z "
             "down (m); theta pitch and alpha = atan2(w_b, u_b) of the ground velocity in "
             "body axes (deg), both against the attitude the controller is asked to hold "
             "(flat reference + its offset-free trim; the flat reference's theta = 0 in level "
             "flight ignores the ~14 deg nose-down needed against drag at 10 m/s).",
             f"* A run is **lost** when the position error exceeds {grid['diverge_m']:g} m "
             "(about 5x the largest feasible amplitude: the vehicle is out of control) or "
             "the plant refuses to integrate (non-finite state, invalid input); the table's "
             "mean ± std (sample std, 0 for one seed) is over the seeds that kept the "
             "vehicle and `lost k/n` counts the others (CSV: `n_seeds` = seeds in the "
             "statistics, `diverged` = seeds lost).",
             "* Every run starts on the reference state with the true plant's hover trim on "
             "the actuators, armed, the trajectory started at t = 0 by the commander, "
             "except the printed SLF, which starts 1 m below its "
             "40 m reference as in the paper (xi_z(0) = 39 m). In SLF that attitude is the "
             "flat theta = 0 while level flight needs ~14-18 deg nose-down, so the first "
             "~0.5 s of the theta/alpha errors "
             "is a start transient (the late window below excludes it).",
             "* alpha at the 1-2 m/s of the feasible 3-D trajectories is ill-conditioned (a few "
             "cm/s of velocity error or gust moves it by degrees); the paper reports theta and "
             "alpha for SLF only.",
             "* Helix flown 50 m up (Eq. 66 starts at altitude 0); the plant has no ground.",
             ""]
    if any(t in VARIANTS for t in grid["trajectories"]):
        lines[-1:-1] = ["* Variants: " + "; ".join(f"`{k}`: {v[2]}" for k, v in VARIANTS.items()
                                                   if k in grid["trajectories"]) + "."]
    errors = [r for r in results if r["status"] == "error"]
    if errors:
        lines += [f"**Harness errors: {len(errors)} runs** (counted as lost): "
                  + "; ".join(f"{r['id']}: {r['reason']}" for r in errors[:5]), ""]
    # Infeasibility.
    # Infeasibility of the printed forms: a fixed paragraph, whatever was flown.
    rep = _feasibility([t for t in grid["trajectories"] if t in PAPER_TRAJECTORIES],
                       ["printed", "feasible"], grid["duration"])
    tab = ["| trajectory | form | max speed (m/s) | max tilt (deg) | max thrust (N) | "
           "violations |", "|---|---|---|---|---|---|"]
    for r in rep:
        tab.append(f"| {r['trajectory']} | {r['form']} | {r['max_speed_m_s']:.1f} | "
                   f"{math.degrees(r['max_tilt_rad']):.1f} | {r['max_thrust_n']:.1f} | "
                   f"{'; '.join(r['violations']) or 'none'} |")
    lines += ["## The printed trajectories are infeasible", "",
              INFEASIBLE_TEXT.format(tmax=rep[0]["thrust_max_n_limit"],
                                     table="\n".join(tab), div=grid["diverge_m"]), ""]
    # Survival table.

    def lost_cell(rs: list[dict[str, Any]]) -> str:
        lost = [r for r in rs if r["diverged"]]
        text = f"{len(lost)}/{len(rs)}"
        if lost:
            text += " (at " + ", ".join(f"{r['t_flown_s']:.1f}" for r in lost) + " s)"
        return text

    lines += ["## Lost runs", ""] + _grid_table(idx, grid, lost_cell)
    auth = plant_authority(grid["seeds"], grid["uncertainty"], draw=grid.get("draw", "flyable"))
    lines += ["", "## Plant authority per seed", "",
              "The seed draws the true plant's 30 % parameter errors. Its own trims (calm air, "
              "no controller: `dfav_fc/core/trim.py` on the true parameters) show how much of "
              "the vane range (|delta| <= 0.35 rad) the vehicle needs just to hold hover or "
              "level flight, and `no trim` when it cannot hold it inside the actuator limits "
              "at all. A seed is *healthy* when hover and 10 m/s level flight need at most "
              f"{AUTHORITY_LIMIT * 100:.0f} % of the vane range and the thrust margin "
              f"T_max / T_hover is at least {THRUST_MARGIN_MIN}.", ""]
    lines += _authority_table(auth, results)
    lines += ["", "## Table 2 (ours): MAE, mean ± std over seeds", "",
              f"Also in [`table2.csv`]({rel}/table2.csv) and [`table2.md`]({rel}/table2.md).",
              "", table_markdown(rows, ctrls)]
    # Next to the paper.
    lines += ["## Next to the paper's Table 2", "",
              "The paper's rows are for its printed trajectories; ours for the feasible forms "
              "(the printed 3-D ones are lost, see above). The paper does not say which of "
              "its two Fig. 5a/7a/8a rows is which 3-D trajectory: we assume print order "
              "(take-off Eq. 65 first, helix Eq. 66 second) for xi_x and xi_y, and show both "
              "of ours for its single 3-D xi_z row.", "",
              "| axis | case | paper row | paper MPC-CFC | paper proposed | our trajectory | "
              + " | ".join(f"our {LABELS[c]}" for c in ctrls) + " |",
              "|" + "---|" * (6 + len(ctrls))]
    by = {(r["trajectory"], r["form"], r["case"], r["axis"], r["controller"]): r for r in rows}
    seen: Counter = Counter()
    for axis, case, fig, cfc, prop in PAPER_TABLE2:
        if case not in grid["cases"]:
            continue
        k = seen[(axis, case, fig[-1])]
        seen[(axis, case, fig[-1])] += 1
        if fig.endswith("b"):
            ours = ["straight_level"]
        elif axis == "xi_z":
            ours = ["takeoff_bank_turn", "helix"]
        else:
            ours = [("takeoff_bank_turn", "helix")[k]]
        for traj in ours:
            if traj not in grid["trajectories"]:
                continue
            form = "feasible" if "feasible" in grid["forms"] else grid["forms"][0]
            cells = [_cell(by[(traj, form, case, axis, c)])
                     if (traj, form, case, axis, c) in by else "" for c in ctrls]
            lines.append(f"| {axis} ({UNITS[axis]}) | {case} | Fig. {fig} | {_fmt(cfc)} | "
                         f"{_fmt(prop)} | {traj} {form} | " + " | ".join(cells) + " |")
    # Whole flight vs late window.
    lines += ["", "## Position MAE: whole flight vs late window", "",
              "Mean of the xi_x, xi_y, xi_z MAEs (m), averaged over the seeds that kept the "
              f"vehicle. Late window: t >= {grid['late_from_s']:g} s (start transients "
              f"over; also in [`table2_late.csv`]({rel}/table2_late.csv)).", "",
              "Whole flight (Eq. 67):", ""] + _position_table(results, grid, "mae") + [
              "", f"Late window (t >= {grid['late_from_s']:g} s):", ""] + _position_table(
              results, grid, "mae_late")
    # Timing.
    lines += ["", "## Computation time per control action (Fig. 9)", "",
              "Paper: 18.62 ms proposed, 19.51 ms MPC-CFC (mean, IPOPT, MATLAB, 2.2 GHz dual "
              "core). Ours: every control action (`compute_time_s` of Algorithm 1: target, "
              "LQR or MPC solve, fallbacks) of the completed runs.", ""]
    if timing_results:
        lines += [f"**Timing pass** ([`timing.csv`]({rel}/timing.csv)): the feasible paper "
                  "trajectories, every case, the first seed, flown one run at a time with "
                  "nothing else on the machine "
                  f"({_mmss(meta.get('timing_pass_wall_s', 0))} wall time).", ""]
        lines += _timing_table(timing, timing_results)
        lines += ["", f"**Inside the campaign** ([`timing_campaign.csv`]"
                      f"({rel}/timing_campaign.csv)): every completed run, {meta['jobs']} "
                      f"worker processes on {meta['cores']} vCPUs. Parallel runs slow each "
                      "other down (shared cores and caches), so these are upper figures.", ""]
        lines += _timing_table(campaign_timing or [], results)
    else:
        lines += [f"Every completed run of the campaign ([`timing.csv`]({rel}/timing.csv)); "
                  f"{meta['jobs']} worker processes on {meta['cores']} vCPUs"
                  + (" (parallel runs share the cores: upper figures)." if meta["jobs"] > 1
                     else "."), ""]
        lines += _timing_table(timing, results)
    # Figures.
    lines += ["", "## Figures", ""]
    for name, cap in figures:
        lines += [f"**{cap}**", "", f"![{cap}]({rel}/{name})", ""]
    # Discussion.
    lines += ["## Discussion", "", "Computed from the runs above:", ""]
    lines += [f"* {s}" for s in discussion(results, rows, timing, grid,
                                           campaign_timing if timing_results else None,
                                           auth)]
    lines += ["", WHY_TEXT.format(horizon=grid["horizon"], cores=meta["cores"])]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")


# =========================================================================== command


def parse_seeds(tokens: list[str] | None) -> list[int] | None:
    """``3`` -> 0, 1, 2; ``0,4,7`` or ``0 4 7`` -> those; ``2-5`` -> 2..5."""
    if not tokens:
        return None
    toks = [t for tok in tokens for t in tok.split(",") if t]
    if len(toks) == 1 and "-" not in toks[0]:
        n = int(toks[0])
        if n < 1:
            raise argparse.ArgumentTypeError("--seeds N needs N >= 1")
        return list(range(n))
    out: list[int] = []
    for t in toks:
        if "-" in t[1:]:
            a, b = t.split("-", 1)
            out.extend(range(int(a), int(b) + 1))
        else:
            out.append(int(t))
    return out


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--trajectories", nargs="+", choices=TRAJECTORIES, default=None,
                   help=f"default: {' '.join(PAPER_TRAJECTORIES)} (variant: "
                        f"{' '.join(VARIANTS)})")
    p.add_argument("--forms", nargs="+", choices=FORMS, default=None, help="default: both")
    p.add_argument("--cases", nargs="+", type=int, choices=[0, 1, 2, 3], default=None,
                   help="default: 1 2 3")
    p.add_argument("--controllers", nargs="+", choices=CONTROLLERS, default=None,
                   help="default: all three")
    p.add_argument("--seeds", nargs="+", default=None,
                   help="N (seeds 0..N-1), or a list '0 4 7' / '0,4,7', or a range '2-5' "
                        "(default 3)")
    p.add_argument("--duration", type=float, default=None, help="simulated s per run (10)")
    p.add_argument("--horizon", type=int, default=20, help="prediction steps N")
    p.add_argument("--solver", choices=["sqp", "ipopt"], default="sqp")
    p.add_argument("--fault-time", type=float, default=5.0, help="case 3 wing fault time (s)")
    p.add_argument("--uncertainty", type=float, default=0.3, help="parametric uncertainty")
    p.add_argument("--diverge-m", type=float, default=10.0,
                   help="position error (m) at which a run counts as lost and stops")
    p.add_argument("--late-from", type=float, default=None,
                   help="start of the late MAE window (s); default 0.6 x duration")
    p.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="worker processes")
    p.add_argument("--out", default="results", help="results folder")
    p.add_argument("--docs", default=None, help="also write the Markdown report here")
    p.add_argument("--traces", choices=["first", "all", "none"], default="first",
                   help="keep state traces in runs/*.json for the first seed (figures), all "
                        "seeds, or none")
    p.add_argument("--quick", action="store_true",
                   help="CI grid: helix + straight_level feasible, cases 1 3, all "
                        "controllers, seed 0, 6 s")
    p.add_argument("--timing-pass", choices=["auto", "on", "off"], default="auto",
                   help="re-fly the feasible paper trajectories (first seed) one run at a time "
                        "for the timing table and Fig. 9; auto: on when --jobs > 1 without "
                        "--quick (parallel runs share the cores and inflate the timings)")
    p.add_argument("--draw", choices=["flyable", "any"], default="flyable",
                   help="flyable (default): redraw a vehicle that cannot trim hover and "
                        "6/10 m/s level flight (sim_bridge.scenario.flyable); any: raw draw")
    p.add_argument("--preflight", type=float, default=30.0, metavar="S",
                   help="proposed controller: seconds of identification flight on the same "
                        "vehicle (calm air, multisine) whose baseline model each run starts "
                        "from; 0 = learn online from physics alone (default 30)")
    p.add_argument("--replot", action="store_true",
                   help="rebuild tables, figures and docs from OUT/runs without flying")


def _grid(args: argparse.Namespace) -> dict[str, Any]:
    base = QUICK if args.quick else FULL
    g = {
        "trajectories": args.trajectories or base["trajectories"],
        "forms": args.forms or base["forms"],
        "cases": args.cases or base["cases"],
        "controllers": args.controllers or base["controllers"],
        "seeds": parse_seeds(args.seeds) or base["seeds"],
        "duration": args.duration or base["duration"],
        "horizon": args.horizon, "solver": args.solver, "fault_time": args.fault_time,
        "uncertainty": args.uncertainty, "diverge_m": args.diverge_m,
        "preflight_s": args.preflight, "draw": args.draw,
    }
    g["late_from_s"] = args.late_from if args.late_from is not None else 0.6 * g["duration"]
    # De-duplicate, keep order.
    for k in ("trajectories", "forms", "cases", "controllers", "seeds"):
        g[k] = list(dict.fromkeys(g[k]))
    return g


def build_specs(grid: dict[str, Any], traces: str = "first") -> list[RunSpec]:
    specs = []
    for traj in grid["trajectories"]:
        for form in grid["forms"]:
            for case in grid["cases"]:
                for ctrl in grid["controllers"]:
                    for k, seed in enumerate(grid["seeds"]):
                        specs.append(RunSpec(
                            traj, form, int(case), ctrl, int(seed), grid["duration"],
                            grid["horizon"], grid["solver"], grid["fault_time"],
                            grid["uncertainty"], grid["diverge_m"], grid["late_from_s"],
                            keep_trace=traces == "all" or (traces == "first" and k == 0),
                            preflight_s=float(grid.get("preflight_s", 30.0)),
                            draw=grid.get("draw", "flyable")))
    return specs


def timing_specs(grid: dict[str, Any]) -> list[RunSpec]:
    """The sequential timing pass: feasible paper trajectories, every case and controller,
    the first seed, flown one at a time so that no other run shares the cores."""
    form = "feasible" if "feasible" in grid["forms"] else grid["forms"][0]
    trajs = [t for t in grid["trajectories"] if t in PAPER_TRAJECTORIES] or grid["trajectories"]
    g = {**grid, "trajectories": trajs, "forms": [form], "seeds": grid["seeds"][:1]}
    return build_specs(g, "none")


def _command_line() -> str:
    argv0 = os.path.basename(sys.argv[0]) if sys.argv else ""
    if argv0 in ("evaluation.py", "-m") or argv0.endswith("evaluation.py"):
        prog = ["python", "-m", "ground_tools.evaluation"]
    else:
        prog = [argv0 or "dfav-gcs"]
    return " ".join(shlex.quote(a) for a in prog + sys.argv[1:])


def _json_default(o: Any) -> Any:
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o)}")


def _load_runs(out: Path, sub: str = "runs") -> list[dict[str, Any]]:
    return [json.loads(p.read_text()) for p in sorted((out / sub).glob("*.json"))]


def _save_run(out: Path, sub: str, r: dict[str, Any]) -> None:
    (out / sub / f"{r['id']}.json").write_text(json.dumps(r, default=_json_default))


def _fly(specs: list[RunSpec], jobs: int, out: Path, sub: str, what: str
         ) -> list[dict[str, Any]]:
    (out / sub).mkdir(parents=True, exist_ok=True)
    for old in (out / sub).glob("*.json"):
        old.unlink()
    print(f"{what}: {len(specs)} runs on {jobs} worker(s)", file=sys.stderr)
    prog = Progress(len(specs))

    def save(r: dict[str, Any]) -> None:
        _save_run(out, sub, r)
        prog.update(r)

    return run_campaign(specs, jobs, on_result=save)


def main(args: argparse.Namespace) -> int:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    if args.replot:
        results = _load_runs(out)
        timing_results = _load_runs(out, "timing_runs") or None
        meta = json.loads((out / "campaign.json").read_text())
        grid = meta["grid"]
        print(f"replot: {len(results)} runs from {out / 'runs'}", file=sys.stderr)
    else:
        grid = _grid(args)
        specs = build_specs(grid, args.traces)
        jobs = max(1, min(args.jobs, len(specs)))
        wu = warm_up(grid["horizon"], grid["solver"])
        print(f"MPC ready in {wu['setup_s']:.1f} s ("
              f"{'cache hit' if wu['cache_hit'] else 'compiled' if wu['compiled'] else 'built'})",
              file=sys.stderr)
        results = _fly(specs, jobs, out, "runs",
                       f"dfav eval: {len(grid['trajectories'])} trajectories x "
                       f"{len(grid['forms'])} forms x {len(grid['cases'])} cases x "
                       f"{len(grid['controllers'])} controllers x {len(grid['seeds'])} seeds, "
                       f"{grid['duration']:g} s each")
        t_fly = time.monotonic() - t0
        do_timing = args.timing_pass == "on" or (args.timing_pass == "auto" and jobs > 1
                                                 and not args.quick)
        timing_results = None
        if do_timing:
            timing_results = _fly(timing_specs(grid), 1, out, "timing_runs",
                                  "timing pass (one run at a time)")
        else:
            for old in (out / "timing_runs").glob("*.json"):
                old.unlink()
        meta = {"command": _command_line(),
                "date": _dt.datetime.now().isoformat(timespec="seconds"), "jobs": jobs,
                "cores": os.cpu_count(),
                "platform": f"{platform.machine()} Python {platform.python_version()}",
                "n_runs": len(results), "grid": grid, "warm_up": wu,
                "flying_wall_s": t_fly,
                "timing_pass_wall_s": time.monotonic() - t0 - t_fly if do_timing else 0.0,
                "load_avg_end": list(os.getloadavg()) if hasattr(os, "getloadavg") else None}
    rows = aggregate(results, grid["trajectories"], grid["forms"], grid["cases"],
                     grid["controllers"])
    write_table_csv(rows, out / "table2.csv")
    (out / "table2.md").write_text(
        "# Table 2 (ours): MAE mean ± std over seeds\n\n"
        "Mean ± sample std over the seeds that kept the vehicle; `lost k/n`: seeds lost. "
        "Generated by `" + meta["command"] + "`.\n\n" + table_markdown(rows, grid["controllers"]))
    late_rows = aggregate(results, grid["trajectories"], grid["forms"], grid["cases"],
                          grid["controllers"], key="mae_late")
    write_table_csv(late_rows, out / "table2_late.csv")
    campaign_timing = timing_rows(results, grid["controllers"])
    timing = timing_rows(timing_results, grid["controllers"]) if timing_results else \
        campaign_timing
    write_timing_csv(timing, out / "timing.csv")
    write_timing_csv(campaign_timing, out / "timing_campaign.csv")
    figures = make_figures(results, out, grid, timing_results)
    if not args.replot:
        meta["wall_s"] = time.monotonic() - t0
        (out / "campaign.json").write_text(json.dumps(meta, indent=2, default=_json_default))
    if args.docs:
        write_docs(Path(args.docs), out, results, rows, timing, grid, meta, figures,
                   campaign_timing=campaign_timing, timing_results=timing_results,
                   late_rows=late_rows)
    lost = sum(r["diverged"] for r in results)
    errors = sum(r["status"] == "error" for r in results)
    print(f"{len(results)} runs, {lost} lost ({errors} harness errors); wrote "
          f"{out / 'table2.md'}, {out / 'table2.csv'}, {out / 'timing.csv'}, "
          f"{len(figures)} figures" + (f", {args.docs}" if args.docs else "")
          + f" in {_mmss(time.monotonic() - t0)}")
    for t in timing:
        print(f"  {LABELS[t['controller']]:12s} mean {_fmt(t['mean_ms'])} ms, median "
              f"{_fmt(t['median_ms'])} ms, p99 {_fmt(t['p99_ms'])} ms")
    return 0


if __name__ == "__main__":
    _ap = argparse.ArgumentParser(prog="python -m ground_tools.evaluation",
                                  description=__doc__.splitlines()[0])
    add_arguments(_ap)
    sys.exit(main(_ap.parse_args()))
