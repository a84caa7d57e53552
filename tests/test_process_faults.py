"""Process faults on loopback, with real processes: kill -9 of the virtual vehicle and of the
external learner in flight. What is asserted is behaviour: the daemon notices and says so,
stays alive, keeps answering every lockstep step, and resumes when the process comes back.

(kill -9 during a model write is covered by tests/test_registry.py.)
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

os.environ["MAVLINK20"] = "1"

from ground_tools.bench_link import (  # noqa: E402
    REPO,
    GroundClient,
    Stack,
    arm_and_take_off,
    free_udp_port,
)

pytestmark = pytest.mark.filterwarnings("ignore::ResourceWarning")


def _steps(stack: Stack) -> int:
    assert stack.tap is not None
    return len(stack.tap.answer_ns)


def _hold(gcs: GroundClient, target, seconds: float) -> float:
    """Poll for ``seconds``; the largest distance of LOCAL_POSITION_NED from target."""
    worst = 0.0
    t_end = time.monotonic() + seconds
    n = 0
    while time.monotonic() < t_end:
        for m in gcs.poll(0.1):
            if m.get_type() == "LOCAL_POSITION_NED":
                n += 1
                worst = max(worst, math.dist((m.x, m.y, m.z), target))
    assert n > 0, "no LOCAL_POSITION_NED"
    return worst


def test_vehicle_killed_mid_flight_then_restarted_on_the_same_port():
    stack = Stack(daemon_args=("--log-level", "warning")).start()
    gcs = GroundClient(stack.ground_addr)
    try:
        gcs.heartbeat()
        arm_and_take_off(gcs, 2.5)
        ok, last = gcs.wait_position((0.0, 0.0, -2.5), 0.3, 20, settle_s=0.3)
        assert ok, (last, stack.logs())
        mark = gcs.mark()
        stack.sim.send_signal(signal.SIGKILL)              # no goodbye, no stats
        stack.sim.wait(timeout=10)
        silent = gcs.wait_text("vehicle link silent", 10, since=mark)
        assert silent is not None, (gcs.statustexts, stack.logs())
        assert stack.daemon.poll() is None                # the daemon lives on
        hb = gcs.wait_for(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1,
                          3)
        assert hb is not None                             # and still talks to the ground

        # a new vehicle process on the same port: its time starts again at 0
        mark = gcs.mark()
        stack.sim = subprocess.Popen(stack.sim_cmd, cwd=stack.cwd, stdout=subprocess.PIPE,
                                     stderr=stack._sim_err, text=True)
        restarted = gcs.wait_text("vehicle restarted", 20, since=mark)
        assert restarted is not None, (gcs.statustexts, stack.logs())
        assert gcs.wait_text("vehicle link resumed", 10, since=mark) is not None
        # the estimator follows the new vehicle (on the ground at 0, 0, 0) ...
        ok, last = gcs.wait_position((0.0, 0.0, 0.0), 0.3, 20)
        assert ok, (last, gcs.statustexts)
        # ... `status` shows it, and it flies again
        r = subprocess.run([sys.executable, "-m", "ground_tools.cli", "status", "--connect",
                            f"udpout:127.0.0.1:{stack.ground_port}"], cwd=REPO,
                           capture_output=True, text=True, timeout=60)
        assert r.returncode == 0, (r.stdout, r.stderr)
        arm_and_take_off(gcs, 2.0)
        ok, last = gcs.wait_position((0.0, 0.0, -2.0), 0.3, 20, settle_s=0.3)
        assert ok, (last, gcs.statustexts)
    finally:
        gcs.close()
        daemon, vehicle = stack.stop()
    assert stack.daemon_returncode == 0, stack.logs()
    assert daemon["counters"]["vehicle_restarts"] == 1
    assert daemon["counters"]["vehicle_silences"] >= 1
    assert daemon["actuator_bounds_violations"] == 0
    assert stack.tap.actuator_violations == []
    assert vehicle["actuators_rejected"] == 0 and vehicle["stalls"] == 0
    assert vehicle["lockstep_steps"] > 40


# ---------------------------------------------------------------------- learner
def _seed_registry(path: Path, versions: int) -> None:
    """Versions 1..n of a (zero) model with the learner's library, as if learned before."""
    from dfav_fc.core.library import N_OUT, default_library
    from dfav_fc.core.params import VehicleParams
    from dfav_fc.core.registry import ModelRegistry
    from dfav_fc.core.sindy import SparseModel

    names = tuple(default_library(VehicleParams()).names)
    reg = ModelRegistry(path)
    for v in range(versions):
        m = SparseModel(np.zeros((len(names), N_OUT)), names, (0.05,) * N_OUT,
                        np.ones(len(names)), np.ones(N_OUT), np.full(N_OUT, 0.1), 100)
        reg.store(m, v or None, {"seeded": True}, 1000 * v)


