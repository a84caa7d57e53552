"""``dfav-fc bench link``: sensor-in to actuator-out latency and lockstep speed over real UDP.

Both processes run for real on loopback (``dfav-sim run --clock lockstep --start ground`` and
``dfav-fc run``) with a passive tap between them: a UDP relay that forwards every datagram
first and only then looks at it. The tap stamps (``time.perf_counter_ns``) each trigger
HIGHRES_IMU arriving from the vehicle and the HIL_ACTUATOR_CONTROLS answering it, so

* ``latency_*_ms`` = trigger seen at the tap -> its answer seen at the tap: the daemon's
  whole path (parse, estimate, commander, MPC step, encode) plus two loopback hops through
  the tap (a few tens of microseconds each, measured as ``relay_hop_us_median``);
* ``lockstep_realtime_factor`` = vehicle seconds per wall second while armed;
* ``ground_position_gap_max_s`` = the longest wall time the ground client went without a
  LOCAL_POSITION_NED (10 Hz) while measuring.

A pymavlink ground client arms, takes off to 2.5 m and hovers while it measures.

    dfav-fc bench link [--json] [--duration S] [--controller KIND] [--rt-priority P]
                       [--clock lockstep|realtime]

``--clock realtime`` runs both processes on the wall clock (no tap: there is no trigger to
answer), for the realtime goal of the daemon's step (``daemon_step_p99_ms`` with the learner
running). The latency and lockstep figures are then absent; ``hover_error_max_m`` (the
daemon's own LOCAL_POSITION_NED against the hover point, while measuring) says whether
the vehicle held. Both processes must run the same clock: a lockstep daemon flying a
realtime vehicle waits for its learner while the vehicle flies on (measured 2026-12-22:
hovers of a nominal vehicle tilted 20-178 deg; docs/controller.md).

The daemon's control thread runs under SCHED_FIFO (``--rt-priority``, 20 as the Docker
deployment runs it; ``daemon_scheduling`` says whether it got it): a loaded machine's
other processes (the learner's worker, the simulator) then do not preempt the step. The
tap's thread asks for the same priority (``tap_scheduling``): it is in every period's
chain twice, and as an ordinary thread it took 10-25 % off the lockstep factor it
measures (docs/controller.md).

The pieces (``ground_tools.launcher.Stack`` and ``LockstepTap``, ``ground_tools.client.
GroundClient``) are also what the integration tests use, so the bench measures the same path
the tests check.
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import sys
import time
from typing import Any

os.environ["MAVLINK20"] = "1"


from dfav_fc.adapters.sched import DEPLOYMENT_PRIORITY  # noqa: E402
from dfav_fc.core.kinds import KINDS  # noqa: E402
from dfav_fc.core.kinds import NAMES as KIND_NAMES  # noqa: E402
from dfav_fc.core.mpc import QP_SOLVERS  # noqa: E402
from ground_tools.bench_results import print_figures  # noqa: E402
from ground_tools.client import GroundClient, arm_and_take_off  # noqa: E402
from ground_tools.launcher import Stack  # noqa: E402

LEARNING_KINDS = tuple(k.name for k in KINDS.values() if k.learner)


HOVER_ALT_M = 2.5       # the take-off's altitude; the hover point is straight above the start


def _tap_figures(tap, n0: int) -> dict[str, Any]:
    """The lockstep figures only the tap sees: the armed steps' round trips (after the
    first ``n0``), the lockstep factor, the relay's own hop, actuator violations."""
    lat = tap.latencies_ms()[n0:]
    if not lat:
        raise RuntimeError("no armed lockstep steps were measured")
    lat_sorted = sorted(lat)
    p99 = lat_sorted[min(len(lat_sorted) - 1, int(math.ceil(0.99 * len(lat_sorted))) - 1)]
    hop_us = statistics.median(tap.hop_ns) * 1e-3 if tap.hop_ns else math.nan
    return {"latency_median_ms": round(statistics.median(lat), 3),
            "latency_p99_ms": round(p99, 3),
            "latency_max_ms": round(max(lat), 3),
            "lockstep_realtime_factor": round(tap.realtime_factor(), 2),
            "steps_measured": len(lat),
            "relay_hop_us_median": round(hop_us, 1),
            "actuator_violations_at_tap": len(tap.actuator_violations)}


