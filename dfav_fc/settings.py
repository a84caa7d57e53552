"""Every setting of ``dfav-fc run``, defined once (PX4's DEFINE_PARAMETERS in spirit).

A :class:`Setting` names its key (the TOML key and ``--key-with-dashes``), type, unit,
range, the MAVLink parameter it is exposed as (if any), whether that parameter may change
in flight, and the config dataclass field it fills. Defaults are read from the dataclasses
themselves (``CommanderConfig``, ``Envelope``, ``DaemonConfig``, ``Home``,
``ControllerConfig``, ``MpcConfig``), so a default lives in exactly one place. The
command-line options, the TOML keys, the PARAM table and the docs table
(``dfav-fc settings --markdown``) are all generated from :data:`SETTINGS`.

Adding a setting: one entry here (and the field in its dataclass).
"""

from __future__ import annotations

import argparse
import math
import tomllib
from dataclasses import dataclass
from typing import Any

MISSING = object()


class SettingsError(ValueError):
    """A bad setting (command line, TOML file or PARAM_SET)."""


@dataclass(frozen=True)
class Setting:
    key: str                          # TOML key = argparse dest (flag: --key-with-dashes)
    kind: str                         # int | float | str | bool | addr | addrs | list
    help: str
    target: str = ""                  # "section.field" it fills; "" = a run option only
    unit: str = ""
    lo: float | None = None
    hi: float | None = None
    choices: tuple[str, ...] | None = None
    param: str | None = None          # MAVLink parameter name (<= 16 characters)
    in_flight: bool = False           # PARAM_SET may change it while running
    default: Any = MISSING            # only for settings without a dataclass field
    param_scale: float = 1.0          # PARAM value = field value x this (e.g. s -> ms)
    indices: tuple[int, ...] = ()     # a tuple field: these elements (e.g. MPC weights)

    @property
    def flag(self) -> str:
        return "--" + self.key.replace("_", "-")


def _kind_names() -> tuple[str, ...]:
    from dfav_fc.core import kinds

    return kinds.NAMES


def _learning_kinds() -> tuple[str, ...]:
    from dfav_fc.core import kinds

    return tuple(k.name for k in kinds.KINDS.values() if k.learner)


