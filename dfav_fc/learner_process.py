"""``dfav-fc learner --vehicle-id ID``: the adaptive-SINDy learner as its own process.

It does what the daemon's built-in ``LearnerThread`` does, over the bus: it subscribes to
``dfav/<id>/measurement`` (``MeasurementMsg``, published every control step by
``TelemetryPublisher``), feeds a ``LearnerThread``, and publishes every accepted model on
``dfav/<id>/model`` (``ModelUpdate``) and its life cycle on ``dfav/<id>/learner``
(``LearnerEvent``: learner_up, divergence, update_accepted, update_rejected, learner_down).
It answers queries for the current model, so a controller started later gets it, and with
``--registry DIR`` it persists every accepted model and resumes the last good one on
restart (republished at start).

It gets data only from a daemon started with ``--learner external`` (the only mode in which
the daemon publishes measurements), and the daemon takes its models only then.

The learner's data thresholds are flags; the defaults are the built-in thread's
(``learner.STACK_LEARNER``: a baseline after 800 samples, a recovery after 150 post-change
samples; the daemon forwards one sample per HIGHRES_IMU, 100 Hz of vehicle time, so 8 s and
1.5 s).

After every processed sample it reports a watermark (``LearnerEvent`` kind ``progress``:
the newest sample's vehicle time and the newest version published). In lockstep the
daemon waits for it (``dfav_fc.handoff``), so a flight with this process is identical to
one with the built-in thread, on a busy machine as on a quiet one.

Exit: after ``--duration`` seconds (wall clock), on SIGINT/SIGTERM, or when the learner
thread stops by itself (exit code 1). A JSON status line goes to stdout at exit.
"""

from __future__ import annotations

import argparse
import faulthandler
import json
import signal
import sys
import threading
import time
from dataclasses import replace
from typing import Any

from dfav_fc.adapters.zenoh_bus import Bus, BusError, add_bus_arguments, bus_config_from_args
from dfav_fc.schema import MeasurementMsg, SchemaError, validate_vehicle_id


def add_arguments(p: argparse.ArgumentParser) -> None:
    from dfav_fc.learner import STACK_LEARNER

    d = STACK_LEARNER
    p.add_argument("--vehicle-id", required=True, help="vehicle to learn for ([A-Za-z0-9_-])")
    p.add_argument("--registry", default=None, metavar="DIR",
                   help="persist accepted models here and resume the latest on start")
    p.add_argument("--baseline-samples", type=int, default=d.baseline_samples,
                   help=f"samples before the first fit (default {d.baseline_samples})")
    p.add_argument("--n-folds", type=int, default=d.n_folds,
                   help="time-series CV folds of the baseline lambda search")
    p.add_argument("--holdout-fraction", type=float, default=d.holdout_fraction,
                   help="newest fraction of a window held out by the update gate")
    p.add_argument("--recovery-samples", type=int, default=d.recovery_samples,
                   help="post-divergence samples before a recovery attempt")
    p.add_argument("--recovery-max-samples", type=int, default=d.recovery_max_samples)
    p.add_argument("--max-gap-us", type=int, default=d.buffer.max_gap_us,
                   help="longest sample gap the buffer and gyro differentiator bridge")
    p.add_argument("--queue-size", type=int, default=d.queue_size)
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="exit after S wall-clock seconds (default: run until signalled)")
    p.add_argument("--poll-period", type=float, default=0.1, metavar="S",
                   help="how often learner status becomes events")
    add_bus_arguments(p, role="spoke")


def learner_config(args: argparse.Namespace) -> Any:
    from dfav_fc.learner import STACK_LEARNER

    d = STACK_LEARNER
    buffer = replace(d.buffer, max_gap_us=args.max_gap_us)
    gyro = replace(d.gyro, max_gap_us=args.max_gap_us)
    return replace(d, queue_size=args.queue_size, buffer=buffer, gyro=gyro,
                   baseline_samples=args.baseline_samples, n_folds=args.n_folds,
                   holdout_fraction=args.holdout_fraction,
                   recovery_samples=args.recovery_samples,
                   recovery_max_samples=args.recovery_max_samples)


