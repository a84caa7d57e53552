"""The MAVLink adapters in-process over real loopback sockets: signing, parsing robustness and
the ground protocol answers (commands, params, missions, FTP, TIMESYNC, setpoints)."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import random
import time
from pathlib import Path

import numpy as np
import pytest
from helpers import wait_until

os.environ["MAVLINK20"] = "1"
from pymavlink.dialects.v20 import common as m2  # noqa: E402

from dfav_fc.adapters.mavlink_link import (  # noqa: E402
    SIGNING_SAVE_INTERVAL_S,
    LinkConfig,
    MavlinkLink,
    SignatureChecker,
    load_signing_key,
    signing_timestamp_now,
)
from dfav_fc.core.modes import Commander, Mode, VehicleState  # noqa: E402
from dfav_fc.ground import (  # noqa: E402
    MAV_CMD_DFAV_FLY_TRAJECTORY,
    PX4_AUTO_LOITER,
    PX4_MAIN_AUTO,
    PX4_MAIN_OFFBOARD,
    GroundConfig,
    GroundServer,
    ParamDef,
    ParamTable,
    Telemetry,
    px4_custom_mode,
)
from ground_tools.client import GroundClient  # noqa: E402

KEY = bytes(range(32))


def signed_packer(key: bytes, sysid: int = 255, link_id: int = 1) -> m2.MAVLink:
    mav = m2.MAVLink(None, srcSystem=sysid, srcComponent=190)
    mav.signing.secret_key = key
    mav.signing.link_id = link_id
    mav.signing.sign_outgoing = True
    mav.signing.timestamp = signing_timestamp_now()
    return mav


def heartbeat(mav: m2.MAVLink) -> bytes:
    return mav.heartbeat_encode(m2.MAV_TYPE_GCS, m2.MAV_AUTOPILOT_INVALID, 0, 0, 0).pack(mav)


# ------------------------------------------------------------------ signing
def test_signing_key_file_hex_or_passphrase(tmp_path):
    p = tmp_path / "k"
    p.write_text(KEY.hex().upper() + "\n")
    assert load_signing_key(p) == KEY
    p.write_text("correct-horse-battery-staple\n")
    assert load_signing_key(p) == hashlib.sha256(b"correct-horse-battery-staple").digest()
    p.write_text("   ")
    with pytest.raises(ValueError, match="empty"):
        load_signing_key(p)


def test_signature_checker_rejects_unsigned_bad_and_replayed():
    chk = SignatureChecker(KEY)
    mav = signed_packer(KEY)
    a, b = heartbeat(mav), heartbeat(mav)
    assert chk.check(a, 255, 190) == "" and chk.check(b, 255, 190) == ""
    assert chk.check(a, 255, 190) == "replay"                       # older timestamp
    assert chk.check(b, 255, 190) == "replay"                       # same timestamp
    assert chk.check(heartbeat(m2.MAVLink(None, 255, 190)), 255, 190) == "unsigned"
    assert chk.check(heartbeat(signed_packer(bytes(32))), 255, 190) == "bad_signature"
    old = signed_packer(KEY, sysid=7)
    old.signing.timestamp = signing_timestamp_now() - 2 * 60 * 100_000   # 2 min old capture
    assert chk.check(heartbeat(old), 7, 190) == "replay"


def test_a_forged_future_timestamp_cannot_lock_out_the_real_sender():
    """pymavlink's own check would record the forged timestamp before verifying it."""
    chk = SignatureChecker(KEY)
    mav = signed_packer(KEY)
    assert chk.check(heartbeat(mav), 255, 190) == ""
    forged = signed_packer(bytes(32))
    forged.signing.timestamp = signing_timestamp_now() + 10**9
    assert chk.check(heartbeat(forged), 255, 190) == "bad_signature"
    assert chk.check(heartbeat(mav), 255, 190) == ""


