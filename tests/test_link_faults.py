"""Links that lie (issue 15, items 6 and 9): our lossy relay (ground_tools/lossy_relay.py)
between real processes on loopback.

* the relay itself: every datagram accounted for (dropped, duplicated, reordered, delivered);
* ground link with 5 % loss and 20 ms jitter: a pymavlink offboard flight completes and no
  ground-loss failsafe fires;
* vehicle link lossy in lockstep: lost triggers and answers are re-sent, the flight goes on,
  and no step is computed twice;
* a ground link that goes silent: the ground-loss failsafe holds, then lands.

The long realtime run (2 % vehicle-link loss, hold within 0.3 m) is ``make relay``
(``DFAV_LONG_RELAY=1``), not in CI.
"""

from __future__ import annotations

import math
import os
import socket
import time

import pytest

os.environ["MAVLINK20"] = "1"
from helpers import wait_until  # noqa: E402
from pymavlink.dialects.v20 import common as m2  # noqa: E402

from dfav_fc.ground import (  # noqa: E402
    PX4_AUTO_LOITER,
    PX4_MAIN_AUTO,
    PX4_MAIN_OFFBOARD,
    px4_custom_mode,
)
from ground_tools.client import HOME_ALT_AMSL_M, GroundClient  # noqa: E402
from ground_tools.launcher import Stack  # noqa: E402
from ground_tools.lossy_relay import LinkFaults, LossyRelay  # noqa: E402

pytestmark = pytest.mark.filterwarnings("ignore::ResourceWarning")
POS_ONLY_MASK = 0x09F8


def _set_arg(cmd: list[str], flag: str, value: str) -> None:
    cmd[cmd.index(flag) + 1] = value


def _addr(a: tuple[str, int]) -> str:
    return f"{a[0]}:{a[1]}"


# ---------------------------------------------------------------------- the relay
def test_relay_drops_duplicates_reorders_and_accounts_for_every_datagram():
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)   # bursts must fit
    sink.bind(("127.0.0.1", 0))
    sink.settimeout(0.5)
    relay = LossyRelay(sink.getsockname()[:2],
                       LinkFaults(drop=0.1, duplicate=0.1, reorder=0.2, jitter_s=0.002),
                       seed=7).start()
    client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    got = []
    try:
        for i in range(500):
            client.sendto(i.to_bytes(4, "little"), relay.listen_addr)
            if i % 10 == 0:
                time.sleep(0.005)
        st = {}

        def drained() -> bool:
            nonlocal st
            with_timeout = True
            while with_timeout:
                try:
                    got.append(int.from_bytes(sink.recv(16), "little"))
                except TimeoutError:
                    with_timeout = False
            st = relay.stats()["up"]
            return st.get("received", 0) == 500 and \
                st["delivered"] == 500 - st["dropped"] + st["duplicated"] == len(got)
        assert wait_until(drained, 30), (relay.stats(), len(got))
    finally:
        relay.stop()
        sink.close()
        client.close()
    assert 20 < st["dropped"] < 90 and 20 < st["duplicated"] < 90 and st["reordered"] > 50
    assert len(set(got)) == 500 - st["dropped"]                   # copies are the duplicates
    assert any(b < a for a, b in zip(got, got[1:], strict=False))  # some arrived out of order


# ---------------------------------------------------------------------- ground link
def _command(gcs: GroundClient, command: int, *params: float, tries: int = 8) -> int | None:
    """COMMAND_LONG with retransmission (as a GCS does on a lossy link)."""
    for attempt in range(tries):
        gcs.send(gcs.mav.command_long_encode(1, 1, command, attempt, *(
            list(params) + [0.0] * (7 - len(params)))))
        ack = gcs.wait_for(lambda m: m.get_type() == "COMMAND_ACK" and m.command == command,
                           1.0)
        if ack is not None:
            return int(ack.result)
    return None


LEASH_US = 250_000       # lockstep vehicle time allowed past the newest setpoint sent
_LEASH: list = [None]    # the running test's tap, when its setpoints hold vehicle time


def _setpoint(gcs: GroundClient, pos: tuple[float, float, float]) -> None:
    """One setpoint; with a leash (see test_daemon_integration.stream_setpoint) lockstep
    vehicle time may then run only LEASH_US past it, whatever the machine's load does to
    this client's pace."""
    gcs.send(gcs.mav.set_position_target_local_ned_encode(
        0, 1, 1, m2.MAV_FRAME_LOCAL_NED, POS_ONLY_MASK, *pos, 0, 0, 0, 0, 0, 0, 0.0, 0))
    tap = _LEASH[0]
    if tap is not None:
        tap.hold_triggers_after_us = (tap.newest_trigger_us or 0) + LEASH_US


