"""``dfav-sim``: the virtual vehicle's command line."""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import logging
import math
import signal
import sys
import tomllib
from pathlib import Path
from typing import Any

from dfav_fc.adapters.mavlink_link import parse_address
from dfav_fc.core.params import ActuatorLimits, VehicleParams
from dfav_fc.core.trim import TrimError, trim_hover, trim_level, trim_level_at_pitch


def _cmd_trim(args: argparse.Namespace) -> int:
    params, limits = VehicleParams(), ActuatorLimits()
    try:
        if args.pitch_deg is not None:
            import math
            tr = trim_level_at_pitch(params, math.radians(args.pitch_deg), limits)
        elif args.speed > 0:
            tr = trim_level(params, args.speed, limits)
        else:
            tr = trim_hover(params, limits)
    except (TrimError, ValueError) as exc:
        print(f"dfav-sim trim: {exc}", file=sys.stderr)
        return 2
    d = tr.as_dict()
    if args.json:
        print(json.dumps(d, indent=2))
    else:
        for k, v in d.items():
            print(f"{k:18s} {v}")
    return 0


def _cmd_identify(args: argparse.Namespace) -> int:
    """Identification flight of the simulated vehicle; the baseline into a registry."""
    from dfav_fc.core.registry import ModelRegistry
    from sim_bridge.identification import IdentificationConfig, identification_flight
    from sim_bridge.scenario import plant_config

    try:
        cfg = IdentificationConfig(duration_s=args.duration)
        # The vehicle of (--case, --seed) as dfav-sim run draws it, flown in calm air without
        # the fault: cases 1-3 share a seed's draw, so only the vehicle matters here.
        pcfg = plant_config(1, seed=args.seed, uncertainty=args.uncertainty, draw=args.draw)
    except ValueError as exc:
        print(f"dfav-sim identify: {exc}", file=sys.stderr)
        return 2
    rec, report = identification_flight(pcfg, config=cfg)
    out: dict[str, Any] = {"case": args.case, "seed": args.seed, "uncertainty": args.uncertainty,
                           "accepted": rec is not None, **report}
    if rec is not None and args.registry:
        stored = ModelRegistry(Path(args.registry)).store(
            rec.model, None, {**rec.metrics, "source": "dfav-sim identify",
                              "seed": args.seed}, rec.created_t_us)
        out["registry"] = {"dir": str(args.registry), "version": stored.version}
    if args.json:
        print(json.dumps(out, indent=2, default=str))
    else:
        print(f"identification flight {args.duration:g} s, case {args.case} vehicle, "
              f"seed {args.seed}: "
              f"{'accepted' if rec is not None else 'refused'} ({report['gate']})")
        for o, terms in (report["active_terms"] or {}).items():
            print(f"  {o:14s} {', '.join(terms) or '(physics alone)'}")
        if "registry" in out:
            print(f"stored as version {out['registry']['version']} in {args.registry}")
    return 0 if rec is not None else 1


class RunConfigError(ValueError):
    """A bad ``dfav-sim run`` option (command line or TOML file)."""


def _peer(text: str) -> tuple[str, int] | None:
    return None if str(text).lower() == "auto" else parse_address(text)


