"""The daemon as a real process: ``dfav-sim run --clock lockstep`` + ``dfav-fc run`` on loopback,
a passive UDP tap between them (every actuator value checked), pymavlink on the ground link.

No timing thresholds: what is asserted is behaviour (arrival within 0.2 m, every lockstep step
answered, failsafes firing within their timeouts in vehicle time, nothing out of bounds).
"""

from __future__ import annotations

import json
import math
import os
import random
import re
import socket
import struct
import subprocess
import sys
import time

import pytest

os.environ["MAVLINK20"] = "1"
from helpers import fifo_refusal  # noqa: E402
from pymavlink.dialects.v20 import common as m2  # noqa: E402
from pymavlink.generator.mavcrc import x25crc  # noqa: E402

from dfav_fc.ground import (  # noqa: E402
    MAV_CMD_DFAV_FLY_TRAJECTORY,
    PX4_AUTO_LAND,
    PX4_AUTO_LOITER,
    PX4_MAIN_AUTO,
    PX4_MAIN_OFFBOARD,
    px4_custom_mode,
)
from ground_tools.client import HOME_ALT_AMSL_M, GroundClient, arm_and_take_off  # noqa: E402
from ground_tools.launcher import REPO, LockstepTap, Stack  # noqa: E402

pytestmark = pytest.mark.filterwarnings("ignore::ResourceWarning")

POS_ONLY_MASK = 0x09F8        # what MAVSDK's set_position_ned sends (yaw used, rest ignored)
HOME_LAT, HOME_LON = 47.397742, 8.545594


def assert_clean_lockstep(stack: Stack, daemon: dict, vehicle: dict, min_steps: int) -> None:
    """Every step answered, nothing refused by the vehicle, nothing out of bounds."""
    logs = stack.logs()
    assert vehicle["lockstep_steps"] >= min_steps, logs
    assert vehicle["actuators_rejected"] == 0, vehicle["rejected_by_reason"]
    assert vehicle["stale"] == 0 and vehicle["duplicate"] == 0, vehicle
    # A "stall" is 2 s of wall time without an answer: a loaded machine can cause one, and
    # in lockstep it costs nothing (the vehicle waits). Asserted: none is pending at the end.
    assert not vehicle["stalled"], logs
    assert vehicle["no_lockstep_flag"] == 0
    # Every accepted answer either advanced one step or held vehicle time on the ground.
    stepped_or_held = vehicle["lockstep_steps"] + vehicle["held_steps"]
    assert 0 <= vehicle["actuators_accepted"] - stepped_or_held <= 1
    assert daemon["actuator_bounds_violations"] == 0
    assert stack.tap is not None and stack.tap.actuator_violations == []
    assert stack.daemon_returncode == 0, logs


LEASH_US = 250_000      # vehicle time a setpoint stream may run ahead of its newest setpoint


def stream_setpoint(gcs: GroundClient, x: float, y: float, z: float, seconds: float,
                    until=None, leash: LockstepTap | None = None) -> bool:
    """Send a position setpoint at 20 Hz (wall) for up to ``seconds``; stop early on until().

    With ``leash`` (the stack's tap), lockstep vehicle time runs at most ``LEASH_US`` past
    the newest setpoint sent: the offboard timeout (vehicle time) then measures the stream,
    not how fast a busy machine lets this client run next to a lockstep vehicle."""
    t_end = time.monotonic() + seconds
    next_send = 0.0
    while time.monotonic() < t_end:
        if time.monotonic() >= next_send:
            gcs.send(gcs.mav.set_position_target_local_ned_encode(
                0, 1, 1, m2.MAV_FRAME_LOCAL_NED, POS_ONLY_MASK, x, y, z, 0, 0, 0, 0, 0, 0, 0.0, 0))
            if leash is not None:
                leash.hold_triggers_after_us = (leash.newest_trigger_us or 0) + LEASH_US
            next_send = time.monotonic() + 0.05
        for m in gcs.poll(0.02):
            if until is not None and until(m):
                return True
    return False


def heartbeat_mode(gcs: GroundClient, timeout_s: float = 3.0) -> m2.MAVLink_message:
    hb = gcs.wait_for(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1,
                      timeout_s)
    assert hb is not None
    return hb


