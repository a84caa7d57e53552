"""The study's figures (PNG) in the spirit of the paper's Figs. 5-9."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ground_tools.metrics import AXES, UNITS, tracking_errors
from ground_tools.study.grid import (
    COLORS,
    LABELS,
    PAPER_MEAN_MS,
    STYLES,
    TRAJ_LABELS,
    make_reference,
)
from ground_tools.study.results import index_results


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