S = Setting
SETTINGS: tuple[Setting, ...] = (
    # --- links
    S("vehicle_bind", "addr", "vehicle link: our UDP address", "daemon.vehicle_bind"),
    S("vehicle", "addr", "vehicle link: the vehicle (only its data is used)",
      "daemon.vehicle_addr"),
    S("ground_bind", "addr", "ground link: our UDP address (clients: udpout://HOST:PORT)",
      "daemon.ground_bind"),
    S("ground_out", "addrs", "comma-separated addresses always sent telemetry, e.g. "
      "127.0.0.1:14550 (QGC) or 127.0.0.1:14540 (MAVSDK udpin)", "daemon.ground_out"),
    S("sysid", "int", "MAVLink system id (component id is 1)", "daemon.sysid", lo=1, hi=255,
      param="MAV_SYS_ID"),
    S("signing_key_file", "str", "MAVLink 2 signing key for the ground link: 64 hex digits, "
      "or a passphrase (sha256)", default=None),
    S("signing_link_id", "int", "link id of our signed messages", "daemon.signing_link_id",
      lo=0, hi=255),
    S("signing_state_file", "str", "signing timestamps, saved every 10 s and at exit "
      "(default: the key file + '.state.json')", default=None),
    # --- control
    S("clock", "str", "'lockstep' (step on each trigger IMU) or 'realtime'", "daemon.clock",
      choices=("lockstep", "realtime")),
    S("rate", "float", "control rate (lockstep: = 1 / the vehicle's period)", "daemon.rate_hz",
      "Hz", 10, 100, param="DFAV_LOOP_RATE"),
    S("controller", "str", "controller kind (dfav_fc/core/kinds.py)", "daemon.controller",
      choices=_kind_names(), param="DFAV_CTRL_KIND"),
    S("horizon", "int", "MPC horizon (compiled)", "daemon.horizon", "steps", 1, 400,
      param="DFAV_HORIZON"),
    S("mpc_dt", "float", "MPC step (compiled)", "mpc.dt_s", "s", 0.01, 0.2,
      param="DFAV_MPC_DT"),
    S("qp_solver", "str", "RTI QP solver: auto (the default: hpipm-native where it loads, "
      "else hpipm), hpipm (sparse, CasADi's interface), hpipm-ocp (the same through HPIPM's "
      "own C interface), hpipm-native (that interface on a BLASFEO built for AVX2; "
      "`dfav-fc hpipm install`), piqp (the same QP) or daqp (condensed)", "mpc.qp_solver",
      choices=("auto", "hpipm", "hpipm-ocp", "hpipm-native", "piqp", "daqp")),
    S("q_pos", "float", "MPC position weight (compiled)", "mpc.q_diag", "1/m^2", 0.0, 1e4,
      param="DFAV_Q_POS", indices=(0, 1, 2)),
    S("q_vel", "float", "MPC velocity weight (compiled)", "mpc.q_diag", "s^2/m^2", 0.0, 1e4,
      param="DFAV_Q_VEL", indices=(3, 4, 5)),
    S("q_att", "float", "MPC roll/pitch weight (compiled)", "mpc.q_diag", "1/rad^2", 0.0,
      1e4, param="DFAV_Q_ATT", indices=(6, 7)),
    S("terminal_radius", "float", "terminal region radius (LQR inside)",
      "controller.terminal_radius", "", 0.0, 1.0, param="DFAV_TERM_RAD", in_flight=True),
    S("deadline", "float", "MPC solve deadline (wall time; 0 = none; realtime only: a "
      "deadline makes a lockstep flight depend on the machine)", "controller.deadline_s",
      "s", 0.0, 0.1, param="DFAV_DEADLINE", in_flight=True, param_scale=1e3),
    S("ground_hold", "bool", "lockstep: vehicle time holds while the vehicle is on the "
      "ground (events of a flight started from the ground meet it at one vehicle time)",
      "daemon.ground_hold"),
    S("offboard_wall_grace", "bool", "lockstep: offboard loss needs the setpoint stream "
      "stale in wall time too (a ground station starved on a busy machine is not a lost "
      "one); off: vehicle time alone, to the control period", "daemon.offboard_wall_grace"),
    # --- commander (failsafes, modes)
    S("offboard_timeout", "float", "offboard setpoint loss -> hold",
      "commander.offboard_timeout_s", "s", 0.2, 10.0, param="COM_OF_LOSS_T", in_flight=True),
    S("offboard_land_after", "float", "hold after offboard loss, then land",
      "commander.offboard_loss_land_s", "s", 0.5, 60.0, param="DFAV_OFB_LAND_T",
      in_flight=True),
    S("state_loss_timeout", "float", "vehicle state loss -> failsafe",
      "commander.state_loss_timeout_s", "s", 0.1, 5.0, param="DFAV_STATE_LOSS",
      in_flight=True),
    S("failsafe_trim_time", "float", "failsafe: hover trim this long, then cut",
      "commander.failsafe_trim_s", "s", 0.1, 10.0, param="DFAV_FS_TRIM_T", in_flight=True),
    S("ground_loss_timeout", "float", "ground link silent this long (wall) -> "
      "ground_loss_action", "commander.ground_link_timeout_s", "s", 1.0, 300.0,
      param="COM_DL_LOSS_T", in_flight=True),
    S("ground_loss_action", "int", "ground link loss: 0 none, 1 hold then land, 3 land",
      "commander.ground_loss_action", "", 0, 3, param="NAV_DLL_ACT", in_flight=True),
    S("ground_loss_land_after", "float", "hold after ground link loss, then land",
      "commander.ground_loss_land_s", "s", 0.5, 300.0, param="DFAV_DLL_LAND_T",
      in_flight=True),
    S("takeoff_alt", "float", "default takeoff climb above the current altitude",
      "commander.takeoff_alt_m", "m", 0.5, 50.0, param="MIS_TAKEOFF_ALT", in_flight=True),
    S("takeoff_speed", "float", "takeoff speed", "commander.takeoff_speed_m_s", "m/s", 0.2,
      5.0, param="MPC_TKO_SPEED", in_flight=True),
    S("land_speed", "float", "landing speed", "commander.land_speed_m_s", "m/s", 0.2, 3.0,
      param="MPC_LAND_SPEED", in_flight=True),
    S("goto_speed", "float", "reposition speed (at most max_speed)",
      "commander.goto_speed_m_s", "m/s", 0.5, 100.0, param="DFAV_GOTO_SPEED", in_flight=True),
    S("land_disarm", "float", "landed this long -> disarm", "commander.land_disarm_s", "s",
      0.1, 20.0, param="COM_DISARM_LAND", in_flight=True),
    S("idle_disarm", "float", "armed but idle on the ground this long -> disarm",
      "commander.idle_disarm_s", "s", 1.0, 60.0, param="COM_DISARM_PRFLT", in_flight=True),
    # --- envelope
    S("geofence_horizontal", "float", "geofence |north|, |east| around home",
      "envelope.max_horizontal_m", "m", 1.0, 1e5, param="GF_MAX_HOR_DIST"),
    S("geofence_altitude", "float", "geofence ceiling above home", "envelope.max_altitude_m",
      "m", 1.0, 1e4, param="GF_MAX_VER_DIST"),
    S("max_speed", "float", "setpoint speed limit", "envelope.max_speed_m_s", "m/s", 0.1,
      100.0, param="DFAV_MAX_SPEED"),
    # --- home, housekeeping
    S("home_lat", "float", "home latitude", "home.lat_deg", "deg", -90.0, 90.0),
    S("home_lon", "float", "home longitude", "home.lon_deg", "deg", -180.0, 180.0),
    S("home_alt", "float", "home altitude AMSL", "home.alt_amsl_m", "m", -500.0, 1e4),
    S("vehicle_timeout", "float", "wall time without vehicle data -> 'link silent'",
      "daemon.vehicle_timeout_s", "s", 0.05, 60.0),
    S("rt_priority", "int", "SCHED_FIFO priority of the control thread (0: ordinary "
      "scheduling; needs CAP_SYS_NICE, refused = a warning)", "daemon.rt_priority",
      lo=0, hi=99),
    S("log_level", "str", "log level", default="info",
      choices=("debug", "info", "warning", "error")),
    # --- bus, learner, models
    S("vehicle_id", "str", "Zenoh namespace dfav/<id>/... of this vehicle", default="dfav1"),
    S("bus", "bool", "the Zenoh bus (--no-bus: no telemetry, no external models; the "
      "built-in learner still runs)", default=True),
    S("learner", "str", "builtin (only for the controllers that learn: "
      f"{', '.join(_learning_kinds())}), external (dfav-fc learner; the only mode that "
      "publishes measurements), or off", default="builtin",
      choices=("builtin", "external", "off")),
    S("learner_worker", "str", "where the builtin learner runs: a worker process (the "
      "control loop keeps the interpreter to itself) or a thread of the daemon",
      default="process", choices=("process", "thread")),
    S("learned_models", "str", "apply: the controller takes the learned models "
      "(governance- and watchdog-guarded, set aside while landing); shadow: learn and "
      "publish, fly on physics", default="apply",
      choices=("shadow", "apply")),
    S("registry", "str", "persist accepted models here; a restart resumes the last good one",
      default=None),
    # --- the learner and the observer (what a sweep tunes: dfav-gcs sweep)
    S("learner_baseline_samples", "int", "discrepancy samples (100 Hz) before the first "
      "model is fitted", "learner.baseline_samples", "samples", 12, 20000),
    S("learner_recovery_samples", "int", "post-divergence samples before a recovery fit",
      "learner.recovery_samples", "samples", 2, 2000),
    S("learner_samples_per_term", "int", "at most one active term per this many training "
      "samples in an output", "learner.samples_per_term", "samples", 1, 1000),
    S("learner_tier_margin", "float", "a richer term tier must lower the holdout error by "
      "this fraction", "learner.tier_margin", "", 0.0, 0.99),
    S("learner_divergence_tol", "float", "divergence detector: ln of the error ratio "
      "tolerated over the model's own growth", "divergence.log_tolerance", "", 0.01, 10.0),
    S("learner_divergence_k_on", "int", "divergence detector: consecutive samples over the "
      "bound that start a recovery", "divergence.k_on", "samples", 1, 1000),
    S("observer_gain", "float", "disturbance observer gain L (MPC-CFC, learned-dob; "
      "L x MPC step < 2)", "dob.gain_1_s", "1/s", 0.1, 39.0),
    S("adopt_from", "list", "also accept model updates other vehicles publish "
      "(comma-separated vehicle ids, or '*'), through the same checks as our own",
      default=()),
    S("flight_log", "str", "write the stack's flight log (per control step, .npz) at exit",
      default=None),
)
BY_KEY: dict[str, Setting] = {s.key: s for s in SETTINGS}
BY_PARAM: dict[str, Setting] = {s.param: s for s in SETTINGS if s.param}


