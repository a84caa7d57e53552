"""The machine-readable summary of a campaign (``summary.json``): per grid cell and
controller, runs, losses, position MAE (mean of the three per-axis MAEs over the whole
flight) and the median paired ratio against every other controller flown on the same seeds,
with its bootstrap 95 % interval."""

from __future__ import annotations

import itertools
from typing import Any

import numpy as np

from ground_tools.study.results import index_results
from ground_tools.study.stats import _position_mae, median_ratio_ci


def summary(results: list[dict[str, Any]], grid: dict[str, Any],
            draws: dict[str, int] | None = None, backend: dict[str, Any] | None = None
            ) -> dict[str, Any]:
    """``backend``: what flew the runs (pool, or Ray with its retried tasks)."""
    idx = index_results(results)
    ctrls = list(grid["controllers"])
    rows = []
    for traj, form, case in itertools.product(grid["trajectories"], grid["forms"],
                                              grid["cases"]):
        by = {c: {r["spec"]["seed"]: r for r in idx.get((traj, form, case, c), [])}
              for c in ctrls}
        for c in ctrls:
            runs = list(by[c].values())
            if not runs:
                continue
            ok = [r for r in runs if not r["diverged"]]
            mae = np.array([_position_mae(r) for r in ok]) if ok else np.zeros(0)
            paired = {}
            for other in ctrls:
                if other == c:
                    continue
                pairs = [(_position_mae(by[c][s]), _position_mae(by[other][s]))
                         for s in sorted(set(by[c]) & set(by[other]))
                         if not by[c][s]["diverged"] and not by[other][s]["diverged"]]
                med, lo, hi = median_ratio_ci(pairs)
                paired[other] = {"median_ratio": _num(med), "ci95": [_num(lo), _num(hi)],
                                 "n_pairs": len(pairs)}
            rows.append({
                "trajectory": traj, "form": form, "case": case, "controller": c,
                "n": len(runs), "lost": len(runs) - len(ok),
                "lost_seeds": sorted(r["spec"]["seed"] for r in runs if r["diverged"]),
                "pos_mae_median_m": _num(np.median(mae)) if mae.size else None,
                "pos_mae_mean_m": _num(np.mean(mae)) if mae.size else None,
                "pos_mae_std_m": _num(np.std(mae, ddof=1)) if mae.size > 1 else None,
                "paired": paired})
    out: dict[str, Any] = {"draws": draws or {}, "rows": rows}
    if backend is not None:
        out["backend"] = backend
    return out


def _num(v: float) -> float | None:
    v = float(v)
    return None if not np.isfinite(v) else round(v, 6)