# ---------------------------------------------------------------------- flight
def test_pymavlink_flight_takeoff_goto_offboard_trajectory_land():
    # The default offboard timeout (1 s of vehicle time): the setpoint stream holds the
    # lockstep vehicle on a leash (stream_setpoint), so a client a busy machine slows down
    # cannot see a loss that did not happen.
    stack = Stack(daemon_args=("--log-level", "info")).start()
    gcs = GroundClient(stack.ground_addr)
    tap = stack.tap
    try:
        gcs.heartbeat()
        hb = heartbeat_mode(gcs, 10)
        assert hb.autopilot == m2.MAV_AUTOPILOT_PX4
        assert hb.custom_mode == px4_custom_mode(PX4_MAIN_AUTO, PX4_AUTO_LOITER)
        arm_and_take_off(gcs, 2.5)
        ok, last = gcs.wait_position((0.0, 0.0, -2.5), 0.2, 20, settle_s=0.3)
        assert ok, (last, stack.logs())

        # goto: MAV_CMD_DO_REPOSITION as COMMAND_INT (what MAVSDK's goto_location sends)
        lat = HOME_LAT + math.degrees(3.0 / 6378137.0)
        lon = HOME_LON + math.degrees(-2.0 / (6378137.0 * math.cos(math.radians(HOME_LAT))))
        gcs.send(gcs.mav.command_int_encode(1, 1, m2.MAV_FRAME_GLOBAL_INT,
                                            m2.MAV_CMD_DO_REPOSITION, 0, 0, -1, 0, 0, math.nan,
                                            int(round(lat * 1e7)), int(round(lon * 1e7)),
                                            HOME_ALT_AMSL_M + 4.0))
        ack = gcs.wait_for(lambda m: m.get_type() == "COMMAND_ACK"
                           and m.command == m2.MAV_CMD_DO_REPOSITION, 3)
        assert ack is not None and ack.result == m2.MAV_RESULT_ACCEPTED
        ok, last = gcs.wait_position((3.0, -2.0, -4.0), 0.2, 30, settle_s=0.5)
        assert ok, (last, gcs.statustexts)

        # offboard position setpoints: a stream first, then the mode
        stream_setpoint(gcs, -1.0, 1.0, -3.0, 0.3, leash=tap)
        gcs.send(gcs.command_encode(m2.MAV_CMD_DO_SET_MODE, 1, PX4_MAIN_OFFBOARD))
        acked = stream_setpoint(gcs, -1.0, 1.0, -3.0, 3.0,
                                lambda m: m.get_type() == "COMMAND_ACK" and m.command == 176,
                                leash=tap)
        assert acked and gcs.last["COMMAND_ACK"].result == m2.MAV_RESULT_ACCEPTED
        assert stream_setpoint(gcs, -1.0, 1.0, -3.0, 60.0,
                               lambda m: m.get_type() == "LOCAL_POSITION_NED"
                               and math.dist((m.x, m.y, m.z), (-1.0, 1.0, -3.0)) < 0.2,
                               leash=tap), (
            str(gcs.last.get("LOCAL_POSITION_NED")), gcs.statustexts, str(heartbeat_mode(gcs)),
            stack.logs())
        # It stays there: the next 10 positions (1 s of the 10 Hz stream). Counted, not
        # timed: a lockstep flight's positions are not spaced in vehicle time by the wall.
        inside = []

        def ten_positions(m) -> bool:
            if m.get_type() == "LOCAL_POSITION_NED":
                inside.append(math.dist((m.x, m.y, m.z), (-1.0, 1.0, -3.0)))
            return len(inside) >= 10

        assert stream_setpoint(gcs, -1.0, 1.0, -3.0, 30.0, ten_positions, leash=tap), inside
        assert max(inside) < 0.2, inside
        assert stream_setpoint(gcs, -1.0, 1.0, -3.0, 3.0, lambda m: m.get_type() == "HEARTBEAT"
                               and m.get_srcComponent() == 1, leash=tap)
        assert gcs.last["HEARTBEAT"].custom_mode == px4_custom_mode(PX4_MAIN_OFFBOARD)
        assert not any("offboard" in t and "lost" in t for t in gcs.statustexts)
        assert gcs.command(m2.MAV_CMD_DO_SET_MODE, 1, PX4_MAIN_AUTO, PX4_AUTO_LOITER) == 0
        tap.hold_triggers_after_us = None                # the stream ends: vehicle time free

        # a named trajectory with the full preview, then land
        mark = gcs.mark()
        assert gcs.command(MAV_CMD_DFAV_FLY_TRAJECTORY, 2, 1, 6.0) == m2.MAV_RESULT_ACCEPTED
        assert gcs.wait_text("helix finished", 30, since=mark) is not None, gcs.statustexts
        assert any("helix: 50 %" in t for t in gcs.statustexts)
        mark = gcs.mark()
        assert gcs.command(m2.MAV_CMD_NAV_LAND) == m2.MAV_RESULT_ACCEPTED
        assert gcs.wait_text("landed: disarmed", 40, since=mark) is not None, gcs.statustexts
        es = gcs.wait_for(lambda m: m.get_type() == "EXTENDED_SYS_STATE", 3)
        assert es.landed_state == m2.MAV_LANDED_STATE_ON_GROUND
        last_t_ms = gcs.last["LOCAL_POSITION_NED"].time_boot_ms
    finally:
        gcs.close()
        daemon, vehicle = stack.stop()
    assert last_t_ms >= 20_000          # at least a 20 s lockstep flight (vehicle time)
    assert_clean_lockstep(stack, daemon, vehicle, 400)
    assert daemon["actuator_messages_armed"] >= 300
    assert vehicle["sim_time_s"] == pytest.approx(vehicle["lockstep_steps"] * 0.05)
    # No offboard loss: the leash kept vehicle time within LEASH_US of the stream. Whether
    # it had to hold a trigger (``tap.held_triggers``) depends on how fast the lockstep
    # vehicle runs next to this client, i.e. on the machine's load: not asserted (it was
    # 0 in a run beside a CPU-bound process, where the vehicle never got ahead).
    assert daemon["commander"].get("offboard_losses", 0) == 0


