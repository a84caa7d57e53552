"""The processes of a flight on loopback, in one place: the command lines of the virtual
vehicle, the daemon and the external learner (:func:`sim_command`, :func:`daemon_command`,
:func:`learner_command`), a group of logged child processes that stops as one
(:class:`ProcessGroup`), and :class:`Stack`, one vehicle + daemon with an optional passive
lockstep tap between them (:class:`LockstepTap`: forwards every datagram, then stamps
triggers and answers). The demo, integration tests, benches and soaks start flights here.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import select
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path

os.environ["MAVLINK20"] = "1"

from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

from dfav_fc.adapters.sched import request_fifo  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
MSG_ID_HIGHRES_IMU = mavlink2.MAVLINK_MSG_ID_HIGHRES_IMU
MSG_ID_HIL_ACTUATOR_CONTROLS = mavlink2.MAVLINK_MSG_ID_HIL_ACTUATOR_CONTROLS
MSG_ID_LOCAL_POSITION_NED = mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED
HOME_ALT_AMSL_M = 488.0


def free_udp_port(kind: int = socket.SOCK_DGRAM) -> int:
    """A loopback port the kernel just handed out (bind to 0, read it, release it), UDP or
    (``socket.SOCK_STREAM``) TCP: for a child process that binds it itself."""
    return free_udp_ports(1, kind)[0]


def free_tcp_port() -> int:
    return free_udp_port(socket.SOCK_STREAM)


def free_udp_ports(n: int, kind: int = socket.SOCK_DGRAM) -> list[int]:
    """``n`` distinct loopback ports: each socket is held until all are bound. Released one
    at a time, the kernel may hand the same port out twice: a vehicle bind and a ground
    bind once collided that way ("cannot bind: Address already in use")."""
    with contextlib.ExitStack() as held:
        ports = []
        for _ in range(n):
            s = held.enter_context(socket.socket(socket.AF_INET, kind))
            s.bind(("127.0.0.1", 0))
            ports.append(s.getsockname()[1])
        return ports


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

    ``hold_triggers_after_us`` (None: off) is a leash on lockstep vehicle time: a trigger
    stamped later is held in the tap until the leash is let out. A test whose ground client
    streams setpoints lets it out after each one, so vehicle time (in which the daemon's
    offboard timeout runs) can never outrun a client that a busy machine slows down.
    """

    def __init__(self, daemon_addr: tuple[str, int], period_us: int = 50_000,
                 rt_priority: int = 0) -> None:
        self.daemon_addr = daemon_addr
        self.period_us = period_us
        # The relay is in every lockstep period's chain (trigger in, answer out): under
        # SCHED_FIFO its wake-ups do not wait behind the learner's worker (bench link).
        self.rt_priority = int(rt_priority)
        self.scheduling: dict | None = None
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
        # Set once a vehicle position reached the daemon; an answer after it (``actuators``
        # beyond ``answers_before_position``) says the daemon has the vehicle's state.
        self.position_forwarded = threading.Event()
        self.answers_before_position = 0
        self.hold_triggers_after_us: int | None = None
        self.newest_trigger_us: int | None = None
        self.held_triggers = 0
        self._held: list[tuple[int, bytes]] = []
        # Set to {} (before start) to keep the first controls answered per stamp (tests).
        self.controls: dict[int, tuple[float, ...]] | None = None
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
        self.scheduling = request_fifo(self.rt_priority).as_dict()
        socks = [self.vehicle_side, self.daemon_side]
        while not self._stop.is_set():
            self._release_held()
            try:
                ready, _, _ = select.select(socks, [], [], 0.002 if self._held else 0.05)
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
        trigger = None
        if mid == MSG_ID_HIGHRES_IMU and len(data) >= 18:
            t_us = int.from_bytes(data[10:18], "little")   # time_usec: first payload field
            if t_us % self.period_us == 0:
                trigger = t_us
        leash = self.hold_triggers_after_us
        if trigger is not None and (self._held or (leash is not None and trigger > leash)):
            self._held.append((trigger, data))              # in order, behind the leash
            self.held_triggers += 1
            return
        self._forward(data, trigger, t_in)

    def _forward(self, data: bytes, trigger: int | None, t_in: int) -> None:
        with contextlib.suppress(OSError):
            self.daemon_side.sendto(data, self.daemon_addr)
        t_out = time.perf_counter_ns()
        if not self.position_forwarded.is_set() and _msgid(data) == MSG_ID_LOCAL_POSITION_NED:
            self.answers_before_position = self.actuators
            self.position_forwarded.set()
        if len(self.hop_ns) < 100_000:
            self.hop_ns.append(t_out - t_in)
        if trigger is not None:
            with self._lock:
                self.trigger_ns.setdefault(trigger, t_in)
            self.newest_trigger_us = max(trigger, self.newest_trigger_us or 0)

    def _release_held(self) -> None:
        leash = self.hold_triggers_after_us
        while self._held and (leash is None or self._held[0][0] <= leash):
            trigger, data = self._held.pop(0)
            self._forward(data, trigger, time.perf_counter_ns())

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
                if self.controls is not None:
                    self.controls.setdefault(int(m.time_usec), tuple(m.controls))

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


# ---------------------------------------------------------------------- command lines
def _cmd(module: str) -> list[str]:
    return [sys.executable, "-m", module]


