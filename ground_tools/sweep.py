"""``dfav-gcs sweep``: choose controller settings with Ray Tune, judged on seeds it never saw.

Why: the MPC weights and the terminal radius are chosen by hand today, and a choice made
on the seeds that are then reported is tuned to them. The sweep searches named settings of
the registry (``dfav_fc.settings.STUDY_KEYS``: the same keys as ``dfav-fc run``'s TOML) on
*training* seeds, then re-flies the best configuration and the defaults on *held-out*
seeds and reports both.

* A trial flies one controller with one combination of values over the training runs
  (trajectories x forms x cases x training seeds), through the study's runner
  (``ground_tools.study.runner``: deterministic, so a trial's result does not depend on the
  worker). Its objective is the mean position MAE (m; mean of the three per-axis MAEs over
  the whole flight) over those runs, a lost run counting as ``--diverge-m``. Every trial
  flies the same vehicles, trajectories and cases: the comparison between trials is paired.
* The identification flights of the training vehicles (the learner kinds' baselines) are
  flown once, as Ray tasks, and shared with every trial through the object store.
* Ties are broken by the order of the grid (the first combination listed wins), so the
  choice does not depend on which trial finished first.

Outputs in ``--out``: ``trials.csv`` (one row per trial), ``objective_<key>.png`` (the
objective against each parameter), ``heldout.csv`` (per held-out run, best and default),
``best.toml`` (the chosen settings; ``dfav-fc run --config`` and ``dfav-gcs eval --config``
read it), ``sweep.json`` (everything, including what the cluster did) and ``sweep.md``.
"""

from __future__ import annotations

import argparse
import csv
import itertools
import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dfav_fc.core.kinds import KINDS
from ground_tools.study.grid import (
    FORMS,
    TRAJECTORIES,
    RunSpec,
    _grid,
    build_specs,
    settings_pairs,
)
from ground_tools.study.stats import _position_mae, median_ratio_ci

QUICK_SWEEP = {"trajectories": ["helix"], "forms": ["feasible"], "cases": [3],
               "duration": 6.0}


@dataclass(frozen=True)
class SweepParam:
    """One named setting and the values the grid gives it."""

    key: str
    values: tuple[Any, ...]


@dataclass(frozen=True)
class SweepConfig:
    params: tuple[SweepParam, ...]
    controller: str
    train_seeds: tuple[int, ...]
    test_seeds: tuple[int, ...]
    grid: dict[str, Any]                       # the study grid (seeds, settings replaced)
    base_settings: tuple[tuple[str, Any], ...] = ()   # --config: what is not swept

    def __post_init__(self) -> None:
        if not self.params:
            raise ValueError("a sweep needs at least one --param")
        if set(self.train_seeds) & set(self.test_seeds):
            raise ValueError(f"training and held-out seeds overlap: "
                             f"{sorted(set(self.train_seeds) & set(self.test_seeds))}")
        if not self.train_seeds or not self.test_seeds:
            raise ValueError("a sweep needs training and held-out seeds")

    @property
    def keys(self) -> tuple[str, ...]:
        return tuple(p.key for p in self.params)

    def combinations(self) -> list[dict[str, Any]]:
        """The grid's trials, in order (the first listed wins a tie)."""
        return [dict(zip(self.keys, vals, strict=True))
                for vals in itertools.product(*(p.values for p in self.params))]

    def settings(self, trial: dict[str, Any] | None) -> dict[str, Any]:
        return {**dict(self.base_settings), **(trial or {})}

    def specs(self, trial: dict[str, Any] | None, seeds: tuple[int, ...]) -> list[RunSpec]:
        g = {**self.grid, "controllers": [self.controller], "seeds": list(seeds),
             "settings": self.settings(trial)}
        return build_specs(g, "none")