# ---------------------------------------------------------------------- failsafes
def heartbeat_after_text(gcs: GroundClient, fragment: str, timeout_s: float = 3.0
                         ) -> m2.MAVLink_message:
    """The first autopilot HEARTBEAT received after the STATUSTEXT chunk holding fragment's
    start (from the log, so a poll batch that held both cannot hide it)."""
    t_end = time.monotonic() + timeout_s
    while True:
        idx = [i for i, m in enumerate(gcs.log) if m.get_type() == "STATUSTEXT"
               and fragment[:20] in m.text]
        if idx:
            for m in gcs.log[idx[-1]:]:
                if m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1:
                    return m
        assert time.monotonic() < t_end, f"no heartbeat after {fragment!r}"
        gcs.poll(0.05)


def _age_in(text: str) -> float:
    return float(re.search(r"for ([0-9.]+) s", text).group(1))


def test_offboard_loss_and_state_loss_failsafes_fire_within_their_timeouts():
    # --no-offboard-wall-grace: the offboard loss on vehicle time alone, to the period
    stack = Stack(daemon_args=("--offboard-timeout", "1.0", "--offboard-land-after", "2.0",
                               "--state-loss-timeout", "0.5", "--failsafe-trim-time", "1.0",
                               "--no-offboard-wall-grace"))
    stack.start()
    gcs = GroundClient(stack.ground_addr)
    try:
        gcs.heartbeat()
        # 20 Hz heartbeats: the HOLD phase is 2 s of vehicle time, well under 1 s of wall time
        assert gcs.command(m2.MAV_CMD_SET_MESSAGE_INTERVAL, m2.MAVLINK_MSG_ID_HEARTBEAT,
                           50_000) == m2.MAV_RESULT_ACCEPTED
        arm_and_take_off(gcs, 3.0)
        stream_setpoint(gcs, 0.0, 0.0, -3.0, 0.3, leash=stack.tap)
        assert gcs.command(m2.MAV_CMD_DO_SET_MODE, 1, PX4_MAIN_OFFBOARD) == 0
        stream_setpoint(gcs, 0.0, 0.0, -3.0, 1.0, leash=stack.tap)
        # stop streaming: hold after 1 s, land after 2 s more (vehicle time)
        mark = gcs.mark()
        assert not any("offboard setpoints lost" in t for t in gcs.statustexts)
        stack.tap.hold_triggers_after_us = None
        lost = gcs.wait_text("offboard setpoints lost", 20, since=mark)
        assert lost is not None
        assert 1.0 <= _age_in(lost) <= 1.0 + 0.05 + 1e-6      # within one control period
        hb = heartbeat_after_text(gcs, "offboard setpoints lost")
        if not any("offboard loss: landing" in t for t in gcs.statustexts[mark:]):
            assert hb.custom_mode == px4_custom_mode(PX4_MAIN_AUTO, PX4_AUTO_LOITER)
        landing = gcs.wait_text("offboard loss: landing", 20, since=mark)
        assert landing is not None
        assert gcs.wait_text("landed: disarmed", 40, since=mark) is not None
        modes = [m.custom_mode for m in gcs.log if m.get_type() == "HEARTBEAT"]
        loiter, land = (px4_custom_mode(PX4_MAIN_AUTO, s) for s in (PX4_AUTO_LOITER,
                                                                    PX4_AUTO_LAND))
        i_off = max(i for i, c in enumerate(modes) if c == px4_custom_mode(PX4_MAIN_OFFBOARD))
        after = modes[i_off:]
        assert loiter in after and land in after and after.index(loiter) < after.index(land)

        # state loss: the tap stops forwarding LOCAL_POSITION_NED in the air
        arm_and_take_off(gcs, 3.0)
        assert stack.tap is not None
        mark = gcs.mark()
        stack.tap.drop_to_daemon = lambda mid: mid == m2.MAVLINK_MSG_ID_LOCAL_POSITION_NED
        fs = gcs.wait_text("vehicle state lost", 20, since=mark)
        assert fs is not None and "failsafe" in fs, fs
        # invalid once the newest position is > 0.1 s old; failsafe 0.5 s after that
        assert 0.5 < _age_in(fs) <= 0.5 + 0.05 + 1e-6
        hb = heartbeat_after_text(gcs, "vehicle state lost")
        assert hb.system_status == m2.MAV_STATE_EMERGENCY and hb.base_mode & 128
        assert gcs.wait_text("motors cut", 20, since=mark) is not None
        hb = gcs.wait_for(lambda m: m.get_type() == "HEARTBEAT" and not m.base_mode & 128, 3)
        assert hb is not None
        assert gcs.command(m2.MAV_CMD_COMPONENT_ARM_DISARM, 1) == m2.MAV_RESULT_DENIED
        stack.tap.drop_to_daemon = None
        stack.tap.dropped = 0
    finally:
        gcs.close()
        daemon, vehicle = stack.stop()
    assert daemon["commander"]["offboard_losses"] == 1
    assert daemon["commander"]["state_loss_failsafes"] == 1
    assert daemon["guidance_actions"]["failsafe_trim"] >= 19      # ~1 s at 20 Hz
    assert_clean_lockstep(stack, daemon, vehicle, 100)