def _addr(a: tuple[str, int]) -> str:
    return f"{a[0]}:{a[1]}"


def sim_command(bind: tuple[str, int], peer: tuple[str, int], *extra: str,
                clock: str = "lockstep") -> list[str]:
    """``dfav-sim run`` on ``bind`` talking to the daemon at ``peer``, on the ground."""
    return _cmd("sim_bridge.cli") + ["run", "--clock", clock, "--start", "ground",
                                     "--bind", _addr(bind), "--peer", _addr(peer), *extra]


def daemon_command(vehicle_bind: tuple[str, int], vehicle: tuple[str, int],
                   ground_bind: tuple[str, int], *extra: str) -> list[str]:
    """``dfav-fc run`` with its vehicle and ground links."""
    return _cmd("dfav_fc.cli") + ["run", "--vehicle-bind", _addr(vehicle_bind),
                                  "--vehicle", _addr(vehicle), "--ground-bind",
                                  _addr(ground_bind), *extra]


def learner_command(vehicle_id: str, zenoh_port: int, *extra: str) -> list[str]:
    """``dfav-fc learner`` for ``vehicle_id`` on the loopback hub at ``zenoh_port``."""
    return _cmd("dfav_fc.cli") + ["learner", "--vehicle-id", vehicle_id, "--zenoh-connect",
                                  f"tcp/127.0.0.1:{int(zenoh_port)}", *extra]


class ProcessGroup:
    """Child processes with their output in ``log_dir/<name>.log``, each in its own process
    group, stopped together: SIGINT, then SIGKILL after ``grace_s``."""

    def __init__(self, log_dir: Path) -> None:
        self.log_dir = Path(log_dir)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.procs: list[subprocess.Popen] = []
        self._logs: list = []

    def spawn(self, name: str, cmd: list[str]) -> subprocess.Popen:
        log = open(self.log_dir / f"{name}.log", "w")  # noqa: SIM115 (closed in stop)
        p = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT,
                             start_new_session=True)
        self.procs.append(p)
        self._logs.append(log)
        return p

    def stop(self, grace_s: float = 3.0) -> float:
        """Stop every child; the seconds it took."""
        t0 = time.monotonic()
        for p in self.procs:
            if p.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p.pid, signal.SIGINT)
        deadline = t0 + grace_s
        for p in self.procs:
            try:
                p.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p.pid, signal.SIGKILL)
                p.wait()
        for log in self._logs:
            log.close()
        return time.monotonic() - t0


class Stack:
    """dfav-fc + tap + dfav-sim on free loopback ports; ``stop()`` returns both stats."""

    def __init__(self, daemon_args: tuple[str, ...] = (), sim_args: tuple[str, ...] = (),
                 cwd: Path = REPO, period_us: int = 50_000, ready_timeout_s: float = 180.0,
                 with_tap: bool = True, tap_rt_priority: int = 0,
                 clock: str = "lockstep") -> None:
        """``clock``: both processes' (a lockstep daemon flying a realtime vehicle waits for
        its learner while the vehicle flies on: docs/controller.md)."""
        if clock not in ("lockstep", "realtime"):
            raise ValueError(f"clock must be 'lockstep' or 'realtime', got {clock!r}")
        self.ground_port, self.daemon_vehicle_port, self.sim_port = free_udp_ports(3)
        self.tap = LockstepTap(("127.0.0.1", self.daemon_vehicle_port), period_us,
                               tap_rt_priority) if with_tap else None
        vehicle_addr = self.tap.daemon_facing if self.tap else ("127.0.0.1", self.sim_port)
        sim_peer = self.tap.vehicle_facing if self.tap else ("127.0.0.1",
                                                            self.daemon_vehicle_port)
        # Off the Zenoh bus unless asked: daemons of concurrent or consecutive tests would
        # otherwise share the default hub port and each other's topics.
        wants_bus = any(a.startswith("--zenoh") or a in ("--learner", "--registry",
                                                          "--vehicle-id")
                        for a in daemon_args)
        self.daemon_cmd = daemon_command(("127.0.0.1", self.daemon_vehicle_port), vehicle_addr,
                                         self.ground_addr, "--clock", clock, *daemon_args,
                                         *([] if wants_bus else ["--no-bus"]))
        # The nominal vehicle (case 0) unless ``sim_args`` ask for another (the last flag
        # wins): what the integration tests and the link bench were written against.
        self.sim_cmd = sim_command(("127.0.0.1", self.sim_port), sim_peer, "--case", "0",
                                   "--log-level", "warning", *sim_args, clock=clock)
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
        if self.tap is not None:
            self._wait_for_the_vehicle(t_end)
        return self

    def _wait_for_the_vehicle(self, t_end: float) -> None:
        """Return once the daemon has the vehicle's state (a position forwarded, a trigger
        answered), so a client never meets a daemon that is up but has no vehicle yet: on a
        busy machine the simulator's start (imports, trim) can take seconds."""
        assert self.tap is not None and self.sim is not None
        tap = self.tap
        while time.monotonic() < t_end:
            if tap.position_forwarded.is_set() and tap.actuators > tap.answers_before_position:
                return
            if self.sim.poll() is not None or (self.daemon and self.daemon.poll() is not None):
                break
            time.sleep(0.02)
        self.stop()
        raise RuntimeError(f"dfav-sim and dfav-fc did not connect: {self.logs()[-2000:]}")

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

