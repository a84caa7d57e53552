"""MAVProxy's fence messages: none in a ground idle, exactly one `fence breach` (and one
`fence OK`) for a real excursion 1 m beyond the fence.

* Ground idle, real stack: lockstep, until ``DFAV_FENCE_IDLE_S`` (default 60) s of *vehicle*
  time have passed on the ground (the fence bit is a function of the vehicle's position and
  time, and lockstep runs several times faster than real time), with SYS_STATUS at 20 Hz so
  MAVProxy sees more samples than at the default 1 Hz. ``make fence-idle`` runs the long
  variant: realtime clock, 60 s of wall time, default rates, as a user sees it.
* Breach: the daemon refuses every way to fly beyond its fence (setpoints, takeoff, goto,
  trajectories), so the excursion is scripted: a real GroundServer on a real socket whose
  vehicle state flies 1 m beyond a 10 m fence (with position noise) and back, watched by a
  real MAVProxy.
"""

from __future__ import annotations

import os
import re
import threading
import time

import numpy as np
import pytest
from helpers import MavproxySession, require_mavproxy
from pymavlink.dialects.v20 import common as m2

from dfav_fc.adapters.mavlink_link import LinkConfig, MavlinkLink
from dfav_fc.core.modes import Commander, CommanderConfig, VehicleState
from dfav_fc.core.safety import Envelope
from dfav_fc.ground import GroundConfig, GroundServer, ParamDef, ParamTable, Telemetry
from ground_tools.client import GroundClient
from ground_tools.launcher import Stack

MODULES = "param,arm,fence,link"


def _fence_lines(lines: list[str]) -> list[str]:
    """MAVProxy's fence announcements (its fence module's words)."""
    return [ln for ln in lines
            if re.search(r"\bfence (breach|OK|present|removed|enabled|disabled)\b", ln)]


@pytest.mark.slow
def test_mavproxy_prints_no_fence_message_in_a_ground_idle(tmp_path):
    require_mavproxy()
    realtime = os.environ.get("DFAV_FENCE_IDLE_REALTIME") == "1"
    idle_s = float(os.environ.get("DFAV_FENCE_IDLE_S", "60"))
    # Lockstep holds vehicle time on the ground by default (dfav_fc/stack.py); the idle
    # needs it to pass, sensor noise and all.
    hold = () if realtime else ("--no-ground-hold",)
    stack = Stack(daemon_args=hold, with_tap=not realtime,
                  clock="realtime" if realtime else "lockstep").start()
    mp = MavproxySession(f"udpout:127.0.0.1:{stack.ground_port}", tmp_path, MODULES)
    side = GroundClient(stack.ground_addr)
    try:
        assert mp.wait("fence enabled", 60), mp.tail()   # announced once, at connect
        start = len(mp.lines)
        side.heartbeat()
        if not realtime:
            side.send(side.command_encode(m2.MAV_CMD_SET_MESSAGE_INTERVAL,
                                          m2.MAVLINK_MSG_ID_SYS_STATUS, 50_000))
        t0_ms = t_ms = None
        n_status = 0
        t_end = time.monotonic() + max(600.0, 5 * idle_s)
        while time.monotonic() < t_end:
            for m in side.poll(0.1):
                if m.get_type() == "LOCAL_POSITION_NED":
                    t_ms = m.time_boot_ms
                    t0_ms = t_ms if t0_ms is None else t0_ms
                elif m.get_type() == "SYS_STATUS":
                    n_status += 1
            mp.collect(0.0)
            if t0_ms is not None and t_ms - t0_ms >= idle_s * 1000:
                break
            side.heartbeat()
        mp.collect(1.0)
    finally:
        side.close()
        mp.close()
        daemon, vehicle = stack.stop()
    assert t0_ms is not None and t_ms - t0_ms >= idle_s * 1000, "the idle did not complete"
    assert n_status >= (idle_s if realtime else 10), n_status
    assert _fence_lines(mp.lines[start:]) == [], mp.tail()
    assert daemon["ground"]["health_changes"]["geofence"] == 0


class _ScriptedVehicle:
    """A GroundServer whose vehicle state follows a script; pumped by a thread."""

    def __init__(self) -> None:
        self.link = MavlinkLink(LinkConfig("ground", ("127.0.0.1", 0), 1, 1))
        self.link.open()
        env = Envelope(max_horizontal_m=10.0, max_altitude_m=20.0)
        self.commander = Commander(CommanderConfig(envelope=env))
        self.t0 = time.monotonic()
        self.x = np.zeros(12)
        self.rng = np.random.default_rng(3)
        self.north_m = 9.0
        self.server = GroundServer(GroundConfig(), self.link, self.commander,
                                   ParamTable([ParamDef("GF_MAX_HOR_DIST", 10, 1, 1e5, "m",
                                                        "fence", True)]),
                                   self.telemetry, self.now, self.now)
        self._stop = False
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def now(self) -> float:
        return time.monotonic() - self.t0

    def telemetry(self) -> Telemetry:
        self.x[0:3] = (self.north_m + self.rng.normal(0, 0.05), 0.0,
                       -2.0 + self.rng.normal(0, 0.005))
        return Telemetry(int(self.now() * 1000), self.x.copy(), True, True, True, True, 0, 0)

    def _run(self) -> None:
        while not self._stop:
            self.commander.update_state(self.now(), VehicleState.from_x(self.x, True))
            for m, a in self.link.poll(32):
                self.server.on_message(m, a)
            self.server.service()
            time.sleep(0.01)

    def close(self) -> None:
        self._stop = True
        self.thread.join(5)
        self.link.close()


@pytest.mark.slow
def test_mavproxy_prints_exactly_one_breach_for_one_metre_beyond_the_fence(tmp_path):
    require_mavproxy()
    v = _ScriptedVehicle()
    port = v.link.address[1]
    mp = MavproxySession(f"udpout:127.0.0.1:{port}", tmp_path, MODULES)
    try:
        assert mp.wait("fence enabled", 60), mp.tail()
        mp.collect(4.0)                      # 1 m inside the fence, noise +-5 cm
        v.north_m = 11.0                     # 1 m beyond it
        assert mp.wait("fence breach", 30), mp.tail()
        mp.collect(5.0)
        v.north_m = 9.0                      # back inside
        assert mp.wait("fence OK", 30), mp.tail()
        mp.collect(4.0)
    finally:
        mp.close()
        v.close()
    fence = _fence_lines(mp.lines)
    assert sum("fence breach" in ln for ln in fence) == 1, fence
    assert sum("fence OK" in ln for ln in fence) == 1, fence
    assert v.server.health_changes()["geofence"] == 2
