"""`dfav-gcs eval` (ground_tools.evaluation, ground_tools/study/): the quick campaign, lost
runs, aggregation."""

import csv
import json
import math
import subprocess
import sys
from itertools import product
from pathlib import Path

import pytest

from ground_tools.metrics import AXES
from ground_tools.study.grid import CSV_COLUMNS, QUICK, TIMING_COLUMNS, RunSpec, parse_seeds
from ground_tools.study.results import aggregate, table_markdown
from ground_tools.study.runner import run_one

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_quick_campaign_writes_table_csv_figures_and_docs(tmp_path):
    out = tmp_path / "results"
    docs = tmp_path / "results.md"
    proc = subprocess.run(
        [sys.executable, "-m", "ground_tools.evaluation", "--quick", "--jobs", "2",
         "--out", str(out), "--docs", str(docs)],
        capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "run" in proc.stderr  # the progress bar
    summ = json.loads((out / "summary.json").read_text())
    assert summ["draws"]["accepted"] == len(QUICK["seeds"])
    cells = {(r["trajectory"], r["case"], r["controller"]) for r in summ["rows"]}
    assert len(cells) == len(QUICK["trajectories"]) * len(QUICK["cases"]) * len(
        QUICK["controllers"])
    row = summ["rows"][0]
    assert set(row["paired"]) == set(QUICK["controllers"]) - {row["controller"]}

    with open(out / "table2.csv") as f:
        reader = csv.reader(f)
        header = next(reader)
        rows = [dict(zip(header, r, strict=True)) for r in reader]
    assert tuple(header) == CSV_COLUMNS
    want = {(t, f, str(c), k, a) for t, f, c, k, a in product(
        QUICK["trajectories"], QUICK["forms"], QUICK["cases"], QUICK["controllers"], AXES)}
    got = [(r["trajectory"], r["form"], r["case"], r["controller"], r["axis"]) for r in rows]
    assert set(got) == want and len(got) == len(want)
    for r in rows:
        n, lost = int(r["n_seeds"]), int(r["diverged"])
        assert n + lost == len(QUICK["seeds"])
        if n:
            assert math.isfinite(float(r["mae_mean"])) and float(r["mae_mean"]) >= 0
            # one seed: no spread to report (a std of 0 would claim one)
            std = float(r["mae_std"])
            assert (math.isfinite(std) and std >= 0) if n >= 2 else math.isnan(std)
        else:
            assert lost > 0   # no statistics only when every seed was lost (flagged)

    with open(out / "timing.csv") as f:
        reader = csv.reader(f)
        assert tuple(next(reader)) == TIMING_COLUMNS
        timing = list(reader)
    assert [t[0] for t in timing] == QUICK["controllers"]
    for t in timing:
        assert all(math.isfinite(float(v)) and float(v) > 0 for v in t[1:])

    md = (out / "table2.md").read_text()
    for name in (*QUICK["trajectories"], "Proposed", "MPC-CFC", "Nominal MPC"):
        assert name in md
    assert md.count("\n| ") >= len(want) // len(QUICK["controllers"])
    assert list(out.glob("*.png")), "no figure written"
    runs = list((out / "runs").glob("*.json"))
    assert len(runs) == len(want) // len(AXES)
    r = json.loads(runs[0].read_text())
    assert r["status"] in ("ok", "diverged") and "mae" in r and "timing" in r

    text = docs.read_text()
    assert "--quick" in text and "## Computed statements" in text and "18.62" in text
    assert "docs/results.md" in text           # the reading is written by hand, there
    for png in out.glob("*.png"):
        assert f"results/{png.name}" in text   # linked relative to the docs file


def test_a_lost_vehicle_is_recorded_not_raised():
    # The printed helix climbs at 50 m/s: every controller loses it within ~1.3 s.
    r = run_one(RunSpec("helix", "printed", 1, "cfc", 0, duration_s=2.0, keep_trace=True))
    assert r["status"] == "diverged" and r["diverged"]
    assert "position error" in r["reason"]
    assert 0.2 < r["t_flown_s"] < 2.0
    assert all(math.isfinite(v) for v in r["mae"].values())      # over the part flown
    assert r["max_pos_err_m"] > r["spec"]["diverge_m"]
    assert len(r["trace"]["t"]) == r["steps"] == len(r["compute_ms"])


def _fake(seed: int, lost: bool, value: float) -> dict:
    spec = {"trajectory": "helix", "form": "feasible", "case": 1, "controller": "cfc",
            "seed": seed}
    return {"spec": spec, "diverged": lost, "t_flown_s": 1.0 if lost else 10.0,
            "mae": {a: value for a in AXES}}


def test_aggregate_uses_surviving_seeds_and_counts_the_lost():
    res = [_fake(0, False, 1.0), _fake(1, False, 3.0), _fake(2, True, 99.0)]
    rows = aggregate(res, ["helix"], ["feasible"], [1], ["cfc", "proposed"])
    assert len(rows) == len(AXES) * 2
    cfc = [r for r in rows if r["controller"] == "cfc"]
    for r in cfc:
        assert r["n_seeds"] == 2 and r["diverged"] == 1
        assert r["mae_mean"] == pytest.approx(2.0)
        assert r["mae_std"] == pytest.approx(math.sqrt(2.0))      # sample std
        assert r["lost_mae_mean"] == pytest.approx(99.0)
    prop = [r for r in rows if r["controller"] == "proposed"]
    assert all(r["n_seeds"] == 0 and r["diverged"] == 0 for r in prop)   # not run
    one = aggregate([_fake(0, False, 1.5)], ["helix"], ["feasible"], [1], ["cfc"])
    assert all(r["n_seeds"] == 1 and r["mae_mean"] == 1.5 and math.isnan(r["mae_std"])
               for r in one)
    assert "±" not in table_markdown(one, ["cfc"])        # no spread claimed for one seed
    assert "2.00 ± 1.4" in table_markdown(rows, ["cfc"])


def test_seed_arguments():
    assert parse_seeds(["3"]) == [0, 1, 2]
    assert parse_seeds(["0,4,7"]) == [0, 4, 7]
    assert parse_seeds(["1", "5"]) == [1, 5]
    assert parse_seeds(["2-4"]) == [2, 3, 4]
    assert parse_seeds(None) is None


@pytest.mark.slow
def test_the_oracle_flies_the_true_parameters_and_no_vehicle_can_choose_it():
    """The study's reference row: MPC-CFC with the true plant's parameters. In calm air
    (case 1) on the same vehicle it tracks better than nominal MPC and at least as well
    as MPC-CFC, whose observer has to learn what the oracle is told. A vehicle has no
    truth: the daemon's choices and DFAV_CTRL_KIND do not offer it."""
    from dfav_fc.core import kinds
    from dfav_fc.settings import SETTINGS, SettingsError, convert
    from ground_tools.study.stats import _position_mae

    assert kinds.kind("oracle").true_params and "oracle" not in kinds.NAMES
    assert "oracle" not in kinds.param_doc()
    setting = next(s for s in SETTINGS if s.key == "controller")
    with pytest.raises(SettingsError, match="must be one of"):
        convert(setting, "oracle", "dfav-fc run")
    mae = {}
    for ctrl in ("oracle", "cfc", "nominal"):
        r = run_one(RunSpec("helix", "feasible", 1, ctrl, 0, duration_s=6.0))
        assert r["status"] == "ok", r["reason"]
        mae[ctrl] = _position_mae(r)
    assert mae["oracle"] < 0.5 * mae["nominal"], mae
    assert mae["oracle"] <= 1.05 * mae["cfc"], mae