# ---------------------------------------------------------------------- defaults
def _sections() -> dict[str, Any]:
    from dfav_fc.core.controller import ControllerConfig
    from dfav_fc.core.modes import CommanderConfig
    from dfav_fc.core.mpc import MpcConfig
    from dfav_fc.daemon import DaemonConfig
    from dfav_fc.ground import Home
    from dfav_fc.learner import STACK_LEARNER

    cc = CommanderConfig()
    ctrl = ControllerConfig()
    return {"daemon": DaemonConfig(), "commander": cc, "envelope": cc.envelope,
            "home": Home(), "controller": ctrl, "mpc": MpcConfig(), "dob": ctrl.dob,
            "learner": STACK_LEARNER, "divergence": STACK_LEARNER.divergence}


def default_of(s: Setting, sections: dict[str, Any] | None = None) -> Any:
    if not s.target:
        return s.default
    sec, fld = s.target.split(".")
    v = getattr((sections or _sections())[sec], fld)
    if s.indices:
        return v[s.indices[0]]
    if s.key == "deadline":
        return 0.0 if v is None else v
    if s.kind in ("addr",) and isinstance(v, tuple):
        return f"{v[0]}:{v[1]}"
    if s.kind == "addrs":
        return ",".join(f"{h}:{p}" for h, p in v)
    return v


