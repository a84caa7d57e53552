"""The paired statistics behind the study's headline sentences (ground_tools/study/stats.py,
summary.py) on a hand-built set of results, against values computed by hand."""

import math

import pytest

from ground_tools.study.results import index_results
from ground_tools.study.stats import _change, _paired, _position_mae, median_ratio_ci
from ground_tools.study.summary import summary


def run(traj: str, ctrl: str, seed: int, pos: tuple[float, float, float], lost: bool = False,
        late: tuple[float, float, float] | None = None, case: int = 1) -> dict:
    """One run file as the runner writes it (the fields the statistics read)."""
    mae = {"xi_x": pos[0], "xi_y": pos[1], "xi_z": pos[2], "theta": 50.0, "alpha": 70.0}
    late = late or pos
    return {"spec": {"trajectory": traj, "form": "feasible", "case": case,
                     "controller": ctrl, "seed": seed},
            "diverged": lost, "mae": mae,
            "mae_late": {"xi_x": late[0], "xi_y": late[1], "xi_z": late[2],
                         "theta": 1.0, "alpha": 2.0}}


# Position MAE (mean of the three position axes) per run, by hand:
#   helix    proposed: s0 0.02, s1 0.03, s2 lost, s3 0.04 (no nominal run)
#   helix    nominal:  s0 0.04, s1 0.03, s2 0.05
#   straight proposed: s0 0.01
#   straight nominal:  s0 0.04 (late window: 0.08)
RESULTS = [
    run("helix", "proposed", 0, (0.01, 0.02, 0.03)),
    run("helix", "proposed", 1, (0.03, 0.03, 0.03)),
    run("helix", "proposed", 2, (9.0, 9.0, 9.0), lost=True),
    run("helix", "proposed", 3, (0.04, 0.04, 0.04)),
    run("helix", "nominal", 0, (0.02, 0.04, 0.06)),
    run("helix", "nominal", 1, (0.01, 0.02, 0.06)),
    run("helix", "nominal", 2, (0.05, 0.05, 0.05)),
    run("straight_level", "proposed", 0, (0.0, 0.01, 0.02), late=(0.0, 0.0, 0.03)),
    run("straight_level", "nominal", 0, (0.04, 0.04, 0.04), late=(0.08, 0.08, 0.08)),
    run("helix", "proposed", 0, (5.0, 5.0, 5.0), case=3),      # another case: not paired
]
IDX = index_results(RESULTS)
TRAJS = ["helix", "straight_level"]


def test_position_mae_is_the_mean_of_the_three_position_axes():
    assert _position_mae(RESULTS[0]) == pytest.approx(0.02)      # theta, alpha ignored
    assert _position_mae(RESULTS[7], "mae_late") == pytest.approx(0.01)


def flat(pairs: list[tuple[float, float]]) -> list[float]:
    return [v for p in pairs for v in p]


def test_paired_keeps_the_seeds_both_controllers_completed_in_grid_order():
    pairs = _paired(IDX, TRAJS, ["feasible"], [1], "proposed", "nominal")
    # helix s0, s1 (s2 lost by proposed, s3 not flown by nominal), then straight s0
    assert len(pairs) == 3
    assert flat(pairs) == pytest.approx([0.02, 0.04, 0.03, 0.03, 0.01, 0.04])
    only = _paired(IDX, TRAJS, ["feasible"], [1], "proposed", "nominal", seeds={1})
    assert flat(only) == pytest.approx([0.03, 0.03])
    late = _paired(IDX, TRAJS, ["feasible"], [1], "proposed", "nominal", key="mae_late")
    assert flat(late) == pytest.approx([0.02, 0.04, 0.03, 0.03, 0.01, 0.08])
    assert _paired(IDX, TRAJS, ["feasible"], [3], "proposed", "nominal") == []
    assert _paired(IDX, ["helix"], ["printed"], [1], "proposed", "nominal") == []


