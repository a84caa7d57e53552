"""``dfav-fc bench sim``: the simulator's period, measured on the shipped vehicle (figures
only, no timing thresholds)."""

import json
import math
import subprocess
import sys

import pytest

from ground_tools import bench_sim


def test_one_period_is_the_plants_substeps_and_every_stream_sample():
    r = bench_sim.run(case=3, periods=12)
    assert r["substeps_per_period"] == 25 and r["control_period_s"] == 0.05
    # 5 IMU, 2.5 position, 2.5 attitude (100 / 50 / 50 Hz) and the 1 Hz heartbeat
    assert 10.0 <= r["messages_per_period"] <= 10.2
    for k in ("period_ms_median", "period_ms_p99", "physics_ms_median",
              "sensors_and_packing_ms_median", "substep_us_median",
              "reference_rk4_dm_us_median", "lockstep_bound_x"):
        assert math.isfinite(r[k]) and r[k] > 0, k
    assert r["physics_ms_median"] < r["period_ms_median"] <= r["period_ms_p99"]
    with pytest.raises(ValueError, match="10 periods"):
        bench_sim.run(periods=3)


def test_the_command_prints_json():
    out = subprocess.run([sys.executable, "-m", "dfav_fc.cli", "bench", "sim", "--json",
                          "--periods", "10", "--case", "0"], capture_output=True, text=True,
                         timeout=120, check=True)
    r = json.loads(out.stdout)
    assert r["case"] == 0 and r["periods"] == 10
