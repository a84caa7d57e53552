"""``dfav-fc bench link``: sensor-in to actuator-out latency and lockstep speed over real UDP.

Both processes run for real on loopback (``dfav-sim run --clock lockstep --start ground`` and
``dfav-fc run``) with a passive tap between them: a UDP relay that forwards every datagram
first and only then looks at it. The tap stamps (``time.perf_counter_ns``) each trigger
HIGHRES_IMU arriving from the vehicle and the HIL_ACTUATOR_CONTROLS answering it, so

* ``latency_*_ms`` = trigger seen at the tap -> its answer seen at the tap: the daemon's
  whole path (parse, estimate, commander, MPC step, encode) plus two loopback hops through
  the tap (a few tens of microseconds each, measured as ``relay_hop_us_median``);
* ``lockstep_realtime_factor`` = vehicle seconds per wall second while armed.

A pymavlink ground client arms, takes off to 2.5 m and hovers while it measures.

    dfav-fc bench link [--json] [--duration S] [--controller KIND]

The pieces (:class:`Stack`, :class:`LockstepTap`, :class:`GroundClient`) are also what the
integration tests use, so the bench measures the same path the tests check.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import select
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

os.environ["MAVLINK20"] = "1"

from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

from dfav_fc.adapters.mavlink_link import signing_timestamp_now  # noqa: E402
from dfav_fc.core.kinds import NAMES as KIND_NAMES  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
MSG_ID_HIGHRES_IMU = mavlink2.MAVLINK_MSG_ID_HIGHRES_IMU
MSG_ID_HIL_ACTUATOR_CONTROLS = mavlink2.MAVLINK_MSG_ID_HIL_ACTUATOR_CONTROLS
HOME_ALT_AMSL_M = 488.0


def free_udp_port() -> int:
    """A port the kernel just handed out (bind to 0, read it, release it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _msgid(buf: bytes) -> int | None:
    if len(buf) >= 10 and buf[0] == 0xFD:
        return buf[7] | (buf[8] << 8) | (buf[9] << 16)
    if len(buf) >= 6 and buf[0] == 0xFE:
        return buf[5]
    return None


# ---------------------------------------------------------------------- the tap
class LockstepTap:
    """UDP relay vehicle <-> daemon that timestamps triggers and answers (see module doc).

    ``drop_to_daemon(msgid) -> bool`` drops vehicle datagrams (e.g. to cut the position
    stream); :meth:`inject_to_daemon` sends bytes to the daemon from the vehicle-side address
    the daemon trusts. Every actuator message is decoded and checked: finite, fan in [0, 1],
    the other channels in [-1, 1].
    """

    def __init__(self, daemon_addr: tuple[str, int], period_us: int = 50_000) -> None:
        self.daemon_addr = daemon_addr
        self.period_us = period_us
        self.vehicle_side = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.vehicle_side.bind(("127.0.0.1", 0))
        self.daemon_side = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.daemon_side.bind(("127.0.0.1", 0))
        for s in (self.vehicle_side, self.daemon_side):
            with contextlib.suppress(OSError):
                s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
            s.setblocking(False)
        self.vehicle_addr: tuple[str, int] | None = None
        self.drop_to_daemon: Callable[[int | None], bool] | None = None
        self.trigger_ns: dict[int, int] = {}
        self.answer_ns: dict[int, int] = {}
        self.answer_armed: dict[int, bool] = {}
        self.hop_ns: list[int] = []
        self.actuators = 0
        self.actuator_violations: list[str] = []
        self.channel_min = [math.inf] * 16
        self.channel_max = [-math.inf] * 16
        self.dropped = 0
        self._parser = mavlink2.MAVLink(None)
        self._parser.robust_parsing = True
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="lockstep-tap", daemon=True)
        self._lock = threading.Lock()

    @property
    def vehicle_facing(self) -> tuple[str, int]:
        """Give this to the vehicle as its peer."""
        return self.vehicle_side.getsockname()[:2]

    @property
    def daemon_facing(self) -> tuple[str, int]:
        """Give this to the daemon as the vehicle's address."""
        return self.daemon_side.getsockname()[:2]

    def start(self) -> LockstepTap:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        self.vehicle_side.close()
        self.daemon_side.close()

    def inject_to_daemon(self, data: bytes) -> None:
        with contextlib.suppress(OSError):
            self.daemon_side.sendto(data, self.daemon_addr)

    def _run(self) -> None:
        socks = [self.vehicle_side, self.daemon_side]
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select(socks, [], [], 0.05)
            except (OSError, ValueError):
                return
            for s in ready:
                for _ in range(256):
                    try:
                        data, addr = s.recvfrom(65535)
                    except OSError:   # empty (BlockingIOError) or an ICMP error
                        break
                    t_in = time.perf_counter_ns()
                    if s is self.vehicle_side:
                        self._from_vehicle(data, addr, t_in)
                    else:
                        self._from_daemon(data, t_in)

    def _from_vehicle(self, data: bytes, addr: tuple[str, int], t_in: int) -> None:
        self.vehicle_addr = addr
        mid = _msgid(data)
        if self.drop_to_daemon is not None and self.drop_to_daemon(mid):
            self.dropped += 1
            return
        with contextlib.suppress(OSError):
            self.daemon_side.sendto(data, self.daemon_addr)
        t_out = time.perf_counter_ns()
        if len(self.hop_ns) < 100_000:
            self.hop_ns.append(t_out - t_in)
        if mid == MSG_ID_HIGHRES_IMU and len(data) >= 18:
            t_us = int.from_bytes(data[10:18], "little")   # time_usec: first payload field
            if t_us % self.period_us == 0:
                with self._lock:
                    self.trigger_ns.setdefault(t_us, t_in)

    def _from_daemon(self, data: bytes, t_in: int) -> None:
        if self.vehicle_addr is not None:
            with contextlib.suppress(OSError):
                self.vehicle_side.sendto(data, self.vehicle_addr)
        if _msgid(data) != MSG_ID_HIL_ACTUATOR_CONTROLS:
            return
        p = self._parser
        p.buf, p.buf_index = bytearray(), 0
        try:
            msgs = p.parse_buffer(data) or []
        except Exception:   # noqa: BLE001 - a tool: count nothing, just skip
            msgs = []
        for m in msgs:
            if m.get_type() != "HIL_ACTUATOR_CONTROLS":
                continue
            self.actuators += 1
            armed = bool(int(m.mode) & 128)
            for i, v in enumerate(m.controls):
                lo = 0.0 if i == 0 else -1.0
                if not (math.isfinite(v) and lo - 1e-6 <= v <= 1.0 + 1e-6):
                    self.actuator_violations.append(f"t={m.time_usec} controls[{i}]={v}")
                elif not armed and v != 0.0:
                    self.actuator_violations.append(f"disarmed but controls[{i}]={v}")
                else:
                    self.channel_min[i] = min(self.channel_min[i], v)
                    self.channel_max[i] = max(self.channel_max[i], v)
            with self._lock:
                self.answer_ns.setdefault(int(m.time_usec), t_in)
                self.answer_armed.setdefault(int(m.time_usec), armed)

    def latencies_ms(self, armed_only: bool = True) -> list[float]:
        with self._lock:
            return [(self.answer_ns[t] - t0) * 1e-6 for t, t0 in self.trigger_ns.items()
                    if t in self.answer_ns and (self.answer_armed.get(t) or not armed_only)]

    def realtime_factor(self, armed_only: bool = True) -> float:
        with self._lock:
            ts = sorted(t for t in self.trigger_ns if t in self.answer_ns
                        and (self.answer_armed.get(t) or not armed_only))
            if len(ts) < 2:
                return math.nan
            wall = (self.trigger_ns[ts[-1]] - self.trigger_ns[ts[0]]) * 1e-9
        return (ts[-1] - ts[0]) * 1e-6 / wall if wall > 0 else math.nan


