"""The MPC benchmark command runs and reports the documented keys (figures, not thresholds)."""

import json
import math
import subprocess
import sys


def test_bench_mpc_json_has_side_by_side_figures():
    out = subprocess.run([sys.executable, "-m", "dfav_fc.cli", "bench", "mpc", "--json",
                          "--duration", "0.5"], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    r = json.loads(out.stdout)
    for side in ("default", "reference"):
        for key in ("solver", "horizon", "median_ms", "p99_ms", "max_ms", "mae_m"):
            assert key in r[side]
        for key in ("median_ms", "p99_ms", "max_ms", "mae_m"):
            assert math.isfinite(r[side][key]) and r[side][key] > 0
        assert r[side]["horizon"] == 20
    assert r["default"]["solver"] != r["reference"]["solver"] == "ipopt"
    assert math.isfinite(r["speedup_median"]) and r["speedup_median"] > 0