# ------------------------------------------------------------------ parsing
def test_every_kind_of_bad_datagram_is_counted_never_raised():
    link = MavlinkLink(LinkConfig("t", ("127.0.0.1", 0)))
    mav = m2.MAVLink(None, 255, 190)
    good = heartbeat(mav)
    assert len(link.handle_datagram(good, ("x", 1))) == 1
    assert link.handle_datagram(good[:-3], ("x", 1)) == []                 # truncated
    bad_crc = bytearray(good)
    bad_crc[-1] ^= 0xFF
    assert link.handle_datagram(bytes(bad_crc), ("x", 1)) == []
    unknown = bytearray(good)
    unknown[7] = 0xEE
    unknown[8] = 0xEE
    assert link.handle_datagram(bytes(unknown), ("x", 1)) == []
    assert link.handle_datagram(b"\x00garbage" + good, ("x", 1))[0].get_type() == "HEARTBEAT"
    rng = random.Random(1)
    for _ in range(3000):
        data = bytearray(good)
        for _ in range(rng.randint(1, 4)):
            data[rng.randrange(len(data))] = rng.randrange(256)
        link.handle_datagram(bytes(data), ("x", 1))
        link.handle_datagram(bytes(rng.randrange(256) for _ in range(rng.randint(0, 300))),
                             ("x", 1))
    r = link.stats()["rejected"]
    assert r["truncated"] >= 1 and r["bad_crc"] >= 1 and r["unknown_id"] >= 1
    assert r["bad_prefix"] >= 1


def test_one_frame_datagrams_decode_as_the_robust_parser_does():
    """The vehicle's samples (one unsigned MAVLink 2 frame a datagram) skip the byte-wise
    framing: the same messages, field for field and byte for byte, as the robust parser
    gives; payloads MAVLink 2 trimmed of trailing zeros too. Two frames in one datagram
    go the robust way and both come out."""
    link = MavlinkLink(LinkConfig("t", ("127.0.0.1", 0)))
    mav = m2.MAVLink(None, 1, 1)
    msgs = [mav.highres_imu_encode(123_456, 0.1, -0.2, -9.8, 0.01, 0.02, -0.03, 0.2, 0.0,
                                   0.4, 1000.0, 0.0, 100.0, 15.0, 0x1BFF),
            mav.highres_imu_encode(5, 0.0, 0.0, -9.8, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0),
            mav.local_position_ned_encode(7, 1.0, 2.0, -3.0, 0.5, 0.0, 0.0),
            mav.attitude_quaternion_encode(9, 1.0, 0.0, 0.0, 0.0, 0.1, 0.2, 0.3),
            mav.hil_actuator_controls_encode(11, [0.5] + [0.0] * 15, 128, 0)]
    ref = m2.MAVLink(None)
    ref.robust_parsing = True
    for msg in msgs:
        data = bytes(msg.pack(mav))
        assert link._one_frame(data) is not None
        (fast,) = link.handle_datagram(data, ("x", 1))
        (slow,) = ref.parse_buffer(data)
        assert fast.to_dict() == slow.to_dict() and fast.get_msgbuf() == slow.get_msgbuf()
    assert len(bytes(msgs[1].pack(mav))) < len(bytes(msgs[0].pack(mav)))   # trimmed
    two = bytes(msgs[2].pack(mav)) + bytes(msgs[3].pack(mav))
    assert link._one_frame(two) is None
    assert [m.get_type() for m in link.handle_datagram(two, ("x", 1))] == [
        "LOCAL_POSITION_NED", "ATTITUDE_QUATERNION"]
    assert link.stats()["rejected"] == {}


def test_signed_link_rejects_and_counts():
    link = MavlinkLink(LinkConfig("t", ("127.0.0.1", 0), signing_key=KEY))
    mav = signed_packer(KEY)
    a = heartbeat(mav)
    assert len(link.handle_datagram(a, ("x", 1))) == 1
    assert link.handle_datagram(a, ("x", 1)) == []
    assert link.handle_datagram(heartbeat(m2.MAVLink(None, 255, 190)), ("x", 1)) == []
    r = link.stats()["rejected"]
    assert r == {"replay": 1, "unsigned": 1}
    out = link.pack(link.mav.heartbeat_encode(0, 0, 0, 0, 0))
    assert out[2] & 1 and SignatureChecker(KEY).check(out, 1, 1) == ""