# key (TOML key = argparse dest; '-' and '_' both accepted in TOML): type, default, help.
# Types: int, float, str, bool; 'addr' is a "host:port" string, 'peer' also accepts "auto".
RUN_OPTIONS: dict[str, tuple[str, Any, str]] = {
    "case": ("int", 1, "scenario case 0..3 (sim_bridge.scenario.CASES; 0: the nominal vehicle, "
                       "1-3: the --seed's uncertainty draw, the vehicle dfav-sim identify "
                       "--seed identifies)"),
    "seed": ("int", 0, "seed of the uncertainty draw (cases 1-3) and the turbulence"),
    "uncertainty": ("float", 0.3, "parametric uncertainty fraction (cases 1-3)"),
    "draw": ("str", "flyable", "'flyable': redraw an uncertainty draw whose true plant cannot "
                               "trim hover and 6/10 m/s level flight (with and without the "
                               "wing fault) inside 80 % of its actuators; 'any': the raw draw"),
    "fault_time": ("float", 3.0, "case 3: wing-fault time, s"),
    "fault_wing": ("str", "right", "case 3: the wing lost, 'left' or 'right' (the flyable draw "
                                   "checks that fault; dfav-sim identify assumes 'right')"),
    "clock": ("str", "lockstep", "'lockstep' or 'realtime'"),
    "bind": ("addr", "127.0.0.1:14560", "vehicle UDP address host:port"),
    "peer": ("peer", "127.0.0.1:14561", "controller address host:port, or 'auto' (learn)"),
    "learn_peer": ("bool", True, "the first valid MAVLink sender becomes the peer"),
    "sysid": ("int", 1, "MAVLink system id"),
    "compid": ("int", 200, "MAVLink component id (200 = MAV_COMP_ID_IMU)"),
    "rate_imu": ("float", 100.0, "HIGHRES_IMU rate, Hz of sim time"),
    "rate_position": ("float", 50.0, "LOCAL_POSITION_NED rate, Hz (0: off)"),
    "rate_attitude": ("float", 50.0, "ATTITUDE_QUATERNION rate, Hz (0: off)"),
    "rate_heartbeat": ("float", 1.0, "HEARTBEAT rate, Hz (0: off)"),
    "period": ("float", 0.05, "lockstep control period, s"),
    "watchdog": ("float", 2.0, "watchdog timeout, s of wall time"),
    "resend_interval": ("float", 0.5, "re-send interval of a waiting trigger, s"),
    "realtime_step": ("float", 0.01, "largest plant step of the realtime clock, s"),
    "start": ("str", "ground", "'ground' (fan off on the floor, z = 0) or 'hover' (the true "
                               "plant's trim at --altitude: it falls unless a controller "
                               "flies it from the first step)"),
    "altitude": ("float", 50.0, "--start hover: height above the floor (z = -altitude), m"),
    "max_sim_time": ("float", None, "stop after this much sim time, s"),
    "exit_when_idle": ("bool", False, "exit when the controller stops answering"),
    "noise": ("bool", True, "sensor noise on/off"),
    "sensor_seed": ("int", None, "seed of the sensor noise (default: --seed)"),
    "log_level": ("str", "info", "debug | info | warning | error"),
}


_UNSET = object()   # a flag not given is absent from the Namespace (default=SUPPRESS)


def _check_type(key: str, kind: str, value: Any, where: str) -> Any:
    ok = {
        "int": isinstance(value, int) and not isinstance(value, bool),
        "float": isinstance(value, int | float) and not isinstance(value, bool),
        "bool": isinstance(value, bool),
    }.get(kind, isinstance(value, str))
    if not ok:
        want = {"addr": "a 'host:port' string", "peer": "'host:port' or 'auto'"}.get(kind, kind)
        raise RunConfigError(f"{where}: '{key}' must be {want}, got {value!r}")
    try:
        if kind == "addr":
            return parse_address(value)
        if kind == "peer":
            return _peer(value)
    except ValueError as exc:
        raise RunConfigError(f"{where}: '{key}': {exc}") from None
    return float(value) if kind == "float" else value