def defaults() -> dict[str, Any]:
    sec = _sections()
    return {s.key: convert(s, default_of(s, sec), "default") for s in SETTINGS}


# ---------------------------------------------------------------------- values
def convert(s: Setting, value: Any, where: str) -> Any:
    """Type- and range-check one value (from TOML, the command line or a default)."""
    from dfav_fc.adapters.mavlink_link import parse_address, parse_addresses

    if value is None and s.default is None and not s.target:
        return None
    k = s.kind
    ok = {"int": isinstance(value, int) and not isinstance(value, bool),
          "float": isinstance(value, int | float) and not isinstance(value, bool),
          "bool": isinstance(value, bool),
          # a list of strings (a TOML list may hold anything: [true] is no vehicle id)
          "list": isinstance(value, str) or (isinstance(value, list | tuple)
                                             and all(isinstance(i, str) for i in value))
          }.get(k, isinstance(value, str))
    if not ok:
        raise SettingsError(f"{where}: '{s.key}' must be {k}, got {value!r}")
    try:
        if k == "addr":
            return parse_address(value)
        if k == "addrs":
            return parse_addresses(value)
        if k == "list":
            if s.key == "adopt_from":
                from dfav_fc.adapters.zenoh_bus import parse_adopt_from
                return parse_adopt_from(value if isinstance(value, str) else ",".join(value))
            return tuple(value)
    except ValueError as exc:
        raise SettingsError(f"{where}: '{s.key}': {exc}") from None
    if k == "float":
        value = float(value)
        if not math.isfinite(value):
            raise SettingsError(f"{where}: '{s.key}' must be finite, got {value}")
    if k in ("int", "float") and ((s.lo is not None and value < s.lo)
                                  or (s.hi is not None and value > s.hi)):
        raise SettingsError(f"{where}: '{s.key}' = {value} outside [{s.lo:g}, {s.hi:g}]"
                            f"{' ' + s.unit if s.unit else ''}")
    if s.key == "ground_loss_action" and value not in (0, 1, 3):
        raise SettingsError(f"{where}: 'ground_loss_action' must be 0, 1 or 3, got {value}")
    if s.choices is not None and value not in s.choices:
        raise SettingsError(f"{where}: '{s.key}' must be one of {list(s.choices)}, "
                            f"got {value!r}")
    return value


