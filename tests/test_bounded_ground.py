"""Bounded ground commands: a demo whose flight goes wrong ends with a summary and a non-zero
exit code, and Ctrl-C stops it and every process it started (issue 15, item 7)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from helpers import wait_until

REPO = Path(__file__).resolve().parents[1]
HANG_S = 300.0    # bounds a hang only


def _env() -> dict:
    return {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}


def _children(pid: int) -> list[int]:
    """Pids of the live processes whose parent is ``pid``."""
    out = []
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                stat = (Path("/proc") / d / "stat").read_text()
            except OSError:
                continue
            fields = stat[stat.rindex(")") + 2:].split()
            if int(fields[1]) == pid and fields[0] != "Z":
                out.append(int(d))
    return out


def _alive(pid: int) -> bool:
    try:
        stat = (Path("/proc") / str(pid) / "stat").read_text()
    except OSError:
        return False
    return stat[stat.rindex(")") + 2:].split()[0] != "Z"


def _start_demo(out_dir: Path, *extra: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "ground_tools.cli", "demo", "--case", "0",
                             "--no-viewer", "--json", "--out", str(out_dir), *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=_env(), cwd=REPO)


def _in_flight(proc: subprocess.Popen, out_dir: Path) -> list[int]:
    """Wait until the daemon took the take-off command; the demo's child pids then."""
    fc_log = out_dir / "fc-dfav1.log"
    assert wait_until(lambda: proc.poll() is not None or (
        fc_log.exists() and "takeoff" in fc_log.read_text()), HANG_S)
    assert proc.poll() is None, proc.communicate()
    kids = _children(proc.pid)
    assert len(kids) == 2, kids                              # vehicle and daemon
    return kids


@pytest.mark.slow
def test_a_flight_that_loses_its_vehicle_ends_at_the_timeout_with_a_summary(tmp_path):
    out_dir = tmp_path / "lost"
    proc = _start_demo(out_dir, "--timeout", "45")
    try:
        kids = _in_flight(proc, out_dir)
        sim = next(k for k in kids if "sim_bridge" in
                   (Path("/proc") / str(k) / "cmdline").read_text())
        os.kill(sim, signal.SIGKILL)          # the vehicle is gone: 'finished' never comes
        out, err = proc.communicate(timeout=HANG_S)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 5, err
    assert "--timeout 45 s ran out" in err, err
    summary = json.loads(out)
    # The summary is printed (killed during the take-off, the trajectory had no sample).
    assert summary["exit_code"] == 5 and summary["vehicles"][0]["vehicle_id"] == "dfav1"
    assert not any(_alive(k) for k in kids)


def test_flight_lost_reads_the_daemons_failsafe_and_disarm_texts():
    from types import SimpleNamespace

    from ground_tools.gcs_commands import flight_lost

    link = SimpleNamespace(texts=["armed", "trajectory helix: 50 %"])
    assert flight_lost(link, 0) == ""
    link.texts.append("vehicle link silent for 1.2 s (the lockstep simulation is paused; "
                      "no failsafe (its time does not pass))")
    assert flight_lost(link, 0) == ""
    for text in ("vehicle state lost for 0.55 s: failsafe, fan at hover trim for 2 s",
                 "failsafe: no vehicle state, motors cut",
                 "auto-disarm: idle on the ground for 10 s"):
        assert flight_lost(SimpleNamespace(texts=["armed", text]), 1) == text
    assert flight_lost(SimpleNamespace(texts=["landed: disarmed"]), 1) == ""


def test_demo_timeout_ends_the_demo_with_exit_code_5_and_a_summary(tmp_path):
    out_dir = tmp_path / "timeout"
    # 1 s cannot fly a 20 s helix (the start-up alone takes longer): the timeout path.
    res = subprocess.run([sys.executable, "-m", "ground_tools.cli", "demo", "--case", "0",
                          "--no-viewer", "--json", "--timeout", "1", "--out", str(out_dir)],
                         capture_output=True, text=True, timeout=HANG_S, env=_env(), cwd=REPO)
    assert res.returncode == 5, (res.returncode, res.stderr)
    assert "--timeout 1 s ran out" in res.stderr, res.stderr
    assert json.loads(res.stdout)["exit_code"] == 5


def test_sigint_stops_the_demo_and_its_children(tmp_path):
    out_dir = tmp_path / "sigint"
    proc = _start_demo(out_dir)
    try:
        kids = _in_flight(proc, out_dir)
        t0 = time.monotonic()
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=HANG_S)
        took = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 130, err
    assert "interrupted" in err and "stopped 2 processes" in err, err
    assert json.loads(out)["exit_code"] == 130
    assert not any(_alive(k) for k in kids), took