def parse_param(text: str) -> SweepParam:
    """``q_pos=20,40,80`` -> SweepParam, each value checked against the registry."""
    from dfav_fc import settings as reg

    key, sep, vals = text.partition("=")
    key = key.strip().replace("-", "_")
    if not sep or not vals.strip():
        raise argparse.ArgumentTypeError(f"--param KEY=V1,V2,...: got {text!r}")
    if key not in reg.STUDY_KEYS:
        raise argparse.ArgumentTypeError(f"--param {key}: not a controller setting; "
                                         f"valid: {', '.join(reg.STUDY_KEYS)}")
    s = reg.BY_KEY[key]
    out = []
    for v in vals.split(","):
        try:
            raw = {"int": int, "float": float}.get(s.kind, str.strip)(v)
            out.append(reg.convert(s, raw, f"--param {key}"))
        except (ValueError, reg.SettingsError) as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None
    if len(set(out)) != len(out):
        raise argparse.ArgumentTypeError(f"--param {key}: repeated value")
    return SweepParam(key, tuple(out))


def parse_seed_list(tokens: list[str]) -> tuple[int, ...]:
    """Explicit seeds: ``'0 4 7'``, ``'0,4,7'``, ``'2-5'`` (no count form: the training
    and held-out sets are disjoint, and a count would start both at 0)."""
    out: list[int] = []
    for t in (t for tok in tokens for t in tok.split(",") if t):
        if "-" in t[1:]:
            a, b = t.split("-", 1)
            out.extend(range(int(a), int(b) + 1))
        else:
            out.append(int(t))
    return tuple(dict.fromkeys(out))


def run_objective_m(r: dict[str, Any], diverge_m: float) -> float:
    """One run's part of the objective: its position MAE, or ``diverge_m`` if lost."""
    return float(diverge_m) if r["diverged"] else _position_mae(r)


def objective_m(results: list[dict[str, Any]], diverge_m: float) -> float:
    return float(np.mean([run_objective_m(r, diverge_m) for r in results]))


# ---------------------------------------------------------------------- Ray Tune side
def _trainable(trial: dict[str, Any], sweep: SweepConfig, baselines: dict) -> None:
    """One Tune trial: the training runs of one combination, one after the other on the
    trial's CPU; reports the objective."""
    import ray
    from ray import tune

    from ground_tools.study.ray_backend import _BaselineFailed
    from ground_tools.study.runner import _error_result, _safe_run, baseline_key, needs_baseline

    results = []
    for spec in sweep.specs(trial, sweep.train_seeds):
        base = ray.get(baselines[baseline_key(spec)]) if needs_baseline(spec) else None
        if isinstance(base, _BaselineFailed):
            results.append(_error_result(spec, base.reason, base.traceback))
        else:
            results.append(_safe_run(spec, base))
    tune.report({"objective_m": objective_m(results, sweep.grid["diverge_m"]),
                 "lost": int(sum(r["diverged"] for r in results)),
                 "n_runs": len(results)})


def _progress_callback(total: int):
    from ray import tune

    from ground_tools.study.runner import Progress

    class _Progress(tune.Callback):
        """The trials as the study's progress bar (tqdm, ETA)."""

        def __init__(self) -> None:
            self.prog = Progress(total)

        def on_trial_complete(self, iteration, trials, trial, **info) -> None:
            self.prog.update({"id": f"trial {trial.trial_id}", "diverged": False})

        def on_trial_error(self, iteration, trials, trial, **info) -> None:
            self.prog.update({"id": f"trial {trial.trial_id}", "diverged": True})

    return _Progress()