def load_toml_options(path: str | Path) -> dict[str, Any]:
    """Read a scenario TOML: flat keys mirroring the flags, plus an optional [sensors] table."""
    from sim_bridge.sensors import SensorConfig

    try:
        with open(path, "rb") as fh:
            raw = tomllib.load(fh)
    except OSError as exc:
        raise RunConfigError(f"cannot read config {path}: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise RunConfigError(f"{path}: invalid TOML: {exc}") from None
    out: dict[str, Any] = {}
    for key, value in raw.items():
        k = key.replace("-", "_")
        if k == "sensors":
            if not isinstance(value, dict):
                raise RunConfigError(f"{path}: [sensors] must be a table")
            names = {f.name for f in dataclasses.fields(SensorConfig)} - {"seed"}
            bad = sorted(set(value) - names)
            if bad:
                raise RunConfigError(f"{path}: unknown key(s) {bad} in [sensors]; valid: "
                                     f"{sorted(names)}")
            out["sensors"] = dict(value)
            continue
        if k not in RUN_OPTIONS:
            raise RunConfigError(f"{path}: unknown key {key!r}; valid keys: "
                                 f"{sorted(RUN_OPTIONS)} and a [sensors] table")
        out[k] = _check_type(key, RUN_OPTIONS[k][0], value, str(path))
    return out


def resolve_run_options(args: argparse.Namespace) -> dict[str, Any]:
    """Defaults <- TOML file (--config) <- command line (only flags actually given)."""
    opts: dict[str, Any] = {}
    for k, (kind, default, _) in RUN_OPTIONS.items():
        opts[k] = _check_type(k, kind, default, "default") if default is not None else None
    opts["sensors"] = {}
    if getattr(args, "config", None):
        opts.update(load_toml_options(args.config))
    for k in RUN_OPTIONS:
        v = getattr(args, k, _UNSET)
        if v is not _UNSET:
            opts[k] = v
    return opts


def build_run_configs(opts: dict[str, Any]):  # -> (VehicleConfig, PlantConfig, SensorConfig)
    """Turn resolved options into the vehicle, plant and sensor configurations."""
    from sim_bridge.scenario import CASES, plant_config
    from sim_bridge.sensors import SensorConfig
    from sim_bridge.vehicle import VehicleConfig

    if opts["case"] not in CASES:
        raise RunConfigError(f"case must be one of {sorted(CASES)}, got {opts['case']}")
    if not (isinstance(opts["altitude"], float) and math.isfinite(opts["altitude"])
            and opts["altitude"] >= 0):
        raise RunConfigError(f"altitude must be >= 0 m, got {opts['altitude']}")
    try:
        pc = plant_config(opts["case"], seed=opts["seed"], uncertainty=opts["uncertainty"],
                          fault_time_s=opts["fault_time"], fault_wing=opts["fault_wing"],
                          ground_z_ned_m=0.0, draw=opts["draw"])
        sensor_kw = dict(opts.get("sensors") or {})
        seed = opts["sensor_seed"] if opts["sensor_seed"] is not None else opts["seed"]
        sc = (SensorConfig(seed=seed, **sensor_kw) if opts["noise"]
              else SensorConfig.noiseless(seed=seed, **sensor_kw))
        vc = VehicleConfig(
            bind=opts["bind"], peer=opts["peer"], learn_peer=opts["learn_peer"],
            sysid=opts["sysid"], compid=opts["compid"], rate_heartbeat_hz=opts["rate_heartbeat"],
            rate_highres_imu_hz=opts["rate_imu"], rate_local_position_ned_hz=opts["rate_position"],
            rate_attitude_quaternion_hz=opts["rate_attitude"], clock=opts["clock"],
            control_period_s=opts["period"], watchdog_timeout_s=opts["watchdog"],
            resend_interval_s=opts["resend_interval"], realtime_step_s=opts["realtime_step"],
            start=opts["start"], hover_z_ned_m=-opts["altitude"],
            max_sim_time_s=opts["max_sim_time"], exit_when_idle=opts["exit_when_idle"])
    except (TypeError, ValueError) as exc:
        raise RunConfigError(str(exc)) from None
    return vc, pc, sc


def _cmd_run(args: argparse.Namespace) -> int:
    from sim_bridge.scenario import CASES
    from sim_bridge.vehicle import VirtualVehicle

    try:
        opts = resolve_run_options(args)
        level = getattr(logging, str(opts["log_level"]).upper(), None)
        if not isinstance(level, int):
            raise RunConfigError(f"unknown log_level {opts['log_level']!r}")
        vc, pc, sc = build_run_configs(opts)
        vehicle = VirtualVehicle(vc, pc, sc)
        if getattr(args, "truth_log", None):
            vehicle.truth = []
    except (RunConfigError, ValueError) as exc:
        print(f"dfav-sim run: {exc}", file=sys.stderr)
        return 2
    logging.basicConfig(level=level, stream=sys.stderr,
                        format="dfav-sim %(levelname)s: %(message)s")
    try:
        vehicle.open()
    except OSError as exc:
        print(f"dfav-sim run: cannot bind {vc.bind[0]}:{vc.bind[1]}: {exc}", file=sys.stderr)
        return 1
    print(f"dfav-sim run: case {opts['case']} ({CASES[opts['case']]}), seed {opts['seed']}; "
          f"{vehicle.summary()}", flush=True)
    previous = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(ValueError):   # ValueError: not the main thread
            previous[sig] = signal.signal(sig, lambda *_: vehicle.stop())
    try:
        code = vehicle.run()
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        vehicle.close()
        if vehicle.truth is not None:
            vehicle.save_truth(args.truth_log)
    print(f"dfav-sim stats: {json.dumps(vehicle.stats(), sort_keys=True)}", flush=True)
    return code


def _add_run_arguments(r: argparse.ArgumentParser) -> None:
    r.add_argument("--config", metavar="TOML", default=None,
                   help="scenario file; its keys mirror these flags (the command line wins)")
    r.add_argument("--truth-log", metavar="FILE.npz", default=None,
                   help="lockstep: write the true state at every step here at exit")
    for k, (kind, default, text) in RUN_OPTIONS.items():
        flag = "--" + k.replace("_", "-")
        # argparse formats help with %: a plain "80 %" in the text must reach it as "%%".
        help_text = f"{text} (default: {default})".replace("%", "%%")
        if kind == "bool":
            r.add_argument(flag, dest=k, action=argparse.BooleanOptionalAction,
                           default=argparse.SUPPRESS, help=help_text)
            continue
        conv: Any = {"int": int, "float": float, "str": str}.get(kind, str)
        if kind in ("addr", "peer"):
            fn = parse_address if kind == "addr" else _peer

            def conv(text: str, fn=fn) -> Any:
                try:
                    return fn(text)
                except ValueError as exc:
                    raise argparse.ArgumentTypeError(str(exc)) from None
        choices = {"case": [0, 1, 2, 3], "clock": ["lockstep", "realtime"],
                   "start": ["hover", "ground"], "fault_wing": ["left", "right"],
                   "draw": ["flyable", "any"]}.get(k)
        r.add_argument(flag, dest=k, type=conv, default=argparse.SUPPRESS, choices=choices,
                       help=help_text)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="dfav-sim", description="DFAV virtual vehicle")
    sub = ap.add_subparsers(dest="cmd", required=True)
    t = sub.add_parser("trim", help="print a trim of the default vehicle")
    t.add_argument("--json", action="store_true", help="machine-readable output")
    t.add_argument("--speed", type=float, default=0.0, help="level-flight speed, m/s (0: hover)")
    t.add_argument("--pitch-deg", type=float, default=None,
                   help="level flight at this pitch (deg); solves for the speed")
    t.set_defaults(func=_cmd_trim)
    i = sub.add_parser("identify", help="identification flight of the simulated vehicle "
                                        "(in-process, calm air); baseline model into a "
                                        "registry that dfav-fc run --registry resumes")
    i.add_argument("--case", type=int, default=RUN_OPTIONS["case"][1], choices=[1, 2, 3],
                   help="the vehicle of dfav-sim run --case C --seed S (cases 1-3 draw the "
                        "same vehicle for a seed; the identification flight is in calm air, "
                        "without the fault) (default: %(default)s, as dfav-sim run)")
    i.add_argument("--seed", type=int, default=RUN_OPTIONS["seed"][1],
                   help="the vehicle: uncertainty draw seed, as dfav-sim run --seed")
    i.add_argument("--uncertainty", type=float, default=0.3, help="parametric uncertainty")
    i.add_argument("--draw", choices=["flyable", "any"], default="flyable",
                   help="the vehicle of --seed as dfav-sim run --draw draws it")
    i.add_argument("--duration", type=float, default=30.0, help="flight time, s (>= 5)")
    i.add_argument("--registry", default=None, metavar="DIR", help="store the model here")
    i.add_argument("--json", action="store_true", help="machine-readable output")
    i.set_defaults(func=_cmd_identify)
    r = sub.add_parser("run", help="run the virtual vehicle (MAVLink 2 over UDP)")
    _add_run_arguments(r)
    r.set_defaults(func=_cmd_run)
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