# ---------------------------------------------------------------------- ground client
class GroundClient:
    """A minimal pymavlink ground station on its own UDP socket (optionally signing)."""

    def __init__(self, daemon_addr: tuple[str, int], sysid: int = 255, compid: int = 190,
                 signing_key: bytes | None = None, target_system: int = 1) -> None:
        self.daemon_addr = daemon_addr
        self.target_system = target_system
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        if signing_key is not None:
            self.mav.signing.secret_key = signing_key
            self.mav.signing.link_id = 1
            self.mav.signing.sign_outgoing = True
            self.mav.signing.timestamp = signing_timestamp_now()
        self.parser = mavlink2.MAVLink(None)
        self.parser.robust_parsing = True
        self.log: list[mavlink2.MAVLink_message] = []
        self.statustexts: list[str] = []
        self._chunks: dict[int, list[str]] = {}
        self.last: dict[str, mavlink2.MAVLink_message] = {}
        self._last_hb = 0.0

    def close(self) -> None:
        self.sock.close()

    def send(self, msg: mavlink2.MAVLink_message) -> bytes:
        if self.mav.signing.sign_outgoing:
            self.mav.signing.timestamp = max(self.mav.signing.timestamp, signing_timestamp_now())
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        self.send_raw(buf)
        return buf

    def send_raw(self, buf: bytes) -> None:
        self.sock.sendto(buf, self.daemon_addr)

    def heartbeat(self) -> None:
        self.send(self.mav.heartbeat_encode(mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID,
                                            0, 0, mavlink2.MAV_STATE_ACTIVE))
        self._last_hb = time.monotonic()

    def poll(self, timeout_s: float = 0.0) -> list[mavlink2.MAVLink_message]:
        if time.monotonic() - self._last_hb > 0.5:
            self.heartbeat()
        out = []
        ready, _, _ = select.select([self.sock], [], [], timeout_s)
        if not ready:
            return out
        while True:
            try:
                data, _ = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            p = self.parser
            p.buf, p.buf_index = bytearray(), 0
            for m in p.parse_buffer(data) or []:
                if m.get_type() == "BAD_DATA":
                    continue
                out.append(m)
                self.last[m.get_type()] = m
                if m.get_type() == "STATUSTEXT":
                    self._statustext(m)
        self.log.extend(out)
        if len(self.log) > 20000:
            del self.log[:10000]
        return out

    def _statustext(self, m: mavlink2.MAVLink_message) -> None:
        """Reassemble chunked STATUSTEXT (id != 0; the last chunk is shorter than 50)."""
        text = m.text if isinstance(m.text, str) else m.text.decode("utf-8", "replace")
        ident = int(getattr(m, "id", 0))
        if ident == 0:
            self.statustexts.append(text)
            return
        parts = self._chunks.setdefault(ident, [])
        parts.append(text)
        if len(text.encode("utf-8")) < 50 or len(parts) >= 8:
            self.statustexts.append("".join(self._chunks.pop(ident)))

    def mark(self) -> int:
        """A position in the STATUSTEXT history, for :meth:`wait_text`'s ``since``."""
        return len(self.statustexts)

    def wait_text(self, fragment: str, timeout_s: float, since: int | None = None) -> str | None:
        """Wait for a (reassembled) STATUSTEXT containing fragment, received after ``since``
        (default: now); None on timeout."""
        t_end = time.monotonic() + timeout_s
        seen = len(self.statustexts) if since is None else since
        while True:
            for text in self.statustexts[seen:]:
                if fragment in text:
                    return text
            seen = len(self.statustexts)
            if time.monotonic() >= t_end:
                return None
            self.poll(0.1)

    def wait_for(self, pred: Callable[[mavlink2.MAVLink_message], bool], timeout_s: float
                 ) -> mavlink2.MAVLink_message | None:
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end:
            for m in self.poll(min(0.1, max(0.0, t_end - time.monotonic()))):
                if pred(m):
                    return m
        return None

    def command_encode(self, command: int, *params: float) -> mavlink2.MAVLink_message:
        p = list(params) + [0.0] * (7 - len(params))
        return self.mav.command_long_encode(self.target_system, 1, command, 0, *p)

    def command(self, command: int, *params: float, timeout_s: float = 3.0) -> int | None:
        """Send COMMAND_LONG, return its COMMAND_ACK result (None: no ACK)."""
        self.send(self.command_encode(command, *params))
        ack = self.wait_for(lambda m: m.get_type() == "COMMAND_ACK" and m.command == command,
                            timeout_s)
        return None if ack is None else int(ack.result)

    def wait_position(self, target: tuple[float, float, float], tol_m: float, timeout_s: float,
                      settle_s: float = 0.0) -> tuple[bool, tuple[float, float, float] | None]:
        """Wait until LOCAL_POSITION_NED stays within tol of target for settle_s (wall)."""
        t_end = time.monotonic() + timeout_s
        inside_since = None
        last = None
        while time.monotonic() < t_end:
            for m in self.poll(0.1):
                if m.get_type() != "LOCAL_POSITION_NED":
                    continue
                last = (m.x, m.y, m.z)
                if math.dist(last, target) < tol_m:
                    inside_since = inside_since or time.monotonic()
                    if time.monotonic() - inside_since >= settle_s:
                        return True, last
                else:
                    inside_since = None
        return False, last