def _offboard(gcs: GroundClient, pos: tuple[float, float, float]) -> bool:
    """Switch to offboard while streaming setpoints (the command re-sent until acked)."""
    for k in range(200):
        _setpoint(gcs, pos)
        if k >= 5 and k % 5 == 0:
            gcs.send(gcs.mav.command_long_encode(1, 1, m2.MAV_CMD_DO_SET_MODE, k, 1,
                                                 PX4_MAIN_OFFBOARD, 0, 0, 0, 0, 0))
        for m in gcs.poll(0.05):
            if m.get_type() == "COMMAND_ACK" and m.command == m2.MAV_CMD_DO_SET_MODE and \
                    m.result == m2.MAV_RESULT_ACCEPTED:
                return True
    return False


def _stream_until_at(gcs: GroundClient, pos, tol_m: float, timeout_s: float) -> bool:
    t_end = time.monotonic() + timeout_s
    next_send = 0.0
    while time.monotonic() < t_end:
        if time.monotonic() >= next_send:
            _setpoint(gcs, pos)
            next_send = time.monotonic() + 0.05
        for m in gcs.poll(0.02):
            if m.get_type() == "LOCAL_POSITION_NED" and \
                    math.dist((m.x, m.y, m.z), pos) < tol_m:
                return True
    return False


def test_offboard_flight_over_a_ground_link_with_5pc_loss_and_20ms_jitter():
    # Offboard timeout 3 s of vehicle time: the setpoints hold lockstep vehicle time on a
    # leash (0.25 s past the newest one sent), so only a run of about a dozen lost
    # setpoints could end the stream, not this client's pace on a busy machine; the
    # ground-loss timeout is the default (10 s, wall).
    stack = Stack(daemon_args=("--log-level", "info", "--offboard-timeout", "3"))
    faults = LinkFaults(drop=0.05, jitter_s=0.02)
    relay = LossyRelay(("127.0.0.1", stack.ground_port), faults, faults, seed=3).start()
    stack.start()
    gcs = GroundClient(relay.listen_addr)
    try:
        gcs.heartbeat()
        assert gcs.wait_for(lambda m: m.get_type() == "LOCAL_POSITION_NED", 60) is not None
        assert _command(gcs, m2.MAV_CMD_COMPONENT_ARM_DISARM, 1) == m2.MAV_RESULT_ACCEPTED
        assert _command(gcs, m2.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan,
                        HOME_ALT_AMSL_M + 2.5) == m2.MAV_RESULT_ACCEPTED
        ok, last = gcs.wait_position((0.0, 0.0, -2.5), 0.2, 60, settle_s=0.3)
        assert ok, (last, gcs.statustexts)
        _LEASH[0] = stack.tap
        assert _offboard(gcs, (-1.0, 1.0, -3.0)), gcs.statustexts
        assert _stream_until_at(gcs, (-1.0, 1.0, -3.0), 0.2, 60), gcs.statustexts
        assert _stream_until_at(gcs, (2.0, -1.0, -3.5), 0.2, 60), gcs.statustexts
        # Holding there in offboard for 5 s of vehicle time (a condition: 100 more steps
        # answered; the wall bound only ends a hang) and until 3 heartbeats came through:
        # they are sent by wall time (1 Hz), and a fast lockstep flies 5 s in under one.
        # Armed, in offboard, within 0.2 m all along.
        hbs, worst = [], 0.0
        n_end = len(stack.tap.answer_ns) + 100
        t_hang = time.monotonic() + 120.0
        while (len(stack.tap.answer_ns) < n_end or len(hbs) < 3) and \
                time.monotonic() < t_hang:
            _setpoint(gcs, (2.0, -1.0, -3.5))
            for m in gcs.poll(0.05):
                if m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1:
                    hbs.append(m)
                elif m.get_type() == "LOCAL_POSITION_NED":
                    worst = max(worst, math.dist((m.x, m.y, m.z), (2.0, -1.0, -3.5)))
        assert len(stack.tap.answer_ns) >= n_end and len(hbs) >= 3, stack.logs()
        assert all(h.base_mode & m2.MAV_MODE_FLAG_SAFETY_ARMED and
                           h.custom_mode == px4_custom_mode(PX4_MAIN_OFFBOARD) for h in hbs)
        assert worst < 0.2, worst
        assert _command(gcs, m2.MAV_CMD_DO_SET_MODE, 1, PX4_MAIN_AUTO, PX4_AUTO_LOITER) == \
            m2.MAV_RESULT_ACCEPTED
    finally:
        _LEASH[0] = None
        if stack.tap is not None:
            stack.tap.hold_triggers_after_us = None
        gcs.close()
        daemon, vehicle = stack.stop()
        relay.stop()
    st = relay.stats()
    print(f"ground relay {st}; setpoints {daemon['commander'].get('setpoints_accepted')}")
    assert st["up"]["dropped"] > 0 and st["down"]["dropped"] > 0, st
    assert "ground_link_losses" not in daemon["commander"], daemon["commander"]
    assert "offboard_losses" not in daemon["commander"], daemon["commander"]
    assert daemon["ground"]["counters"].get("ground_link_losses", 0) == 0
    assert daemon["actuator_bounds_violations"] == 0 and stack.daemon_returncode == 0