def main(args: argparse.Namespace) -> int:
    from dfav_fc.core.params import VehicleParams
    from dfav_fc.core.registry import ModelRegistry
    from dfav_fc.learner import LearnerThread
    from dfav_fc.telemetry import LearnerPublisher, core_measurement

    try:
        vehicle_id = validate_vehicle_id(args.vehicle_id)
        config = learner_config(args)
        bus_config = bus_config_from_args(args)
    except (SchemaError, ValueError) as exc:
        print(f"dfav-fc learner: {exc}", file=sys.stderr)
        return 2
    registry = ModelRegistry(args.registry) if args.registry else None
    learner = LearnerThread(VehicleParams(), config, registry=registry,
                            name=f"dfav-learner-{vehicle_id}")
    stop = threading.Event()
    counts = {"measurements": 0, "offered": 0, "dropped": 0}

    def on_signal(signum: int, _frame: Any) -> None:
        stop.set()
        # A shutdown that hangs (a blocked publish or session close) must not keep the
        # process: after 20 s dump every thread's stack to stderr and exit.
        faulthandler.dump_traceback_later(20.0, exit=True)

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, on_signal)

    try:
        bus = Bus(bus_config, vehicle_id)
    except BusError as exc:
        print(f"dfav-fc learner: {exc}", file=sys.stderr)
        return 1
    pub = LearnerPublisher(bus, vehicle_id, learner, role="external")
    rc = 0
    try:
        def on_measurement(msg: Any) -> None:
            assert isinstance(msg, MeasurementMsg)
            counts["measurements"] += 1
            pub.note_sample(msg.t_us)
            # Waiting (bounded) rather than dropping: a lockstep daemon waits for us, so a
            # full queue is a passing backlog, and a dropped sample would change the flight.
            if learner.offer(core_measurement(msg), block_s=1.0):
                counts["offered"] += 1
            else:
                counts["dropped"] += 1

        def report_progress() -> None:
            n = 0
            while not stop.is_set():
                if learner.wait_processed(n + 1, 0.05):
                    n = learner.progress()[0]
                    pub.progress()
                elif not learner.alive:
                    stop.wait(0.05)

        bus.subscribe("measurement", on_measurement, vehicle_id)
        bus.announce("learner")        # after subscribing: see Bus.announce
        learner.start()
        threading.Thread(target=report_progress, name="learner-progress", daemon=True).start()
        version = learner.status()["current_version"]
        pub.event("learner_up", "resumed from registry" if version else "", version)
        pub.publish_current()
        print(f"dfav-fc learner: ready vehicle={vehicle_id} listen={list(bus_config.listen)} "
              f"connect={list(bus_config.connect)}", file=sys.stderr, flush=True)
        deadline = None if args.duration is None else time.monotonic() + args.duration
        pub.poll()
        while not stop.is_set():
            if deadline is not None and time.monotonic() >= deadline:
                break
            stop.wait(args.poll_period)
            pub.poll()
            if not learner.status()["alive"]:
                rc = 1
                break
    finally:
        if rc == 0:
            pub.poll()      # the last divergences and rejections (alive -> no down event)
        learner.stop()
        st = learner.status()
        if rc == 0:
            pub.event("learner_down", "process exiting", st["current_version"])
        else:
            pub.poll()      # alive -> dead: learner_down with the thread's reason
        time.sleep(0.05)       # let the last events leave before the session closes
        closer = threading.Thread(target=bus.close, name="bus-close", daemon=True)
        closer.start()
        closer.join(5.0)
        if closer.is_alive():
            print("dfav-fc learner: the bus did not close within 5 s; exiting anyway",
                  file=sys.stderr, flush=True)
    print(json.dumps({"vehicle_id": vehicle_id, "bus": bus.counters(), "input": counts,
                      "learner": {k: st[k] for k in ("current_version", "counters",
                                                     "stopped_reason", "last_error",
                                                     "last_gate_reason")}},
                     default=str), flush=True)
    faulthandler.cancel_dump_traceback_later()
    return rc