# ---------------------------------------------------------------------- processes
def _cmd(module: str) -> list[str]:
    return [sys.executable, "-m", module]


class Stack:
    """dfav-fc + tap + dfav-sim on free loopback ports; ``stop()`` returns both stats."""

    def __init__(self, daemon_args: tuple[str, ...] = (), sim_args: tuple[str, ...] = (),
                 cwd: Path = REPO, period_us: int = 50_000, ready_timeout_s: float = 180.0,
                 with_tap: bool = True) -> None:
        self.ground_port = free_udp_port()
        self.daemon_vehicle_port = free_udp_port()
        self.sim_port = free_udp_port()
        self.tap = LockstepTap(("127.0.0.1", self.daemon_vehicle_port), period_us) \
            if with_tap else None
        vehicle_addr = self.tap.daemon_facing if self.tap else ("127.0.0.1", self.sim_port)
        sim_peer = self.tap.vehicle_facing if self.tap else ("127.0.0.1",
                                                            self.daemon_vehicle_port)
        # Off the Zenoh bus unless asked: daemons of concurrent or consecutive tests would
        # otherwise share the default hub port and each other's topics.
        wants_bus = any(a.startswith("--zenoh") or a in ("--learner", "--registry",
                                                          "--vehicle-id")
                        for a in daemon_args)
        self.daemon_cmd = _cmd("dfav_fc.cli") + [
            "run", "--vehicle-bind", f"127.0.0.1:{self.daemon_vehicle_port}",
            "--vehicle", f"{vehicle_addr[0]}:{vehicle_addr[1]}",
            "--ground-bind", f"127.0.0.1:{self.ground_port}", *daemon_args,
            *([] if wants_bus else ["--no-bus"])]
        self.sim_cmd = _cmd("sim_bridge.cli") + [
            "run", "--clock", "lockstep", "--start", "ground", "--bind",
            f"127.0.0.1:{self.sim_port}", "--peer", f"{sim_peer[0]}:{sim_peer[1]}",
            "--log-level", "warning", *sim_args]
        self.cwd = cwd
        self.log_dir = Path(tempfile.mkdtemp(prefix="dfav-stack-"))
        self.ready_timeout_s = ready_timeout_s
        self.daemon: subprocess.Popen | None = None
        self.sim: subprocess.Popen | None = None
        self.daemon_out = ""
        self.sim_out = ""
        self.ready_line = ""

    @property
    def ground_addr(self) -> tuple[str, int]:
        return ("127.0.0.1", self.ground_port)

    def start(self) -> Stack:
        # stderr (logs) to files: a full pipe would block the process that writes to it
        self._daemon_err = open(self.log_dir / "dfav-fc.err", "w")   # noqa: SIM115
        self._sim_err = open(self.log_dir / "dfav-sim.err", "w")     # noqa: SIM115
        self.daemon = subprocess.Popen(self.daemon_cmd, cwd=self.cwd, stdout=subprocess.PIPE,
                                       stderr=self._daemon_err, text=True)
        t_end = time.monotonic() + self.ready_timeout_s
        assert self.daemon.stdout is not None
        while time.monotonic() < t_end:
            line = self.daemon.stdout.readline()
            if not line:
                break
            if "ready" in line:
                self.ready_line = line.strip()
                break
        if not self.ready_line:
            self.stop()
            raise RuntimeError(f"dfav-fc did not get ready: {self.daemon_out}")
        if self.tap is not None:
            self.tap.start()
        self.sim = subprocess.Popen(self.sim_cmd, cwd=self.cwd, stdout=subprocess.PIPE,
                                    stderr=self._sim_err, text=True)
        return self

    def __enter__(self) -> Stack:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def stop_sim(self) -> dict:
        if self.sim is None:
            return {}
        if self.sim.poll() is None:
            self.sim.send_signal(signal.SIGTERM)
        try:
            out, _ = self.sim.communicate(timeout=20)
        except subprocess.TimeoutExpired:
            self.sim.kill()
            out, _ = self.sim.communicate()
        self.sim_out = out
        self.sim_returncode = self.sim.returncode
        self.sim = None
        return _stats_line(out, "dfav-sim stats: ")

    def stop(self) -> tuple[dict, dict]:
        vehicle = self.stop_sim()
        daemon: dict = {}
        if self.daemon is not None:
            if self.daemon.poll() is None:
                self.daemon.send_signal(signal.SIGTERM)
            try:
                out, _ = self.daemon.communicate(timeout=20)
            except subprocess.TimeoutExpired:
                self.daemon.kill()
                out, _ = self.daemon.communicate()
            self.daemon_out = out
            self.daemon_returncode = self.daemon.returncode
            self.daemon = None
            daemon = _stats_line(out, "dfav-fc stats: ")
        if self.tap is not None and self.tap._thread.is_alive():
            self.tap.stop()
        for f in (getattr(self, "_daemon_err", None), getattr(self, "_sim_err", None)):
            if f is not None and not f.closed:
                f.close()
        self._logs = self.logs()
        shutil.rmtree(self.log_dir, ignore_errors=True)
        self.daemon_stats, self.vehicle_stats = daemon, vehicle
        return daemon, vehicle

    def logs(self) -> str:
        """The stderr of both processes (for assertion messages; kept after stop())."""
        if getattr(self, "_logs", None) is not None:
            return self._logs
        out = []
        for name in ("dfav-fc.err", "dfav-sim.err"):
            path = self.log_dir / name
            if path.exists():
                out.append(f"--- {name}\n{path.read_text()[-4000:]}")
        return "\n".join(out)


