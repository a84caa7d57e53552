"""The study's grid: trajectories, forms, cases, controllers, seeds, one run's spec."""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from typing import Any

import numpy as np

from dfav_fc.core.kinds import KINDS

PAPER_TRAJECTORIES: tuple[str, ...] = ("takeoff_bank_turn", "helix", "straight_level")


# Project variants: (base trajectory, config overrides, description).
VARIANTS: dict[str, tuple[str, dict[str, float], str]] = {
    "straight_level_6ms": ("straight_level", {"speed_m_s": 6.0},
                           "straight-and-level flight at 6 m/s instead of 10 m/s"),
}


TRAJECTORIES: tuple[str, ...] = PAPER_TRAJECTORIES + tuple(VARIANTS)


def resolve_variant(trajectory: str) -> tuple[str, dict[str, float]]:
    """A trajectory name -> (the paper's trajectory it is, its overrides)."""
    if trajectory in VARIANTS:
        base, overrides, _ = VARIANTS[trajectory]
        return base, overrides
    return trajectory, {}


FORMS: tuple[str, ...] = ("printed", "feasible")


CASES: tuple[int, ...] = (1, 2, 3)


CONTROLLERS: tuple[str, ...] = ("proposed", "cfc", "nominal")     # the paper's study


LABELS = {k.name: k.label for k in KINDS.values()}


COLORS = {k.name: k.color for k in KINDS.values()}


STYLES = {k: {"ls": "-", "lw": 1.2, "zorder": 3} for k in KINDS}   # any registered kind
STYLES.update({"proposed": {"ls": "-", "lw": 1.6, "zorder": 4},
               "cfc": {"ls": "-", "lw": 1.1, "zorder": 3},
               "nominal": {"ls": (0, (5, 2, 1, 2)), "lw": 1.3, "zorder": 5},
               "learned-dob": {"ls": (0, (3, 1)), "lw": 1.6, "zorder": 6}})


TRAJ_LABELS = {"takeoff_bank_turn": "take-off + bank turn (Eq. 65)",
               "helix": "helix (Eq. 66)", "straight_level": "SLF",
               "straight_level_6ms": "SLF 6 m/s (variant)"}


# The helix of Eq. 66 starts at altitude ~0; it is flown 50 m up like the other two (the
# plant has no ground here and nothing in the model depends on altitude).
OFFSETS_NED_M = {"helix": (0.0, 0.0, -50.0)}


# Paper Sec. 4.1, SLF: "xi_z(0) = 39 m" while the printed reference holds 40 m: the printed
# SLF starts the vehicle 1 m low (the feasible reference itself starts at 39 m).
PRINTED_SLF_START_ALT_M = 39.0


QUICK = {"trajectories": ["helix", "straight_level"], "forms": ["feasible"], "cases": [1, 3],
         "controllers": list(CONTROLLERS), "seeds": [0], "duration": 6.0}


FULL = {"trajectories": list(PAPER_TRAJECTORIES), "forms": list(FORMS), "cases": list(CASES),
        "controllers": list(CONTROLLERS), "seeds": [0, 1, 2], "duration": 10.0}


