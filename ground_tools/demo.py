"""``dfav-gcs demo``: the whole system on loopback, one command.

Starts the virtual vehicle (Case 3 with the wing fault by default, lockstep), the daemon
with its learner thread and the Rerun viewer (a window when a display exists, otherwise a
``.rrd`` recording), arms, flies the feasible helix through the named-trajectory command,
prints a tracking summary and where the recording is, and stops every process it started,
also on Ctrl-C. ``--vehicles N`` starts N vehicle/daemon pairs with their own MAVLink ports
and Zenoh namespaces; the viewer shows all of them.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dfav_fc import schema
from dfav_fc.adapters.sched import DEPLOYMENT_PRIORITY
from dfav_fc.adapters.zenoh_bus import Bus, BusConfig
from dfav_fc.core.kinds import NAMES as KIND_NAMES
from ground_tools import launcher

CONNECT_TIMEOUT_S = 300.0   # the daemon's first heartbeat, a cold MPC compile included
DEFAULT_TIMEOUT_S = 600.0   # a 20 s helix takes 1-3 min here; several vehicles take longer
STOP_GRACE_S = 3.0          # SIGINT to the children, then SIGKILL: all gone within ~5 s
EXIT_FAILED, EXIT_TIMEOUT, EXIT_INTERRUPTED = 1, 5, 130


class DemoTimeout(RuntimeError):
    """The demo's --timeout ran out."""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--case", type=int, default=3, choices=[0, 1, 2, 3])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--draw", choices=["flyable", "any"], default="flyable",
                   help="the vehicles' uncertainty draw (dfav-sim run --draw)")
    p.add_argument("--fault-time", type=float, default=16.0,
                   help="wing fault at this vehicle time, s (take-off takes ~5 s)")
    p.add_argument("--altitude", type=float, default=5.0, help="take-off altitude, m")
    p.add_argument("--trajectory", default="helix")
    p.add_argument("--trajectories", default=None, metavar="NAME,NAME,...",
                   help="one trajectory per vehicle (dfav1 first; cycled if shorter than "
                        "--vehicles); default: --trajectory for every vehicle")
    p.add_argument("--form", default="feasible", choices=["feasible", "printed"])
    p.add_argument("--duration", type=float, default=20.0, help="trajectory length, s")
    p.add_argument("--controller", default="learned-dob", choices=list(KIND_NAMES),
                   help="controller kind (default: learned-dob, the daemon's; proposed: the "
                        "paper's; docs/results.md)")
    p.add_argument("--learner", default="builtin", choices=["builtin", "thread", "external"],
                   help="the daemon's built-in learner in its worker process (the "
                        "daemon's default), in a thread of the daemon, or a 'dfav-fc "
                        "learner' process per vehicle (lockstep flies the same each way)")
    p.add_argument("--vehicles", type=int, default=1, help="vehicle/daemon pairs")
    p.add_argument("--rt-priority", type=int, default=DEPLOYMENT_PRIORITY, metavar="P",
                   help="each daemon's --rt-priority: its control thread under SCHED_FIFO "
                        f"(default {DEPLOYMENT_PRIORITY}, as docker/compose.yaml; 0: "
                        "ordinary; refused without the privilege, which the summary says)")
    p.add_argument("--zenoh-port", type=int, default=0,
                   help="loopback port of the Zenoh hub the first daemon hosts (default: a "
                        "free one); other tools can join the fleet's bus there")
    p.add_argument("--out", default="results/demo", help="folder for the recording")
    p.add_argument("--no-viewer", action="store_true", help="do not start the viewer")
    p.add_argument("--quick", action="store_true",
                   help="short run (CI): 8 s trajectory, fault at 9 s")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("--timeout", type=float, default=DEFAULT_TIMEOUT_S, metavar="S",
                   help="give up after this many wall seconds: stop everything, print the "
                        f"summary, exit {EXIT_TIMEOUT} (default: {DEFAULT_TIMEOUT_S:g})")


@dataclass
class VehicleRun:
    vid: str
    sysid: int
    ground_port: int
    procs: list = field(default_factory=list)
    state: list = field(default_factory=list)        # (t_us, pos)
    reference: dict = field(default_factory=dict)    # t_us -> pos
    diag: list = field(default_factory=list)         # (t_us, mode, compute_ms, version)
    events: list = field(default_factory=list)       # (kind, reason, version, t_us)
    models: set = field(default_factory=set)
    trajectory: str = "helix"
    foreign: int = 0                                 # messages carrying another vehicle id