def add_arguments(p: argparse.ArgumentParser) -> None:
    """One option per setting, no defaults of their own (``resolve`` fills them)."""
    for s in SETTINGS:
        dflt = default_of(s)
        text = f"{s.help}{', ' + s.unit if s.unit else ''} (default: {dflt})"
        if s.kind == "bool":
            p.add_argument(s.flag, dest=s.key, action=argparse.BooleanOptionalAction,
                           default=argparse.SUPPRESS, help=text)
            continue

        def conv(text: str, s=s) -> Any:
            raw: Any = text
            if s.kind == "int":
                try:
                    raw = int(text)
                except ValueError:
                    raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
            elif s.kind == "float":
                try:
                    raw = float(text)
                except ValueError:
                    raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
            try:
                return convert(s, raw, "command line")
            except SettingsError as exc:
                raise argparse.ArgumentTypeError(str(exc)) from None

        p.add_argument(s.flag, dest=s.key, type=conv, default=argparse.SUPPRESS,
                       metavar=s.key.upper(), help=text)


def load_toml(path: str) -> dict[str, Any]:
    """The settings a TOML file gives (checked, keys normalised), and only those."""
    try:
        with open(path, "rb") as fh:
            raw = tomllib.load(fh)
    except OSError as exc:
        raise SettingsError(f"cannot read config {path}: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise SettingsError(f"{path}: invalid TOML: {exc}") from None
    out: dict[str, Any] = {}
    for key, value in raw.items():
        k = key.replace("-", "_")
        if k not in BY_KEY:
            raise SettingsError(f"{path}: unknown key {key!r}; valid: {sorted(BY_KEY)}")
        out[k] = convert(BY_KEY[k], value, str(path))
    return out


def resolve(args: argparse.Namespace, config_path: str | None = None) -> dict[str, Any]:
    """Defaults <- TOML file <- command line (the flags actually given)."""
    opts = defaults()
    path = config_path if config_path is not None else getattr(args, "config", None)
    if path:
        opts.update(load_toml(path))
    for k in BY_KEY:
        if hasattr(args, k):
            opts[k] = getattr(args, k)
    return opts


# ---------------------------------------------------------------------- configs
def build(opts: dict[str, Any], signing_key: bytes | None = None):
    """The DaemonConfig of resolved options (every section filled from its settings)."""
    import dataclasses

    from dfav_fc.daemon import DaemonConfig

    sec = _sections()
    values: dict[str, dict[str, Any]] = {k: {} for k in sec}
    for s in SETTINGS:
        if not s.target:
            continue
        name, fld = s.target.split(".")
        v = opts[s.key]
        if s.key == "deadline":
            v = v if v > 0 else None
        if s.indices:
            base = list(values[name].get(fld, getattr(sec[name], fld)))
            for i in s.indices:
                base[i] = v
            v = tuple(base)
        values[name][fld] = v
    env = dataclasses.replace(sec["envelope"], **values["envelope"])
    cc = dataclasses.replace(sec["commander"], envelope=env, **values["commander"])
    mpc = dataclasses.replace(sec["mpc"], **{**values["mpc"], "horizon": opts["horizon"]})
    dob = dataclasses.replace(sec["dob"], **values["dob"])
    ctrl = dataclasses.replace(sec["controller"], kind=opts["controller"], mpc=mpc, dob=dob,
                               **values["controller"])
    div = dataclasses.replace(sec["divergence"], **values["divergence"])
    learner = dataclasses.replace(sec["learner"], divergence=div, **values["learner"])
    home = dataclasses.replace(sec["home"], **values["home"])
    state = opts["signing_state_file"] or (
        f"{opts['signing_key_file']}.state.json" if signing_key is not None else None)
    return DaemonConfig(**values["daemon"], commander=cc, home=home, controller_config=ctrl,
                        signing_key=signing_key, signing_state_file=state,
                        apply_models=opts["learned_models"] == "apply",
                        flight_log=opts["flight_log"], learner_config=learner)


# The settings that shape the controller a study run flies (the MPC's and the controller's
# own), which ``dfav-gcs eval --config`` and ``dfav-gcs sweep`` take. Not the deadline: a
# wall-clock budget would make a lockstep run depend on the machine and its load.
# The learner's and the observer's settings are study keys too.
STUDY_KEYS: tuple[str, ...] = tuple(
    s.key for s in SETTINGS
    if s.target.split(".")[0] in ("mpc", "controller", "dob", "learner", "divergence")
    and s.key != "deadline")


def _study_build(overrides: dict[str, Any]):
    bad = sorted(set(overrides) - set(STUDY_KEYS))
    if bad:
        raise SettingsError(f"not a controller setting: {bad}; valid: {list(STUDY_KEYS)}")
    opts = defaults()
    opts.update({k: convert(BY_KEY[k], v, "override") for k, v in overrides.items()})
    return build(opts)


def controller_config(overrides: dict[str, Any]):
    """The ControllerConfig of the defaults with ``overrides`` (study keys), built by the
    same mapping as ``dfav-fc run`` (``build``), so a TOML file means the same to both."""
    return _study_build(overrides).controller_config


def learner_config(overrides: dict[str, Any]):
    """The built-in learner's LearnerConfig with ``overrides`` (study keys), as ``build``."""
    return _study_build(overrides).learner_config


def param_value(s: Setting, cfg) -> float:
    """The PARAM value of ``s`` in a DaemonConfig."""
    from dfav_fc.core import kinds

    sec, fld = s.target.split(".")
    obj = {"daemon": cfg, "commander": cfg.commander, "envelope": cfg.commander.envelope,
           "home": cfg.home, "controller": cfg.controller_config,
           "mpc": cfg.controller_config.mpc}[sec]     # the settings with a PARAM name
    v = getattr(obj, fld)
    if s.indices:
        v = v[s.indices[0]]
    if s.key == "controller":
        return float(kinds.kind(v).param_index)
    if v is None:
        return 0.0
    return float(v) * s.param_scale


def param_range(s: Setting) -> tuple[float, float]:
    from dfav_fc.core import kinds

    if s.key == "controller":
        return 0.0, float(len(kinds.NAMES) - 1)
    return float(s.lo) * s.param_scale, float(s.hi) * s.param_scale


def param_doc(s: Setting) -> str:
    from dfav_fc.core import kinds

    return kinds.param_doc() if s.key == "controller" else s.help


def param_unit(s: Setting) -> str:
    return "ms" if s.param_scale == 1e3 and s.unit == "s" else s.unit


def markdown_table() -> str:
    """The docs table (docs/interfaces.md), generated: key, flag, PARAM, unit, range,
    default, in flight, what."""
    lines = ["| setting (TOML key) | flag | PARAM | unit | range | default | in flight | what |",
             "|---|---|---|---|---|---|---|---|"]
    sec = _sections()
    for s in SETTINGS:
        rng = (f"{s.lo:g} .. {s.hi:g}" if s.lo is not None else
               " \\| ".join(s.choices) if s.choices else "")
        dflt = default_of(s, sec)
        dflt = "" if dflt is None or dflt == () else str(dflt)
        lines.append(f"| `{s.key}` | `{s.flag}` | {s.param or ''} | {s.unit} | {rng} | "
                     f"{dflt} | {'yes' if s.in_flight else ''} | {s.help} |")
    return "\n".join(lines)


DOCS_BEGIN = "<!-- settings table: generated by `python -m dfav_fc.settings --markdown` -->"
DOCS_END = "<!-- end of settings table -->"


def main(argv: list[str] | None = None) -> int:
    import sys

    ap = argparse.ArgumentParser(prog="python -m dfav_fc.settings",
                                 description="the settings registry of dfav-fc run")
    ap.add_argument("--markdown", action="store_true", help="the docs table")
    ap.add_argument("--write", metavar="DOC.md", default=None,
                    help="replace the table between the markers in this document")
    a = ap.parse_args(argv)
    table = markdown_table()
    if a.write:
        with open(a.write, encoding="utf-8") as fh:
            text = fh.read()
        i, j = text.index(DOCS_BEGIN), text.index(DOCS_END)
        text = text[:i] + DOCS_BEGIN + "\n\n" + table + "\n\n" + text[j:]
        with open(a.write, "w", encoding="utf-8") as fh:
            fh.write(text)
        return 0
    sys.stdout.write(table + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
