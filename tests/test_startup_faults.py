"""Start-up faults of ``dfav-fc run`` as a real process: corrupt files on disk never crash
it, and a start-up that fails exits (code 1, one message, no traceback) instead of hanging
with the Zenoh session's threads alive. (Unit cases of every bad record: test_registry.py.)
"""

from __future__ import annotations

import json
import selectors
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from helpers import free_port, seed_registry

REPO = Path(__file__).resolve().parents[1]
EXIT_WAIT_S = 60.0    # bounds a hang only


def _daemon(registry: Path, log: Path) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "dfav_fc.cli", "run", "--registry", str(registry),
         "--vehicle-bind", "127.0.0.1:0", "--ground-bind", "127.0.0.1:0",
         "--zenoh-listen", f"tcp/127.0.0.1:{free_port()}", "--log-level", "info",
         "--learned-models", "apply"],
        cwd=REPO, stdout=subprocess.PIPE, stderr=log.open("w"), text=True)


def _ready_line(proc: subprocess.Popen) -> str:
    """The first stdout line with 'ready', or '' (EOF or EXIT_WAIT_S without one)."""
    sel = selectors.DefaultSelector()
    sel.register(proc.stdout, selectors.EVENT_READ)
    t_end = time.monotonic() + EXIT_WAIT_S
    while time.monotonic() < t_end:
        if sel.select(0.1):
            line = proc.stdout.readline()
            if not line or "ready" in line:
                return line
    return ""


def _wait_exit(proc: subprocess.Popen) -> int | None:
    try:
        proc.wait(timeout=EXIT_WAIT_S)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        return None
    return proc.returncode


@pytest.mark.parametrize("content", ["[]", '{"format": "dfav-sparse-model/1", "version": 2}',
                                     "NaN"])
def test_corrupt_pointed_model_is_quarantined_and_the_daemon_starts_on_the_last_intact(
        tmp_path, content):
    registry = tmp_path / "registry"
    seed_registry(registry, 2)                      # latest.json points at version 2
    (registry / "model_v000002.json").write_text(content)
    log = tmp_path / "fc.err"
    proc = _daemon(registry, log)
    ready = _ready_line(proc)
    if "ready" not in ready:
        proc.kill()
        proc.wait()
    assert "ready" in ready, log.read_text()
    proc.send_signal(signal.SIGINT)
    code = _wait_exit(proc)
    err = log.read_text()
    out = proc.stdout.read()
    assert code == 0, err
    assert "Traceback" not in err
    # The built-in learner resumed version 1 and handed it to the stack's model hand-off
    # (in shadow mode, the default, it is never flown).
    bus = json.loads(next(ln for ln in out.splitlines()
                          if ln.startswith("dfav-fc bus: "))[len("dfav-fc bus: "):])
    assert bus["learner"]["version"] == 1 and bus["handoff"]["arrived"] == 1, bus
    quarantine = [ln for ln in err.splitlines() if "quarantined" in ln]
    assert len(quarantine) == 1 and "model_v000002.json" in quarantine[0], err
    assert (registry / "model_v000002.json.corrupt").exists()
    assert (registry / "model_v000001.json").exists()


def test_a_failed_start_up_exits_with_a_message_and_no_thread_keeps_it_alive(tmp_path):
    not_a_dir = tmp_path / "registry"
    not_a_dir.write_text("a file where the registry directory should be")
    log = tmp_path / "fc.err"
    proc = _daemon(not_a_dir, log)
    code = _wait_exit(proc)
    err = log.read_text()
    assert code == 1, ("still running after the start-up failed" if code is None else code,
                       err)
    assert "Traceback" not in err
    assert "dfav-fc run: start-up failed" in err and str(not_a_dir) in err, err