class Demo:
    def __init__(self, args: argparse.Namespace) -> None:
        self.args = args
        self.out = Path(args.out)
        self.out.mkdir(parents=True, exist_ok=True)
        self.zenoh_port = int(getattr(args, "zenoh_port", 0) or 0) or launcher.free_tcp_port()
        self.group = launcher.ProcessGroup(self.out)
        self.runs: list[VehicleRun] = []
        self.lock = threading.Lock()
        self.bus: Bus | None = None
        self.stopping = threading.Event()   # fly threads end when it is set
        self.deadline = time.monotonic() + float(getattr(args, "timeout", DEFAULT_TIMEOUT_S))
        self.learner = getattr(args, "learner", "builtin")

    # ------------------------------------------------------------------ processes
    def start(self) -> None:
        a = self.args
        py = sys.executable
        zen = ["--zenoh-port", str(self.zenoh_port)]
        for i in range(a.vehicles):
            vid = f"dfav{i + 1}"
            sim_port, fc_port, gnd_port = launcher.free_udp_ports(3)
            run = VehicleRun(vid, i + 1, gnd_port, trajectory=self.trajectory_of(i))
            for f in (self.out / f"flight-{vid}.npz", self.out / f"truth-{vid}.npz"):
                f.unlink(missing_ok=True)     # written anew by the processes at exit
            lo = "127.0.0.1"
            self.group.spawn(f"sim-{vid}", launcher.sim_command(
                (lo, sim_port), (lo, fc_port), "--case", str(a.case), "--seed",
                str(a.seed + i), "--fault-time", str(a.fault_time),
                "--draw", getattr(a, "draw", "flyable"),
                "--truth-log", str(self.out / f"truth-{vid}.npz")))
            # The first daemon hosts the loopback hub; the others listen on their own port
            # and connect to it.
            role = [] if i == 0 else ["--zenoh-listen",
                                      f"tcp/127.0.0.1:{launcher.free_tcp_port()}",
                                      "--zenoh-connect", f"tcp/127.0.0.1:{self.zenoh_port}"]
            self.group.spawn(f"fc-{vid}", launcher.daemon_command(
                (lo, fc_port), (lo, sim_port), (lo, gnd_port), "--clock", "lockstep",
                "--controller", a.controller, "--sysid", str(i + 1), "--vehicle-id", vid,
                "--learned-models", "apply",
                "--learner", "builtin" if self.learner == "thread" else self.learner,
                *(["--learner-worker", "thread"] if self.learner == "thread" else []),
                "--flight-log", str(self.out / f"flight-{vid}.npz"),
                "--rt-priority", str(getattr(a, "rt_priority", DEPLOYMENT_PRIORITY)),
                *(zen if i == 0 else role)))
            if self.learner == "external":
                self.group.spawn(f"learner-{vid}",
                                 launcher.learner_command(vid, self.zenoh_port))
            self.runs.append(run)
        cfg = BusConfig(mode="peer", listen=(),
                        connect=(f"tcp/127.0.0.1:{self.zenoh_port}",))
        for _ in range(100):  # the first daemon hosts the loopback hub
            try:
                self.bus = Bus(cfg, "demo-gcs")
                break
            except Exception:  # noqa: BLE001 - hub not up yet
                time.sleep(0.1)
        if self.bus is None:
            raise RuntimeError("could not join the Zenoh bus of the daemon")
        for run in self.runs:
            self._subscribe(run)
        if not a.no_viewer:
            rrd = self.out / "demo.rrd"
            view = [py, "-m", "ground_tools.cli", "view", "--all",
                    "--zenoh-connect", f"tcp/127.0.0.1:{self.zenoh_port}"]
            has_display = bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
            self.recording = None if has_display else rrd
            self.group.spawn("viewer", view + ([] if has_display else ["--save", str(rrd),
                                                                      "--no-spawn"]))

    def trajectory_of(self, i: int) -> str:
        names = [t.strip() for t in (self.args.trajectories or "").split(",") if t.strip()]
        return names[i % len(names)] if names else self.args.trajectory

    def _subscribe(self, run: VehicleRun) -> None:
        assert self.bus is not None

        def on(msg) -> None:
            with self.lock:
                if msg.vehicle_id != run.vid:
                    run.foreign += 1
                elif isinstance(msg, schema.StateMsg):
                    run.state.append((msg.t_us, msg.pos_ned_m))
                elif isinstance(msg, schema.ReferenceMsg):
                    run.reference[msg.t_us] = msg.pos_ned_m
                elif isinstance(msg, schema.DiagnosticsMsg):
                    run.diag.append((msg.t_us, msg.mode, msg.compute_ms, msg.model_version))
                elif isinstance(msg, schema.LearnerEvent):
                    run.events.append((msg.kind, msg.reason, msg.version, msg.t_us))
                elif isinstance(msg, schema.ModelUpdate):
                    run.models.add(msg.version)

        for topic in ("state", "reference", "diagnostics", "learner", "model"):
            self.bus.subscribe(topic, on, vehicle_id=run.vid)

    def stop(self) -> float:
        """Stop every child (SIGINT, SIGKILL after ``STOP_GRACE_S``) and the bus; seconds."""
        t0 = time.monotonic()
        self.stopping.set()
        self.group.stop(STOP_GRACE_S)
        if self.bus is not None:
            # A Zenoh close waits for its peers; bounded, so Ctrl-C always ends the demo.
            closer = threading.Thread(target=self.bus.close, daemon=True)
            closer.start()
            closer.join(1.0)
        return time.monotonic() - t0

    # ------------------------------------------------------------------ flight
    def gcs(self, run: VehicleRun, *cmd: str, timeout: float = 120) -> None:
        out = subprocess.run([sys.executable, "-m", "ground_tools.cli", *cmd,
                              "--connect", f"udpout:127.0.0.1:{run.ground_port}",
                              "--target-system", str(run.sysid), "--timeout", "20"],
                             capture_output=True, text=True, timeout=timeout)
        if out.returncode != 0:
            raise RuntimeError(f"{run.vid}: dfav-gcs {' '.join(cmd)} failed: "
                               f"{out.stderr.strip() or out.stdout.strip()}")

    def fly_one(self, run: VehicleRun) -> None:
        """Arm, fly the trajectory from the ground (take-off and landing included: one
        command) over one ground link, in this process.

        One link, not one ``dfav-gcs`` process per step: with several lockstep vehicles
        sharing the CPUs, a process start between arm and take-off can outlast the idle
        auto-disarm, and the wait for 'finished' keeps sending heartbeats (the daemon stops
        telemetry, STATUSTEXT included, to a ground peer silent for 5 s)."""
        from ground_tools import gcs_commands as g

        a = self.args
        ns = argparse.Namespace(connect=f"udpout:127.0.0.1:{run.ground_port}",
                                target_system=run.sysid, timeout=20.0, signing_key_file=None,
                                json=True, alt=a.altitude, wait=120.0, tolerance=0.3)
        ids = {v: k for k, v in g.TRAJECTORY_IDS.items()}
        forms = {v: k for k, v in g.TRAJECTORY_FORMS.items()}
        if run.trajectory not in ids:
            raise RuntimeError(f"{run.vid}: unknown trajectory {run.trajectory!r}; expected "
                               f"one of {sorted(ids)}")
        link = None
        step = "connect"
        try:
            if self.learner == "external":
                # Up before the flight (its subscription reached the daemon before its
                # token did), so it sees every sample: the flight is then the thread's.
                step = "wait for the learner process"
                if not (self.bus and self.bus.wait_for_role("learner", run.vid, 120.0)):
                    raise g.GcsError(g.EXIT_TIMEOUT, "no learner process on the bus")
            link = g.Link(ns)
            # A daemon's first start on a machine compiles its MPC before it answers: 30-60 s
            # on a quiet machine, more on a busy one. The demo waits for it, within its own
            # deadline, instead of the 20 s a command gives a running vehicle.
            try:
                link.connect(3.0)
            except g.GcsError:
                print(f"demo: {run.vid}: waiting for the daemon (a first start compiles the "
                      f"MPC)", file=sys.stderr, flush=True)
                link.connect(max(ns.timeout, min(CONNECT_TIMEOUT_S,
                                                 self.deadline - time.monotonic())))
            # In lockstep the vehicle's time holds while it is on the ground: arming and the
            # one fly command (take-off included) meet it at one vehicle time, so the whole
            # flight, wind and fault included, is the same on every run.
            step = "arm"
            g.cmd_arm(link, ns)
            step = f"fly {run.trajectory}"
            n_texts = len(link.texts)
            # param5 = 1: land where it ends, so the landing too starts at a defined
            # vehicle time (a land command sent on 'finished' would meet the flight at
            # whatever vehicle time the machine's load gives it).
            link.command(g.MAV_CMD_DFAV_FLY_TRAJECTORY, ids[run.trajectory], forms[a.form],
                         a.duration, a.altitude, 1.0)
            # Wall time: lockstep vehicles sharing the CPUs can fly slower than real time.
            deadline = min(time.monotonic() + a.duration * 20 + 60, self.deadline)
            while not any("finished" in t.lower() for t in link.texts[n_texts:]):
                if time.monotonic() > deadline or self.stopping.is_set():
                    raise g.GcsError(g.EXIT_TIMEOUT, "did not report 'finished' in time")
                lost = g.flight_lost(link, n_texts)
                if lost:
                    raise g.GcsError(g.EXIT_REFUSED, f"vehicle lost: {lost}")
                link.wait_for("STATUSTEXT", 0.5)      # sends our heartbeat every second
            step = "land"
            g.wait_landed(link, ns)
            # ... and until it disarmed itself: then its time holds on the ground and the
            # flight log is complete, so the summary's step and mode counts are the same on
            # every run (stopped at 'on ground', they depended on when that arrived).
            step = "disarm after landing"
            if not g.wait_disarmed(link, 60.0):
                raise g.GcsError(g.EXIT_TIMEOUT, "did not disarm after landing")
            # A failsafe on the way down also ends 'on ground' and disarmed (motors cut):
            # that is a lost vehicle, not a landing.
            lost = g.flight_lost(link, n_texts, ignore=("landed: disarmed",))
            if lost:
                raise g.GcsError(g.EXIT_REFUSED, f"vehicle lost while landing: {lost}")
        except g.GcsError as exc:
            raise RuntimeError(f"{run.vid}: {step} failed: {exc}") from None
        finally:
            if link is not None:
                link.close()

    def fly(self) -> None:
        a = self.args
        threads, errors = [], []

        def one(run: VehicleRun) -> None:
            try:
                self.fly_one(run)
            except Exception as exc:  # noqa: BLE001 - reported in the summary
                errors.append(str(exc))

        for run in self.runs:
            # Daemon threads: a flight stuck in a wait can never keep the demo alive.
            t = threading.Thread(target=one, args=(run,), daemon=True)
            t.start()
            threads.append(t)
        while any(t.is_alive() for t in threads):
            if time.monotonic() > self.deadline:
                raise DemoTimeout(f"--timeout {a.timeout:g} s ran out while flying")
            with self.lock:
                n = sum(len(r.state) for r in self.runs)
            if not a.json and sys.stderr.isatty():
                print(f"\r  flying: {n} state samples received", end="", file=sys.stderr)
            time.sleep(0.5)
        if not a.json and sys.stderr.isatty():
            print(file=sys.stderr)
        if errors:
            if time.monotonic() > self.deadline:     # a flight's wait ran into the timeout
                raise DemoTimeout(f"--timeout {a.timeout:g} s ran out while flying")
            raise RuntimeError("; ".join(errors))

    # ------------------------------------------------------------------ summary
    def _logs(self, run: VehicleRun) -> tuple[dict, dict]:
        def load(name: str) -> dict:
            path = self.out / f"{name}-{run.vid}.npz"
            if not path.exists():
                return {}
            with np.load(path) as z:
                return {k: z[k] for k in z.files}
        return load("flight"), load("truth")

    def _control_thread(self, run: VehicleRun) -> str | None:
        """The daemon's control thread as it started (SCHED_FIFO, or why not)."""
        try:
            return _control_thread_of((self.out / f"fc-{run.vid}.log").read_text(
                errors="replace"))
        except OSError:
            return None

    def summary(self) -> dict:
        """From the daemon's flight log and the vehicle's true states (complete, in vehicle
        time: the same on every run), plus the learner's events seen on the bus."""
        from ground_tools.metrics import flight_tracking, landing_check

        out = {"case": self.args.case, "controller": self.args.controller,
               "learner": self.learner,
               "trajectory": f"{self.args.trajectory} ({self.args.form})",
               "recording": (None if getattr(self, "recording", None) is None
                             else str(self.recording)),
               "viewer": not self.args.no_viewer, "vehicles": []}
        with self.lock:
            for run in self.runs:
                flight, truth = self._logs(run)
                tr = flight_tracking(flight, truth)
                landing = landing_check(flight, truth)
                comp = np.asarray(flight.get("compute_ms", np.zeros(0)), dtype=float)
                modes = np.asarray(flight.get("mode", np.zeros(0)))
                div = [e for e in run.events if e[0] == "divergence"]
                out["vehicles"].append({
                    "vehicle_id": run.vid,
                    "trajectory": run.trajectory,
                    "foreign_messages": run.foreign,
                    "samples": tr["samples"],
                    "mae_m": tr["mae_m"],
                    "mae_mean_m": tr.get("mae_mean_m"),
                    "mae_against": tr["against"],    # true states, or the estimate
                    "first_divergence_at_s": (div[0][3] / 1e6 if div and div[0][3] else None),
                    "divergences": len(div),
                    "model_updates_accepted": tr["model_changes"],
                    "model_versions_flown": tr["versions"],
                    "models_published": len(run.models),
                    # updates the gate's governance did not fly: not better on data they
                    # were not fitted on, or superseded while they waited (gust chasing)
                    "gust_refits": _last_int(flight.get("gust_refits")),
                    "model_rollbacks": _last_int(flight.get("model_rollbacks")),
                    "compute_median_ms": float(np.median(comp)) if comp.size else None,
                    "compute_p99_ms": float(np.percentile(comp, 99)) if comp.size else None,
                    "control_thread": self._control_thread(run),
                    "modes": {str(m): int(np.count_nonzero(modes == m))
                              for m in sorted(set(modes.tolist()))},
                    "landing": landing,
                })
        return out


