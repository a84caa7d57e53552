"""``dfav-fc bench mpc``: the default solver and the paper's IPOPT configuration, side by side.

The reference is IPOPT on the exact NLP (exact Hessian, full convergence, warm-started from
the shifted solution and its multipliers) with compiled derivative functions
(``MpcConfig(ipopt_derivatives="compiled")``: generated C in the disk cache), reported as
``reference`` with ``"derivatives": "compiled"``; the uncompiled SX virtual machine of the
same NLP is ``reference_plain``. The paper's own 18.62 ms per step is printed beside both.

All fly the same fixed scenario (Case 2 wind on the feasible helix, seed 0, MPC-CFC) on the
identical Problem 1, in one run. Every control action is an MPC solve here (the terminal
LQR shortcut of Algorithm 1 is off), so the figures are solver figures, not LQR figures.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from dfav_fc.core.controller import ControllerConfig
from dfav_fc.core.hpipm_ocp import native_status
from dfav_fc.core.mpc import QP_SOLVERS, MpcConfig
from dfav_fc.core.params import VehicleParams
from dfav_fc.core.reference import make_trajectory
from dfav_fc.core.setpoints import TrajectoryReference
from sim_bridge.lockstep import make_loop, run_lockstep
from sim_bridge.scenario import plant_config

QP_LABELS = {"piqp": "sparse, PIQP multistage", "daqp": "condensed, DAQP",
             "hpipm": "sparse, HPIPM (CasADi)", "hpipm-ocp": "OCP, HPIPM (its C interface)",
             "hpipm-native": "OCP, HPIPM on BLASFEO for AVX2 (its C interface)"}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", action="store_true", help="print JSON")
    p.add_argument("--horizon", type=int, default=20, help="prediction steps N")
    p.add_argument("--duration", type=float, default=6.0, help="simulated seconds per solver")
    p.add_argument("--case", type=int, default=2, choices=[0, 1, 2, 3])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--sqp-iter", type=int, default=1, help="SQP iterations per step (1 = RTI)")
    p.add_argument("--no-reference", action="store_true", help="skip the IPOPT references")
    p.add_argument("--no-alternatives", action="store_true",
                   help="skip the rows of the other QP solvers (hpipm: the previous default)")
    p.add_argument("--no-plain", action="store_true",
                   help="skip the uncompiled IPOPT reference (the slowest run)")


def _fly(solver: str, args: argparse.Namespace, derivatives: str = "compiled",
         qp: str = MpcConfig.qp_solver) -> dict:
    params = VehicleParams()
    mpc = MpcConfig(horizon=args.horizon, solver=solver, sqp_iter=args.sqp_iter,
                    ipopt_derivatives=derivatives, qp_solver=qp)
    cfg = ControllerConfig(kind="cfc", mpc=mpc, use_terminal_lqr=False)
    ref = TrajectoryReference(make_trajectory("helix", "feasible"), params,
                              offset_ned_m=(0.0, 0.0, -50.0))
    t0 = time.perf_counter()
    loop = make_loop("cfc", ref, params, config=cfg)
    setup_s = time.perf_counter() - t0
    prob = loop.controller.problem
    notice = (prob.uncompiled_notice() if solver == "sqp" and qp == MpcConfig.qp_solver
              else None)
    if notice:       # once, loudly: the figures below are not the compiled MPC's
        print(f"{'!' * 78}\ndfav-fc bench mpc: {notice}\n{'!' * 78}", file=sys.stderr,
              flush=True)
    parts: list[tuple[float, float]] = []

    def hook(_m, _o) -> None:
        lt = prob.last_timing
        parts.append((lt.get("linearise_s", 0.0), lt.get("qp_s", 0.0)))

    qp = prob.qp_solver            # 'auto' resolved
    label = f"sqp+{qp}" if solver == "sqp" else f"ipopt ({derivatives})"

    def progress(frac: float) -> None:
        if not args.json and sys.stderr.isatty():
            print(f"\r  {label}: {frac * 100:5.1f} %", end="", file=sys.stderr, flush=True)

    log = run_lockstep(loop, plant_config(args.case, seed=args.seed), args.duration,
                       step_hook=hook if solver == "sqp" else None, progress=progress)
    if not args.json and sys.stderr.isatty():
        print(file=sys.stderr)
    a = log.arrays()
    settle = min(1.0, args.duration / 2)  # MAE after the initial transient
    act = a["compute_ms"]
    solve = a["solve_ms"]
    out = {
        "solver": f"sqp-rti+{qp}" if solver == "sqp" else "ipopt",
        "qp": QP_LABELS[qp] if solver == "sqp" else None,
        "qp_solver_reason": prob.qp_solver_reason if solver == "sqp" else None,
        "qp_fallbacks": prob.qp_fallbacks if solver == "sqp" else None,
        "derivatives": "compiled" if prob.compiled else "plain",
        "horizon": args.horizon,
        "sqp_iter": args.sqp_iter if solver == "sqp" else None,
        "actions": int(act.size),
        "median_ms": float(np.median(act)),
        "p99_ms": float(np.percentile(act, 99)),
        "max_ms": float(np.max(act)),
        "mean_ms": float(np.mean(act)),
        "solve_median_ms": float(np.median(solve)),
        "iterations_median": float(np.median(a["iterations"])),
        "setup_s": setup_s,
        "compiled": bool(prob.compiled),
        "cache_hit": bool(prob.cache_hit),
        "mae_m": float(np.mean(log.position_mae_m(after_s=settle))),
        "mae_per_axis_m": [float(v) for v in log.position_mae_m(after_s=settle)],
        "mae_after_s": settle,
        "modes": {m: int(np.sum(a["mode"] == m)) for m in sorted(set(a["mode"]))},
    }
    if parts:
        pa = np.asarray(parts) * 1e3
        out["breakdown_median_ms"] = {
            "linearise": float(np.median(pa[:, 0])), "qp": float(np.median(pa[:, 1])),
            "target_glue_other": float(np.median(act - pa[:, 0] - pa[:, 1]))}
    return out


def run(args: argparse.Namespace) -> dict:
    result = {"scenario": f"case {args.case}, helix feasible, seed {args.seed}, MPC-CFC, "
                          f"{args.duration} s, terminal LQR off",
              "default": _fly("sqp", args)}
    if not args.no_alternatives:   # the other QP solvers on the same flight, side by side
        ran = result["default"]["solver"].removeprefix("sqp-rti+")
        for qp in QP_SOLVERS:
            if qp in ("auto", ran):
                continue
            if qp == "hpipm-native":
                ok, why = native_status()
                if not ok:
                    result[qp] = {"skipped": why}
                    continue
            result[qp] = _fly("sqp", args, qp=qp)
    if not args.no_reference:
        result["reference"] = _fly("ipopt", args, "compiled")
        result["speedup_median"] = result["reference"]["median_ms"] / result["default"][
            "median_ms"]
        if not args.no_plain:
            result["reference_plain"] = _fly("ipopt", args, "plain")
            result["speedup_median_plain"] = (result["reference_plain"]["median_ms"]
                                              / result["default"]["median_ms"])
    result["paper_mean_ms"] = 18.62
    return result


def _print_table(r: dict) -> None:
    print(f"scenario: {r['scenario']}")
    cols = ["solver", "derivatives", "horizon", "median_ms", "p99_ms", "max_ms", "mean_ms",
            "iterations_median", "setup_s", "mae_m"]
    rows = [r["default"]] + [r[k] for k in (*QP_SOLVERS, "reference", "reference_plain")
                             if k in r and "skipped" not in r[k]]
    print("  ".join(f"{c:>17s}" for c in cols))
    for row in rows:
        print("  ".join(f"{row[c]:>17.4g}" if isinstance(row[c], float) else f"{row[c]!s:>17s}"
                        for c in cols))
    for key in ("default", *QP_SOLVERS):
        if key in r and "breakdown_median_ms" in r[key]:
            print(f"{key} ({r[key]['qp']}) breakdown (median ms):",
                  {k: round(v, 3) for k, v in r[key]["breakdown_median_ms"].items()})
    if "speedup_median" in r:
        plain = (f", {r['speedup_median_plain']:.1f}x against the uncompiled one"
                 if "speedup_median_plain" in r else "")
        print(f"speedup (compiled IPOPT reference median / default median): "
              f"{r['speedup_median']:.1f}x{plain}; the paper's CasADi + IPOPT: "
              f"{r['paper_mean_ms']} ms per step (its machine)")


def main(args: argparse.Namespace) -> int:
    r = run(args)
    if args.json:
        print(json.dumps(r, indent=2))
    else:
        _print_table(r)
    return 0