# Paper, Table 2 as printed: (axis, case, figure, MPC-CFC, proposed), rows in print order.
# For xi_x / xi_y each case has two Fig. 5a/7a/8a rows (the two 3-D trajectories, Eqs. 65
# and 66, in presentation order); xi_z has one SLF row (Fig. b) and one 3-D row.
PAPER_TABLE2: tuple[tuple[str, int, str, float, float], ...] = (
    ("xi_y", 1, "5a", 1.5752, 0.0016), ("xi_y", 1, "5a", 0.1569, 0.0157),
    ("xi_y", 2, "7a", 2.3279, 0.0141), ("xi_y", 2, "7a", 0.2357, 0.0235),
    ("xi_y", 3, "8a", 2.8687, 0.0157), ("xi_y", 3, "8a", 0.4729, 0.0314),
    ("xi_x", 1, "5a", 0.03066, 0.0003), ("xi_x", 1, "5a", 0.0325, 0.0033),
    ("xi_x", 2, "7a", 0.4429, 0.0029), ("xi_x", 2, "7a", 0.0486, 0.049),
    ("xi_x", 3, "8a", 0.5446, 0.0033), ("xi_x", 3, "8a", 0.0966, 0.0065),
    ("xi_z", 1, "5b", 0.1711, 0.1424), ("xi_z", 1, "5a", 0.0011, 1.09e-6),
    ("xi_z", 2, "7b", 0.0999, 0.0987), ("xi_z", 2, "7a", 0.0016, 9.82e-6),
    ("xi_z", 3, "8b", 0.122, 0.0782), ("xi_z", 3, "8a", 0.002, 1.091e-5),
    ("theta", 1, "5b", 0.0482, 0.0378), ("theta", 2, "7b", 0.0376, 0.0349),
    ("theta", 3, "8b", 0.0748, 0.0284),
    ("alpha", 1, "5b", 0.0466, 0.0460), ("alpha", 2, "7b", 0.0371, 0.0344),
    ("alpha", 3, "8b", 0.069, 0.0389),
)


PAPER_MEAN_MS = {"proposed": 18.62, "cfc": 19.51}


CSV_COLUMNS = ("trajectory", "form", "case", "controller", "axis", "mae_mean", "mae_std",
               "n_seeds", "diverged")


TIMING_COLUMNS = ("controller", "mean_ms", "median_ms", "p99_ms")


@dataclass(frozen=True)
class RunSpec:
    trajectory: str
    form: str
    case: int
    controller: str
    seed: int
    duration_s: float = 10.0
    horizon: int = 20
    solver: str = "sqp"
    fault_time_s: float = 5.0
    uncertainty: float = 0.3
    diverge_m: float = 10.0
    late_from_s: float = 6.0
    keep_trace: bool = False
    # Proposed only: seconds of identification flight (sim_bridge.identification) on the
    # same vehicle before the run, whose baseline model the run starts from; 0 = learn
    # online from physics alone.
    preflight_s: float = 30.0
    draw: str = "flyable"          # sim_bridge.scenario.draw_params
    # Controller settings (dfav_fc.settings.STUDY_KEYS: MPC weights, terminal radius) as
    # sorted (key, value) pairs, from ``eval --config`` or a sweep's trial; () = defaults.
    settings: tuple[tuple[str, Any], ...] = ()

    @property
    def run_id(self) -> str:
        return (f"{self.trajectory}__{self.form}__case{self.case}__{self.controller}"
                f"__seed{self.seed}")


class VehicleLost(RuntimeError):
    """Raised from the step hook to end a run whose vehicle is lost."""


def make_reference(trajectory: str, form: str, duration_s: float, params=None):
    """The reference source of a grid trajectory name (paper trajectory or variant)."""
    from dfav_fc.core.params import VehicleParams
    from dfav_fc.core.reference import make_trajectory
    from dfav_fc.core.setpoints import TrajectoryReference

    params = params or VehicleParams()
    base, overrides = resolve_variant(trajectory)
    traj = make_trajectory(base, form, duration_s=duration_s, **overrides)
    return TrajectoryReference(traj, params, offset_ned_m=OFFSETS_NED_M.get(base, (0, 0, 0)))


def initial_state(trajectory: str, form: str, ref) -> np.ndarray | None:
    """Start state: on the reference (None), except the printed SLF's 1 m low start."""
    base, _ = resolve_variant(trajectory)
    if base == "straight_level" and form == "printed":
        x0 = np.array(ref.state_at(0.0), dtype=float)
        x0[2] = -PRINTED_SLF_START_ALT_M
        return x0
    return None