def _control_thread_of(log_text: str) -> str | None:
    """What a daemon's start-up line says its control thread runs under."""
    for line in log_text.splitlines():
        if line.startswith("dfav-fc run: ready") and "control thread: " in line:
            return line.split("control thread: ", 1)[1].strip()
    return None


def _last_int(a) -> int | None:
    """The last value of a running count in the flight log (None: not logged)."""
    a = np.asarray(a if a is not None else np.zeros(0))
    return int(a[-1]) if a.size else None


def _print(s: dict) -> None:
    print(f"demo: case {s['case']}, {s['controller']} controller, {s['trajectory']}")
    for v in s["vehicles"]:
        mae = ", ".join(f"{k} {val * 100:.1f} cm" for k, val in v["mae_m"].items())
        print(f"  {v['vehicle_id']}: position MAE {mae or 'n/a'} over {v['samples']} samples")
        print(f"    first divergence detected at: {v['first_divergence_at_s']} s; divergences "
              f"{v['divergences']}; model updates flown: {v['model_updates_accepted']}")
        if v.get("gust_refits") is not None:
            print(f"    refits not flown (gust-driven): {v['gust_refits']}; rollbacks: "
                  f"{v['model_rollbacks']}")
        ld = v.get("landing") or {}
        if ld.get("samples"):
            print(f"    landing: worst descent {ld['max_descent_m_s']:.2f} m/s, ended "
                  f"{ld['drift_m']:.2f} m from where it began"
                  + (f"; LOST: {ld['why']}" if ld["why"] else ""))
        if v["compute_median_ms"] is not None:
            print(f"    time per control action: median {v['compute_median_ms']:.2f} ms, "
                  f"p99 {v['compute_p99_ms']:.2f} ms; modes {v['modes']}")
        if v.get("control_thread"):
            print(f"    control thread: {v['control_thread']}")
    live = "shown live in the Rerun viewer" if s.get("viewer") else "none (--no-viewer)"
    print(f"  recording: {s['recording'] or live}")


