"""Bounded fuzz of every decoder (a few thousand examples, seconds): the targets of
``ground_tools.fuzz`` (``make fuzz`` runs the same ones for 10 minutes)."""

from __future__ import annotations

import subprocess
import sys

import pytest

from ground_tools import fuzz
from ground_tools.launcher import REPO

EXAMPLES = {"schema": 600, "daemon_vehicle": 600, "daemon_ground": 500, "vehicle": 500,
            "daemon_toml": 300, "sim_toml": 300, "decode_controls": 400}


@pytest.fixture(scope="module")
def targets():
    return {t.name: t for t in fuzz.all_targets()}


@pytest.mark.parametrize("name", sorted(EXAMPLES))
def test_decoder_survives_fuzz(targets, name):
    t = targets[name]
    t.run(EXAMPLES[name])          # derandomized: the same inputs every run
    assert t.examples >= EXAMPLES[name] // 2


def test_mavlink_fuzz_reaches_the_handlers_and_is_counted(targets):
    """The mutants are not all rejected at the CRC: some get through to the handlers, the
    rest are counted by reason (the daemon's link counters increase)."""
    d = fuzz.fuzz_daemon()
    v0 = dict(d.vehicle_link.counters)
    solved0 = sum(d.stack.modes.values())
    targets["daemon_vehicle"].run(300)
    c = d.vehicle_link.counters
    # The daemon flies its real controller through the fuzz: the answers checked in bounds
    # after the fuzzed inputs were computed by it (MPC or terminal LQR), not hover trim.
    assert sum(d.stack.modes.values()) - solved0 >= 150, dict(d.stack.actions)
    assert c["rx_datagrams"] - v0.get("rx_datagrams", 0) >= 150
    assert c["rx_messages"] > v0.get("rx_messages", 0)
    rejected = sum(n for k, n in c.items() if k.startswith("rejected_"))
    assert rejected > sum(n for k, n in v0.items() if k.startswith("rejected_"))
    assert d.counters.get("vehicle_handler_errors", 0) == 0
    assert d.stack.counters.get("control_errors", 0) == 0


def test_ground_fuzz_meets_the_controller(targets):
    """Fuzzed ground commands (arm, take-off, goto, modes, params) reach their handlers
    without a handler error, and the controller keeps flying after them."""
    d = fuzz.fuzz_daemon()
    g0 = d.ground_link.counters["rx_messages"]
    solved0 = sum(d.stack.modes.values())
    targets["daemon_ground"].run(200)
    assert d.ground_link.counters["rx_messages"] > g0
    assert d.ground.counters.get("handler_errors", 0) == 0
    assert sum(d.stack.modes.values()) - solved0 >= 100, dict(d.stack.actions)


@pytest.mark.parametrize("cli,text", [
    ("dfav_fc.cli", 'clock = "sometimes"\n'),
    ("dfav_fc.cli", "rate = [1, {]\n"),
    ("dfav_fc.cli", 'vehicle_bind = "host:99999"\n'),
    ("dfav_fc.cli", "adopt_from = [true]\n"),      # found by make fuzz: was a TypeError
    ("sim_bridge.cli", "case = 7\n"),
    ("sim_bridge.cli", "[sensors]\nbogus = 1\n"),
    ("sim_bridge.cli", "\x00\x01 = ]]\n"),
])
def test_bad_config_file_exits_2_without_traceback(tmp_path, cli, text):
    cfg = tmp_path / "bad.toml"
    cfg.write_text(text)
    r = subprocess.run([sys.executable, "-m", cli, "run", "--config", str(cfg)], cwd=REPO,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2, (r.stdout, r.stderr)
    assert "Traceback" not in r.stderr and r.stderr.strip()
