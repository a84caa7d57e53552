"""Virtual vehicle: actuator codec, sensors, and the MAVLink 2 / UDP endpoint (lockstep and
realtime), exercised over real loopback sockets with real pymavlink."""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from helpers import wait_until

os.environ["MAVLINK20"] = "1"
from pymavlink.dialects.v20 import common as m2  # noqa: E402

from dfav_fc.core.actuator_codec import (  # noqa: E402
    HIL_FLAG_LOCKSTEP,
    MAV_MODE_FLAG_SAFETY_ARMED,
    N_CONTROLS,
    decode_controls,
    encode_controls,
    encode_mode,
    is_armed,
)
from dfav_fc.core.params import ActuatorLimits, VehicleParams  # noqa: E402
from dfav_fc.core.trim import trim_hover  # noqa: E402
from sim_bridge import cli  # noqa: E402
from sim_bridge.scenario import plant_config  # noqa: E402
from sim_bridge.sensors import (  # noqa: E402
    FIELDS_UPDATED,
    SensorConfig,
    SensorModel,
    isa_pressure_hpa,
)
from sim_bridge.vehicle import VehicleConfig, VirtualVehicle  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
LIMITS = ActuatorLimits()
TRIM = trim_hover(VehicleParams(), LIMITS)
HOVER = encode_controls(TRIM.omega_r_rad_s, TRIM.delta_rad, LIMITS)
PERIOD_US = 50_000


# ------------------------------------------------------------------ helpers
def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def dfav_sim_command() -> list[str]:
    """The installed ``dfav-sim`` entry point of this interpreter's environment."""
    exe = Path(sys.executable).parent / "dfav-sim"
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "sim_bridge.cli"]


def stamp_us(m) -> int | None:
    if m.get_type() == "HIGHRES_IMU":
        return int(m.time_usec)
    if m.get_type() in ("LOCAL_POSITION_NED", "ATTITUDE_QUATERNION"):
        return int(m.time_boot_ms) * 1000
    return None


