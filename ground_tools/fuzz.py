"""Long-running fuzz of every decoder of the stack (``make fuzz``; not in CI).

The same targets as ``tests/test_fuzz_decoders.py`` (which runs a few thousand examples),
run round-robin with hypothesis until the time budget is spent:

* ``schema``: ``dfav_fc.schema.decode`` over every message type, fed random bytes and
  mutated valid encodings; only ``SchemaError`` may escape;
* ``daemon_vehicle`` / ``daemon_ground``: the daemon's own parse path
  (``MavlinkLink.handle_datagram``) and then its handlers (``Daemon._on_vehicle``,
  ``GroundServer.on_message``), fed random datagrams and mutated pymavlink-encoded frames;
  nothing may raise, no handler error may be counted, ``rx_datagrams`` must count every
  datagram. The daemon has its real controller and is kept flying: after every fuzzed
  datagram one clean control step runs, and its answer must be in bounds;
* ``vehicle``: ``VirtualVehicle.handle_datagram`` (dfav-sim's parse path + actuator checks):
  every datagram is parsed or counted, every actuator message accepted or rejected;
* ``daemon_toml`` / ``sim_toml``: the TOML config loaders of ``dfav-fc run`` and
  ``dfav-sim run`` (random TOML-ish text and random valid TOML tables): a config error
  (the exit-code-2 path) or a config, never another exception;
* ``decode_controls``: ``actuator_codec.decode_controls``: ``ValueError`` only.

    python -m ground_tools.fuzz [--minutes 10] [--examples-per-round 500] [--only NAME]

Prints progress per round and a summary (examples per decoder, failures); exit code 1 if
anything failed (the falsifying input is printed).
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import math
import os
import random
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

os.environ["MAVLINK20"] = "1"

from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

from dfav_fc import schema  # noqa: E402

VEHICLE_ADDR = ("127.0.0.1", 14560)
GROUND_ADDR = ("127.0.0.1", 40000)


# ---------------------------------------------------------------------- seeds
def schema_examples() -> list[schema.Message]:
    """One valid message of every type (the mutation seeds)."""
    import numpy as np

    vid = "fuzz_1"
    x = np.linspace(-1.0, 1.0, 12)
    coef = np.zeros((3, 6))
    coef[1, 2] = 0.25
    return [
        schema.StateMsg.from_x(1_000_000, vid, x),
        schema.ReferenceMsg.from_x(1_000_000, vid, x, "helix",
                                   np.outer(np.arange(3), np.ones(12)), 0.05),
        schema.ActuatorMsg.from_inputs(50_000, vid, 735.8, [0.01, -0.02, 0.0, 0.35],
                                       [15.68, 0.001, -0.002, 0.0], [15.6, 0.001, -0.002, 0.0],
                                       ("delta_4",)),
        schema.DiagnosticsMsg(50_000, vid, "mpc", "", 3.2, 4.1, 2, 12.5, 0.3, 4, 0.0,
                              ((0.0, 0.0, -50.0), (0.1, 0.0, -50.0))),
        schema.LearnerEvent(7, vid, "divergence", "error grows", 3, 0.15),
        schema.MeasurementMsg(9, vid, x, [15.68, 0, 0, 0], [0.0, 0.0, -9.8], [0.0, 0.01, 0.0]),
        schema.WindMsg(10, vid, [1.0, -0.5, 0.2]),
        schema.ModelUpdate.create(11, vid, 4, 3, ["1", "a", "b"],
                                  ["ax", "ay", "az", "pd", "qd", "rd"], coef, {"score": 0.1}),
    ]


def mavlink_seeds() -> list[bytes]:
    """Valid frames of every message the daemon and the vehicle act on."""
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=200)
    gcs = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
    msgs = [
        (mav, mav.highres_imu_encode(50_000, 0.1, 0.0, -9.8, 0.0, 0.01, 0.0, 0.2, 0.0, 0.4,
                                     960.0, 0, 0, 20.0, 0x1FFF)),
        (mav, mav.local_position_ned_encode(50, 0.0, 0.0, -2.0, 0.0, 0.0, 0.0)),
        (mav, mav.attitude_quaternion_encode(50, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)),
        (mav, mav.heartbeat_encode(2, 0, 0, 0, 4)),
        (mav, mav.hil_actuator_controls_encode(50_000, [0.5] + [0.0] * 15, 128, 1)),
        (gcs, gcs.heartbeat_encode(6, 8, 0, 0, 4)),
        (gcs, gcs.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)),
        (gcs, gcs.command_long_encode(1, 1, 22, 0, 0, 0, 0, math.nan, math.nan, math.nan, 491)),
        (gcs, gcs.command_long_encode(1, 1, 176, 0, 1, 6, 0, 0, 0, 0, 0)),
        (gcs, gcs.command_int_encode(1, 1, 6, 192, 0, 0, -1, 0, 0, math.nan, 473977420,
                                     85455940, 492.0)),
        (gcs, gcs.set_position_target_local_ned_encode(0, 1, 1, 1, 0x09F8, 1.0, 2.0, -3.0,
                                                       0, 0, 0, 0, 0, 0, 0.0, 0)),
        (gcs, gcs.param_request_list_encode(1, 1)),
        (gcs, gcs.param_request_read_encode(1, 1, b"COM_OF_LOSS_T", -1)),
        (gcs, gcs.param_set_encode(1, 1, b"COM_OF_LOSS_T", 2.0, 9)),
        (gcs, gcs.mission_request_list_encode(1, 1, 0)),
        (gcs, gcs.request_data_stream_encode(1, 1, 0, 10, 1)),
    ]
    out = []
    for enc, m in msgs:
        out.append(m.pack(enc))
        enc.seq = (enc.seq + 1) % 256
    return out


def _mutate(seed: bytes, edits: list[tuple[int, int, int]]) -> bytes:
    """Apply (kind, position, value) edits: 0 flip a byte, 1 insert, 2 delete, 3 truncate."""
    b = bytearray(seed)
    for kind, pos, val in edits:
        if not b:
            b.append(val)
            continue
        i = pos % len(b)
        if kind == 0:
            b[i] = val
        elif kind == 1:
            b.insert(i, val)
        elif kind == 2:
            del b[i]
        else:
            del b[i:]
    return bytes(b)


_EDITS = st.lists(st.tuples(st.integers(0, 3), st.integers(0, 1 << 16), st.integers(0, 255)),
                  min_size=1, max_size=6)


def _with_crc(frame: bytes, payload_edits: list[tuple[int, int, int]]) -> bytes:
    """Mutate inside a MAVLink 2 payload and re-stamp the CRC so the frame gets past the CRC
    check and into the payload decoder and handlers (the interesting part)."""
    from pymavlink.generator.mavcrc import x25crc

    if len(frame) < 12 or frame[0] != 0xFD:
        return frame
    head, payload = bytearray(frame[:10]), bytearray(frame[10:10 + frame[1]])
    for _kind, pos, val in payload_edits:
        if payload:
            payload[pos % len(payload)] = val
    msgid = head[7] | (head[8] << 8) | (head[9] << 16)
    extra = mavlink2.mavlink_map[msgid].crc_extra if msgid in mavlink2.mavlink_map else 0
    crc = x25crc(bytes(head[1:]) + bytes(payload))
    crc.accumulate(bytes([extra]))
    return bytes(head) + bytes(payload) + crc.crc.to_bytes(2, "little")


def datagrams(seeds: list[bytes]) -> st.SearchStrategy[bytes]:
    """Random bytes, MAVLink-prefixed noise, byte-level mutants and CRC-valid payload mutants,
    and concatenations of those (several frames in one datagram)."""
    seed = st.sampled_from(seeds)
    one = st.one_of(
        st.binary(max_size=300),
        st.binary(min_size=1, max_size=280).map(lambda b: b"\xfd" + b),
        st.binary(min_size=1, max_size=263).map(lambda b: b"\xfe" + b),
        seed,
        st.builds(_mutate, seed, _EDITS),
        st.builds(_with_crc, seed, _EDITS),
    )
    return st.one_of(one, st.lists(one, min_size=2, max_size=4).map(b"".join))


# ---------------------------------------------------------------------- targets
class Target:
    """One decoder: a hypothesis strategy and a check that raises on a real failure."""

    def __init__(self, name: str, strategy: st.SearchStrategy, check: Callable[[Any], None]
                 ) -> None:
        self.name = name
        self.strategy = strategy
        self.check = check
        self.examples = 0

    def run(self, max_examples: int, seed: int | None = None) -> None:
        """Run ``max_examples`` hypothesis examples (raises the falsifying example's error)."""
        def body(value: Any) -> None:
            self.examples += 1
            self.check(value)

        test = settings(max_examples=max_examples, deadline=None, database=None,
                        derandomize=seed is None, print_blob=False,
                        suppress_health_check=list(HealthCheck))(given(self.strategy)(body))
        if seed is not None:
            test = __import__("hypothesis").seed(seed)(test)
        test()


def _schema_target() -> Target:
    seeds = [schema.encode(m) for m in schema_examples()]
    types = st.sampled_from([None, *schema.MESSAGE_TYPES])

    def json_ish(b: bytes) -> bytes:
        return b'{"schema": "dfav/1", "type": "state", "vehicle_id": "v", "data": ' + b + b"}"

    data = st.one_of(
        st.binary(max_size=400),
        st.text(max_size=200).map(str.encode),
        st.sampled_from(seeds),
        st.builds(_mutate, st.sampled_from(seeds), _EDITS),
        st.binary(max_size=200).map(json_ish),
        st.recursive(st.none() | st.booleans() | st.integers() | st.floats() | st.text(),
                     lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(), c,
                                                                         max_size=4),
                     max_leaves=12).map(lambda v: repr(v).encode()),
    )

    def check(arg: tuple[bytes, type | None]) -> None:
        raw, kind = arg
        try:
            msg = schema.decode(raw, kind)
        except schema.SchemaError:
            return
        assert isinstance(msg, schema.Message)
        assert kind is None or isinstance(msg, kind)
        assert schema.decode(schema.encode(msg), type(msg)) == msg   # what decodes re-encodes

    return Target("schema", st.tuples(data, types), check)