# ---------------------------------------------------------------------- signing
def test_signing_unsigned_refused_signed_accepted_replay_refused(tmp_path):
    key_file = tmp_path / "signing.key"
    key_file.write_text("dfav-test-passphrase\n")
    key = __import__("hashlib").sha256(b"dfav-test-passphrase").digest()
    stack = Stack(daemon_args=("--signing-key-file", str(key_file))).start()
    signed = GroundClient(stack.ground_addr, signing_key=key)
    plain = GroundClient(stack.ground_addr, sysid=254)
    try:
        signed.heartbeat()
        assert signed.wait_for(lambda m: m.get_type() == "LOCAL_POSITION_NED", 20) is not None
        hb = heartbeat_mode(signed)
        assert hb.get_msgbuf()[2] & 1                      # the daemon signs its messages
        plain.heartbeat()
        assert plain.command(m2.MAV_CMD_COMPONENT_ARM_DISARM, 1, timeout_s=1.0) is None
        assert plain.log == []                            # unsigned: not even a peer
        raw_arm = signed.send(signed.command_encode(m2.MAV_CMD_COMPONENT_ARM_DISARM, 1))
        ack = signed.wait_for(lambda m: m.get_type() == "COMMAND_ACK", 3)
        assert ack is not None and ack.result == m2.MAV_RESULT_ACCEPTED
        assert signed.command(m2.MAV_CMD_COMPONENT_ARM_DISARM, 0) == m2.MAV_RESULT_ACCEPTED
        signed.send_raw(raw_arm)                           # replayed signed packet
        assert signed.wait_for(lambda m: m.get_type() == "COMMAND_ACK", 1.0) is None
        hb = heartbeat_mode(signed)
        assert not hb.base_mode & m2.MAV_MODE_FLAG_SAFETY_ARMED
        bad = GroundClient(stack.ground_addr, sysid=253, signing_key=bytes(32))
        bad.heartbeat()
        assert bad.command(m2.MAV_CMD_COMPONENT_ARM_DISARM, 1, timeout_s=1.0) is None
        bad.close()
    finally:
        signed.close()
        plain.close()
        daemon, vehicle = stack.stop()
    rej = daemon["ground_link"]["rejected"]
    assert rej["unsigned"] >= 2 and rej["replay"] >= 1 and rej["bad_signature"] >= 2
    assert daemon["ground"]["command_results"] == {"accepted": 2}


