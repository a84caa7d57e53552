"""``dfav-gcs view``: the bus, live in Rerun (native viewer, web viewer) or recorded to .rrd.

Subscribes to state, reference, actuators, diagnostics, model, learner and wind of one
vehicle (``--vehicle-id``) or all of them (``--all``, the default) and feeds
``RerunSink``. Sinks, any combination: ``--save FILE.rrd`` (headless), ``--serve`` (gRPC
server + web viewer, loopback unless ``--bind``), a native viewer when a display exists
(``--spawn``/``--no-spawn`` to force). Exits after ``--duration`` seconds or on
Ctrl-C/SIGTERM, flushing the recording, and prints a JSON summary on stdout.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time
from typing import Any

from dfav_fc.adapters.zenoh_bus import add_bus_arguments, bus_config_from_args
from dfav_fc.schema import SchemaError, validate_vehicle_id

TOPICS = ("state", "reference", "actuators", "diagnostics", "model", "learner", "wind")


def add_arguments(p: argparse.ArgumentParser) -> None:
    who = p.add_mutually_exclusive_group()
    who.add_argument("--vehicle-id", default=None, help="one vehicle")
    who.add_argument("--all", action="store_true", help="every vehicle on the bus (default)")
    p.add_argument("--save", default=None, metavar="FILE.rrd", help="record to an .rrd file")
    p.add_argument("--serve", action="store_true", help="host a web viewer")
    p.add_argument("--web-port", type=int, default=9090)
    p.add_argument("--grpc-port", type=int, default=9876)
    p.add_argument("--bind", default="127.0.0.1", help="address the --serve servers bind")
    spawn = p.add_mutually_exclusive_group()
    spawn.add_argument("--spawn", dest="spawn", action="store_true", default=None,
                       help="start a native viewer (default: when DISPLAY is set)")
    spawn.add_argument("--no-spawn", dest="spawn", action="store_false")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="stop after S wall-clock seconds (default: until Ctrl-C)")
    add_bus_arguments(p, role="spoke")


def main(args: argparse.Namespace) -> int:
    from dfav_fc.adapters.rerun_view import RerunSink, display_available, open_recording
    from dfav_fc.adapters.zenoh_bus import Bus, BusError

    try:
        vid = None if args.vehicle_id is None else validate_vehicle_id(args.vehicle_id)
        bus_config = bus_config_from_args(args)
    except (SchemaError, ValueError) as exc:
        print(f"dfav-gcs view: {exc}", file=sys.stderr)
        return 2
    spawn = args.spawn if args.spawn is not None else display_available()
    if args.save is None and not args.serve and not spawn:
        print("dfav-gcs view: nothing to show on: give --save FILE.rrd or --serve "
              "(no display for a native viewer)", file=sys.stderr)
        return 2
    try:
        rec, info = open_recording(f"dfav_{vid or 'fleet'}", save=args.save, serve=args.serve,
                                   spawn=spawn, web_port=args.web_port,
                                   grpc_port=args.grpc_port, bind_ip=args.bind)
    except (OSError, RuntimeError, ValueError) as exc:
        print(f"dfav-gcs view: cannot open the recording: {exc}", file=sys.stderr)
        return 1
    sink = RerunSink(rec)
    stop = threading.Event()

    def on_signal(signum: int, _frame: Any) -> None:
        stop.set()

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, on_signal)
    errors = {"sink_errors": 0}

    def feed(msg: Any) -> None:
        try:
            sink.log(msg)
        except Exception:  # noqa: BLE001 - one bad message must not stop the viewer
            errors["sink_errors"] += 1

    try:
        bus = Bus(bus_config, vid or "gcs")
    except BusError as exc:
        print(f"dfav-gcs view: {exc}", file=sys.stderr)
        sink.close()
        return 1
    try:
        for topic in TOPICS:
            bus.subscribe(topic, feed, vid or "*")
        bus.announce("viewer", vid or "all")
        where = info.web_url or info.save_path or "native viewer"
        print(f"dfav-gcs view: ready vehicle={vid or '*'} -> {where}", file=sys.stderr,
              flush=True)
        deadline = None if args.duration is None else time.monotonic() + args.duration
        while not stop.is_set():
            timeout = 0.2 if deadline is None else min(0.2, deadline - time.monotonic())
            if timeout <= 0:
                break
            stop.wait(timeout)
    finally:
        bus.close()         # no callback runs after this
        sink.close()
    print(json.dumps({"vehicle_id": vid or "*", "bus": bus.counters(), "logged": sink.counters,
                      **errors, "save": info.save_path, "web": info.web_url}), flush=True)
    return 0