_DAEMON: Any = None
PERIOD_US = 50_000                     # the daemon's default control period
HOVER_Z_NED_M = -2.0                   # where the fuzz daemon flies (as the seeds say)


class _CleanVehicle:
    """Well-formed frames of a vehicle hovering at ``HOVER_Z_NED_M``: what the fuzz daemon
    needs to keep flying between two fuzzed datagrams."""

    def __init__(self) -> None:
        self.mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=200)

    def frames(self, t_us: int) -> list[bytes]:
        mav, ms = self.mav, t_us // 1000
        msgs = [mav.local_position_ned_encode(ms, 0.0, 0.0, HOVER_Z_NED_M, 0.0, 0.0, 0.0),
                mav.attitude_quaternion_encode(ms, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
                mav.highres_imu_encode(t_us, 0.0, 0.0, -9.80665, 0.0, 0.0, 0.0, 0.21, 0.0,
                                       0.43, 960.0, 0, 0, 20.0, 0x1FFF)]
        out = []
        for m in msgs:
            out.append(m.pack(mav))
            mav.seq = (mav.seq + 1) % 256
        return out


_CLEAN = _CleanVehicle()


def fuzz_daemon() -> Any:
    """A ``Daemon`` that is never opened (no sockets: sends are dropped) with its real
    controller built (the compiled MPC): between fuzzed datagrams it is kept armed and
    flying (:func:`control_step`), so every answer it gives after a fuzzed input comes from
    the controller, and the send-path checks on it can fail."""
    global _DAEMON
    if _DAEMON is None:
        from dfav_fc.daemon import Daemon, DaemonConfig

        logging.getLogger("dfav_fc").setLevel(logging.CRITICAL)
        _DAEMON = Daemon(DaemonConfig(vehicle_addr=VEHICLE_ADDR))
        _DAEMON.build_controller()
    return _DAEMON


def _feed(d: Any, frames: list[bytes]) -> None:
    for frame in frames:
        for m in d.vehicle_link.handle_datagram(frame, VEHICLE_ADDR):
            d._on_vehicle(m, VEHICLE_ADDR)


def control_step(d: Any) -> Any:
    """The next control-grid trigger with clean sensor frames, through the daemon's own
    parse path and handlers: one control step. Re-arms (in the air, where it holds) a daemon
    that a fuzzed input or a failsafe disarmed. The answer it sent (HIL_ACTUATOR_CONTROLS),
    or None when this trigger got none (e.g. refused as out of sequence)."""
    last = d._last_trigger_us
    t_us = PERIOD_US if last is None else last + PERIOD_US
    n0 = d.counters["actuator_messages"]
    _feed(d, _CLEAN.frames(t_us))
    if not d.commander.armed and d.commander.state_valid:
        d.commander.arm(d.control_now_s())
    return d._last_answer if d.counters["actuator_messages"] > n0 else None


def check_answer(msg: Any) -> None:
    """What the vehicle would receive: 16 finite channels, fan in [0, 1], the rest in
    [-1, 1], all zero when disarmed (the vehicle's own decoder, plus the disarmed rule)."""
    from dfav_fc.core.actuator_codec import decode_controls, is_armed

    decode_controls(msg.controls)          # raises ValueError naming the channel
    if not is_armed(msg.mode):
        assert all(v == 0.0 for v in msg.controls), f"disarmed but {list(msg.controls)}"


def _daemon_vehicle_target() -> Target:
    def check(data: bytes) -> None:
        d = fuzz_daemon()
        link = d.vehicle_link
        n0 = link.counters["rx_datagrams"]
        errors0 = d.counters["vehicle_handler_errors"]
        for m in link.handle_datagram(data, VEHICLE_ADDR):
            d._on_vehicle(m, VEHICLE_ADDR)
        d._check_vehicle_silence(time.monotonic())
        assert link.counters["rx_datagrams"] == n0 + 1
        answer = control_step(d)
        if answer is not None:
            check_answer(answer)
        assert d.counters["vehicle_handler_errors"] == errors0, "a handler raised"
        assert d.counters.get("actuator_bounds_violations", 0) == 0
        assert d.stack.counters.get("control_errors", 0) == 0, "the controller raised"

    return Target("daemon_vehicle", datagrams(mavlink_seeds()), check)


def _daemon_ground_target() -> Target:
    def check(data: bytes) -> None:
        d = fuzz_daemon()
        link = d.ground_link
        n0 = link.counters["rx_datagrams"]
        errors0 = d.ground.counters["handler_errors"]
        for m in link.handle_datagram(data, GROUND_ADDR):
            d.ground.on_message(m, GROUND_ADDR)
        d.ground.service()
        assert link.counters["rx_datagrams"] == n0 + 1
        assert d.ground.counters["handler_errors"] == errors0, "a ground handler raised"
        # Fuzzed commands (arm, take-off, goto, modes, params) then meet the controller.
        answer = control_step(d)
        if answer is not None:
            check_answer(answer)
        assert d.counters.get("actuator_bounds_violations", 0) == 0
        assert d.stack.counters.get("control_errors", 0) == 0, "the controller raised"

    return Target("daemon_ground", datagrams(mavlink_seeds()), check)


_VEHICLE: Any = None


def _vehicle_target() -> Target:
    def check(data: bytes) -> None:
        global _VEHICLE
        if _VEHICLE is None:
            from sim_bridge.vehicle import VehicleConfig, VirtualVehicle

            logging.getLogger("sim_bridge").setLevel(logging.CRITICAL)
            # Realtime clock: every actuator message reaches the decoder and the plant's
            # input check (in lockstep, with no trigger sent, all would be 'stale').
            _VEHICLE = VirtualVehicle(VehicleConfig(clock="realtime"))
        v = _VEHICLE
        before = v.stats()
        v.handle_datagram(data, ("127.0.0.1", 14561))
        after = v.stats()
        seen = (sum(after["received"].values()) + after["parse_errors"]
                - sum(before["received"].values()) - before["parse_errors"])
        assert seen >= 1 or not data, "a datagram was neither parsed nor counted"
        hil = "HIL_ACTUATOR_CONTROLS"
        n_hil = after["received"].get(hil, 0) - before["received"].get(hil, 0)
        decided = (after["actuators_accepted"] + after["actuators_rejected"]
                   - before["actuators_accepted"] - before["actuators_rejected"])
        assert decided == n_hil, "an actuator message was neither accepted nor rejected"
        assert after["plant_errors"] == before["plant_errors"]

    return Target("vehicle", datagrams(mavlink_seeds()), check)


# TOML: random text built from TOML-ish tokens, and random valid tables with the real keys
_TOKENS = ["=", "\n", "[", "]", "[[", "]]", '"', "'", ".", ",", "{", "}", "#", " ", "true",
           "false", "nan", "inf", "-inf", "1e999", "0x1F", "1_000", "-0", "3.5", "2025-01-01",
           "127.0.0.1:14561", '"127.0.0.1:0"', '"auto"', '"x:y"', "[sensors]", "\\u0000",
           '"""', "clock", "rate", "case", "bind", "peer", "vehicle", "ground_bind",
           "log_level", "seed", "start", "horizon", "\x00", "é"]


def _toml_values() -> st.SearchStrategy:
    scalar = (st.booleans() | st.integers(-(1 << 63), (1 << 63) - 1)
              | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=30)
              | st.sampled_from(["127.0.0.1:14561", "auto", "lockstep", "realtime", "hover",
                                 "ground", "info", "proposed", "left", ""]))
    return st.recursive(scalar, lambda c: st.lists(c, max_size=3)
                        | st.dictionaries(st.text(max_size=8), c, max_size=3), max_leaves=6)


