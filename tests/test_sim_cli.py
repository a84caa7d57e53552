"""The dfav-sim command line as a user runs it."""

import json
import subprocess
import sys


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "sim_bridge.cli", *args],
                          capture_output=True, text=True, timeout=120)


def test_trim_json_has_the_documented_keys():
    out = run_cli("trim", "--json")
    assert out.returncode == 0, out.stderr
    d = json.loads(out.stdout)
    assert abs(d["omega_r_rad_s"] - 735.8) / 735.8 < 0.01
    assert abs(d["thrust_n"] - 15.68) < 1e-6
    assert len(d["delta_rad"]) == 4
    assert abs(d["v_af_m_s"] - 12.52) / 12.52 < 0.01
    assert d["residual"] <= 1e-9


def test_unreachable_trim_fails_with_a_reason():
    out = run_cli("trim", "--pitch-deg", "5")
    assert out.returncode == 2
    assert "negative speed" in out.stderr or "saturated" in out.stderr