def search(sweep: SweepConfig, ray, out: Path, baselines: dict, max_failures: int = 2
           ) -> list[dict[str, Any]]:
    """Every combination, as Tune trials on the cluster (one CPU each); one row per
    combination, in grid order. ``baselines``: the training vehicles' identification
    flights in the object store (``ray_backend.submit_baselines``)."""
    import os

    # Tune's console reporting off (our progress bar, our CSV); its result files stay in
    # OUT/tune (the result grid is read from them).
    os.environ.setdefault("RAY_AIR_NEW_OUTPUT", "0")
    from ray import tune

    combos = sweep.combinations()
    trainable = tune.with_resources(
        tune.with_parameters(_trainable, sweep=sweep, baselines=baselines), {"cpu": 1})
    tuner = tune.Tuner(
        trainable,
        param_space={p.key: tune.grid_search(list(p.values)) for p in sweep.params},
        tune_config=tune.TuneConfig(metric="objective_m", mode="min"),
        run_config=tune.RunConfig(
            name="trials", storage_path=str((out / "tune").resolve()), verbose=0,
            failure_config=tune.FailureConfig(max_failures=max_failures),
            callbacks=[_progress_callback(len(combos))]))
    grid = tuner.fit()
    by_values: dict[tuple, dict[str, Any]] = {}
    for res in grid:
        vals = tuple(res.config[k] for k in sweep.keys)
        m = res.metrics or {}
        by_values[vals] = {"objective_m": m.get("objective_m", math.nan),
                           "lost": m.get("lost"), "n_runs": m.get("n_runs"),
                           "error": None if res.error is None else
                           f"{type(res.error).__name__}: {res.error}"}
    rows = []
    for i, c in enumerate(combos):
        r = by_values.get(tuple(c[k] for k in sweep.keys),
                          {"objective_m": math.nan, "lost": None, "n_runs": None,
                           "error": "no result"})
        rows.append({"trial": i, **c, **r})
    return rows


def best_row(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """The lowest objective; the first in grid order among equals."""
    ok = [r for r in rows if math.isfinite(r["objective_m"])]
    if not ok:
        raise RuntimeError("no trial finished")
    return min(ok, key=lambda r: (r["objective_m"], r["trial"]))


# ---------------------------------------------------------------------- outputs
def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(v)
    return json.dumps(str(v))


def write_toml(path: Path, settings: dict[str, Any], controller: str, header: str) -> None:
    """The chosen settings as a dfav-fc run config (the registry's TOML keys)."""
    lines = [f"# {line}" for line in header.splitlines()]
    lines.append(f"controller = {_toml_value(controller)}")
    lines += [f"{k} = {_toml_value(v)}" for k, v in sorted(settings.items())]
    path.write_text("\n".join(lines) + "\n")


def write_trials_csv(path: Path, rows: list[dict[str, Any]], keys: tuple[str, ...]) -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["trial", *keys, "objective_m", "lost", "n_runs", "error"])
        for r in rows:
            w.writerow([r["trial"], *(r[k] for k in keys), r["objective_m"], r["lost"],
                        r["n_runs"], r["error"] or ""])