def run_bench(duration_s: float = 10.0, controller: str = "learned-dob",
              learner_worker: str = "process", qp_solver: str = "auto",
              rt_priority: int = DEPLOYMENT_PRIORITY, clock: str = "lockstep"
              ) -> dict[str, Any]:
    realtime = clock == "realtime"
    stack = Stack(daemon_args=("--controller", controller, "--log-level", "warning",
                               "--learner-worker", learner_worker, "--qp-solver", qp_solver,
                               "--rt-priority", str(rt_priority)),
                  with_tap=not realtime, tap_rt_priority=rt_priority, clock=clock)
    t0 = time.monotonic()
    stack.start()
    startup_s = time.monotonic() - t0
    compiled = "MPC UNCOMPILED" not in stack.ready_line
    if not compiled:       # once, loudly, with the cost the daemon measured at start
        said = [ln for ln in stack.logs().splitlines() if "MPC uncompiled" in ln]
        print(f"{'!' * 78}\ndfav-fc bench link: "
              f"{said[0] if said else 'the daemon runs the MPC uncompiled'}\n{'!' * 78}",
              file=sys.stderr, flush=True)
    gcs = GroundClient(stack.ground_addr)
    try:
        gcs.heartbeat()
        arm_and_take_off(gcs, HOVER_ALT_M)
        n0 = len(stack.tap.latencies_ms()) if stack.tap is not None else 0
        t_end = time.monotonic() + duration_s
        last_s, gap_s = time.monotonic(), 0.0     # since the last LOCAL_POSITION_NED
        err_max = 0.0
        while time.monotonic() < t_end:
            msgs = gcs.poll(0.02)
            now = time.monotonic()
            gap_s = max(gap_s, now - last_s)
            for m in msgs:
                if m.get_type() == "LOCAL_POSITION_NED":
                    last_s = now
                    err_max = max(err_max, math.dist((m.x, m.y, m.z),
                                                     (0.0, 0.0, -HOVER_ALT_M)))
        # realtime: no tap, so no lockstep figures (the module docstring)
        link = {} if stack.tap is None else _tap_figures(stack.tap, n0)
    finally:
        gcs.close()
        daemon, vehicle = stack.stop()
    return {
        "clock": clock,
        **link,
        "hover_error_max_m": round(err_max, 3),
        "daemon_step_compute_ms_median": daemon.get("step_compute_ms_median"),
        "daemon_step_compute_ms_p99": daemon.get("step_compute_ms_p99"),
        # The same p99 under the name the speed goals use; the learner runs (built-in,
        # in its worker process unless --learner-worker thread) whenever the controller
        # is a learning kind, as the default is. Compute: the lockstep wait for the
        # learner's progress (vehicle and daemon paused for it, up to a fit) is not in
        # it; the wall time of the step, with that wait, is beside it.
        "daemon_step_p99_ms": daemon.get("step_compute_ms_p99"),
        # What the step leaves for after its command is out (the model gate's verdict,
        # the flight-log row, the hand-off to the learner): not in the latency above, but
        # in the lockstep period.
        "daemon_after_command_ms_median": daemon.get("after_command_ms_median"),
        "daemon_after_command_ms_p99": daemon.get("after_command_ms_p99"),
        "daemon_step_wall_ms_median": daemon.get("step_wall_ms_median"),
        "daemon_step_wall_ms_p99": daemon.get("step_wall_ms_p99"),
        "daemon_learner_wait_s_total": (daemon.get("handoff") or {}).get("wait_s_total"),
        "daemon_learner_wait_s_max": (daemon.get("handoff") or {}).get("wait_s_max"),
        # The longest the ground went without a position (10 Hz stream), while measuring:
        # a lockstep wait for the learner must not silence the ground link.
        "ground_position_gap_max_s": round(gap_s, 3),
        "learner_running": controller in LEARNING_KINDS,
        "learner_worker": learner_worker,
        "controller": controller,
        "qp_solver": daemon.get("qp_solver"),      # 'auto' as the daemon resolved it
        # What the control thread ran under (SCHED_FIFO as asked, or why not).
        "daemon_scheduling": daemon.get("scheduling"),
        "tap_scheduling": stack.tap.scheduling if stack.tap is not None else None,
        "mpc_compiled": compiled,
        "controller_modes": daemon.get("controller_modes"),
        "vehicle_lockstep_steps": vehicle.get("lockstep_steps"),
        "vehicle_realtime_overruns": vehicle.get("realtime_overruns"),
        "vehicle_actuators_rejected": vehicle.get("actuators_rejected"),
        "vehicle_stalls": vehicle.get("stalls"),
        "startup_s": round(startup_s, 2),
        "measured_wall_s": duration_s,
    }


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.add_argument("--duration", type=float, default=10.0,
                   help="wall seconds of armed hover to measure (default 10)")
    p.add_argument("--controller", default="learned-dob", choices=list(KIND_NAMES))
    p.add_argument("--learner-worker", default="process", choices=["process", "thread"],
                   help="where the daemon's built-in learner runs (default: its worker "
                        "process, as the daemon's default)")
    p.add_argument("--qp-solver", default="auto", choices=list(QP_SOLVERS),
                   help="the daemon's QP solver (default auto, as the daemon's)")
    p.add_argument("--rt-priority", type=int, default=DEPLOYMENT_PRIORITY, metavar="P",
                   help=f"the daemon's --rt-priority (default {DEPLOYMENT_PRIORITY}, as "
                        "docker/compose.yaml runs it; 0: ordinary scheduling)")
    p.add_argument("--clock", default="lockstep", choices=["lockstep", "realtime"],
                   help="both processes' clock (default lockstep; realtime: the step's "
                        "figures on the wall clock, no latency or lockstep figures)")


def main(args: argparse.Namespace) -> int:
    try:
        res = run_bench(args.duration, args.controller, args.learner_worker,
                        args.qp_solver, args.rt_priority, args.clock)
    except (RuntimeError, OSError) as exc:
        print(f"dfav-fc bench link: {exc}", file=sys.stderr)
        return 1
    print_figures(res, args.json)
    return 0


if __name__ == "__main__":
    _p = argparse.ArgumentParser(prog="dfav-fc bench link")
    add_arguments(_p)
    sys.exit(main(_p.parse_args()))
