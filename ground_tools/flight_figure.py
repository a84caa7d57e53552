"""``python -m ground_tools.flight_figure``: one flight flown by several controllers, one PNG.

Why: the demo prints per-axis MAE; what a reader wants to see is *when* a controller loses
or gains (the trajectory start, the wing fault, a model update). Each run is a
``dfav-gcs demo --out DIR`` folder: the daemon's flight log and the vehicle's truth log
(``flight-<id>.npz``, ``truth-<id>.npz``), joined per control step as
``metrics.flight_tracking`` joins them.

    python -m ground_tools.flight_figure --out docs/images/demo_controllers.png \\
        results/ldob:learned-dob results/cfc:MPC-CFC results/nominal:"nominal MPC"
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np


def tracking_error(flight: dict, truth: dict, commander_mode: str = "trajectory"
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t_s from the phase's start, |true - reference| position error in m, model version)
    at the steps in ``commander_mode`` the vehicle recorded."""
    t_f = np.asarray(flight["t_us"], dtype=np.int64)
    index = {int(t): i for i, t in enumerate(np.asarray(truth["t_us"], dtype=np.int64))}
    sel = [i for i in np.flatnonzero(np.asarray(flight["commander_mode"]) == commander_mode)
           if int(t_f[i]) in index]
    if not sel:
        return np.zeros(0), np.zeros(0), np.zeros(0, dtype=int)
    vi = [index[int(t_f[i])] for i in sel]
    err = np.linalg.norm(np.asarray(truth["x"])[vi, 0:3]
                         - np.asarray(flight["x_ref"])[sel, 0:3], axis=1)
    t = (t_f[sel] - t_f[sel[0]]) * 1e-6
    return t, err, np.asarray(flight["model_version"], dtype=int)[sel]


def _load(path: Path) -> dict:
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def plot(runs: list[tuple[Path, str]], out: Path, vehicle_id: str = "dfav1",
         fault_time_s: float | None = None, title: str = "") -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 4.2))
    t0_fault = None
    for folder, label in runs:
        flight = _load(folder / f"flight-{vehicle_id}.npz")
        truth = _load(folder / f"truth-{vehicle_id}.npz")
        t, err, ver = tracking_error(flight, truth)
        if t.size == 0:
            raise ValueError(f"{folder}: no trajectory steps in its flight log")
        line, = ax.plot(t, err * 100, lw=1.2,
                        label=f"{label} (mean |p - p_ref| {np.mean(err) * 100:.2f} cm)")
        changes = np.flatnonzero(np.diff(ver)) + 1
        if changes.size:
            ax.plot(t[changes], err[changes] * 100, "v", color=line.get_color(), ms=5,
                    label=f"{label}: model update or rollback")
        if fault_time_s is not None and t0_fault is None:
            t_start_s = float(flight["t_us"][np.flatnonzero(
                np.asarray(flight["commander_mode"]) == "trajectory")[0]]) * 1e-6
            t0_fault = fault_time_s - t_start_s
    if t0_fault is not None and t0_fault >= 0:
        ax.axvline(t0_fault, color="k", ls="--", lw=0.8, label="wing fault")
    ax.set_xlabel("time since the trajectory started (s, vehicle time)")
    ax.set_ylabel("position error |p - p_ref| (cm)")
    ax.set_yscale("log")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8, loc="upper right")
    if title:
        ax.set_title(title, fontsize=10)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out


def _run_arg(text: str) -> tuple[Path, str]:
    folder, sep, label = text.partition(":")
    if not sep or not label:
        raise argparse.ArgumentTypeError(f"expected DIR:LABEL, got {text!r}")
    return Path(folder), label


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m ground_tools.flight_figure",
                                description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+", type=_run_arg, metavar="DIR:LABEL",
                   help="a dfav-gcs demo --out folder and its label")
    p.add_argument("--out", required=True, help="PNG to write")
    p.add_argument("--vehicle-id", default="dfav1")
    p.add_argument("--fault-time", type=float, default=None, metavar="S",
                   help="the wing fault's vehicle time (dfav-gcs demo --fault-time)")
    p.add_argument("--title", default="")
    a = p.parse_args(argv)
    try:
        out = plot(a.runs, Path(a.out), a.vehicle_id, a.fault_time, a.title)
    except (OSError, ValueError, KeyError) as exc:
        print(f"flight_figure: {exc}", file=sys.stderr)
        return 1
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
