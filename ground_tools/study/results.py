"""Results of a campaign: indexing, aggregation per grid cell, CSV and Markdown tables."""

from __future__ import annotations

import csv
import math
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from ground_tools.metrics import AXES, UNITS
from ground_tools.study.grid import CSV_COLUMNS, LABELS, TIMING_COLUMNS
from ground_tools.study.runner import _stats_ms


def _std(v: list[float]) -> float:
    """Sample standard deviation over seeds; NaN below two seeds, where it is undefined
    (0 would claim that one seed showed no spread)."""
    return float(np.std(v, ddof=1)) if len(v) >= 2 else math.nan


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
    s = _fmt(r["mae_mean"])
    if r["n_seeds"] >= 2:
        s += f" ± {_fmt(r['mae_std'], 2)}"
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
