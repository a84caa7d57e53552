"""Soak test: the real-time stack for a long hover in Case 3 (``make soak``; not in CI).

``dfav-sim run --clock realtime --case 3`` (parametric uncertainty + wind + a wing fault
at ``--fault-time``) and ``dfav-fc run --clock realtime`` on loopback, with bench_link's
passive tap between them; a pymavlink ground client takes off to 2.5 m and holds there for
``--duration`` seconds. Reported:

* ``deadline_misses``: the daemon's ``realtime_overruns`` (a control tick more than one
  period late; stats JSON printed at exit), and the vehicle's own realtime overruns;
* ``latency_*_ms``: sensor-in to actuator-out at the tap: a HIGHRES_IMU seen at the tap ->
  the first HIL_ACTUATOR_CONTROLS stamped with it (in realtime the daemon steps on its own
  20 Hz clock with the newest IMU, so this includes up to one IMU period of waiting for the
  tick: it is the age of the data the command was computed from), plus the daemon's own
  step compute time;
* ``daemon_rss_*``: VmRSS of the daemon (``/proc/PID/status``) after takeoff and at the end;
* ``dropped_*``: datagrams the tap forwarded to the daemon minus those the daemon read,
  and actuator messages daemon -> tap -> vehicle (the daemon is stopped first, so neither
  counts the shutdown; the realtime daemon's answers before the vehicle process is up are
  reported apart), plus the links' rejected/error counters;
* ``controller_modes``/``fallback_fraction``/``fallback_reasons``: how often the MPC fell
  back, and why (solver status or deadline);
* ``max_position_error_m``: the largest distance from the hold point after takeoff, before
  and after the wing fault (wall time since the vehicle started ~ its realtime clock).

    python -m ground_tools.soak [--duration 600] [--fault-time 30] [--json]
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import statistics
import sys
import time
from typing import Any

from ground_tools.client import GroundClient, arm_and_take_off
from ground_tools.launcher import Stack


def rss_kib(pid: int) -> int | None:
    try:
        with open(f"/proc/{pid}/status") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


def _pct(sorted_vals: list[float], q: float) -> float:
    return sorted_vals[min(len(sorted_vals) - 1, max(0, int(math.ceil(q * len(sorted_vals))) - 1))]


def run_soak(duration_s: float = 600.0, fault_time_s: float = 30.0, alt_m: float = 2.5,
             progress: Any = None) -> dict[str, Any]:
    stack = Stack(daemon_args=("--log-level", "warning", "--no-bus"),
                  sim_args=("--case", "3", "--fault-time", str(fault_time_s)),
                  period_us=1,     # the tap records every IMU stamp (see module doc)
                  clock="realtime")
    tap = stack.tap
    assert tap is not None
    forwarded = {"n": 0, "on": True}
    from_vehicle = tap._from_vehicle

    def counting(data: bytes, addr: tuple[str, int], t_in: int) -> None:
        if forwarded["on"]:
            forwarded["n"] += 1
        from_vehicle(data, addr, t_in)

    tap._from_vehicle = counting     # datagrams the tap forwarded to the daemon
    acts = {"in": 0, "forwarded": 0, "before_vehicle": 0}
    from_daemon = tap._from_daemon

    def counting_daemon(data: bytes, t_in: int) -> None:
        if data[:1] == b"\xfd" and len(data) > 10 and int.from_bytes(data[7:10], "little") \
                == 93:                                    # HIL_ACTUATOR_CONTROLS
            acts["in"] += 1
            acts["forwarded" if tap.vehicle_addr is not None else "before_vehicle"] += 1
        from_daemon(data, t_in)

    tap._from_daemon = counting_daemon
    stack.start()
    t_sim0 = time.monotonic()
    gcs = GroundClient(stack.ground_addr)
    target = (0.0, 0.0, -alt_m)
    worst = {"before_fault": 0.0, "after_fault": 0.0}
    n_pos = 0
    try:
        gcs.heartbeat()
        try:
            arm_and_take_off(gcs, alt_m, timeout_s=60)
        except RuntimeError as exc:
            raise RuntimeError(f"{exc}; STATUSTEXT: {gcs.statustexts[-6:]}") from None
        assert stack.daemon is not None and stack.tap is not None
        pid = stack.daemon.pid
        rss0 = rss_kib(pid)
        n0 = len(stack.tap.latencies_ms(armed_only=True))
        t0 = time.monotonic()
        t_end = t0 + duration_s
        next_report = t0 + 60.0
        while time.monotonic() < t_end:
            for m in gcs.poll(0.1):
                if m.get_type() == "LOCAL_POSITION_NED":
                    n_pos += 1
                    k = ("after_fault" if time.monotonic() - t_sim0 >= fault_time_s
                         else "before_fault")
                    worst[k] = max(worst[k], math.dist((m.x, m.y, m.z), target))
            if progress is not None and time.monotonic() >= next_report:
                next_report += 60.0
                print(f"[soak {time.monotonic() - t0:6.0f} s] max error {worst} m, "
                      f"daemon RSS {rss_kib(pid)} KiB", file=progress, flush=True)
            if stack.daemon.poll() is not None or stack.sim is None or \
                    stack.sim.poll() is not None:
                raise RuntimeError("a process exited during the soak:\n" + stack.logs())
        rss1 = rss_kib(pid)
        lat = stack.tap.latencies_ms(armed_only=True)[n0:]
        tap_violations = len(stack.tap.actuator_violations)
        statustexts = list(gcs.statustexts)
        # the daemon first (its failsafe counters must not see the vehicle's shutdown), and
        # stop counting what the tap forwards to it
        forwarded["on"] = False
        tap.drop_to_daemon = lambda _mid: True      # nothing more reaches the daemon
        time.sleep(0.2)                             # it reads what is in flight
        stack.daemon.send_signal(signal.SIGTERM)
        stack.daemon.wait(timeout=20)
    finally:
        gcs.close()
        daemon, vehicle = stack.stop()
    if not lat:
        raise RuntimeError("no armed steps were measured")
    lat.sort()
    modes = daemon.get("controller_modes") or {}
    total = sum(modes.values()) or 1
    fallback = sum(v for k, v in modes.items() if k.startswith("fallback"))
    vl = daemon.get("vehicle_link", {})
    sent_act = vl.get("tx_by_type", {}).get("HIL_ACTUATOR_CONTROLS", 0)
    got_act = vehicle.get("received", {}).get("HIL_ACTUATOR_CONTROLS", 0)
    return {
        "duration_s": duration_s,
        "case": 3,
        "fault_time_s": fault_time_s,
        "deadline_misses": daemon.get("counters", {}).get("realtime_overruns", 0),
        "vehicle_realtime_overruns": vehicle.get("realtime_overruns"),
        "vehicle_realtime_max_lag_s": vehicle.get("realtime_max_lag_s"),
        "control_steps": daemon.get("control_steps"),
        "latency_median_ms": round(statistics.median(lat), 3),
        "latency_p99_ms": round(_pct(lat, 0.99), 3),
        "latency_max_ms": round(lat[-1], 3),
        "latency_samples": len(lat),
        "step_compute_ms_median": daemon.get("step_compute_ms_median"),
        "step_compute_ms_p99": daemon.get("step_compute_ms_p99"),
        "daemon_rss_start_kib": rss0,
        "daemon_rss_end_kib": rss1,
        "daemon_rss_growth_kib": None if rss0 is None or rss1 is None else rss1 - rss0,
        "dropped_vehicle_to_daemon": forwarded["n"] - vl.get("rx_datagrams", 0),
        "dropped_daemon_to_tap": sent_act - acts["in"],
        "dropped_tap_to_vehicle": acts["forwarded"] - got_act,
        "actuators_before_vehicle_up": acts["before_vehicle"],
        "vehicle_link_rejected": vl.get("rejected_total"),
        "vehicle_link_socket_errors": vl.get("socket_errors"),
        "vehicle_parse_errors": vehicle.get("parse_errors"),
        "vehicle_actuators_rejected": vehicle.get("actuators_rejected"),
        "controller_modes": modes,
        "fallback_fraction": round(fallback / total, 4),
        "fallback_reasons": daemon.get("fallback_reasons") or {},
        "actuator_bounds_violations": daemon.get("actuator_bounds_violations"),
        "actuator_violations_at_tap": tap_violations,
        "max_position_error_m": {k: round(v, 3) for k, v in worst.items()},
        "position_messages": n_pos,
        "failsafes": daemon.get("commander", {}),
        "daemon_exit_code": stack.daemon_returncode,
        "warnings": [t for t in statustexts if "lost" in t or "silent" in t or "fail" in t],
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m ground_tools.soak", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--duration", type=float, default=600.0,
                   help="seconds of hover after takeoff (default 600)")
    p.add_argument("--fault-time", type=float, default=30.0,
                   help="Case 3 wing-fault time, s of vehicle time (default 30)")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    args = p.parse_args(argv)
    try:
        res = run_soak(args.duration, args.fault_time, progress=sys.stderr)
    except (RuntimeError, OSError, AssertionError) as exc:
        print(f"soak: {exc}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(res, indent=2))
    else:
        for k, v in res.items():
            print(f"{k:28s} {v}")
    ok = (res["actuator_bounds_violations"] == 0 and res["actuator_violations_at_tap"] == 0
          and res["daemon_exit_code"] == 0)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