def _toml_dump(table: dict) -> str:
    def val(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, int):
            return str(v)
        if isinstance(v, float):
            return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") \
                if math.isinf(v) else repr(v)
        if isinstance(v, str):
            return '"' + v.encode("unicode_escape").decode("ascii").replace('"', '\\"') + '"'
        if isinstance(v, list):
            return "[" + ", ".join(val(x) for x in v) + "]"
        return "{" + ", ".join(f'"{k}" = {val(x)}' for k, x in v.items()) + "}"
    return "\n".join(f'"{k}" = {val(v)}' for k, v in table.items()) + "\n"


def toml_texts(keys: list[str]) -> st.SearchStrategy[str]:
    key = st.sampled_from(keys + [k.replace("_", "-") for k in keys] + ["sensors", "nope"])
    return st.one_of(
        st.lists(st.sampled_from(_TOKENS), max_size=20).map("".join),
        st.text(max_size=120),
        st.dictionaries(key, _toml_values(), max_size=6).map(_toml_dump),
    )


class _TomlFile:
    def __init__(self) -> None:
        self.path = Path(tempfile.mkdtemp(prefix="dfav-fuzz-")) / "c.toml"

    def write(self, text: str) -> str:
        self.path.write_bytes(text.encode("utf-8", "surrogatepass"))
        return str(self.path)


