"""Benchmark of the adaptive-SINDy learner core, side by side with pysindy on the same data.

Data: a smooth random flight at 100 Hz (thrust 1-30 N, speeds of a few m/s), the DFAV library
evaluated on it, and a planted sparse discrepancy plus sensor-like noise (0.05 m/s^2 on the
translational outputs, 0.45 rad/s^2 on the angular ones). Timings are medians of repeats,
measured with ``time.perf_counter`` (this is a tool, not the core).

    python -m ground_tools.bench_learner [--json] [--samples N] [--repeats R]

Goals: modify <= 1 ms, full three-step update <= 10 ms, grid search <= 2 s, our STLSQ fit
faster than pysindy's.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
import warnings
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from dfav_fc.core.library import N_OUT, default_library
from dfav_fc.core.params import VehicleParams
from dfav_fc.core.registry import compose_per_output
from dfav_fc.core.sindy import (
    DEFAULT_LAMBDAS,
    DivergenceDetector,
    GramData,
    fit_baseline,
    modify,
    offset_update,
    recover,
    stlsq_gram,
)
from dfav_fc.learner import LearnerConfig, LearnerThread

PLANTED = {0: {"V_af*vb_x": -0.06, "|V_B|*vb_x": -0.01},
           1: {"V_af*vb_y": -0.06, "vb_y": 0.1},
           2: {"T": -0.1, "|V_B|*vb_z": -0.02, "1": 0.3},
           3: {"V_af^2*u11": 0.25, "p": -0.5},
           4: {"V_af^2*u12": 0.25, "q": -0.5, "vb_x": 0.1},
           5: {"V_af^2*u13": 0.3, "T": 0.2}}
NOISE = np.array([0.05, 0.05, 0.05, 0.45, 0.45, 0.45])
GOALS = {"modify_ms": 1.0, "update_ms": 10.0, "grid_search_s": 2.0,
         "update_composed_ms": 10.0, "baseline_tiers_s": 2.0}


def planted_data(n: int, seed: int, change: tuple[int, str, float] | None = None
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(Theta, Y, true coef) on a smooth random flight."""
    lib = default_library(VehicleParams())
    rng = np.random.default_rng(seed)
    t = np.arange(n) * 0.01

    def smooth(fmax: float = 1.5) -> np.ndarray:
        f, ph, a = rng.uniform(0.05, fmax, 6), rng.uniform(0, 2 * np.pi, 6), rng.normal(size=6)
        s = (a[:, None] * np.sin(2 * np.pi * f[:, None] * t + ph[:, None])).sum(0)
        return s / np.sqrt(np.mean(s**2))

    x = np.zeros((n, 12))
    for i, amp in zip(range(3, 6), (4.0, 3.0, 1.5), strict=True):
        x[:, i] = amp * smooth()
    x[:, 6], x[:, 7] = 0.15 * smooth(), 0.15 * smooth()
    for i in range(9, 12):
        x[:, i] = 0.6 * smooth(3.0)
    u = np.column_stack([15.68 + 6.0 * smooth()] + [0.03 * smooth(3.0) for _ in range(3)])
    coef = np.zeros((lib.n_features, N_OUT))
    for i, terms in PLANTED.items():
        for name, v in terms.items():
            coef[lib.names.index(name), i] = v
    if change is not None:
        out, name, v = change
        coef[lib.names.index(name), out] = v
    theta = lib.evaluate(x, u)
    y = theta @ coef + rng.normal(size=(n, N_OUT)) * NOISE
    return theta, y, coef


def _median_ms(fn: Callable[[], Any], repeats: int) -> float:
    fn()  # warm-up (BLAS threads, caches)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