def test_signed_arm_captured_before_a_restart_is_refused_after_it(tmp_path):
    """MAVLink 2 signing per spec: the timestamps persist (--signing-key-file's
    '.state.json', saved every 10 s and at exit), so a signed ARM captured before a daemon
    restart does not replay after it (it did within 60 s: the streams were in memory)."""
    key_file = tmp_path / "signing.key"
    key_file.write_text("dfav-replay-test\n")
    key = __import__("hashlib").sha256(b"dfav-replay-test").digest()
    stack = Stack(daemon_args=("--signing-key-file", str(key_file))).start()
    signed = GroundClient(stack.ground_addr, signing_key=key)
    try:
        signed.heartbeat()
        assert signed.wait_for(lambda m: m.get_type() == "LOCAL_POSITION_NED", 20) is not None
        raw_arm = signed.send(signed.command_encode(m2.MAV_CMD_COMPONENT_ARM_DISARM, 1))
        ack = signed.wait_for(lambda m: m.get_type() == "COMMAND_ACK", 3)
        assert ack is not None and ack.result == m2.MAV_RESULT_ACCEPTED
        assert signed.command(m2.MAV_CMD_COMPONENT_ARM_DISARM, 0) == m2.MAV_RESULT_ACCEPTED
    finally:
        signed.close()
        stack.stop()
    assert stack.daemon_returncode == 0
    saved = json.loads((tmp_path / "signing.key.state.json").read_text())
    assert saved["clean"] is True and saved["streams"], saved
    again = Stack(daemon_args=("--signing-key-file", str(key_file))).start()
    attacker = GroundClient(again.ground_addr)
    try:
        attacker.send_raw(raw_arm)                          # the captured signed ARM
        assert attacker.wait_for(lambda m: m.get_type() == "COMMAND_ACK", 3) is None
    finally:
        attacker.close()
        daemon, _ = again.stop()
    assert daemon["ground_link"]["rejected"].get("replay", 0) >= 1, daemon["ground_link"]
    assert daemon["ground"]["command_results"] == {}
    assert not daemon["armed"]


# ---------------------------------------------------------------------- fuzz
IDS = sorted(m2.mavlink_map)
SPECIAL = [struct.pack("<f", v) for v in (math.nan, math.inf, -math.inf, 3.0e38, -0.0)]
COMMANDS = [400, 176, 22, 21, 192, 512, 511, 510, 520, 410, MAV_CMD_DFAV_FLY_TRAJECTORY, 0, 16]
FLOATS = [math.nan, math.inf, -math.inf, 0.0, 1.0, -1.0, 1e38, 21196.0, 4.0, 6.0, 3.0, 1e-9]


def _frame(rng: random.Random, msgid: int | None = None, payload: bytes | None = None,
           sysid: int | None = None) -> bytes:
    """A well-formed MAVLink 2 frame (correct CRC) with random field values."""
    msgid = rng.choice(IDS) if msgid is None else msgid
    cls = m2.mavlink_map[msgid]
    if payload is None:
        p = bytearray(rng.randbytes(cls.unpacker.size))
        if rng.random() < 0.5:
            for _ in range(rng.randint(1, 4)):
                off = rng.randrange(0, max(1, len(p) - 3)) & ~3
                p[off:off + 4] = rng.choice(SPECIAL)
        payload = bytes(p)
    hdr = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, rng.randrange(256),
                      rng.randrange(256) if sysid is None else sysid, rng.randrange(256),
                      msgid & 0xFFFF, msgid >> 16)
    crc = x25crc(hdr[1:] + payload)
    crc.accumulate(bytes([cls.crc_extra]))
    return hdr + payload + struct.pack("<H", crc.crc)


def _targeted(rng: random.Random, mav: m2.MAVLink) -> bytes:
    """A frame aimed at the handlers the daemon has, with random (often nasty) values."""
    f = lambda: rng.choice(FLOATS) if rng.random() < 0.6 else rng.uniform(-1e3, 1e3)  # noqa
    kind = rng.randrange(6)
    if kind == 0:
        msg = mav.command_long_encode(1, rng.choice([0, 1]), rng.choice(COMMANDS), rng.randrange(3),
                                      *(f() for _ in range(7)))
    elif kind == 1:
        msg = mav.command_int_encode(1, 1, rng.randrange(12), rng.choice(COMMANDS), 0, 0,
                                     *(f() for _ in range(4)), rng.randrange(-2**31, 2**31),
                                     rng.randrange(-2**31, 2**31), f())
    elif kind == 2:
        msg = mav.set_position_target_local_ned_encode(
            0, 1, 1, rng.choice([1, 8, 0, 7]), rng.choice([0x9F8, 0x9C7, 0x800, 0x9C0,
                                                           rng.randrange(65536)]),
            *(f() for _ in range(11)))
    elif kind == 3:
        msg = mav.param_set_encode(1, 1, rng.choice([b"COM_OF_LOSS_T", b"DFAV_TERM_RAD",
                                                     b"MIS_TAKEOFF_ALT", b"DFAV_HORIZON",
                                                     rng.randbytes(16)]), f(), rng.randrange(12))
    elif kind == 4:
        msg = mav.set_mode_encode(1, rng.randrange(256), rng.randrange(2**32))
    else:
        msg = mav.highres_imu_encode(rng.randrange(2**64), *(f() for _ in range(13)),
                                     rng.randrange(65536))
    return msg.pack(mav)


