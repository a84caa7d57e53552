"""The dfav-sim command line as a user runs it."""

import json
import subprocess
import sys

import pytest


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


@pytest.mark.slow
def test_identify_stores_a_baseline_the_learner_resumes(tmp_path):
    from dfav_fc.core.library import default_library
    from dfav_fc.core.params import VehicleParams
    from dfav_fc.core.registry import ModelRegistry
    from dfav_fc.learner import LearnerThread

    reg = tmp_path / "registry"
    out = run_cli("identify", "--seed", "0", "--duration", "20", "--registry", str(reg),
                  "--json")
    assert out.returncode == 0, out.stderr
    d = json.loads(out.stdout)
    assert d["accepted"] and d["registry"]["version"] == 1
    assert d["max_speed_m_s"] > 5.0
    rec = ModelRegistry(reg).load_latest()
    assert rec is not None and rec.version == 1
    assert rec.metrics["source"] == "dfav-sim identify"
    # What dfav-fc run --registry does: its learner starts from the stored model.
    lib = default_library(VehicleParams())
    assert rec.model.feature_names == lib.names
    learner = LearnerThread(VehicleParams(), registry=ModelRegistry(reg), library=lib)
    assert learner.status()["current_version"] == 1
    bad = run_cli("identify", "--duration", "1")
    assert bad.returncode == 2 and "at least 5 s" in bad.stderr


def test_docs_table_of_run_options_is_generated_from_them():
    from pathlib import Path

    from sim_bridge import run_docs

    doc = (Path(__file__).resolve().parents[1] / "docs" / "interfaces.md").read_text()
    assert run_docs.markdown() in doc, \
        "regenerate with: python -m sim_bridge.run_docs --write docs/interfaces.md"