def test_ground_link_silence_holds_then_lands():
    listener = GroundClient(("127.0.0.1", 9))        # never sends: only --ground-out telemetry
    listener._last_hb = math.inf
    stack = Stack(daemon_args=("--log-level", "info", "--ground-loss-timeout", "2",
                               "--ground-loss-land-after", "3",
                               "--ground-out", _addr(listener.sock.getsockname()[:2])))
    stack.start()
    gcs = GroundClient(stack.ground_addr)
    try:
        gcs.heartbeat()
        assert gcs.wait_for(lambda m: m.get_type() == "LOCAL_POSITION_NED", 60) is not None
        assert gcs.command(m2.MAV_CMD_COMPONENT_ARM_DISARM, 1) == m2.MAV_RESULT_ACCEPTED
        assert gcs.command(m2.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan,
                           HOME_ALT_AMSL_M + 2.5) == m2.MAV_RESULT_ACCEPTED
        ok, last = gcs.wait_position((0.0, 0.0, -2.5), 0.2, 60, settle_s=0.3)
        assert ok, (last, gcs.statustexts)
        gcs.close()                                    # the ground station is gone
        mark = listener.mark()
        texts = listener.statustexts
        assert listener.wait_text("ground link lost", 60, since=mark) is not None, texts
        assert listener.wait_text("ground link loss: landing", 60, since=mark), texts
        assert listener.wait_text("landed: disarmed", 90, since=mark), texts
    finally:
        listener.close()
        daemon, vehicle = stack.stop()
    assert daemon["commander"]["ground_link_losses"] == 1
    assert not daemon["armed"] and stack.daemon_returncode == 0