def fuzz_frames(rng: random.Random, n: int, targeted: bool) -> list[bytes]:
    mav = m2.MAVLink(None, srcSystem=201, srcComponent=1)
    out = []
    for _ in range(n):
        r = rng.random()
        if r < 0.25:
            out.append(_targeted(rng, mav) if targeted and rng.random() < 0.6 else _frame(rng))
            continue
        base = _frame(rng)
        if r < 0.45:
            out.append(base[:rng.randrange(len(base))])                  # truncated
        elif r < 0.65:
            b = bytearray(base)
            for _ in range(rng.randint(1, 3)):
                b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)       # bit flips
            out.append(bytes(b))
        elif r < 0.8:
            out.append(base[:-2] + bytes([base[-2] ^ 0x5A, base[-1]]))  # bad CRC
        else:
            out.append(rng.randbytes(rng.randrange(0, 300)))           # random bytes
    return out


def _ping_sync(sock: socket.socket, addr: tuple[str, int], seq: int,
               timeout_s: float = 2.0) -> bool:
    mav = m2.MAVLink(None, srcSystem=201, srcComponent=1)
    sock.sendto(mav.ping_encode(seq, seq, 0, 0).pack(mav), addr)
    parser = m2.MAVLink(None)
    parser.robust_parsing = True
    sock.settimeout(0.05)
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        try:
            data, _ = sock.recvfrom(65535)
        except TimeoutError:
            continue
        parser.buf, parser.buf_index = bytearray(), 0
        for m in parser.parse_buffer(data) or []:
            if m.get_type() == "PING" and m.seq == seq and m.target_system == 201:
                return True
    return False


@pytest.mark.slow
def test_fuzz_both_ports_during_a_lockstep_flight_never_reaches_the_actuators():
    n_per_port = 100_000
    stack = Stack(daemon_args=("--log-level", "warning")).start()
    gcs = GroundClient(stack.ground_addr)
    attackers = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(3)]
    sent = {"ground": 0, "vehicle_foreign": 0, "vehicle_trusted": 0}
    try:
        gcs.heartbeat()
        arm_and_take_off(gcs, 3.0)
        assert stack.tap is not None
        n_prev = stack.tap.actuators
        rng = random.Random(20240613)
        vehicle_addr = ("127.0.0.1", stack.daemon_vehicle_port)
        t0 = time.monotonic()
        chunk = 200
        for ping_seq, _ in enumerate(range(0, n_per_port, chunk), start=1):
            g = fuzz_frames(rng, chunk, targeted=True)
            v = fuzz_frames(rng, chunk, targeted=False)
            for i, data in enumerate(g):
                attackers[i % 2].sendto(data, stack.ground_addr)
            sent["ground"] += len(g)
            for i, data in enumerate(v):
                if i % 2:
                    attackers[2].sendto(data, vehicle_addr)          # a foreign source
                    sent["vehicle_foreign"] += 1
                else:
                    stack.tap.inject_to_daemon(data)                 # from the vehicle address
                    sent["vehicle_trusted"] += 1
            gcs.poll(0.0)
            # Pace by feedback: the PING answer proves the daemon drained the ground queue up
            # to it (and the vehicle queue, read first, at least as far): no kernel drops.
            _ping_sync(attackers[0], stack.ground_addr, ping_seq)
            assert stack.daemon.poll() is None, stack.logs()
            # The control loop keeps going during the flood: an actuator message after every
            # chunk (a condition; the 60 s only bound a hang, not a rate). Every message
            # counts: should the targeted fuzz land and disarm the vehicle, its time holds on
            # the ground and the daemon answers held steps.
            t_hang = time.monotonic() + 60.0
            while stack.tap.actuators <= n_prev and time.monotonic() < t_hang:
                gcs.poll(0.005)
            assert stack.tap.actuators > n_prev, "the loop stalled during the fuzz"
            n_prev = stack.tap.actuators
        fuzz_wall_s = time.monotonic() - t0
        # the loop keeps going after the flood
        # (a condition, not a rate: in lockstep the step may wait for the learner's fit).
        n_mid = stack.tap.actuators
        deadline = time.monotonic() + 60.0
        while stack.tap.actuators <= n_mid + 10 and time.monotonic() < deadline:
            gcs.wait_for(lambda m: False, 0.5)
        n_after = stack.tap.actuators
        assert stack.daemon.poll() is None, stack.logs()
        hb = heartbeat_mode(gcs)
    finally:
        for s in attackers:
            s.close()
        gcs.close()
        daemon, vehicle = stack.stop()
    assert sent["ground"] == n_per_port
    assert sent["vehicle_foreign"] + sent["vehicle_trusted"] == n_per_port
    assert n_after > n_mid + 10, "the loop stalled after the fuzz"
    assert hb is not None
    assert daemon["actuator_bounds_violations"] == 0
    assert stack.tap.actuator_violations == []
    # Stale answers (a re-sent old step under load) are ignored by the vehicle: harmless.
    assert vehicle["actuators_rejected"] == 0
    assert daemon["counters"].get("control_errors", 0) == 0
    g, v = daemon["ground_link"], daemon["vehicle_link"]
    # most datagrams reached the daemon and were classified (the kernel may drop a few)
    assert g["rx_datagrams"] >= 0.9 * n_per_port, g
    assert v["rx_datagrams"] >= 0.9 * n_per_port, v
    for kind in ("bad_crc", "truncated", "bad_prefix", "unknown_id"):
        assert g["rejected"].get(kind, 0) > 0 and v["rejected"].get(kind, 0) > 0, kind
    assert daemon["counters"]["vehicle_foreign_source"] > 0
    assert daemon["estimator"]["rejected_total"] > 0
    assert daemon["ground"]["counters"].get("handler_errors", 0) == 0
    assert daemon["counters"].get("vehicle_handler_errors", 0) == 0
    print(f"fuzz: {sum(sent.values())} frames in {fuzz_wall_s:.1f} s; ground rejected "
          f"{g['rejected_total']}, vehicle rejected {v['rejected_total']}")