def test_median_ratio_and_its_bootstrap_interval_by_hand():
    # ratios 0.5 and 1.0: the median is 0.75; resampled pairs give medians 0.5, 0.75 or 1.0
    # (probabilities 1/4, 1/2, 1/4), so the 95 % interval is [0.5, 1.0].
    assert median_ratio_ci([(1.0, 2.0), (1.0, 1.0)]) == pytest.approx((0.75, 0.5, 1.0))
    # equal ratios: no spread at all
    assert median_ratio_ci([(1.0, 2.0), (2.0, 4.0), (3.0, 6.0)]) == pytest.approx(
        (0.5, 0.5, 0.5))
    assert median_ratio_ci([(3.0, 2.0)]) == pytest.approx((1.5, 1.5, 1.5))
    # a zero denominator cannot make a ratio: that pair is left out
    assert median_ratio_ci([(1.0, 0.0), (1.0, 4.0)]) == pytest.approx((0.25, 0.25, 0.25))
    assert all(math.isnan(v) for v in median_ratio_ci([]))
    assert all(math.isnan(v) for v in median_ratio_ci([(1.0, 0.0)]))
    # fixed bootstrap seed: the same results give the same interval
    pairs = [(0.02, 0.04), (0.03, 0.03), (0.01, 0.04), (0.05, 0.02), (0.02, 0.03)]
    a = median_ratio_ci(pairs)
    assert median_ratio_ci(pairs) == a
    assert a[1] <= a[0] <= a[2] and a[0] == pytest.approx(2 / 3)    # ratios .5 1 .25 2.5 .67


def test_change_sentence_by_hand():
    # means 0.0200 vs 0.0333: -40 %; ratios 0.5, 1.0, 0.5: median 0.5; a resample has the
    # median 1.0 when two of its three draws are the 1.0 pair (probability 7/27 > 2.5 %),
    # so the interval is [0.5, 1.0]; proposed lower in 2 of 3.
    pairs = [(0.01, 0.02), (0.02, 0.02), (0.03, 0.06)]
    assert _change(pairs) == ("-40 % in the mean (0.0200 m vs 0.0333 m), median paired ratio "
                              "0.500 (95 % CI 0.500-1.00), lower in 2 of 3 paired runs")
    assert _change([]) == "no seed completed by both"
    hand = _change(_paired(IDX, TRAJS, ["feasible"], [1], "proposed", "nominal"))
    # means 0.02 vs 0.036667: -45 %; ratios 0.5, 1.0, 0.25: median 0.5
    assert hand.startswith("-45 % in the mean (0.0200 m vs 0.0367 m), median paired ratio "
                           "0.500 (95 % CI 0.250-1.00), lower in 2 of 3")


def test_summary_rows_pair_the_same_seeds():
    grid = {"trajectories": TRAJS, "forms": ["feasible"], "cases": [1],
            "controllers": ["proposed", "nominal"]}
    rows = {(r["trajectory"], r["controller"]): r for r in summary(RESULTS, grid)["rows"]}
    hp = rows[("helix", "proposed")]
    assert hp["n"] == 4 and hp["lost"] == 1 and hp["lost_seeds"] == [2]
    assert hp["pos_mae_median_m"] == pytest.approx(0.03)           # 0.02, 0.03, 0.04
    assert hp["pos_mae_mean_m"] == pytest.approx(0.03)
    assert hp["pos_mae_std_m"] == pytest.approx(0.01)              # sample std
    # helix pairs: s0 (0.02, 0.04), s1 (0.03, 0.03): ratios 0.5, 1.0
    assert hp["paired"]["nominal"] == {"median_ratio": 0.75, "ci95": [0.5, 1.0], "n_pairs": 2}
    hn = rows[("helix", "nominal")]
    assert hn["paired"]["proposed"]["median_ratio"] == pytest.approx(1.5)   # 2.0 and 1.0
    sp = rows[("straight_level", "proposed")]
    assert sp["pos_mae_std_m"] is None                              # one seed: no spread
    assert sp["paired"]["nominal"] == {"median_ratio": 0.25, "ci95": [0.25, 0.25],
                                       "n_pairs": 1}