class Controller:
    """A minimal pymavlink controller on its own loopback socket."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.addr = self.sock.getsockname()
        self.mav = m2.MAVLink(None, srcSystem=1, srcComponent=1)
        self.parser = m2.MAVLink(None, srcSystem=255, srcComponent=190)
        self.log: list = []          # every message received, in order
        self.answered: list[int] = []

    def close(self) -> None:
        self.sock.close()

    def recv(self, timeout_s: float) -> list:
        self.sock.settimeout(timeout_s)
        try:
            data, _ = self.sock.recvfrom(65535)
        except TimeoutError:
            return []
        msgs = [m for m in (self.parser.parse_buffer(data) or [])
                if m.get_type() != "BAD_DATA"]
        self.log.extend(msgs)
        return msgs

    def pack(self, msg) -> bytes:
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        return buf

    def send_raw(self, to, data: bytes) -> None:
        self.sock.sendto(data, to)

    def send_actuators(self, to, t_us: int, controls, armed: bool = True,
                       flags: int = HIL_FLAG_LOCKSTEP) -> None:
        msg = self.mav.hil_actuator_controls_encode(t_us, list(controls), encode_mode(armed),
                                                    flags)
        self.send_raw(to, self.pack(msg))

    def drive_lockstep(self, to, until_us: int, answer, wall_timeout_s: float = 60.0) -> None:
        """Answer each trigger (IMU at a period boundary) once with answer(t_us) -> controls,
        (controls, armed) or None (no answer yet), until a trigger at until_us arrives."""
        last = -1
        deadline = time.monotonic() + wall_timeout_s
        while time.monotonic() < deadline:
            for m in self.recv(0.2):
                if not (m.get_type() == "HIGHRES_IMU" and m.time_usec % PERIOD_US == 0
                        and m.time_usec > last):
                    continue
                if m.time_usec >= until_us:
                    return
                a = answer(int(m.time_usec))
                if a is None:
                    continue
                controls, armed = a if isinstance(a, tuple) else (a, True)
                self.send_actuators(to, int(m.time_usec), controls, armed)
                self.answered.append(int(m.time_usec))
                last = int(m.time_usec)
        raise AssertionError(f"lockstep drive timed out (last answered t_us={last})")

    def of_type(self, name: str) -> list:
        return [m for m in self.log if m.get_type() == name]


@pytest.fixture
def controller():
    c = Controller()
    yield c
    c.close()


@contextlib.contextmanager
def running_vehicle(ctl: Controller, plant=None, sensors=None, **kw):
    kw.setdefault("peer", ctl.addr)
    v = VirtualVehicle(VehicleConfig(bind=("127.0.0.1", 0), **kw), plant or plant_config(0),
                       sensors or SensorConfig.noiseless())
    v.open()
    result: dict = {}
    th = threading.Thread(target=lambda: result.setdefault("code", v.run()), daemon=True)
    th.start()
    try:
        yield v
    finally:
        v.stop()
        th.join(10)
        v.close()
        assert not th.is_alive(), "vehicle thread did not stop"
    assert result.get("code") == 0


def record_commands(v: VirtualVehicle) -> list:
    """Wrap plant.step to record every command the plant actually integrates."""
    seen = []
    orig = v.plant.step

    def step(cmd, duration_s):
        seen.append(cmd)
        return orig(cmd, duration_s)

    v.plant.step = step  # type: ignore[method-assign]
    return seen


# -------------------------------------------------------------------- codec
def test_codec_round_trip_and_float32():
    delta = np.array([0.1, -0.35, 0.0, 0.2])
    c = encode_controls(735.77, delta, LIMITS)
    assert len(c) == N_CONTROLS and c[5:] == [0.0] * 11
    assert c[0] == pytest.approx(735.77 / 1040) and c[2] == pytest.approx(-1.0)
    c32 = [float(np.float32(v)) for v in c]            # what MAVLink transports
    w, d = decode_controls(c32, LIMITS)
    assert w == pytest.approx(735.77, rel=1e-6)
    np.testing.assert_allclose(d, delta, atol=1e-6)
    assert abs(d[1]) <= LIMITS.delta_max_rad and 0 <= w <= LIMITS.omega_r_max_rad_s
    # Encoding clips; the extremes decode to the limits exactly.
    c = encode_controls(5000.0, [1.0, -1.0, 0.5, -0.5], LIMITS)
    assert c[:5] == [1.0, 1.0, -1.0, 1.0, -1.0]
    assert decode_controls(c, LIMITS)[0] == LIMITS.omega_r_max_rad_s
    assert encode_controls(-3.0, [0, 0, 0, 0])[0] == 0.0
    assert is_armed(encode_mode(True)) and not is_armed(encode_mode(False))
    assert encode_mode(True) & MAV_MODE_FLAG_SAFETY_ARMED


@pytest.mark.parametrize("controls, match", [
    ([math.nan] + [0.0] * 15, r"controls\[0\] is not finite"),
    ([0.5, math.inf] + [0.0] * 14, r"controls\[1\] is not finite"),
    ([0.5] + [0.0] * 14 + [math.nan], r"controls\[15\] is not finite"),
    ([1.5] + [0.0] * 15, r"fan.*outside \[0, 1\]"),
    ([-0.01] + [0.0] * 15, r"fan.*outside \[0, 1\]"),
    ([0.5, 0.0, 0.0, -1.2] + [0.0] * 12, r"controls\[3\] \(vane\).*outside"),
    ([0.5] + [0.0] * 9 + [7.0] + [0.0] * 5, r"unused channel"),
    ([0.5] * 8, r"16 channels, got 8"),
    (["x"] * 16, r"must be 16 numbers"),
])
def test_codec_rejects(controls, match):
    with pytest.raises(ValueError, match=match):
        decode_controls(controls, LIMITS)


def test_codec_encode_refuses_non_finite():
    with pytest.raises(ValueError, match="fan speed"):
        encode_controls(math.nan, [0, 0, 0, 0])
    with pytest.raises(ValueError, match="vane"):
        encode_controls(700.0, [0, math.inf, 0, 0])
    with pytest.raises(ValueError, match="4 vane"):
        encode_controls(700.0, [0, 0, 0])


# ------------------------------------------------------------------ sensors
def test_sensors_noiseless_hover():
    s = SensorModel(SensorConfig.noiseless())
    x = TRIM.x.copy()
    x[2] = -50.0
    imu = s.highres_imu(1_230_000, x, np.array([0.0, 0.0, -9.8]))
    assert imu.time_usec == 1_230_000 and imu.fields_updated == FIELDS_UPDATED
    assert (imu.xacc, imu.yacc, imu.zacc) == (0.0, 0.0, -9.8)
    assert (imu.xgyro, imu.ygyro, imu.zgyro) == (0.0, 0.0, 0.0)
    np.testing.assert_allclose([imu.xmag, imu.ymag, imu.zmag], [0.21, 0.0, 0.43], atol=1e-12)
    assert imu.abs_pressure == pytest.approx(isa_pressure_hpa(50.0))
    assert 1006.5 < imu.abs_pressure < 1007.5
    assert imu.pressure_alt == pytest.approx(50.0, abs=1e-6)
    assert imu.temperature == pytest.approx(15.0 - 0.325)
    pos = s.local_position_ned(1_230_000, x)
    assert pos.time_boot_ms == 1230 and pos.z == -50.0
    att = s.attitude_quaternion(1_230_000, x)
    assert (att.q1, att.q2, att.q3, att.q4) == pytest.approx((1.0, 0.0, 0.0, 0.0))
    # Yawed 90 deg: the north-pointing field component appears on -y (right) body axis.
    x[8] = math.pi / 2
    imu = s.highres_imu(0, x, np.zeros(3))
    np.testing.assert_allclose([imu.xmag, imu.ymag, imu.zmag], [0.0, -0.21, 0.43], atol=1e-12)


def test_sensors_deterministic_per_seed_and_noise_level():
    x = np.zeros(12)
    sf = np.array([0.0, 0.0, -9.8])

    def draw(seed, n=400):
        s = SensorModel(SensorConfig(seed=seed))
        return np.array([[s.highres_imu(k, x, sf).xgyro, s.local_position_ned(k, x).x]
                         for k in range(n)])

    a, b, c = draw(3), draw(3), draw(4)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert np.std(a[:, 0]) == pytest.approx(SensorConfig().gyro_noise_rad_s, rel=0.2)
    with pytest.raises(ValueError, match="gyro_noise"):
        SensorConfig(gyro_noise_rad_s=-1.0)
    with pytest.raises(ValueError, match="accel_bias"):
        SensorConfig(accel_bias_m_s2=(0.0, math.nan, 0.0))


# ------------------------------------------------------- lockstep, subprocess
def test_lockstep_subprocess_hover_5s(controller):
    """`dfav-sim run` in its own process; the controller answers every trigger with trim."""
    port = free_udp_port()
    to = ("127.0.0.1", port)
    cmd = dfav_sim_command() + ["run", "--case", "0", "--seed", "1", "--start", "hover",
           "--clock", "lockstep", "--bind", f"127.0.0.1:{port}",
           "--peer", f"127.0.0.1:{controller.addr[1]}", "--max-sim-time", "5",
           "--resend-interval", "0.2", "--log-level", "warning"]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    try:
        controller.drive_lockstep(to, 5_000_000, lambda t: HOVER, wall_timeout_s=30)
        out, err = proc.communicate(timeout=15)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, err
    assert out.startswith("dfav-sim run: case 0"), out
    stats = json.loads(out.split("dfav-sim stats: ", 1)[1])

    # Every step answered, none stale or rejected, no stall; sim time advanced exactly.
    assert controller.answered == list(range(0, 5_000_000, PERIOD_US))
    assert stats["lockstep_steps"] == 100 and stats["sim_time_s"] == 5.0
    assert stats["actuators_accepted"] == 100 and stats["actuators_rejected"] == 0
    # (no stall count: a stall is 2 s of wall time without an answer, which load can cause)
    assert stats["stale"] == 0 and not stats["stalled"] and stats["parse_errors"] == 0
    assert stats["exit_reason"].startswith("max sim time")

    # IMU: every 10 ms of sim time, no gaps, no repeats; rates per sim second match config.
    imu_t = [m.time_usec for m in controller.of_type("HIGHRES_IMU")]
    assert imu_t == list(range(0, 5_000_001, 10_000))
    for name, rate in (("HIGHRES_IMU", 100), ("LOCAL_POSITION_NED", 50),
                       ("ATTITUDE_QUATERNION", 50)):
        per_s = Counter(stamp_us(m) // 1_000_000 for m in controller.of_type(name))
        assert [per_s[k] for k in range(5)] == [rate] * 5, name
    assert len(controller.of_type("HEARTBEAT")) == 6     # t = 0, 1, ..., 5 s
    hb = controller.of_type("HEARTBEAT")[0]
    assert hb.autopilot == m2.MAV_AUTOPILOT_INVALID and hb.type == m2.MAV_TYPE_GENERIC
    assert controller.log[0].get_srcSystem() == 1 and controller.log[0].get_srcComponent() == 200

    # Order: nothing after a trigger is older than it; at one instant the IMU comes last.
    stamped = [(stamp_us(m), m.get_type()) for m in controller.log if stamp_us(m) is not None]
    assert [t for t, _ in stamped] == sorted(t for t, _ in stamped)
    for i, (t, name) in enumerate(stamped[:-1]):
        if name == "HIGHRES_IMU":
            assert stamped[i + 1][0] > t

    # Open-loop trim hover of the nominal plant: stays put (sensor noise is on).
    last = controller.of_type("LOCAL_POSITION_NED")[-1]
    assert last.time_boot_ms == 5000
    assert np.linalg.norm([last.x, last.y, last.z + 50.0]) < 0.05
    assert np.linalg.norm([last.vx, last.vy, last.vz]) < 0.05
    imu = controller.of_type("HIGHRES_IMU")[-1]
    assert imu.zacc == pytest.approx(-9.8, abs=0.2)


# --------------------------------------------------------- lockstep, threads
def test_rejects_nan_and_out_of_range_keeps_last_good(controller):
    bad = {
        6: [math.nan] + HOVER[1:],
        7: [1.5] + HOVER[1:],
        8: HOVER[:2] + [-3.0] + HOVER[3:],
        9: HOVER[:4] + [math.inf] + HOVER[5:],
    }
    with running_vehicle(controller, max_sim_time_s=0.75) as v:
        seen = record_commands(v)
        to = v.address
        controller.drive_lockstep(to, 750_000, lambda t: bad.get(t // PERIOD_US, HOVER))
    st = v.stats()
    assert st["actuators_rejected"] == 4
    assert st["rejected_by_reason"] == {"non_finite": 2, "out_of_range": 2}
    assert st["lockstep_steps"] == 15 and st["actuators_accepted"] == 11
    assert seen, "plant never stepped"
    for cmd in seen:   # the plant only ever got finite, in-range commands (the trim)
        assert cmd.omega_r_rad_s == pytest.approx(TRIM.omega_r_rad_s, rel=1e-6)
        assert all(math.isfinite(d) and abs(d) <= LIMITS.delta_max_rad for d in cmd.delta_rad)
    assert np.all(np.isfinite(v.plant.x))


def test_disarmed_means_fan_off(controller):
    with running_vehicle(controller, max_sim_time_s=1.0) as v:
        seen = record_commands(v)
        controller.drive_lockstep(v.address, 1_000_000, lambda t: (HOVER, False))
    assert seen and all(c.omega_r_rad_s == 0.0 and c.delta_rad == (0.0,) * 4 for c in seen)
    st = v.stats()
    assert st["disarmed_commands"] == 20 and not st["armed"]
    assert v.plant.omega_r_rad_s < 1.0        # the fan spun down (50 ms lag)
    pos = controller.of_type("LOCAL_POSITION_NED")[-1]
    assert pos.vz > 5.0                       # falling (NED: down is +)
    hb = controller.of_type("HEARTBEAT")[-1]
    assert not hb.base_mode & m2.MAV_MODE_FLAG_SAFETY_ARMED


def test_watchdog_reports_stall_and_recovers(controller, caplog):
    caplog.set_level(logging.INFO, logger="sim_bridge.vehicle")
    copies: Counter[int] = Counter()

    def answer(t_us):
        # The controller "hangs" on this step until the vehicle has re-sent its trigger
        # four times: a condition, not a pause. The vehicle re-sends only once its watchdog
        # (1 s of wall time without an answer, far beyond any answer time of the other
        # steps) has called the stall.
        copies[t_us] += 1
        if t_us == 500_000 and copies[t_us] < 5:
            return None
        return HOVER

    with running_vehicle(controller, max_sim_time_s=1.0, watchdog_timeout_s=1.0,
                         resend_interval_s=0.1) as v:
        controller.drive_lockstep(v.address, 1_000_000, answer, wall_timeout_s=60.0)
    st = v.stats()
    assert st["stalls"] == 1 and not st["stalled"]
    assert st["trigger_resends"] >= 4 and copies[500_000] == 5
    assert st["lockstep_steps"] == 20 and st["actuators_accepted"] == 20
    text = caplog.text
    peer = f"{controller.addr[0]}:{controller.addr[1]}"
    assert f"lockstep stalled: waiting for actuators from {peer} for step t=0.500" in text
    assert text.count("lockstep stalled") == 1
    assert "lockstep resumed" in text
    # The re-sent trigger is the same sample: identical stamp and values.
    trig = [m for m in controller.of_type("HIGHRES_IMU") if m.time_usec == 500_000]
    assert len(trig) >= 5 and len({(m.xacc, m.zacc, m.abs_pressure) for m in trig}) == 1


def test_slow_vehicle_is_not_a_stall(controller):
    """The watchdog times the controller's answer, not the vehicle's own work: a period
    that takes the vehicle longer than the watchdog is no stall. (The watchdog, 1 s, is far
    beyond the controller's answer time, so a loaded machine does not make one either.)"""
    with running_vehicle(controller, max_sim_time_s=0.1, watchdog_timeout_s=1.0,
                         resend_interval_s=0.1) as v:
        orig = v.plant.step

        def slow(cmd, duration_s):
            time.sleep(0.25)  # 5 IMU stops per period: 1.25 s of work > the watchdog
            return orig(cmd, duration_s)

        v.plant.step = slow  # type: ignore[method-assign]
        controller.drive_lockstep(v.address, 100_000, lambda t: HOVER, wall_timeout_s=60.0)
    st = v.stats()
    assert st["lockstep_steps"] == 2 and st["stalls"] == 0 and st["trigger_resends"] == 0


def test_stale_answers_are_ignored(controller):
    def answer(t_us):
        if t_us >= PERIOD_US:
            controller.send_actuators(v.address, t_us - PERIOD_US, [0.0] * 16)  # stale, off
        return HOVER

    with running_vehicle(controller, max_sim_time_s=0.5) as v:
        seen = record_commands(v)
        controller.drive_lockstep(v.address, 500_000, answer)
    st = v.stats()
    assert st["stale"] == 9 and st["lockstep_steps"] == 10
    assert all(c.omega_r_rad_s > 700 for c in seen)


def test_peer_learned_from_first_message(controller):
    with running_vehicle(controller, peer=None, max_sim_time_s=0.2,
                         resend_interval_s=0.1) as v:
        hb = controller.mav.heartbeat_encode(m2.MAV_TYPE_GENERIC, m2.MAV_AUTOPILOT_GENERIC,
                                             0, 0, m2.MAV_STATE_ACTIVE)
        controller.send_raw(v.address, controller.pack(hb))
        controller.drive_lockstep(v.address, 200_000, lambda t: HOVER)
    st = v.stats()
    assert st["peer"] == f"127.0.0.1:{controller.addr[1]}"
    assert st["lockstep_steps"] == 4 and st["not_sent_no_peer"] > 0


def test_garbage_and_random_frames_do_not_crash(controller):
    rng = np.random.default_rng(0)
    hb = controller.mav.heartbeat_encode(m2.MAV_TYPE_GENERIC, m2.MAV_AUTOPILOT_GENERIC, 0, 0, 0)
    good = controller.pack(hb)
    act = controller.pack(controller.mav.hil_actuator_controls_encode(
        0, [float(v) for v in rng.normal(size=16)], 255, 1))

    def junk() -> bytes:
        kind = rng.integers(6)
        if kind == 0:
            return rng.bytes(int(rng.integers(1, 300)))
        if kind == 1:                     # bit flip in a valid frame: bad CRC (or header)
            b = bytearray(good if rng.random() < 0.5 else act)
            b[int(rng.integers(1, len(b)))] ^= 1 << int(rng.integers(8))
            return bytes(b)
        if kind == 2:                     # truncated frame
            return act[: int(rng.integers(1, len(act)))]
        if kind == 3:                     # v2 magic, huge length, random rest
            return bytes([0xFD, 0xFF]) + rng.bytes(int(rng.integers(0, 40)))
        if kind == 4:                     # frame with an unknown message id
            return bytes([0xFD, 4, 0, 0, 7, 1, 1, 0xEE, 0xEE, 0x0E]) + rng.bytes(6)
        return good + rng.bytes(int(rng.integers(1, 20))) + good  # glued, junk in between

    def answer(t_us):
        for _ in range(25):
            controller.send_raw(v.address, junk())
        return HOVER

    # Straight at the parser of a vehicle that is not running: thousands of datagrams.
    offline = VirtualVehicle(VehicleConfig(learn_peer=False), plant_config(0))
    for _ in range(3000):
        offline.handle_datagram(junk(), ("127.0.0.1", 9))
    st = offline.stats()
    assert st["parse_errors"] > 1000 and st["received"]["HEARTBEAT"] > 100
    assert set(st["parse_errors_by_reason"]) >= {"bad CRC", "bad prefix", "truncated frame",
                                                 "unknown message id"}
    # Over the socket, interleaved with the lockstep traffic.
    with running_vehicle(controller, max_sim_time_s=1.0) as v:
        controller.drive_lockstep(v.address, 1_000_000, answer)
    st = v.stats()
    assert st["lockstep_steps"] == 20
    assert st["parse_errors"] > 100
    assert st["parse_errors_by_reason"].get("bad CRC", 0) > 0
    assert st["actuators_accepted"] >= 20
    assert np.all(np.isfinite(v.plant.x))


def test_exit_when_idle(controller):
    # 1 s without an answer is idle; the steps before are answered far sooner. The wait
    # for the exit is a condition; its 30 s only bound a hang.
    with running_vehicle(controller, watchdog_timeout_s=1.0, exit_when_idle=True) as v:
        controller.drive_lockstep(v.address, 150_000, lambda t: HOVER, wall_timeout_s=60.0)
        assert wait_until(lambda: v.stats()["exit_reason"] != "", 30.0)
    st = v.stats()
    assert st["exit_reason"].startswith("idle") and st["lockstep_steps"] == 3
    assert st["stalls"] == 0


# ------------------------------------------------------------------ realtime
def test_realtime_subprocess_stops_gracefully_on_sigterm(controller):
    port = free_udp_port()
    cmd = dfav_sim_command() + ["run", "--clock", "realtime", "--bind", f"127.0.0.1:{port}",
                                "--peer", f"127.0.0.1:{controller.addr[1]}"]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    try:
        deadline = time.monotonic() + 15.0
        while not controller.of_type("HEARTBEAT") and time.monotonic() < deadline:
            controller.recv(0.2)
        assert controller.of_type("HEARTBEAT"), "no heartbeat from the realtime vehicle"
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, err
    stats = json.loads(out.split("dfav-sim stats: ", 1)[1])
    assert stats["exit_reason"] == "stopped" and stats["clock"] == "realtime"
    assert stats["sent"]["HEARTBEAT"] >= 1


def test_realtime_runs_and_sends_heartbeats(controller):
    # Realtime: vehicle time never runs ahead of the wall clock. Checked per message, one
    # sided (a loaded machine only makes the vehicle lag): every IMU stamp received is at
    # most the wall time since before the vehicle started. No duration is asserted.
    t0 = time.monotonic()
    ahead: list[tuple[float, float]] = []
    with running_vehicle(controller, clock="realtime", max_sim_time_s=1.5) as v:
        deadline = t0 + 60.0          # bounds a hang only
        sent = False
        done = False
        while time.monotonic() < deadline and not done:
            msgs = controller.recv(0.2)
            wall_s = time.monotonic() - t0
            for m in msgs:
                if m.get_type() == "HIGHRES_IMU":
                    if m.time_usec * 1e-6 > wall_s:
                        ahead.append((m.time_usec * 1e-6, wall_s))
                    done = done or m.time_usec >= 1_500_000
            if msgs and not sent:
                controller.send_actuators(v.address, 0, HOVER, flags=0)
                sent = True
        assert done, "no IMU sample at t = 1.5 s"
        assert wait_until(lambda: v.stats()["exit_reason"] != "", 30.0)
    st = v.stats()
    assert ahead == [], ahead[:5]
    assert st["sim_time_s"] == pytest.approx(1.5)
    assert st["actuators_accepted"] == 1 and st["armed"]
    hbs = controller.of_type("HEARTBEAT")
    assert len(hbs) == 2 and all(h.base_mode & m2.MAV_MODE_FLAG_SAFETY_ARMED for h in hbs[1:])
    assert abs(len(controller.of_type("HIGHRES_IMU")) - 151) <= 1
    pos = controller.of_type("LOCAL_POSITION_NED")[-1]
    assert abs(pos.z + 50.0) < 0.05


def test_a_lockstep_controller_of_a_realtime_vehicle_is_said_and_counted(controller, caplog):
    # A controller on another clock: a realtime vehicle does not wait for a lockstep one
    # (docs/controller.md, "The step in realtime"). It still flies its commands.
    with caplog.at_level(logging.WARNING, logger="sim_bridge.vehicle"), \
            running_vehicle(controller, clock="realtime", max_sim_time_s=60.0) as v:
        assert wait_until(lambda: any(m.get_type() == "HIGHRES_IMU"
                                      for m in controller.recv(0.1)), 30.0)
        for flags in (HIL_FLAG_LOCKSTEP, HIL_FLAG_LOCKSTEP, 0):
            controller.send_actuators(v.address, 0, HOVER, flags=flags)
        assert wait_until(lambda: v.stats()["actuators_accepted"] == 3, 30.0)
        st = v.stats()
    assert st["lockstep_controller_commands"] == 2
    said = [r.getMessage() for r in caplog.records if "runs in lockstep" in r.getMessage()]
    assert len(said) == 1 and "--clock realtime" in said[0], said


# ----------------------------------------------------------- configuration
def test_toml_and_command_line_override(tmp_path):
    f = tmp_path / "scenario.toml"
    f.write_text('case = 2\nseed = 7\nclock = "realtime"\nrate-imu = 200\n'
                 'peer = "127.0.0.1:15000"\nexit_when_idle = true\nfault_time = 4\n'
                 '[sensors]\ngyro_noise_rad_s = 0.01\n')
    args = cli.build_parser().parse_args(
        ["run", "--config", str(f), "--seed", "9", "--clock", "lockstep", "--no-noise"])
    opts = cli.resolve_run_options(args)
    assert opts["case"] == 2 and opts["seed"] == 9 and opts["clock"] == "lockstep"
    assert opts["rate_imu"] == 200.0 and opts["peer"] == ("127.0.0.1", 15000)
    assert opts["exit_when_idle"] is True and opts["noise"] is False
    assert opts["bind"] == ("127.0.0.1", 14560) and opts["fault_time"] == 4.0
    vc, pc, sc = cli.build_run_configs(opts)
    assert vc.clock == "lockstep" and vc.rate_highres_imu_hz == 200.0
    assert vc.peer == ("127.0.0.1", 15000) and vc.hover_z_ned_m == -50.0
    assert pc.seed == 9 and pc.wind.dryden is not None and pc.fault is None
    assert sc.seed == 9 and sc.gyro_noise_rad_s == 0.01 and sc.accel_noise_m_s2 == 0.0
    args = cli.build_parser().parse_args(["run", "--config", str(f), "--peer", "auto",
                                          "--case", "3"])
    vc, pc, _ = cli.build_run_configs(cli.resolve_run_options(args))
    assert vc.peer is None and vc.learn_peer and pc.fault is not None
    assert pc.fault.time_s == 4.0


@pytest.mark.parametrize("text, match", [
    ("bogus = 1\n", "unknown key 'bogus'"),
    ("[sensors]\ngyro = 1.0\n", r"unknown key\(s\) \['gyro'\] in \[sensors\]"),
    ('seed = "seven"\n', "'seed' must be int"),
    ("bind = \"localhost\"\n", "host:port"),
    ("case = 7\n", "case must be one of"),
    ("clock = \"fast\"\n", "clock must be one of"),
    ("period = 0.033\n", "multiple of the plant step"),
    ("rate_imu = 30\n", "HIGHRES_IMU sample at every period end"),
    ("case = [\n", "invalid TOML"),
])
def test_bad_config_is_a_clear_error(tmp_path, capsys, text, match):
    f = tmp_path / "bad.toml"
    f.write_text(text)
    assert cli.main(["run", "--config", str(f), "--bind", "127.0.0.1:0"]) == 2
    assert "dfav-sim run:" in capsys.readouterr().err
    with pytest.raises(ValueError, match=match):
        opts = cli.resolve_run_options(cli.build_parser().parse_args(
            ["run", "--config", str(f)]))
        VirtualVehicle(*cli.build_run_configs(opts))