def _stats_line(out: str, prefix: str) -> dict:
    for line in reversed(out.splitlines()):
        if line.startswith(prefix):
            return json.loads(line[len(prefix):])
    return {}


def arm_and_take_off(gcs: GroundClient, alt_m: float = 2.5, timeout_s: float = 60.0) -> None:
    """Wait for the daemon's state, arm, take off and wait until it holds at alt_m."""
    if gcs.wait_for(lambda m: m.get_type() == "LOCAL_POSITION_NED", timeout_s) is None:
        raise RuntimeError("no LOCAL_POSITION_NED from the daemon")
    mark = gcs.mark()
    if gcs.command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1) != mavlink2.MAV_RESULT_ACCEPTED:
        raise RuntimeError(f"arming refused: {gcs.statustexts[-3:]}")
    r = gcs.command(mavlink2.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan,
                    HOME_ALT_AMSL_M + alt_m)
    if r != mavlink2.MAV_RESULT_ACCEPTED:
        raise RuntimeError(f"takeoff refused: {gcs.statustexts[-3:]}")
    if gcs.wait_text("takeoff complete", timeout_s, since=mark) is None:
        raise RuntimeError("takeoff did not complete")


# ---------------------------------------------------------------------- bench
def run_bench(duration_s: float = 10.0, controller: str = "proposed") -> dict[str, Any]:
    stack = Stack(daemon_args=("--controller", controller, "--log-level", "warning"))
    t0 = time.monotonic()
    stack.start()
    startup_s = time.monotonic() - t0
    gcs = GroundClient(stack.ground_addr)
    try:
        gcs.heartbeat()
        arm_and_take_off(gcs)
        assert stack.tap is not None
        n0 = len(stack.tap.latencies_ms())
        t_end = time.monotonic() + duration_s
        while time.monotonic() < t_end:
            gcs.poll(0.1)
        lat = stack.tap.latencies_ms()[n0:]
        factor = stack.tap.realtime_factor()
        hop_us = statistics.median(stack.tap.hop_ns) * 1e-3 if stack.tap.hop_ns else math.nan
        violations = len(stack.tap.actuator_violations)
    finally:
        gcs.close()
        daemon, vehicle = stack.stop()
    if not lat:
        raise RuntimeError("no armed lockstep steps were measured")
    lat_sorted = sorted(lat)
    p99 = lat_sorted[min(len(lat_sorted) - 1, int(math.ceil(0.99 * len(lat_sorted))) - 1)]
    return {
        "latency_median_ms": round(statistics.median(lat), 3),
        "latency_p99_ms": round(p99, 3),
        "latency_max_ms": round(max(lat), 3),
        "lockstep_realtime_factor": round(factor, 2),
        "steps_measured": len(lat),
        "relay_hop_us_median": round(hop_us, 1),
        "daemon_step_compute_ms_median": daemon.get("step_compute_ms_median"),
        "daemon_step_compute_ms_p99": daemon.get("step_compute_ms_p99"),
        "controller": controller,
        "controller_modes": daemon.get("controller_modes"),
        "vehicle_lockstep_steps": vehicle.get("lockstep_steps"),
        "vehicle_actuators_rejected": vehicle.get("actuators_rejected"),
        "vehicle_stalls": vehicle.get("stalls"),
        "actuator_violations_at_tap": violations,
        "startup_s": round(startup_s, 2),
        "measured_wall_s": duration_s,
    }


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.add_argument("--duration", type=float, default=10.0,
                   help="wall seconds of armed hover to measure (default 10)")
    p.add_argument("--controller", default="proposed", choices=list(KIND_NAMES))


def main(args: argparse.Namespace) -> int:
    try:
        res = run_bench(args.duration, args.controller)
    except (RuntimeError, OSError) as exc:
        print(f"dfav-fc bench link: {exc}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(res, indent=2))
    else:
        for k, v in res.items():
            print(f"{k:32s} {v}")
    return 0


if __name__ == "__main__":
    _p = argparse.ArgumentParser(prog="dfav-fc bench link")
    add_arguments(_p)
    sys.exit(main(_p.parse_args()))