def _daemon_toml_target() -> Target:
    from dfav_fc.daemon import DaemonConfigError, build_config, resolve_options

    f = _TomlFile()

    def check(text: str) -> None:
        args = argparse.Namespace(config=f.write(text))
        try:
            opts = resolve_options(args)
            build_config(opts)
        except DaemonConfigError:
            return      # dfav-fc run prints it and exits 2

    return Target("daemon_toml", toml_texts(list(_daemon_keys())), check)


def _daemon_keys() -> list[str]:
    from dfav_fc.settings import BY_KEY as RUN_OPTIONS

    return list(RUN_OPTIONS)


def _sim_toml_target() -> Target:
    from sim_bridge.cli import RUN_OPTIONS, RunConfigError, build_run_configs, resolve_run_options
    from sim_bridge.vehicle import VirtualVehicle

    f = _TomlFile()

    def check(text: str) -> None:
        args = argparse.Namespace(config=f.write(text))
        try:
            opts = resolve_run_options(args)
            vc, pc, sc = build_run_configs(opts)
            VirtualVehicle(vc, pc, sc)    # what _cmd_run builds before it binds
        except (RunConfigError, ValueError):
            return      # dfav-sim run prints it and exits 2

    return Target("sim_toml", toml_texts(list(RUN_OPTIONS) + ["sensors"]), check)