def _start_learner(port: int, registry: Path, log: Path) -> subprocess.Popen:
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    err = open(log, "w")   # noqa: SIM115 - closed with the process
    proc = subprocess.Popen(
        [sys.executable, "-m", "dfav_fc.cli", "learner", "--vehicle-id", "dfav1",
         "--zenoh-connect", f"tcp/127.0.0.1:{port}", "--registry", str(registry)],
        cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=err, text=True)
    proc._err_file = err   # type: ignore[attr-defined]
    t_end = time.monotonic() + 60
    while time.monotonic() < t_end:
        if "ready" in log.read_text():
            return proc
        assert proc.poll() is None, log.read_text()
        time.sleep(0.1)
    raise AssertionError(f"learner not ready: {log.read_text()}")


def test_learner_killed_mid_flight_daemon_flies_on_and_restart_resumes_registry(tmp_path):
    registry = tmp_path / "registry"
    _seed_registry(registry, 2)
    zport = free_udp_port()
    stack = Stack(daemon_args=("--log-level", "warning", "--learner", "external",
                               "--zenoh-listen", f"tcp/127.0.0.1:{zport}")).start()
    gcs = GroundClient(stack.ground_addr)
    procs = []
    try:
        gcs.heartbeat()
        learner = _start_learner(zport, registry, tmp_path / "learner1.err")
        procs.append(learner)
        arm_and_take_off(gcs, 2.5)
        ok, last = gcs.wait_position((0.0, 0.0, -2.5), 0.3, 20, settle_s=0.3)
        assert ok, (last, stack.logs())
        learner.send_signal(signal.SIGKILL)
        learner.wait(timeout=10)
        n0 = _steps(stack)
        worst = _hold(gcs, (0.0, 0.0, -2.5), 4.0)         # ~20 s of vehicle time
        assert _steps(stack) - n0 >= 40, stack.logs()      # steps keep being answered
        assert worst < 0.3, worst                          # and it holds position
        assert stack.daemon.poll() is None

        # the learner comes back with the same registry: it resumes the last good model
        learner2 = _start_learner(zport, registry, tmp_path / "learner2.err")
        procs.append(learner2)
        worst = _hold(gcs, (0.0, 0.0, -2.5), 2.0)
        assert worst < 0.3, worst
        learner2.send_signal(signal.SIGINT)
        out, _ = learner2.communicate(timeout=30)
        assert learner2.returncode == 0, (tmp_path / "learner2.err").read_text()
        status = json.loads(out.strip().splitlines()[-1])
        assert status["learner"]["current_version"] >= 2, status   # not back to 0
        assert status["input"]["measurements"] > 0, status   # it was fed by the daemon
    finally:
        gcs.close()
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.communicate()
            p._err_file.close()
        daemon, vehicle = stack.stop()
    assert stack.daemon_returncode == 0, stack.logs()
    assert daemon["actuator_bounds_violations"] == 0
    assert vehicle["actuators_rejected"] == 0 and vehicle["stalls"] == 0
    assert "dfav-fc bus:" in stack.daemon_out