def run(json_out: bool = False, n_samples: int = 3000, repeats: int = 7,
        window: int = 200) -> dict[str, Any]:
    """Run every timing on the same data; print a table (or JSON) and return the figures."""
    from pysindy.optimizers import STLSQ

    lib = default_library(VehicleParams())
    theta, y, _ = planted_data(n_samples, 0)
    threshold, alpha = 0.01, 1e-3

    def ours() -> np.ndarray:
        return stlsq_gram(theta.T @ theta, theta.T @ y, threshold, alpha)

    def theirs() -> np.ndarray:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return STLSQ(threshold=threshold, alpha=alpha).fit(theta, y).coef_.T

    ref = theirs()
    max_diff = float(np.max(np.abs(ours() - ref)) / max(float(np.max(np.abs(ref))), 1e-300))
    res: dict[str, Any] = {"n_samples": n_samples, "n_features": lib.n_features,
                           "n_outputs": N_OUT, "repeats": repeats, "window": window}
    res["ours_fit_ms"] = _median_ms(ours, repeats)
    res["pysindy_fit_ms"] = _median_ms(theirs, max(3, repeats // 2))
    res["ours_vs_pysindy_max_rel_diff"] = max_diff   # relative to the largest coefficient

    model = fit_baseline(theta, y, DEFAULT_LAMBDAS, 5, lib.names)
    grid_ms = _median_ms(lambda: fit_baseline(theta, y, DEFAULT_LAMBDAS, 5, lib.names),
                         max(3, repeats // 2))
    res["grid_search_s"] = grid_ms / 1e3
    res["grid_points"] = len(DEFAULT_LAMBDAS)

    th_mod, y_mod, _ = planted_data(window, 7, (3, "V_af^2*u11", -0.35))
    th_add, y_add, _ = planted_data(window, 8, (3, "vb_x^2", 0.1))
    res["modify_ms"] = _median_ms(lambda: modify(model, th_mod, y_mod), repeats * 5)
    res["update_ms"] = _median_ms(lambda: recover(model, th_add, y_add), repeats * 3)
    _, report = recover(model, th_add, y_add)
    res["update_steps"] = list(report.steps)
    det = DivergenceDetector(model.noise_rms)
    resid = y - theta @ model.coef

    def detect() -> None:
        for k in range(resid.shape[0]):
            det.update(k * 10_000, resid[k], 0.7)

    # What the learner runs end to end: the baseline on every model-order tier plus the
    # per-output choice, and a recovery step with its three candidates (offset update,
    # modification, full recovery) and the per-output choice.
    learner = LearnerThread(VehicleParams(), LearnerConfig(envelope_scaling=False,
                                                           excluded_terms=()), library=lib)
    n_hold = n_samples // 5
    th_fit, y_fit, th_h, y_h = theta[:-n_hold], y[:-n_hold], theta[-n_hold:], y[-n_hold:]

    def tiered() -> None:
        fits = [fit_baseline(th_fit * m, y_fit, DEFAULT_LAMBDAS, 5, lib.names)
                for m in learner.tier_masks]
        compose_per_output(fits, None, th_h, y_h, 1e4, margin=0.1)

    res["baseline_tiers_s"] = _median_ms(tiered, max(3, repeats // 2)) / 1e3
    res["tiers"] = len(learner.tier_masks)
    w_fit = window * 4 // 5

    def composed_update() -> None:
        cands = [offset_update(model, th_add[:w_fit], y_add[:w_fit]),
                 modify(model, th_add[:w_fit], y_add[:w_fit]),
                 recover(model, th_add[:w_fit], y_add[:w_fit])[0]]
        compose_per_output(cands, model, th_add[w_fit:], y_add[w_fit:], 1e4, margin=0.1)

    res["update_composed_ms"] = _median_ms(composed_update, repeats * 3)
    res["detector_us_per_sample"] = _median_ms(detect, repeats) / resid.shape[0] * 1e3
    res["gram_window_ms"] = _median_ms(lambda: GramData.from_data(th_add, y_add), repeats * 5)
    res["goals"] = {k: {"goal": g, "met": bool(res[k] <= g)} for k, g in GOALS.items()}
    res["goals"]["faster_than_pysindy"] = {"met": bool(res["ours_fit_ms"]
                                                       < res["pysindy_fit_ms"])}
    if json_out:
        print(json.dumps(res, indent=2))
    else:
        print(_table(res))
    return res


def _table(res: dict[str, Any]) -> str:
    rows = [
        ("STLSQ fit, ours (Gram + solve)", f"{res['ours_fit_ms']:.2f} ms", ""),
        ("STLSQ fit, pysindy", f"{res['pysindy_fit_ms']:.2f} ms",
         f"max rel. diff {res['ours_vs_pysindy_max_rel_diff']:.1e}"),
        ("grid search + CV (baseline)", f"{res['grid_search_s']:.3f} s",
         f"{res['grid_points']} lambdas x 5 folds"),
        ("baseline on every tier + choice", f"{res['baseline_tiers_s']:.3f} s",
         f"{res['tiers']} tiers (what the learner runs)"),
        ("modification step", f"{res['modify_ms']:.3f} ms", f"window {res['window']}"),
        ("update as the learner runs it", f"{res['update_composed_ms']:.3f} ms",
         "offset + modification + recovery, per-output choice"),
        ("full update (mod+del+add)", f"{res['update_ms']:.3f} ms",
         ",".join(res["update_steps"])),
        ("divergence detector", f"{res['detector_us_per_sample']:.2f} us/sample", ""),
        ("window Gram matrix", f"{res['gram_window_ms']:.3f} ms", ""),
    ]
    w = max(len(r[0]) for r in rows)
    lines = [f"learner benchmark: {res['n_samples']} samples x {res['n_features']} features "
             f"x {res['n_outputs']} outputs (median of {res['repeats']})"]
    lines += [f"  {a:<{w}}  {b:>16}  {c}" for a, b, c in rows]
    lines.append("  goals: " + ", ".join(f"{k} {'met' if v['met'] else 'MISSED'}"
                                         for k, v in res["goals"].items()))
    return "\n".join(lines)


def add_arguments(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("--json", action="store_true", help="print JSON instead of a table")
    ap.add_argument("--samples", type=int, default=3000)
    ap.add_argument("--repeats", type=int, default=7)


def main(args: argparse.Namespace | Sequence[str] | None = None) -> int:
    """Entry for ``dfav-fc bench learner`` (a Namespace) or ``python -m`` (an argv list)."""
    if not isinstance(args, argparse.Namespace):
        ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
        add_arguments(ap)
        args = ap.parse_args(args)
    run(args.json, args.samples, args.repeats)
    return 0


if __name__ == "__main__":
    sys.exit(main())
