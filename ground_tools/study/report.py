"""The study's generated report: set-up, tables, figures and computed statements."""

from __future__ import annotations

import itertools
import math
import os
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from ground_tools.metrics import AXES, UNITS
from ground_tools.study.grid import (
    LABELS,
    PAPER_MEAN_MS,
    PAPER_TABLE2,
    PAPER_TRAJECTORIES,
    TRAJ_LABELS,
    VARIANTS,
    make_reference,
)
from ground_tools.study.results import _cell, _fmt, index_results, table_markdown
from ground_tools.study.runner import _mmss
from ground_tools.study.stats import _change, _paired, _position_mae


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
            f"Feasible runs lost on the seeds the authority table calls healthy "
            f"{sorted(healthy)}: {sum(r['diverged'] for r in on_h)}/{len(on_h)}; "
            f"on the other seeds {sorted({a['seed'] for a in authority} - healthy)}: "
            f"{sum(r['diverged'] for r in on_u)}/{len(on_u)}.")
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
    lines = ["# Results: the paper's study, reproduced", "",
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
             *[line for r in meta.get("reflown", []) for line in (
                 "", f"Re-flown on {r['date']}: {r['what']}, by `{r['command']}` "
                 f"({_mmss(r['flying_wall_s'])}), its runs copied into `{rel}/runs/`.")],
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
              "it flies as nominal MPC until its first baseline "
              f"({_stack_baseline()} samples at 100 Hz, ~{_stack_baseline() / 100:g} s)."),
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
             "mean ± std (sample std; one seed shows the mean alone, `nan` in the CSV) is "
             "over the seeds that kept the "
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
    lines += ["## Computed statements", "", "Computed from the runs above:", ""]
    lines += [f"* {s}" for s in discussion(results, rows, timing, grid,
                                           campaign_timing if timing_results else None,
                                           auth)]
    by_hand = Path(__file__).resolve().parents[2] / "docs" / "results.md"
    lines += ["", "What these numbers mean, and how they compare with the paper's, is written by "
              f"hand in [docs/results.md]({os.path.relpath(by_hand, path.parent.resolve())}): "
              "this page states only what was computed."]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")


def _stack_baseline() -> int:
    from dfav_fc.learner import STACK_LEARNER

    return STACK_LEARNER.baseline_samples
