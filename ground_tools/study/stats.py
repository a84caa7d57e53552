"""Paired statistics of the study: the same seeds for every controller."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from ground_tools.metrics import POSITION_AXES
from ground_tools.study.results import _fmt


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


def median_ratio_ci(pairs: list[tuple[float, float]], n_boot: int = 2000,
                    seed: int = 0) -> tuple[float, float, float]:
    """Median of a/b over the pairs and its bootstrap 95 % interval (percentile method,
    pairs resampled with replacement; a fixed seed: the same results give the same
    interval)."""
    r = np.array([a / b for a, b in pairs if b > 0 and math.isfinite(a / b)])
    if r.size == 0:
        return math.nan, math.nan, math.nan
    rng = np.random.default_rng(seed)
    boot = np.median(r[rng.integers(0, r.size, size=(n_boot, r.size))], axis=1)
    lo, hi = np.percentile(boot, [2.5, 97.5])
    return float(np.median(r)), float(lo), float(hi)


def _change(pairs: list[tuple[float, float]]) -> str:
    if not pairs:
        return "no seed completed by both"
    a = np.mean([p[0] for p in pairs])
    b = np.mean([p[1] for p in pairs])
    ratio, lo, hi = median_ratio_ci(pairs)
    wins = sum(p[0] < p[1] for p in pairs)
    return (f"{(a / b - 1) * 100:+.0f} % in the mean ({_fmt(a)} m vs {_fmt(b)} m), median "
            f"paired ratio {_fmt(ratio)} (95 % CI {_fmt(lo)}-{_fmt(hi)}), lower in {wins} of "
            f"{len(pairs)} paired runs")
