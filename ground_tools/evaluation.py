"""``dfav-gcs eval``: the paper's study (Sec. 4, Table 2, Figs. 5-9), side by side.

Every run flies one (trajectory, form, case, controller, seed) through the shipped flight
stack in the in-process lockstep harness (``sim_bridge.harness``: the virtual vehicle's own
MAVLink sensor messages, estimator, commander, learner thread; true plant at 500 Hz, control
at 20 Hz, faster than real time); the runs are spread over worker processes, or over a Ray
runtime or cluster with ``--ray`` (same results: the runs are deterministic). The parts live
in ``ground_tools.study``: ``grid`` (what is flown), ``runner`` (flying it), ``ray_backend``
(flying it on Ray), ``results``
(tables), ``stats`` (paired statistics), ``figures``, ``report`` (the generated page, which
states only computed numbers; their reading is written by hand in docs/results.md). Per run it
records the Eq. 67 MAE per Table 2 axis, the computation time of every control action, the
modes of Algorithm 1 and, for the proposed controller, the learner's activity. A run that
loses the vehicle (position error above ``--diverge-m``, a non-finite plant state, an input
the plant refuses) ends there and is recorded as lost with the MAE over the part flown.

Outputs in ``--out``: ``table2.md``/``table2.csv`` (Table 2 layout), ``timing.csv``, figures in
the spirit of Figs. 5-9, ``runs/*.json`` (one per run, traces for the figure seed) and
``campaign.json``; ``--docs`` writes the generated Markdown report.
``--replot`` rebuilds every output from ``runs/`` without flying.

Definitions (also in the generated report):

* MAE over the whole flight (Eq. 67, every control period from t = 0).
* theta and alpha are compared with the attitude the controller is asked to hold: the flat
  reference attitude plus the controller's offset-free trim correction (``x_target``).
  The flat reference alone ignores aerodynamics (level flight at 10 m/s needs ~14 deg
  nose-down against drag, the flat theta is 0), so errors against it are dominated by that
  offset; they are kept in the run files as ``mae_flat_reference``.
* Statistics over seeds use the runs that kept the vehicle: ``n_seeds`` is their number,
  ``diverged`` the number of seeds lost (std: sample std, NaN for one seed).
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import platform
import shlex
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from dfav_fc.core.kinds import KINDS
from ground_tools.study.figures import (  # noqa: F401 (re-exported)
    make_figures,
)
from ground_tools.study.grid import (  # noqa: F401 (re-exported)
    CONTROLLERS,
    FORMS,
    LABELS,
    PAPER_TRAJECTORIES,
    TRAJECTORIES,
    VARIANTS,
    RunSpec,
    VehicleLost,
    _grid,
    build_specs,
    make_reference,
    parse_seeds,
    timing_specs,
)
from ground_tools.study.report import (  # noqa: F401 (re-exported)
    write_docs,
)
from ground_tools.study.results import (  # noqa: F401 (re-exported)
    _fmt,
    aggregate,
    index_results,
    table_markdown,
    timing_rows,
    write_table_csv,
    write_timing_csv,
)
from ground_tools.study.runner import (  # noqa: F401 (re-exported)
    Progress,
    _mmss,
    identified_baseline,
    run_campaign,
    run_one,
    study_stack,
    warm_up,
)
from ground_tools.study.summary import summary


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--trajectories", nargs="+", choices=TRAJECTORIES, default=None,
                   help=f"default: {' '.join(PAPER_TRAJECTORIES)} (variant: "
                        f"{' '.join(VARIANTS)})")
    p.add_argument("--forms", nargs="+", choices=FORMS, default=None, help="default: both")
    p.add_argument("--cases", nargs="+", type=int, choices=[0, 1, 2, 3], default=None,
                   help="default: 1 2 3")
    p.add_argument("--controllers", nargs="+", choices=list(KINDS), default=None,
                   help="controller kinds (dfav_fc/core/kinds.py); default: the paper's three "
                        f"({', '.join(CONTROLLERS)})")
    p.add_argument("--seeds", nargs="+", default=None,
                   help="N (seeds 0..N-1), or a list '0 4 7' / '0,4,7', or a range '2-5' "
                        "(default 3)")
    p.add_argument("--duration", type=float, default=None, help="simulated s per run (10)")
    p.add_argument("--horizon", type=int, default=None, help="prediction steps N (20)")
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
    p.add_argument("--ray", nargs="?", const="local", default=None, metavar="ADDRESS|local",
                   help="fly the runs as Ray tasks: 'local' (the default of a bare --ray) "
                        "starts a Ray runtime here with --jobs CPUs; HOST:PORT joins a "
                        "cluster started with 'ray start --head' (docs/deployment.md; "
                        "needs the [cluster] extra). Without it: the local process pool")
    p.add_argument("--ray-attempts", type=int, default=3, metavar="N",
                   help="--ray: submit a run lost with its worker or node at most N times "
                        "in all (default 3); retries are reported in summary.json")
    p.add_argument("--config", metavar="TOML", default=None,
                   help="controller settings from a dfav-fc run config (e.g. a sweep's "
                        "best.toml): the MPC weights and terminal radius apply to every "
                        "controller flown; its horizon applies unless --horizon is given; "
                        "the rest of the file (links, failsafes) does not concern the study")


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


def _fly(specs: list[RunSpec], jobs: int, out: Path, sub: str, what: str, ray=None,
         ray_config=None) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """The runs (saved as they finish, with progress): on the local pool, or as Ray tasks
    when ``ray`` is connected; (results in spec order, what the backend did)."""
    (out / sub).mkdir(parents=True, exist_ok=True)
    for old in (out / sub).glob("*.json"):
        old.unlink()
    where = f"{jobs} worker(s)" if ray is None else f"Ray at {ray_config.address}"
    print(f"{what}: {len(specs)} runs on {where}", file=sys.stderr)
    prog = Progress(len(specs))

    def save(r: dict[str, Any]) -> None:
        _save_run(out, sub, r)
        prog.update(r)

    if ray is None:
        return run_campaign(specs, jobs, on_result=save), {"backend": "pool", "jobs": jobs}
    from ground_tools.study.ray_backend import run_campaign_ray

    results, report = run_campaign_ray(specs, ray, ray_config, on_result=save)
    return results, report.as_dict()


def study_settings(path: str | None) -> tuple[dict[str, Any], int | None]:
    """The controller settings of a dfav-fc run TOML (``--config``), and its horizon."""
    if not path:
        return {}, None
    from dfav_fc import settings as reg

    raw = reg.load_toml(path)
    if raw.get("deadline", 0.0):
        raise SystemExit(f"{path}: 'deadline' > 0 makes a lockstep run depend on the "
                         f"machine's load; the study flies without one")
    used = {k: v for k, v in raw.items() if k in reg.STUDY_KEYS}
    unused = sorted(set(raw) - set(used) - {"horizon", "deadline"})
    if unused:
        print(f"--config {path}: not used by the study: {', '.join(unused)}",
              file=sys.stderr)
    return used, raw.get("horizon")


def draws_count(grid: dict[str, Any]) -> dict[str, int]:
    """Vehicles flown, and uncertainty draws refused as unflyable before them."""
    from dfav_fc.core.params import VehicleParams
    from sim_bridge.scenario import draw_params

    if grid.get("draw", "flyable") != "flyable":
        return {"accepted": len(grid["seeds"]), "refused": 0}
    refused = sum(draw_params(VehicleParams(), grid["uncertainty"], s)[1]
                  for s in grid["seeds"])
    return {"accepted": len(grid["seeds"]), "refused": int(refused)}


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
        settings, toml_horizon = study_settings(args.config)
        if args.horizon is None:
            args.horizon = toml_horizon or 20
        grid = _grid(args)
        if settings:
            grid["settings"] = settings
        specs = build_specs(grid, args.traces)
        jobs = max(1, min(args.jobs, len(specs)))
        pairs = tuple(sorted(settings.items()))
        wu = warm_up(grid["horizon"], grid["solver"], pairs)
        print(f"MPC ready in {wu['setup_s']:.1f} s ("
              f"{'cache hit' if wu['cache_hit'] else 'compiled' if wu['compiled'] else 'built'})",
              file=sys.stderr)
        runtime, ray_config, ray = None, None, None
        if args.ray:
            from ground_tools.study.ray_backend import RayConfig, RayRuntime, warm_up_nodes

            ray_config = RayConfig(address=args.ray, cpus=jobs, max_attempts=args.ray_attempts)
            runtime = RayRuntime(ray_config)
            ray = runtime.__enter__()
            warm_up_nodes(ray, grid["horizon"], grid["solver"], pairs)
        try:
            results, backend = _fly(
                specs, jobs, out, "runs",
                f"dfav eval: {len(grid['trajectories'])} trajectories x "
                f"{len(grid['forms'])} forms x {len(grid['cases'])} cases x "
                f"{len(grid['controllers'])} controllers x {len(grid['seeds'])} seeds, "
                f"{grid['duration']:g} s each", ray, ray_config)
        finally:
            if runtime is not None:
                runtime.__exit__(None, None, None)
        t_fly = time.monotonic() - t0
        do_timing = args.timing_pass == "on" or (args.timing_pass == "auto" and jobs > 1
                                                 and not args.quick)
        timing_results = None
        if do_timing:
            # On this machine, one run at a time, whatever flew the campaign: the timings
            # are of one controller alone on one core.
            timing_results, _ = _fly(timing_specs(grid), 1, out, "timing_runs",
                                     "timing pass (one run at a time)")
        else:
            for old in (out / "timing_runs").glob("*.json"):
                old.unlink()
        meta = {"command": _command_line(),
                "date": _dt.datetime.now().isoformat(timespec="seconds"), "jobs": jobs,
                "cores": os.cpu_count(), "backend": backend,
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
    (out / "summary.json").write_text(json.dumps(
        summary(results, grid, draws_count(grid), meta.get("backend")), indent=1) + "\n")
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
    retried = (meta.get("backend") or {}).get("retried")
    if retried:
        print(f"Ray: {retried} task(s) submitted again after a lost worker or node "
              f"(summary.json 'backend')", file=sys.stderr)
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