# ------------------------------------------------------------------ ground protocol
class Harness:
    """A GroundServer on a real socket, a commander with a hovering state, a client."""

    def __init__(self, signing_key: bytes | None = None) -> None:
        self.link = MavlinkLink(LinkConfig("ground", ("127.0.0.1", 0), 1, 1, signing_key))
        self.link.open()
        self.commander = Commander()
        self.t = 0.0
        self.x = np.zeros(12)
        self.x[2] = -5.0
        defs = [ParamDef("COM_OF_LOSS_T", 1.0, 0.2, 10.0, "s", "offboard loss"),
                ParamDef("DFAV_HORIZON", 20, 1, 400, "steps", "horizon", True)]
        self.applied: list[tuple[str, float]] = []
        self.params = ParamTable(defs, lambda n, v: self.applied.append((n, v)) or "")
        self.server = GroundServer(GroundConfig(), self.link, self.commander, self.params,
                                   self.telemetry, lambda: self.t, time.monotonic)
        self.client = GroundClient(self.link.address, signing_key=signing_key)

    def telemetry(self) -> Telemetry:
        return Telemetry(int(self.t * 1000), self.x, True, True, True, True, 100, 0)

    def pump(self, seconds: float = 0.15) -> list:
        out = []
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            for m, a in self.link.poll(64):
                self.server.on_message(m, a)
            self.server.service()
            out.extend(self.client.poll(0.01))
        return out

    def hover(self) -> None:
        self.commander.update_state(self.t, VehicleState.from_x(self.x, True))

    def close(self) -> None:
        self.client.close()
        self.link.close()


@pytest.fixture
def h():
    hh = Harness()
    yield hh
    hh.close()


def acks(msgs: list, command: int) -> list[int]:
    return [m.result for m in msgs if m.get_type() == "COMMAND_ACK" and m.command == command]


def test_heartbeat_identity_and_telemetry_streams(h):
    h.client.heartbeat()
    msgs = h.pump(1.1)
    types = {m.get_type() for m in msgs}
    assert {"HEARTBEAT", "SYS_STATUS", "ATTITUDE", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT",
            "EXTENDED_SYS_STATE", "HOME_POSITION"} <= types
    hb = next(m for m in msgs if m.get_type() == "HEARTBEAT")
    assert hb.autopilot == m2.MAV_AUTOPILOT_PX4 and hb.get_srcComponent() == 1
    assert hb.custom_mode == px4_custom_mode(PX4_MAIN_AUTO, PX4_AUTO_LOITER)
    assert hb.base_mode & m2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    gp = next(m for m in msgs if m.get_type() == "GLOBAL_POSITION_INT")
    assert gp.relative_alt == 5000 and gp.alt == 493000 and gp.lat == 473977420


def test_every_command_gets_an_ack_and_refusals_a_statustext(h):
    h.client.heartbeat()
    h.pump(0.1)
    c = h.client
    c.send(c.command_encode(m2.MAV_CMD_COMPONENT_ARM_DISARM, 1))
    msgs = h.pump()
    assert acks(msgs, 400) == [m2.MAV_RESULT_DENIED]
    assert any("no vehicle state" in t for t in c.statustexts)
    h.hover()
    c.send(c.command_encode(m2.MAV_CMD_COMPONENT_ARM_DISARM, 1))
    c.send(c.command_encode(m2.MAV_CMD_COMPONENT_ARM_DISARM, 1))    # duplicate: idempotent
    c.send(c.command_encode(m2.MAV_CMD_COMPONENT_ARM_DISARM, 7))
    c.send(c.command_encode(m2.MAV_CMD_DO_SET_MODE, 1, PX4_MAIN_OFFBOARD))
    c.send(c.command_encode(m2.MAV_CMD_DO_SET_MODE, 1, 1))           # MANUAL
    c.send(c.command_encode(12345))
    c.send(c.command_encode(m2.MAV_CMD_REQUEST_MESSAGE, m2.MAVLINK_MSG_ID_AUTOPILOT_VERSION))
    c.send(c.command_encode(m2.MAV_CMD_REQUEST_MESSAGE, 9999))
    c.send(c.command_encode(m2.MAV_CMD_SET_MESSAGE_INTERVAL, m2.MAVLINK_MSG_ID_ATTITUDE, 20000))
    c.send(c.command_encode(m2.MAV_CMD_SET_MESSAGE_INTERVAL, m2.MAVLINK_MSG_ID_ATTITUDE, 10))
    c.send(c.command_encode(m2.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1))
    c.send(c.command_encode(MAV_CMD_DFAV_FLY_TRAJECTORY, 9, 1, 10))
    c.send(c.command_encode(m2.MAV_CMD_NAV_TAKEOFF, math.nan, 0, 0, math.nan, math.nan,
                            math.nan, math.nan))
    msgs = h.pump(0.3)
    assert acks(msgs, 400) == [0, 0, m2.MAV_RESULT_DENIED]
    assert acks(msgs, 176) == [m2.MAV_RESULT_DENIED, m2.MAV_RESULT_DENIED]
    assert acks(msgs, 12345) == [m2.MAV_RESULT_UNSUPPORTED]
    assert acks(msgs, 512) == [0, m2.MAV_RESULT_UNSUPPORTED]
    assert acks(msgs, 511) == [0, m2.MAV_RESULT_DENIED]
    assert acks(msgs, 520) == [0]
    assert acks(msgs, MAV_CMD_DFAV_FLY_TRAJECTORY) == [m2.MAV_RESULT_DENIED]
    assert acks(msgs, 22) == [0] and h.commander.mode == Mode.TAKEOFF
    av = [m for m in msgs if m.get_type() == "AUTOPILOT_VERSION"]
    assert len(av) == 2
    caps = av[0].capabilities
    for bit in (m2.MAV_PROTOCOL_CAPABILITY_MAVLINK2, m2.MAV_PROTOCOL_CAPABILITY_COMMAND_INT,
                m2.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT, m2.MAV_PROTOCOL_CAPABILITY_MISSION_INT,
                m2.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED):
        assert caps & bit
    assert not caps & m2.MAV_PROTOCOL_CAPABILITY_FTP
    texts = " | ".join(c.statustexts)
    for fragment in ("param1 must be 0 or 1", "no live setpoint stream", "stick input",
                     "12345 is not supported", "unknown trajectory id"):
        assert fragment in texts