# ---------------------------------------------------------------------- realtime
def test_realtime_clock_takeoff_and_hold():
    stack = Stack(with_tap=False, clock="realtime")
    assert stack.daemon_cmd.count("--clock") == stack.sim_cmd.count("--clock") == 1
    stack.start()
    gcs = GroundClient(stack.ground_addr)
    try:
        gcs.heartbeat()
        arm_and_take_off(gcs, 2.0, timeout_s=30)
        ok, last = gcs.wait_position((0.0, 0.0, -2.0), 0.2, 10, settle_s=1.0)
        assert ok, last
    finally:
        gcs.close()
        daemon, vehicle = stack.stop()
    assert daemon["actuator_bounds_violations"] == 0
    assert vehicle["actuators_rejected"] == 0 and vehicle["clock"] == "realtime"
    assert daemon["actuator_messages_armed"] > 0


def _learner_worker_pid(daemon_pid: int) -> int:
    """The daemon's learner worker: its one child started by multiprocessing's spawn."""
    found = set()
    for task in os.listdir(f"/proc/{daemon_pid}/task"):
        try:
            with open(f"/proc/{daemon_pid}/task/{task}/children") as f:
                children = f.read().split()
            for pid in children:
                with open(f"/proc/{pid}/cmdline", "rb") as c:
                    if b"spawn_main" in c.read():
                        found.add(int(pid))
        except FileNotFoundError:     # a thread (or child) that ended meanwhile
            continue
    assert len(found) == 1, found
    return found.pop()