def _interrupt(signum, frame) -> None:
    raise KeyboardInterrupt


def main(args: argparse.Namespace) -> int:
    if args.quick:
        args.duration, args.fault_time = 8.0, 9.0
    if not (args.timeout > 0):
        print(f"demo: --timeout must be > 0 s, got {args.timeout}", file=sys.stderr)
        return 2
    with contextlib.suppress(ValueError):       # SIGTERM ends the demo like Ctrl-C
        signal.signal(signal.SIGTERM, _interrupt)
        # A demo started in the background by a non-interactive shell inherits SIGINT as
        # ignored; `kill -INT` must still stop it (and its children).
        signal.signal(signal.SIGINT, signal.default_int_handler)
    demo = Demo(args)
    code = 0
    try:
        demo.start()
        demo.fly()
    except KeyboardInterrupt:
        print("demo: interrupted, stopping", file=sys.stderr)
        code = EXIT_INTERRUPTED
    except DemoTimeout as exc:
        print(f"demo: {exc} (logs in {demo.out})", file=sys.stderr)
        code = EXIT_TIMEOUT
    except Exception as exc:  # noqa: BLE001 - the user gets the reason and the logs
        print(f"demo: {exc} (logs in {demo.out})", file=sys.stderr)
        code = EXIT_FAILED
    finally:
        stop_s = demo.stop()
        print(f"demo: stopped {len(demo.group.procs)} processes in {stop_s:.1f} s", file=sys.stderr)
    s = demo.summary()
    for v in s["vehicles"]:
        if v["landing"]["why"] and code == 0:     # a crash the telemetry did not show
            print(f"demo: {v['vehicle_id']}: vehicle lost while landing (true states): "
                  f"{v['landing']['why']} (logs in {demo.out})", file=sys.stderr)
            code = EXIT_FAILED
    s["exit_code"] = code
    if args.json:
        print(json.dumps(s, indent=2))
    else:
        _print(s)
    return code