def start_trim_speed_m_s(trajectory: str, form: str, ref) -> float | None:
    """The feasible level flight starts in steady level flight: the true vehicle's trim
    attitude and actuators at the reference's start speed (None: hover actuators).

    The paper's SLF starts near its desired angles (theta(0) = 4.8 deg against 5; the
    printed form keeps that). The feasible form started at zero attitude with the hover
    actuators, about 18 degrees of pitch and the fan's trim away from its reference at 10
    m/s: every controller was 20-33 cm off at 0.5 s and back within about a centimetre by
    2.5 s, and that start transient decided the whole flight's MAE (docs/results.md)."""
    base, _ = resolve_variant(trajectory)
    if base != "straight_level" or form != "feasible":
        return None
    return float(np.linalg.norm(np.asarray(ref.state_at(0.0))[3:5]))


def parse_seeds(tokens: list[str] | None) -> list[int] | None:
    """``3`` -> 0, 1, 2; ``0,4,7`` or ``0 4 7`` -> those; ``2-5`` -> 2..5."""
    if not tokens:
        return None
    toks = [t for tok in tokens for t in tok.split(",") if t]
    if len(toks) == 1 and "-" not in toks[0]:
        n = int(toks[0])
        if n < 1:
            raise argparse.ArgumentTypeError("--seeds N needs N >= 1")
        return list(range(n))
    out: list[int] = []
    for t in toks:
        if "-" in t[1:]:
            a, b = t.split("-", 1)
            out.extend(range(int(a), int(b) + 1))
        else:
            out.append(int(t))
    return out


def _grid(args: argparse.Namespace) -> dict[str, Any]:
    base = QUICK if args.quick else FULL
    g = {
        "trajectories": args.trajectories or base["trajectories"],
        "forms": args.forms or base["forms"],
        "cases": args.cases or base["cases"],
        "controllers": args.controllers or base["controllers"],
        "seeds": parse_seeds(args.seeds) or base["seeds"],
        "duration": args.duration or base["duration"],
        "horizon": args.horizon, "solver": args.solver, "fault_time": args.fault_time,
        "uncertainty": args.uncertainty, "diverge_m": args.diverge_m,
        "preflight_s": args.preflight, "draw": args.draw,
    }
    g["late_from_s"] = args.late_from if args.late_from is not None else 0.6 * g["duration"]
    # De-duplicate, keep order.
    for k in ("trajectories", "forms", "cases", "controllers", "seeds"):
        g[k] = list(dict.fromkeys(g[k]))
    return g


def settings_pairs(settings: dict[str, Any]) -> tuple[tuple[str, Any], ...]:
    """A settings dict as RunSpec's hashable, order-independent pairs."""
    return tuple(sorted(settings.items()))


def build_specs(grid: dict[str, Any], traces: str = "first") -> list[RunSpec]:
    specs = []
    for traj in grid["trajectories"]:
        for form in grid["forms"]:
            for case in grid["cases"]:
                for ctrl in grid["controllers"]:
                    for k, seed in enumerate(grid["seeds"]):
                        specs.append(RunSpec(
                            traj, form, int(case), ctrl, int(seed), grid["duration"],
                            grid["horizon"], grid["solver"], grid["fault_time"],
                            grid["uncertainty"], grid["diverge_m"], grid["late_from_s"],
                            keep_trace=traces == "all" or (traces == "first" and k == 0),
                            preflight_s=float(grid.get("preflight_s", 30.0)),
                            draw=grid.get("draw", "flyable"),
                            settings=settings_pairs(grid.get("settings") or {})))
    return specs


def timing_specs(grid: dict[str, Any]) -> list[RunSpec]:
    """The sequential timing pass: feasible paper trajectories, every case and controller,
    the first seed, flown one at a time so that no other run shares the cores."""
    form = "feasible" if "feasible" in grid["forms"] else grid["forms"][0]
    trajs = [t for t in grid["trajectories"] if t in PAPER_TRAJECTORIES] or grid["trajectories"]
    g = {**grid, "trajectories": trajs, "forms": [form], "seeds": grid["seeds"][:1]}
    return build_specs(g, "none")