def test_a_lockstep_wait_for_the_learner_keeps_the_ground_link_alive():
    """A lockstep step waits for the learner's progress (seconds, for a baseline fit) on
    the daemon's only link thread. The learner worker is held (SIGSTOP) until the ground
    has had 20 more positions and 2 heartbeats (2 s of the 10 Hz and 1 Hz streams): the
    vehicle stands still in time meanwhile, and the ground link goes on. Counted, not
    timed; without the fix not one arrives (bounded at 30 s, within the wait's 60 s).
    Let go, the flight goes on with no wait timed out."""
    import signal

    stack = Stack().start()
    gcs = GroundClient(stack.ground_addr)
    try:
        gcs.heartbeat()
        arm_and_take_off(gcs, 2.0)
        pid = _learner_worker_pid(stack.daemon.pid)
        os.kill(pid, signal.SIGSTOP)
        try:
            # the vehicle comes to its wait: the same vehicle time five times running
            # (0.5 s at 10 Hz; a busy machine's pause, or a fit's own wait, is shorter)
            seen: list[int] = []
            while len(seen) < 5 or len(set(seen[-5:])) != 1:
                assert len(seen) < 200, seen
                m = gcs.wait_for(lambda m: m.get_type() == "LOCAL_POSITION_NED", 5.0)
                assert m is not None, seen
                seen.append(m.time_boot_ms)
            pos, beats, t_pos = [], 0, []
            t_end = time.monotonic() + 30.0
            while (len(pos) < 20 or beats < 2) and time.monotonic() < t_end:
                for m in gcs.poll(0.05):
                    if m.get_type() == "LOCAL_POSITION_NED":
                        pos.append(m.time_boot_ms)
                        t_pos.append(time.monotonic())
                    beats += m.get_type() == "HEARTBEAT"
        finally:
            os.kill(pid, signal.SIGCONT)
        assert len(pos) >= 20 and beats >= 2, (pos, beats)
        assert set(pos) == {seen[-1]}, (seen, pos)            # the vehicle waited all along
        ok, last = gcs.wait_position((0.0, 0.0, -2.0), 0.3, 30, settle_s=0.5)
        assert ok, last
        assert gcs.last["LOCAL_POSITION_NED"].time_boot_ms > pos[-1] + 500   # time passes
    finally:
        gcs.close()
        daemon, _ = stack.stop()
    h = daemon["handoff"]
    assert h["wait_services"] >= len(pos) and h["wait_timeouts"] == 0, h
    assert h["wait_s_max"] >= t_pos[-1] - t_pos[0], h        # one wait, all that time


# ---------------------------------------------------------------------- bench
def test_bench_link_realtime_runs_both_processes_on_the_wall_clock():
    """``--clock realtime``: the vehicle never steps in lockstep, the daemon never waits for
    its learner, and there are no lockstep figures to report (nothing is timed against a
    threshold: only what ran, and that the vehicle held its hover)."""
    out = subprocess.run([sys.executable, "-m", "dfav_fc.cli", "bench", "link", "--json",
                          "--duration", "3", "--clock", "realtime"], cwd=REPO,
                         capture_output=True, text=True, timeout=240)
    assert out.returncode == 0, out.stderr
    res = json.loads(out.stdout)
    assert res["clock"] == "realtime" and res["learner_running"] is True
    assert res["vehicle_lockstep_steps"] == 0 and res["daemon_learner_wait_s_total"] == 0.0
    assert "latency_p99_ms" not in res and "lockstep_realtime_factor" not in res
    assert res["daemon_step_p99_ms"] > 0 and res["vehicle_actuators_rejected"] == 0
    assert res["hover_error_max_m"] < 0.5, res


def test_bench_link_json_has_the_documented_keys():
    out = subprocess.run([sys.executable, "-m", "dfav_fc.cli", "bench", "link", "--json",
                          "--duration", "2"], cwd=REPO, capture_output=True, text=True,
                         timeout=240)
    assert out.returncode == 0, out.stderr
    res = json.loads(out.stdout)
    for key in ("latency_median_ms", "latency_p99_ms", "lockstep_realtime_factor"):
        assert isinstance(res[key], float) and math.isfinite(res[key]) and res[key] > 0
    assert res["latency_p99_ms"] >= res["latency_median_ms"]
    assert res["daemon_step_p99_ms"] == res["daemon_step_compute_ms_p99"] > 0
    # every step's wall time is its compute plus its lockstep wait for the learner
    assert res["daemon_step_wall_ms_p99"] >= res["daemon_step_p99_ms"]
    assert res["daemon_learner_wait_s_total"] >= 0.0
    assert res["daemon_learner_wait_s_max"] <= res["daemon_learner_wait_s_total"]
    assert 0.0 < res["ground_position_gap_max_s"] < res["measured_wall_s"]
    assert res["learner_running"] is True            # the default controller learns
    assert res["learner_worker"] == "process"          # in its worker, as the daemon's default
    from dfav_fc.core.mpc import resolve_qp_solver

    assert res["qp_solver"] == resolve_qp_solver("auto")[0]   # as its start-up line says
    assert res["steps_measured"] > 0 and res["actuator_violations_at_tap"] == 0
    assert res["vehicle_actuators_rejected"] == 0
    # the control thread, as docker/compose.yaml runs it, and the tap's relay thread
    for s in (res["daemon_scheduling"], res["tap_scheduling"]):
        assert s["requested"] == 20
        if not fifo_refusal():         # this machine grants SCHED_FIFO: both took it
            assert s["policy"] == "fifo" and s["priority"] == 20, s
        else:                          # refused, and each says why
            assert s["policy"] == "other" and "CAP_SYS_NICE" in s["reason"], s
