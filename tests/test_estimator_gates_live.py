"""Estimator gates on a live lockstep flight (issue 15, item 3): a HIGHRES_IMU stamped 10 s
ahead of the last trigger (and one far behind) and a LOCAL_POSITION_NED 1 km off, injected
from the vehicle's address while the vehicle hovers, are refused and counted; the vehicle
stays armed and holds, and the ground is told."""

from __future__ import annotations

import math
import os

import pytest

os.environ["MAVLINK20"] = "1"
from helpers import wait_until  # noqa: E402
from pymavlink.dialects.v20 import common as m2  # noqa: E402

from ground_tools.client import GroundClient, arm_and_take_off  # noqa: E402
from ground_tools.launcher import Stack  # noqa: E402

pytestmark = pytest.mark.filterwarnings("ignore::ResourceWarning")
TARGET = (0.0, 0.0, -2.5)


def test_forged_time_jumps_and_a_1km_position_are_refused_in_flight():
    stack = Stack(daemon_args=("--log-level", "info")).start()
    gcs = GroundClient(stack.ground_addr)
    forger = m2.MAVLink(None, srcSystem=1, srcComponent=200)
    try:
        gcs.heartbeat()
        arm_and_take_off(gcs, 2.5)
        ok, last = gcs.wait_position(TARGET, 0.3, 30, settle_s=0.3)
        assert ok, (last, stack.logs())
        mark = gcs.mark()
        last_trigger = max(stack.tap.trigger_ns)
        n0 = len(stack.tap.answer_ns)
        behind = (last_trigger // 2) // 50_000 * 50_000      # half the flight ago
        for stamp in (last_trigger + 10_000_000, behind):
            stack.tap.inject_to_daemon(forger.highres_imu_encode(
                stamp, 0.0, 0.0, -9.8, 0.0, 0.0, 0.0, 0.2, 0.0, 0.4, 1013.0,
                0.0, 0.0, 20.0, 0x1FFF).pack(forger))
        stack.tap.inject_to_daemon(forger.local_position_ned_encode(
            last_trigger // 1000 + 150, 1000.0, 0.0, -2.5, 0.0, 0.0, 0.0).pack(forger))
        # 80 more lockstep steps (4 s of vehicle time, far beyond the 0.5 s state-loss
        # timeout), watching every position the daemon reports.
        worst = 0.0
        armed = True

        def watch() -> bool:
            nonlocal worst, armed
            for m in gcs.poll(0.05):
                if m.get_type() == "LOCAL_POSITION_NED":
                    worst = max(worst, math.dist((m.x, m.y, m.z), TARGET))
                elif m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1:
                    armed = armed and bool(m.base_mode & m2.MAV_MODE_FLAG_SAFETY_ARMED)
            return len(stack.tap.answer_ns) >= n0 + 80
        assert wait_until(watch, 120), stack.logs()
        texts = gcs.statustexts[mark:]
    finally:
        gcs.close()
        daemon, vehicle = stack.stop()
    assert armed and worst < 0.3, (armed, worst, texts)
    assert not any("failsafe" in t or "restarted" in t or "disarm" in t for t in texts), texts
    assert any(t.startswith("estimator gate:") for t in texts), texts
    rejected = daemon["estimator"]["rejected"]
    assert rejected.get("position_innovation", 0) == 1, rejected
    assert rejected.get("imu_jump", 0) == 1 and rejected.get("imu_reordered", 0) >= 1, rejected
    assert daemon["counters"]["trigger_out_of_sequence"] == 2, daemon["counters"]
    assert "vehicle_restarts" not in daemon["counters"]
    assert "state_loss_failsafes" not in daemon["commander"], daemon["commander"]
    assert daemon["actuator_bounds_violations"] == 0 and vehicle["actuators_rejected"] == 0
    assert stack.daemon_returncode == 0