def _decode_controls_target() -> Target:
    from dfav_fc.core.actuator_codec import N_CONTROLS, decode_controls

    num = (st.floats(allow_nan=True, allow_infinity=True) | st.integers(-5, 5)
           | st.floats(-1.0, 1.0))
    weird = st.one_of(num, st.text(max_size=5), st.none(), st.booleans(),
                      st.lists(num, max_size=2))
    controls = st.one_of(
        st.lists(num, min_size=N_CONTROLS, max_size=N_CONTROLS),
        st.lists(num, max_size=20),
        st.lists(weird, max_size=18),
        st.text(max_size=20), st.none(), st.integers(), st.binary(max_size=20),
    )

    def check(c: Any) -> None:
        try:
            omega, delta = decode_controls(c)
        except ValueError:
            return
        assert math.isfinite(omega) and omega >= 0.0
        assert len(delta) == 4 and all(math.isfinite(v) for v in delta)

    return Target("decode_controls", controls, check)


def all_targets() -> list[Target]:
    return [_schema_target(), _daemon_vehicle_target(), _daemon_ground_target(),
            _vehicle_target(), _daemon_toml_target(), _sim_toml_target(),
            _decode_controls_target()]


# ---------------------------------------------------------------------- runner
def run(minutes: float, per_round: int, only: list[str] | None = None,
        out: Any = sys.stdout) -> dict[str, Any]:
    targets = [t for t in all_targets() if not only or t.name in only]
    if not targets:
        raise SystemExit(f"no such target: {only}")
    failures: dict[str, list[str]] = {t.name: [] for t in targets}
    t0 = time.monotonic()
    t_end = t0 + minutes * 60.0
    rnd = random.Random(os.getpid() ^ int(time.time()))
    rounds = 0
    while time.monotonic() < t_end:
        rounds += 1
        for t in targets:
            if time.monotonic() >= t_end and rounds > 1:
                break
            try:
                t.run(per_round, seed=rnd.getrandbits(64))
            except Exception as exc:   # noqa: BLE001 - a failure to report, keep fuzzing
                failures[t.name].append(f"{type(exc).__name__}: {exc}")
                print(f"FAILURE in {t.name}: {type(exc).__name__}: {exc}", file=out, flush=True)
        done = {t.name: t.examples for t in targets}
        print(f"[{time.monotonic() - t0:7.1f} s] round {rounds}: "
              + ", ".join(f"{k}={v}" for k, v in done.items()), file=out, flush=True)
    return {"seconds": round(time.monotonic() - t0, 1), "rounds": rounds,
            "examples": {t.name: t.examples for t in targets},
            "examples_total": sum(t.examples for t in targets),
            "failures": {k: len(v) for k, v in failures.items()},
            "failures_total": sum(len(v) for v in failures.values()),
            "failure_messages": {k: v[:5] for k, v in failures.items() if v}}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m ground_tools.fuzz", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--minutes", type=float, default=10.0, help="time budget (default 10)")
    p.add_argument("--examples-per-round", type=int, default=500,
                   help="hypothesis examples per decoder per round (default 500)")
    p.add_argument("--only", action="append", default=None,
                   help="only this decoder (repeatable): schema, daemon_vehicle, "
                        "daemon_ground, vehicle, daemon_toml, sim_toml, decode_controls")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    args = p.parse_args(argv)
    # With --json, stdout carries the summary alone; progress goes to stderr.
    res = run(args.minutes, args.examples_per_round, args.only,
              out=sys.stderr if args.json else sys.stdout)
    if args.json:
        import json

        print(json.dumps(res, indent=2))
    else:
        print(f"fuzz summary: {res['examples_total']} examples in {res['seconds']} s "
              f"({res['rounds']} rounds)")
        for name, n in res["examples"].items():
            print(f"  {name:16s} {n:9d} examples, {res['failures'][name]} failures")
        print(f"failures = {res['failures_total']}")
    with contextlib.suppress(Exception):
        sys.stdout.flush()
    return 1 if res["failures_total"] else 0


if __name__ == "__main__":
    sys.exit(main())