def plot_objective(out: Path, rows: list[dict[str, Any]], sweep: SweepConfig,
                   best: dict[str, Any], default_train_m: float) -> list[Path]:
    """One PNG per parameter: every trial's objective against that parameter's value."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from dfav_fc import settings as reg

    paths = []
    for p in sweep.params:
        fig, ax = plt.subplots(figsize=(5.0, 3.4))
        xs = [r[p.key] for r in rows]
        ys = [r["objective_m"] for r in rows]
        ax.plot(xs, ys, "o", color="tab:blue", alpha=0.7, label="trial")
        ax.plot([best[p.key]], [best["objective_m"]], "*", ms=14, color="tab:red",
                label="best")
        if math.isfinite(default_train_m):
            ax.axhline(default_train_m, ls="--", color="0.4", lw=1.0, label="defaults")
        unit = reg.BY_KEY[p.key].unit
        ax.set_xlabel(f"{p.key}" + (f" ({unit})" if unit else ""))
        ax.set_ylabel("objective: position MAE (m)")
        ax.set_title(f"{KINDS[sweep.controller].label}: {len(sweep.train_seeds)} training "
                     f"seed(s)", fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        fig.tight_layout()
        path = out / f"objective_{p.key}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)
    return paths


def _heldout_rows(name: str, results: list[dict[str, Any]], diverge_m: float
                  ) -> list[dict[str, Any]]:
    return [{"config": name, "trajectory": r["spec"]["trajectory"],
             "form": r["spec"]["form"], "case": r["spec"]["case"],
             "seed": r["spec"]["seed"], "pos_mae_m": _position_mae(r),
             "diverged": bool(r["diverged"]),
             "objective_m": run_objective_m(r, diverge_m)} for r in results]


def _paired(best: list[dict[str, Any]], dflt: list[dict[str, Any]]) -> dict[str, Any]:
    """Best against defaults on the same held-out runs (both kept the vehicle)."""
    pairs = [(_position_mae(a), _position_mae(b)) for a, b in zip(best, dflt, strict=True)
             if not a["diverged"] and not b["diverged"]]
    med, lo, hi = median_ratio_ci(pairs)
    return {"n_pairs": len(pairs), "median_ratio": med, "ci95": [lo, hi],
            "lower_in": int(sum(a < b for a, b in pairs))}


# ---------------------------------------------------------------------- command
def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--param", action="append", type=parse_param, required=True,
                   metavar="KEY=V1,V2,...",
                   help="a setting of the registry and its values (repeat for a grid); "
                        "keys: dfav_fc.settings.STUDY_KEYS (MPC weights q_pos q_vel q_att, "
                        "mpc_dt, terminal_radius; learner_* windows, tiers and detector; "
                        "observer_gain)")
    p.add_argument("--controller", choices=list(KINDS), default="learned-dob",
                   help="the controller kind whose settings are searched (learned-dob, the "
                        "daemon's default)")
    p.add_argument("--train-seeds", nargs="+", default=["0-4"],
                   help="vehicles the search sees: '0 4 7', '0,4,7' or '0-4' (default 0-4)")
    p.add_argument("--test-seeds", nargs="+", default=["100-104"],
                   help="held-out vehicles, flown only with the defaults and the best "
                        "(default 100-104)")
    p.add_argument("--trajectories", nargs="+", choices=TRAJECTORIES, default=None,
                   help="default: the study's paper trajectories")
    p.add_argument("--forms", nargs="+", choices=FORMS, default=None,
                   help="default: feasible")
    p.add_argument("--cases", nargs="+", type=int, choices=[0, 1, 2, 3], default=None,
                   help="default: 1 2 3")
    p.add_argument("--duration", type=float, default=None, help="simulated s per run (10)")
    p.add_argument("--horizon", type=int, default=20, help="prediction steps N")
    p.add_argument("--uncertainty", type=float, default=0.3, help="parametric uncertainty")
    p.add_argument("--fault-time", type=float, default=5.0, help="case 3 wing fault time (s)")
    p.add_argument("--diverge-m", type=float, default=10.0,
                   help="position error (m) that ends a run as lost; a lost run counts "
                        "as this in the objective")
    p.add_argument("--preflight", type=float, default=30.0, metavar="S",
                   help="learner kinds: seconds of identification flight (as eval)")
    p.add_argument("--config", metavar="TOML", default=None,
                   help="settings the sweep starts from (a dfav-fc run config); the swept "
                        "keys replace theirs")
    p.add_argument("--quick", action="store_true",
                   help="small grid: helix feasible, case 3, 6 s")
    p.add_argument("--ray", default="local", metavar="ADDRESS|local",
                   help="'local' (default): a Ray runtime here with --jobs CPUs; HOST:PORT "
                        "joins a cluster (docs/deployment.md)")
    p.add_argument("--jobs", type=int, default=2, help="CPUs of a local Ray runtime")
    p.add_argument("--max-failures", type=int, default=2,
                   help="Tune restarts a trial lost with its worker at most this often")
    p.add_argument("--out", default="results/sweep", help="results folder")


def sweep_config(args: argparse.Namespace) -> SweepConfig:
    from ground_tools.evaluation import study_settings

    base = QUICK_SWEEP if args.quick else {"forms": ["feasible"]}
    ns = argparse.Namespace(
        quick=False, trajectories=args.trajectories or base.get("trajectories"),
        forms=args.forms or base.get("forms"), cases=args.cases or base.get("cases"),
        controllers=[args.controller], seeds=None,
        duration=args.duration or base.get("duration"), horizon=args.horizon,
        solver="sqp", fault_time=args.fault_time, uncertainty=args.uncertainty,
        diverge_m=args.diverge_m, preflight=args.preflight, draw="flyable", late_from=None)
    grid = _grid(ns)
    settings, _ = study_settings(args.config)
    params = tuple(args.param)
    keys = [p.key for p in params]
    if len(set(keys)) != len(keys):
        raise SystemExit("sweep: a --param key is given twice")
    return SweepConfig(params=params, controller=args.controller,
                       train_seeds=parse_seed_list(args.train_seeds),
                       test_seeds=parse_seed_list(args.test_seeds), grid=grid,
                       base_settings=settings_pairs(
                           {k: v for k, v in settings.items() if k not in keys}))


def main(args: argparse.Namespace) -> int:
    from ground_tools.evaluation import _command_line, _json_default
    from ground_tools.study.ray_backend import (
        RayConfig,
        RayRuntime,
        run_campaign_ray,
        submit_baselines,
        warm_up_nodes,
    )
    from ground_tools.study.runner import Progress, _mmss

    try:
        sweep = sweep_config(args)
    except ValueError as exc:
        print(f"sweep: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    combos = sweep.combinations()
    g = sweep.grid
    shape = " x ".join(f"{p.key} {len(p.values)}" for p in sweep.params)
    print(f"dfav sweep: {len(combos)} trials ({shape}) "
          f"of {sweep.controller}, each {len(g['trajectories'])} trajectories x "
          f"{len(g['forms'])} forms x {len(g['cases'])} cases x {len(sweep.train_seeds)} "
          f"training seeds, {g['duration']:g} s; then defaults and best on "
          f"{len(sweep.test_seeds)} held-out seeds", file=sys.stderr)
    ray_config = RayConfig(address=args.ray, cpus=max(1, args.jobs))
    with RayRuntime(ray_config) as ray:
        # The compiled problems (one per combination of the MPC's own settings) once per
        # node, before the trials: no two trials compile the same one.
        mpc_keys = [p.key for p in sweep.params if p.key in _mpc_keys()]
        problems = [settings_pairs(sweep.settings(
            {k: v for k, v in (c or {}).items() if k in mpc_keys})) for c in [None, *combos]]
        warm_up_nodes(ray, g["horizon"], g["solver"], more=problems)
        t_warm = time.monotonic() - t0
        baselines = submit_baselines(ray, sweep.specs(None, sweep.train_seeds)
                                     + sweep.specs(None, sweep.test_seeds))
        rows = search(sweep, ray, out, baselines, args.max_failures)
        t_search = time.monotonic() - t0 - t_warm
        best = best_row(rows)
        best_trial = {k: best[k] for k in sweep.keys}
        print(f"best of {len(rows)}: {best_trial}, training objective "
              f"{best['objective_m']:.5g} m; held-out flights", file=sys.stderr)
        phases = {"best_test": sweep.specs(best_trial, sweep.test_seeds),
                  "default_test": sweep.specs(None, sweep.test_seeds),
                  "default_train": sweep.specs(None, sweep.train_seeds)}
        specs = [s for v in phases.values() for s in v]
        prog = Progress(len(specs))
        results, report = run_campaign_ray(specs, ray, ray_config, on_result=prog.update,
                                           baselines=baselines)
    flown: dict[str, list[dict[str, Any]]] = {}
    k = 0
    for name, v in phases.items():
        flown[name] = results[k:k + len(v)]
        k += len(v)
    dm = g["diverge_m"]
    figures = {
        "train_best_m": best["objective_m"],
        "train_default_m": objective_m(flown["default_train"], dm),
        "test_best_m": objective_m(flown["best_test"], dm),
        "test_default_m": objective_m(flown["default_test"], dm),
        "test_best_lost": int(sum(r["diverged"] for r in flown["best_test"])),
        "test_default_lost": int(sum(r["diverged"] for r in flown["default_test"])),
    }
    paired = _paired(flown["best_test"], flown["default_test"])
    chosen = sweep.settings(best_trial)
    write_trials_csv(out / "trials.csv", rows, sweep.keys)
    held = (_heldout_rows("best", flown["best_test"], dm)
            + _heldout_rows("default", flown["default_test"], dm))
    with open(out / "heldout.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(held[0]))
        w.writeheader()
        w.writerows(held)
    pngs = plot_objective(out, rows, sweep, best, figures["train_default_m"])
    cmd = _command_line().replace("python -m ground_tools.evaluation", "dfav-gcs sweep")
    write_toml(out / "best.toml", chosen, sweep.controller,
               f"Chosen by: {cmd}\nTraining objective {figures['train_best_m']:.6g} m "
               f"(defaults {figures['train_default_m']:.6g} m) on seeds "
               f"{list(sweep.train_seeds)};\nheld-out {figures['test_best_m']:.6g} m "
               f"(defaults {figures['test_default_m']:.6g} m) on seeds "
               f"{list(sweep.test_seeds)}.\n"
               f"Read by dfav-fc run --config and dfav-gcs eval --config.")
    meta = {"command": cmd, "controller": sweep.controller,
            "params": {p.key: list(p.values) for p in sweep.params},
            "base_settings": dict(sweep.base_settings),
            "train_seeds": list(sweep.train_seeds), "test_seeds": list(sweep.test_seeds),
            "grid": {k: v for k, v in g.items() if k not in ("controllers", "seeds")},
            "objective": "mean position MAE (m) over the runs, a lost run counting as "
                         f"diverge_m = {dm:g} m",
            "trials": rows, "best": best_trial, "chosen_settings": chosen,
            "figures": figures, "heldout_paired_best_vs_default": paired,
            "heldout": held, "backend": report.as_dict(),
            "wall_s": {"warm_up": t_warm, "search": t_search,
                       "total": time.monotonic() - t0}}
    (out / "sweep.json").write_text(json.dumps(meta, indent=1, default=_json_default) + "\n")
    (out / "sweep.md").write_text(_markdown(meta, sweep, pngs))
    print(f"{len(rows)} trials; best {best_trial}: training {figures['train_best_m']:.5g} m "
          f"(defaults {figures['train_default_m']:.5g} m), held-out "
          f"{figures['test_best_m']:.5g} m (defaults {figures['test_default_m']:.5g} m); "
          f"wrote {out / 'best.toml'}, {out / 'trials.csv'}, {out / 'heldout.csv'}, "
          f"{len(pngs)} figures in {_mmss(time.monotonic() - t0)}")
    return 0


def _mpc_keys() -> set[str]:
    from dfav_fc import settings as reg

    return {k for k in reg.STUDY_KEYS if reg.BY_KEY[k].target.startswith("mpc.")}


def _markdown(meta: dict[str, Any], sweep: SweepConfig, pngs: list[Path]) -> str:
    f = meta["figures"]
    p = meta["heldout_paired_best_vs_default"]
    lines = [
        f"# Sweep: {KINDS[sweep.controller].label}", "",
        f"Generated by `{meta['command']}`.", "",
        f"Objective: {meta['objective']}; training seeds {meta['train_seeds']}, held-out "
        f"seeds {meta['test_seeds']}.", "",
        "| settings | training objective (m) | held-out objective (m) | held-out lost |",
        "|---|---|---|---|",
        f"| defaults | {f['train_default_m']:.5g} | {f['test_default_m']:.5g} | "
        f"{f['test_default_lost']} |",
        f"| best: {', '.join(f'{k} = {v:g}' for k, v in meta['best'].items())} | "
        f"{f['train_best_m']:.5g} | {f['test_best_m']:.5g} | {f['test_best_lost']} |", "",
        f"Held-out, best against defaults on the same runs: median paired ratio "
        f"{p['median_ratio']:.4g} (95 % CI {p['ci95'][0]:.4g}-{p['ci95'][1]:.4g}), lower in "
        f"{p['lower_in']} of {p['n_pairs']} runs.", "",
        "| trial | " + " | ".join(sweep.keys) + " | objective (m) | lost |",
        "|---|" + "---|" * len(sweep.keys) + "---|---|"]
    for r in meta["trials"]:
        lines.append(f"| {r['trial']} | " + " | ".join(f"{r[k]:g}" for k in sweep.keys)
                     + f" | {r['objective_m']:.5g} | {r['lost']} |")
    lines += [""] + [f"![{q.stem}]({q.name})" for q in pngs] + [""]
    return "\n".join(lines)


if __name__ == "__main__":
    _ap = argparse.ArgumentParser(prog="python -m ground_tools.sweep",
                                  description=__doc__.splitlines()[0])
    add_arguments(_ap)
    sys.exit(main(_ap.parse_args()))