def test_retransmitted_command_is_acked_again_but_executed_once(h):
    h.hover()
    c = h.client
    cmd = c.mav.command_long_encode(1, 1, m2.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    c.send(cmd)
    h.pump(0.1)
    h.commander.armed = False      # pretend something disarmed in between ...
    retry = c.mav.command_long_encode(1, 1, m2.MAV_CMD_COMPONENT_ARM_DISARM, 1, 1, 0, 0, 0, 0,
                                      0, 0)
    c.send(retry)                  # ... a retransmission (confirmation 1) is only re-acked
    msgs = h.pump(0.1)
    assert acks(msgs, 400) == [0] and not h.commander.armed
    assert h.server.counters["command_retransmissions"] == 1


def test_offboard_setpoints_type_masks_and_refusals(h):
    h.hover()
    c = h.client
    pos_only, vel_only, pva = 0x09F8, 0x09C7, 0x0800   # what MAVSDK sends

    def sp(mask, x=1.0, y=2.0, z=-4.0, vx=0.0, vy=0.0, vz=0.0, frame=m2.MAV_FRAME_LOCAL_NED):
        return c.mav.set_position_target_local_ned_encode(0, 1, 1, frame, mask, x, y, z, vx, vy,
                                                          vz, 0, 0, 0, 0.3, 0)

    c.send(sp(pos_only))
    h.pump(0.05)
    assert h.commander._setpoint.pos_ned_m == pytest.approx((1.0, 2.0, -4.0))
    assert h.commander._setpoint.yaw_rad == pytest.approx(0.3)
    assert h.commander._setpoint.vel_ned_m_s is None
    c.send(sp(vel_only, vx=1.0))
    h.pump(0.05)
    assert h.commander._setpoint.pos_ned_m is None
    c.send(sp(pva, vx=1.0))
    h.pump(0.05)
    assert h.commander._setpoint.acc_ned_m_s2 == (0.0, 0.0, 0.0)
    before = h.commander._setpoint
    for bad in (sp(pos_only, x=900.0), sp(pos_only, z=-200.0), sp(vel_only, vx=40.0),
                sp(pos_only, x=math.nan), sp(0x09F9), sp(pos_only, frame=m2.MAV_FRAME_GLOBAL),
                sp(0x0FFF)):
        c.send(bad)
    h.pump(0.2)
    assert h.commander._setpoint == before
    assert h.server.counters["setpoints_refused"] == 7
    texts = h.client.statustexts
    assert any("geofence" in t for t in texts) and any("velocity" in t for t in texts)
    assert any("ignores only some" in t for t in texts)
    c.send(c.command_encode(m2.MAV_CMD_DO_SET_MODE, 1, PX4_MAIN_OFFBOARD))
    assert acks(h.pump(0.1), 176) == [0] and h.commander.mode == Mode.OFFBOARD


def test_params_list_read_set_and_refusals(h):
    c = h.client
    c.send(c.mav.param_request_list_encode(1, 1))
    msgs = h.pump()
    pv = [m for m in msgs if m.get_type() == "PARAM_VALUE"]
    assert [m.param_id for m in pv] == ["COM_OF_LOSS_T", "DFAV_HORIZON"]
    assert all(m.param_count == 2 and m.param_type == m2.MAV_PARAM_TYPE_REAL32 for m in pv)
    c.send(c.mav.param_request_read_encode(1, 1, b"DFAV_HORIZON", -1))
    c.send(c.mav.param_request_read_encode(1, 1, b"", 0))
    pv = [m for m in h.pump() if m.get_type() == "PARAM_VALUE"]
    assert [(m.param_id, m.param_index) for m in pv] == [("DFAV_HORIZON", 1),
                                                        ("COM_OF_LOSS_T", 0)]
    real32 = m2.MAV_PARAM_TYPE_REAL32
    c.send(c.mav.param_set_encode(1, 1, b"COM_OF_LOSS_T", 2.5, real32))
    c.send(c.mav.param_set_encode(1, 1, b"COM_OF_LOSS_T", 99.0, real32))      # out of range
    c.send(c.mav.param_set_encode(1, 1, b"COM_OF_LOSS_T", math.nan, real32))
    c.send(c.mav.param_set_encode(1, 1, b"DFAV_HORIZON", 30.0, real32))       # read-only
    c.send(c.mav.param_set_encode(1, 1, b"NO_SUCH_PARAM", 1.0, real32))
    msgs = h.pump(0.2)
    pv = [(m.param_id, m.param_value) for m in msgs if m.get_type() == "PARAM_VALUE"]
    assert pv == [("COM_OF_LOSS_T", 2.5), ("COM_OF_LOSS_T", 2.5), ("COM_OF_LOSS_T", 2.5),
                  ("DFAV_HORIZON", 20.0)]
    assert h.applied == [("COM_OF_LOSS_T", 2.5)]
    texts = " | ".join(c.statustexts)
    assert "out of range" in texts and "read-only" in texts and "unknown parameter" in texts


def test_mission_ftp_timesync_ping_answers(h):
    c = h.client
    c.send(c.mav.mission_request_list_encode(1, 1, m2.MAV_MISSION_TYPE_FENCE))
    c.send(c.mav.mission_clear_all_encode(1, 1, 0))
    c.send(c.mav.mission_count_encode(1, 1, 0, 0))
    c.send(c.mav.mission_count_encode(1, 1, 3, 0))
    c.send(c.mav.mission_request_int_encode(1, 1, 0, 0))
    payload = [0] * 251
    payload[0:2] = [7, 0]
    payload[3] = m2.MAV_FTP_OPCODE_OPENFILERO
    c.send(c.mav.file_transfer_protocol_encode(0, 1, 1, payload))
    c.send(c.mav.timesync_encode(0, 123456789))
    c.send(c.mav.ping_encode(42, 7, 0, 0))
    msgs = h.pump(0.2)
    count = [m for m in msgs if m.get_type() == "MISSION_COUNT"]
    assert len(count) == 1 and count[0].count == 0
    assert count[0].mission_type == m2.MAV_MISSION_TYPE_FENCE
    mack = [m.type for m in msgs if m.get_type() == "MISSION_ACK"]
    assert mack == [m2.MAV_MISSION_ACCEPTED, m2.MAV_MISSION_ACCEPTED, m2.MAV_MISSION_NO_SPACE,
                    m2.MAV_MISSION_INVALID_SEQUENCE]
    ftp = [m for m in msgs if m.get_type() == "FILE_TRANSFER_PROTOCOL"]
    assert len(ftp) == 1
    p = bytes(ftp[0].payload)
    assert p[0] == 8 and p[3] == m2.MAV_FTP_OPCODE_NAK and p[5] == m2.MAV_FTP_OPCODE_OPENFILERO
    assert p[12] == m2.MAV_FTP_ERR_FILENOTFOUND
    ts = [m for m in msgs if m.get_type() == "TIMESYNC"]
    assert len(ts) == 1 and ts[0].ts1 == 123456789 and ts[0].tc1 > 0
    ping = [m for m in msgs if m.get_type() == "PING"]
    assert len(ping) == 1 and ping[0].seq == 7 and ping[0].target_system == 255


def test_signed_ground_link_rejects_unsigned_and_replays():
    h = Harness(signing_key=KEY)
    try:
        h.hover()
        plain = GroundClient(h.link.address)
        plain.send(plain.command_encode(m2.MAV_CMD_COMPONENT_ARM_DISARM, 1))
        h.pump(0.1)
        assert plain.poll(0.05) == [] and not h.commander.armed
        raw = h.client.send(h.client.command_encode(m2.MAV_CMD_COMPONENT_ARM_DISARM, 1))
        msgs = h.pump(0.1)
        assert acks(msgs, 400) == [0] and h.commander.armed
        # Every answer of the daemon is signed with the link's key (checked on the frame:
        # the client's parser holds no key, so pymavlink's get_signed() would be False).
        checker = SignatureChecker(KEY)
        assert msgs and all(checker.check(m.get_msgbuf(), m.get_srcSystem(),
                                          m.get_srcComponent()) == "" for m in msgs)
        h.commander.armed = False
        h.client.send_raw(raw)       # replay of the captured signed arm
        msgs = h.pump(0.1)
        assert acks(msgs, 400) == [] and not h.commander.armed
        r = h.link.stats()["rejected"]
        assert r["unsigned"] >= 1 and r["replay"] == 1
        plain.close()
    finally:
        h.close()


# ------------------------------------------------------------------ daemon configuration
def test_daemon_config_from_toml_and_flags(tmp_path):
    import argparse

    from dfav_fc.daemon import DaemonConfigError, add_arguments, build_config, resolve_options

    p = argparse.ArgumentParser()
    add_arguments(p)
    toml = tmp_path / "fc.toml"
    toml.write_text('ground_out = "127.0.0.1:14550,127.0.0.1:14540"\nsysid = 7\n'
                    'offboard-timeout = 2.0\nclock = "realtime"\n')
    key = tmp_path / "key"
    key.write_text("ab" * 32)
    args = p.parse_args(["--config", str(toml), "--sysid", "9", "--signing-key-file", str(key)])
    cfg = build_config(resolve_options(args))
    assert cfg.sysid == 9 and cfg.clock == "realtime" and cfg.signing_key == bytes([0xAB]) * 32
    assert cfg.ground_out == (("127.0.0.1", 14550), ("127.0.0.1", 14540))
    assert cfg.commander.offboard_timeout_s == 2.0 and cfg.period_us == 50_000
    toml.write_text("no_such_key = 1\n")
    with pytest.raises(DaemonConfigError, match="unknown key"):
        resolve_options(p.parse_args(["--config", str(toml)]))
    # Out of range: refused on the command line (by argparse) and in the file alike.
    with pytest.raises(SystemExit):
        p.parse_args(["--rate", "300"])
    toml.write_text("rate = 300\n")
    with pytest.raises(DaemonConfigError, match="rate"):
        resolve_options(p.parse_args(["--config", str(toml)]))


def test_px4_identity_answers_protocol_version_and_body_ned_positions(h):
    """What a ground station asks of a PX4 autopilot: PROTOCOL_VERSION (QGC falls back to
    MAVLink 1 without it), and MAVProxy's `position` command (frame BODY_NED)."""
    h.hover()
    c = h.client
    c.send(c.command_encode(m2.MAV_CMD_REQUEST_MESSAGE, 300))          # PROTOCOL_VERSION
    c.send(c.command_encode(m2.MAV_CMD_REQUEST_PROTOCOL_VERSION, 1))
    msgs = h.pump(0.2)
    assert acks(msgs, 512) == [0] and acks(msgs, 519) == [0]
    pv = [m for m in msgs if m.get_type() == "PROTOCOL_VERSION"]
    assert len(pv) == 2 and pv[0].max_version == 200 and pv[0].min_version == 100
    body_pos = c.mav.set_position_target_local_ned_encode(
        0, 1, 1, m2.MAV_FRAME_BODY_NED, 3576, 1.0, 2.0, -4.0, 0, 0, 0, 0, 0, 0, 0, 0)
    c.send(body_pos)
    h.pump(0.05)
    assert h.commander._setpoint.pos_ned_m == pytest.approx((1.0, 2.0, -4.0))
    assert h.commander._setpoint.yaw_rad is None
    c.send(c.mav.set_position_target_local_ned_encode(
        0, 1, 1, m2.MAV_FRAME_BODY_NED, 0x0000, 1, 2, -4, 0, 0, 0, 0, 0, 0, 0, 0))  # + accel
    h.pump(0.05)
    assert any("frame 8 is not supported" in t for t in c.statustexts)


def _fence_bit(msgs: list) -> list[bool]:
    return [bool(m.onboard_control_sensors_health & m2.MAV_SYS_STATUS_GEOFENCE)
            for m in msgs if m.get_type() == "SYS_STATUS"]


def test_sys_status_geofence_bit_ignores_the_ground_and_needs_time_beyond_the_fence(h):
    h.client.heartbeat()
    rng = np.random.default_rng(0)
    seen: list[bool] = []
    for _ in range(30):                              # on the ground, altitude noise +-5 mm
        h.x[:3] = (0.0, 0.0, float(rng.normal(0.0, 0.005)))
        h.t += 0.05
        h.client.send(h.client.command_encode(m2.MAV_CMD_REQUEST_MESSAGE,
                                              m2.MAVLINK_MSG_ID_SYS_STATUS))
        seen += _fence_bit(h.pump(0.03))
    assert seen and all(seen)
    h.x[:3] = (501.0, 0.0, -5.0)                      # 1 m beyond the 500 m fence
    seen = []
    for _ in range(40):                              # 2 s of control time
        h.t += 0.05
        h.client.send(h.client.command_encode(m2.MAV_CMD_REQUEST_MESSAGE,
                                              m2.MAVLINK_MSG_ID_SYS_STATUS))
        seen += _fence_bit(h.pump(0.03))
    assert seen[0] and not seen[-1]
    assert sum(a != b for a, b in zip(seen, seen[1:], strict=False)) == 1    # one change
    assert h.server.health_changes()["geofence"] == 1


def test_protocol_version_message_matches_mavgen_crc_and_round_trips():
    from pymavlink.generator.mavcrc import x25crc

    from dfav_fc.adapters.mavlink_extra import MAVLink_protocol_version_message, protocol_version

    crc = x25crc(b"PROTOCOL_VERSION ")
    cls = MAVLink_protocol_version_message
    for typ, name, n in zip(cls.fieldtypes, cls.ordered_fieldnames, cls.array_lengths,
                            strict=True):
        crc.accumulate_str(f"{typ} {name} ")
        if n:
            crc.accumulate([n])
    assert cls.crc_extra == (crc.crc & 0xFF) ^ (crc.crc >> 8)
    mav = m2.MAVLink(None, 1, 1)
    back = m2.MAVLink(None, 255, 190).decode(bytearray(protocol_version().pack(mav)))
    assert back.get_type() == "PROTOCOL_VERSION" and (back.version, back.max_version) == (200, 200)


def test_takeoff_amsl_below_home_climbs_mis_takeoff_alt_above_home_as_asked(h):
    h.x[:] = 0.0                                     # on the ground at home
    h.hover()
    c = h.client
    c.send(c.command_encode(m2.MAV_CMD_COMPONENT_ARM_DISARM, 1))
    c.send(c.command_encode(m2.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 3.0))   # MAVProxy's
    msgs = h.pump(0.2)
    assert acks(msgs, 22) == [0] and h.commander._takeoff[0][2] == pytest.approx(-2.5)
    assert any("below home" in t and "MIS_TAKEOFF_ALT 2.5" in t for t in c.statustexts)
    c.send(c.command_encode(m2.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 488.0 + 2.0))
    assert acks(h.pump(0.2), 22) == [0] and h.commander._takeoff[0][2] == pytest.approx(-2.0)


# ------------------------------------------------------------------ peers (issue 15)
def test_unsigned_newcomers_cannot_evict_an_established_ground_station(h):
    h.client.heartbeat()
    h.pump(0.2)
    established = next(iter(h.server.peers))
    spoofers = [GroundClient(h.link.address) for _ in range(8)]
    try:
        for _ in range(3):
            for s in spoofers:
                s.heartbeat()
            h.client.heartbeat()
            h.pump(0.2)
        assert established in h.server.peers
        assert h.server.counters["peers_refused"] >= 1
        assert h.server.counters.get("peers_evicted", 0) == 0
        msgs = h.pump(1.1)                       # and it still gets telemetry
        assert any(m.get_type() == "HEARTBEAT" for m in msgs)
    finally:
        for s in spoofers:
            s.close()


def test_a_silent_ground_link_tells_the_commander_once():
    hh = Harness()
    try:
        hh.commander.replace_config(dataclasses.replace(hh.commander.config,
                                                        ground_link_timeout_s=1.0))
        hh.pump(0.2)
        hh.server.service()
        assert hh.server.counters.get("ground_link_losses", 0) == 0   # never connected
        hh.client.heartbeat()
        hh.pump(0.3)
        hh.client._last_hb = float("inf")         # the client goes silent
        assert wait_until(lambda: hh.pump(0.05) is not None and
                          hh.server.counters.get("ground_link_losses", 0) == 1, 10)
        assert hh.commander.counters["ground_link_losses"] == 1
        hh.pump(0.3)
        assert hh.server.counters["ground_link_losses"] == 1          # an edge, not a level
    finally:
        hh.close()



# ------------------------------------------------------------------ signing per spec (issue 15)
def test_passphrase_rule_is_mavproxys_and_refuses_what_mavproxy_cannot_type(tmp_path):
    from MAVProxy.modules.mavproxy_signing import SigningModule

    p = tmp_path / "k"
    p.write_text("dfav-Secret_42\n")
    assert load_signing_key(p) == SigningModule.passphrase_to_key(None, "dfav-Secret_42")
    for bad in ("two words", "caf\u00e9"):
        p.write_text(bad)
        with pytest.raises(ValueError, match="one word of ASCII"):
            load_signing_key(p)


def _signed_heartbeat(key: bytes, ts: int, link_id: int = 1) -> bytes:
    mav = signed_packer(key, link_id=link_id)
    mav.signing.timestamp = ts
    return heartbeat(mav)


def _link(state: Path) -> MavlinkLink:
    return MavlinkLink(LinkConfig("ground", ("127.0.0.1", 0), 1, 1, KEY,
                                  signing_state_file=str(state)))


def test_signing_timestamps_survive_a_restart_clean_or_not(tmp_path):
    state = tmp_path / "signing.state.json"
    now = signing_timestamp_now()
    first = _signed_heartbeat(KEY, now)
    a = _link(state)
    assert len(a.handle_datagram(first, ("127.0.0.1", 5))) == 1
    assert a.save_signing_state(0.0, clean=True) and json.loads(state.read_text())["clean"]
    b = _link(state)                                   # a clean restart
    assert b.handle_datagram(first, ("127.0.0.1", 5)) == []
    assert b.stats()["rejected"] == {"replay": 1}
    assert len(b.handle_datagram(_signed_heartbeat(KEY, now + 1), ("127.0.0.1", 5))) == 1
    # A crash: the last periodic save is up to SIGNING_SAVE_INTERVAL_S old; everything sent
    # in that interval may have been captured. Loaded unclean, the state is advanced by it.
    assert b.save_signing_state(100.0)
    assert not json.loads(state.read_text())["clean"]
    captured = _signed_heartbeat(KEY, now + int(0.9 * SIGNING_SAVE_INTERVAL_S * 100_000))
    c = _link(state)
    assert c.handle_datagram(captured, ("127.0.0.1", 5)) == []
    assert c.stats()["rejected"] == {"replay": 1}
    # Our own timestamps never go back either.
    assert c.mav.signing.timestamp > now


def test_a_clock_running_behind_cannot_reopen_old_timestamps(tmp_path):
    state = tmp_path / "s.json"
    day = 86_400 * 100_000
    ahead = signing_timestamp_now() + day       # what the host saw before its clock fell back
    a = _link(state)
    assert len(a.handle_datagram(_signed_heartbeat(KEY, ahead), ("127.0.0.1", 5))) == 1
    a.save_signing_state(0.0, clean=True)
    b = _link(state)
    # A new stream (another link id) stamped "now" by the wrong clock: a day older than
    # the newest timestamp the daemon has seen, so older than the one-minute window.
    assert b.handle_datagram(_signed_heartbeat(KEY, ahead - day, link_id=9),
                             ("127.0.0.1", 6)) == []
    assert len(b.handle_datagram(_signed_heartbeat(KEY, ahead + 5, link_id=9),
                                 ("127.0.0.1", 6))) == 1


def test_a_corrupt_signing_state_is_moved_aside_not_fatal(tmp_path):
    state = tmp_path / "s.json"
    state.write_text("[1, 2")
    link = _link(state)
    assert link.counters["signing_state_errors"] == 1
    assert (tmp_path / "s.json.corrupt").exists()
    assert len(link.handle_datagram(_signed_heartbeat(KEY, signing_timestamp_now()),
                                    ("127.0.0.1", 5))) == 1