# ---------------------------------------------------------------------- vehicle link
@pytest.mark.slow
def test_lockstep_over_a_lossy_vehicle_link_resends_and_never_answers_a_step_twice():
    stack = Stack(daemon_args=("--log-level", "warning"), with_tap=False,
                  sim_args=("--watchdog", "0.3", "--resend-interval", "0.2"))
    # Up (vehicle -> daemon, ~10 datagrams a step): 3 % lost, 2 % doubled; down (one
    # answer a step): 10 % lost.
    relay = LossyRelay(("127.0.0.1", stack.daemon_vehicle_port),
                       LinkFaults(drop=0.03, duplicate=0.02), LinkFaults(drop=0.1), seed=5)
    _set_arg(stack.daemon_cmd, "--vehicle", _addr(relay.upstream_addr))
    _set_arg(stack.sim_cmd, "--peer", _addr(relay.listen_addr))
    relay.start()
    stack.start()
    gcs = GroundClient(stack.ground_addr)
    try:
        gcs.heartbeat()
        assert gcs.wait_for(lambda m: m.get_type() == "LOCAL_POSITION_NED", 60) is not None
        assert _command(gcs, m2.MAV_CMD_COMPONENT_ARM_DISARM, 1) == m2.MAV_RESULT_ACCEPTED
        assert _command(gcs, m2.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan,
                        HOME_ALT_AMSL_M + 2.0) == m2.MAV_RESULT_ACCEPTED
        ok, last = gcs.wait_position((0.0, 0.0, -2.0), 0.2, 120, settle_s=1.0)
        assert ok, (last, gcs.statustexts, stack.logs())
        # Hold until 15 s of vehicle time (300 steps), within 0.2 m.
        worst = 0.0

        def flown() -> bool:
            nonlocal worst
            for m in gcs.poll(0.05):
                if m.get_type() == "LOCAL_POSITION_NED":
                    worst = max(worst, math.dist((m.x, m.y, m.z), (0.0, 0.0, -2.0)))
                    if m.time_boot_ms >= 15_000:
                        return True
            return False
        assert wait_until(flown, 180), stack.logs()
        assert worst < 0.2, worst
    finally:
        gcs.close()
        daemon, vehicle = stack.stop()
        relay.stop()
    st = relay.stats()
    c = daemon["counters"]
    print(f"vehicle relay {st}; daemon steps {daemon['control_steps']}, vehicle steps "
          f"{vehicle['lockstep_steps']}, stalls {vehicle['stalls']}, "
          f"duplicates {c.get('trigger_duplicates')}, re-answered {c.get('trigger_reanswered')}")
    assert st["up"]["dropped"] > 0 and st["down"]["dropped"] > 0, st
    # Lost triggers and answers: the vehicle's watchdog re-sent the trigger set.
    assert vehicle["stalls"] > 0, vehicle
    # Lost answers: the vehicle re-sent its trigger and got the stored answer again.
    assert c.get("trigger_duplicates", 0) > 0 and c.get("trigger_reanswered", 0) > 0, c
    # No step computed twice: one control step per distinct trigger the vehicle stepped on,
    # plus the held steps on the ground before the take-off (no vehicle time passes there).
    held = c.get("held_steps", 0)
    assert daemon["control_steps"] <= vehicle["lockstep_steps"] + held + 1, (daemon, vehicle)
    assert vehicle["lockstep_steps"] <= daemon["control_steps"] + 1
    assert vehicle["actuators_rejected"] == 0 and daemon["actuator_bounds_violations"] == 0
    assert "vehicle_restarts" not in c and stack.daemon_returncode == 0


@pytest.mark.skipif(not os.environ.get("DFAV_LONG_RELAY"),
                    reason="long realtime run: make relay (DFAV_LONG_RELAY=1)")
def test_realtime_hold_within_0_3m_with_2pc_vehicle_link_loss():
    stack = Stack(daemon_args=("--log-level", "warning"), with_tap=False, clock="realtime")
    faults = LinkFaults(drop=0.02)
    relay = LossyRelay(("127.0.0.1", stack.daemon_vehicle_port), faults, faults, seed=11)
    _set_arg(stack.daemon_cmd, "--vehicle", _addr(relay.upstream_addr))
    _set_arg(stack.sim_cmd, "--peer", _addr(relay.listen_addr))
    relay.start()
    stack.start()
    gcs = GroundClient(stack.ground_addr)
    worst = 0.0
    try:
        gcs.heartbeat()
        assert gcs.wait_for(lambda m: m.get_type() == "LOCAL_POSITION_NED", 60) is not None
        assert _command(gcs, m2.MAV_CMD_COMPONENT_ARM_DISARM, 1) == m2.MAV_RESULT_ACCEPTED
        assert _command(gcs, m2.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan,
                        HOME_ALT_AMSL_M + 2.0) == m2.MAV_RESULT_ACCEPTED
        ok, last = gcs.wait_position((0.0, 0.0, -2.0), 0.2, 60, settle_s=2.0)
        assert ok, (last, gcs.statustexts)
        t_end = time.monotonic() + float(os.environ.get("DFAV_RELAY_HOLD_S", "60"))
        while time.monotonic() < t_end:
            for m in gcs.poll(0.1):
                if m.get_type() == "LOCAL_POSITION_NED":
                    worst = max(worst, math.dist((m.x, m.y, m.z), (0.0, 0.0, -2.0)))
        texts = list(gcs.statustexts)      # before the stop (the vehicle stops first)
    finally:
        gcs.close()
        daemon, vehicle = stack.stop()
        relay.stop()
    print(f"relay {relay.stats()}; worst hold error {worst:.3f} m; "
          f"overruns {daemon['counters'].get('realtime_overruns', 0)}")
    assert worst < 0.3, worst
    assert not any("state lost" in t for t in texts), texts
    assert vehicle["actuators_rejected"] == 0 and daemon["actuator_bounds_violations"] == 0
