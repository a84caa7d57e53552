"""Every message on the DFAV bus, and its one encoding (schema ``dfav/1``).

Messages are frozen dataclasses: the timestamp ``t_us`` (int, microseconds of vehicle time)
comes first, then ``vehicle_id``, then the payload with SI units and frames in the field
names (``pos_ned_m``, ``vel_ned_m_s``, ``euler_rad`` = ZYX (phi, theta, psi),
``rates_frd_rad_s``, ``omega_r_rad_s``, ``delta_rad`` ...). Vectors are tuples of floats,
so a message is immutable and compares by value; ``StateMsg.x`` and friends give numpy
arrays back.

Encoding: compact UTF-8 JSON, one object per message::

    {"schema": "dfav/1", "type": "state", "vehicle_id": "v1", "data": {"t_us": ..., ...}}

``data`` holds every field except ``vehicle_id`` (which is in the header), exactly once.
JSON keeps the wire debuggable (``z_sub`` prints it) and floats round-trip exactly (Python
writes ``repr``). ``decode`` is strict: size bounded before parsing, no NaN/Infinity
literals, no duplicate keys, exactly the declared fields, exact types (``true`` is not an
int), fixed vector sizes, bounded list and string lengths, finite numbers, known schema
version and message type. Anything else, whatever the bytes, raises ``SchemaError`` (a
``ValueError``) with a message that says what was wrong; never another exception type.

``ModelUpdate`` carries a sha256 ``checksum`` of the canonical JSON of its identity and
coefficient payload (vehicle, version, parent, names, coefficients); ``decode`` verifies it
(``ChecksumError``). It is an integrity check against corruption and truncation, not an
authentication: use Zenoh's TLS and access control for that (see ``adapters.zenoh_bus``).

Key layout: ``dfav/<vehicle_id>/<topic>``, topics in ``TOPICS``; ``key_expr`` builds the
subscription form with ``*`` for all vehicles.
"""

from __future__ import annotations

import dataclasses
import hashlib
import hmac
import json
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

SCHEMA = "dfav/1"
KEY_PREFIX = "dfav"
TOPICS = ("model", "state", "reference", "actuators", "diagnostics", "learner",
          "measurement", "wind")
VEHICLE_ID_RE = re.compile(r"[A-Za-z0-9_-]{1,32}")

# Controller modes (dfav_fc.core.controller.MODES; repeated here so the schema stays light,
# a test checks the two agree) and learner event kinds.
CONTROLLER_MODES = ("lqr", "mpc", "fallback_plan", "fallback_lqr", "fallback_hover")
LEARNER_EVENT_KINDS = ("divergence", "update_accepted", "update_rejected", "learner_down",
                       "learner_up", "progress")

MAX_MESSAGE_BYTES = 1 << 20       # 1 MiB: a 1024 x 16 coefficient matrix fits easily
MAX_TEXT_CHARS = 256
MAX_NAME_CHARS = 64
MAX_FEATURES = 1024
MAX_OUTPUTS = 16
MAX_METRICS = 128
MAX_PATH_POINTS = 512
MAX_SATURATED = 16
INT64_MAX = (1 << 63) - 1
INT32_MAX = (1 << 31) - 1
_HEX64_RE = re.compile(r"[0-9a-f]{64}")


class SchemaError(ValueError):
    """A message that does not conform to the schema.

    ``kind`` classifies the failure for counters: 'parse' (not JSON / not UTF-8 / too
    large), 'version' (unknown schema), 'type' (wrong or unknown message type), 'vehicle'
    (bad or mismatched vehicle id), 'field' (missing, extra, wrong type or shape),
    'nonfinite' (NaN or Inf), 'range' (out of bounds), 'checksum'.
    """

    def __init__(self, message: str, kind: str = "field") -> None:
        super().__init__(message)
        self.kind = kind


class ChecksumError(SchemaError):
    """A model update whose coefficients do not match its sha256 checksum."""

    def __init__(self, message: str) -> None:
        super().__init__(message, "checksum")


# --------------------------------------------------------------------------- keys


def validate_vehicle_id(vehicle_id: Any) -> str:
    if not isinstance(vehicle_id, str) or VEHICLE_ID_RE.fullmatch(vehicle_id) is None:
        raise SchemaError(f"vehicle id must match [A-Za-z0-9_-]{{1,32}}, got {vehicle_id!r:.48}",
                          "vehicle")
    return vehicle_id


def _check_topic(topic: Any) -> str:
    if topic not in TOPICS:
        raise SchemaError(f"unknown topic {topic!r:.48}; topics are {TOPICS}", "type")
    return topic


def key(vehicle_id: str, topic: str) -> str:
    """The Zenoh key of one vehicle's topic: ``dfav/<vehicle_id>/<topic>``."""
    return f"{KEY_PREFIX}/{validate_vehicle_id(vehicle_id)}/{_check_topic(topic)}"


def key_expr(vehicle_id: str, topic: str) -> str:
    """Subscription key expression; ``vehicle_id='*'`` matches every vehicle."""
    if vehicle_id == "*":
        return f"{KEY_PREFIX}/*/{_check_topic(topic)}"
    return key(vehicle_id, topic)


def parse_key(text: str) -> tuple[str, str]:
    """``dfav/<vehicle_id>/<topic>`` -> (vehicle_id, topic); SchemaError otherwise."""
    parts = str(text).split("/")
    if len(parts) != 3 or parts[0] != KEY_PREFIX:
        raise SchemaError(f"not a dfav key: {text!r:.80}", "vehicle")
    return validate_vehicle_id(parts[1]), _check_topic(parts[2])


# --------------------------------------------------------------------------- field specs


def _is_int(v: Any, wire: bool) -> bool:
    if isinstance(v, bool):
        return False
    return isinstance(v, int) or (not wire and isinstance(v, np.integer))


def _to_float(name: str, v: Any, wire: bool) -> float:
    if isinstance(v, bool | np.bool_):
        raise SchemaError(f"{name}: expected a number, got a boolean")
    if not (isinstance(v, int | float) or (not wire and isinstance(v, np.integer | np.floating))):
        raise SchemaError(f"{name}: expected a number, got {type(v).__name__}")
    try:
        f = float(v)
    except (OverflowError, ValueError) as exc:
        raise SchemaError(f"{name}: number out of range", "range") from exc
    if not math.isfinite(f):
        raise SchemaError(f"{name}: must be finite, got {f}", "nonfinite")
    return f


def _as_sequence(name: str, v: Any, wire: bool) -> Sequence[Any]:
    if wire:
        if not isinstance(v, list):
            raise SchemaError(f"{name}: expected a list, got {type(v).__name__}")
        return v
    if isinstance(v, np.ndarray):
        return list(v)
    if isinstance(v, list | tuple):
        return v
    raise SchemaError(f"{name}: expected a sequence, got {type(v).__name__}")


@dataclass(frozen=True)
class Int:
    lo: int = 0
    hi: int = INT64_MAX
    optional: bool = False

    def check(self, name: str, v: Any, wire: bool) -> int | None:
        if v is None and self.optional:
            return None
        if not _is_int(v, wire):
            raise SchemaError(f"{name}: expected an integer, got {type(v).__name__}")
        i = int(v)
        if not self.lo <= i <= self.hi:
            raise SchemaError(f"{name}: {i} outside [{self.lo}, {self.hi}]", "range")
        return i


@dataclass(frozen=True)
class Float:
    lo: float = -math.inf
    hi: float = math.inf
    optional: bool = False

    def check(self, name: str, v: Any, wire: bool) -> float | None:
        if v is None and self.optional:
            return None
        if not wire and self.optional and isinstance(v, float | np.floating) and math.isnan(v):
            return None   # constructing from a NaN "not available" value (e.g. LQR cost)
        f = _to_float(name, v, wire)
        if not self.lo <= f <= self.hi:
            raise SchemaError(f"{name}: {f} outside [{self.lo}, {self.hi}]", "range")
        return f


@dataclass(frozen=True)
class Bool:
    def check(self, name: str, v: Any, wire: bool) -> bool:
        if isinstance(v, bool) or (not wire and isinstance(v, np.bool_)):
            return bool(v)
        raise SchemaError(f"{name}: expected a boolean, got {type(v).__name__}")


@dataclass(frozen=True)
class Str:
    max_len: int = MAX_TEXT_CHARS
    min_len: int = 0
    choices: tuple[str, ...] | None = None

    def check(self, name: str, v: Any, wire: bool) -> str:
        if not isinstance(v, str):
            raise SchemaError(f"{name}: expected a string, got {type(v).__name__}")
        if not self.min_len <= len(v) <= self.max_len:
            raise SchemaError(f"{name}: length {len(v)} outside [{self.min_len}, "
                              f"{self.max_len}]", "range")
        if self.choices is not None and v not in self.choices:
            raise SchemaError(f"{name}: {v!r:.48} is not one of {self.choices}", "range")
        try:
            v.encode("utf-8")
        except UnicodeEncodeError as exc:   # lone surrogates: JSON allows them, UTF-8 not
            raise SchemaError(f"{name}: not encodable as UTF-8", "field") from exc
        return v


@dataclass(frozen=True)
class Vec:
    n: int

    def check(self, name: str, v: Any, wire: bool) -> tuple[float, ...]:
        if not wire and isinstance(v, np.ndarray) and v.ndim != 1:
            raise SchemaError(f"{name}: expected {self.n} values, got shape {v.shape}")
        seq = _as_sequence(name, v, wire)
        if len(seq) != self.n:
            raise SchemaError(f"{name}: expected {self.n} values, got {len(seq)}")
        return tuple(_to_float(f"{name}[{i}]", x, wire) for i, x in enumerate(seq))


@dataclass(frozen=True)
class Matrix:
    """Rectangular rows x cols of finite floats; rows in [min_rows, max_rows]."""

    max_rows: int
    max_cols: int
    min_rows: int = 0
    cols: int | None = None    # fixed column count, else any in [1, max_cols]

    def check(self, name: str, v: Any, wire: bool) -> tuple[tuple[float, ...], ...]:
        rows = _as_sequence(name, v, wire)
        if not self.min_rows <= len(rows) <= self.max_rows:
            raise SchemaError(f"{name}: {len(rows)} rows outside [{self.min_rows}, "
                              f"{self.max_rows}]", "range")
        out = []
        width = self.cols
        for i, row in enumerate(rows):
            r = _as_sequence(f"{name}[{i}]", row, wire)
            if width is None:
                width = len(r)
                if not 1 <= width <= self.max_cols:
                    raise SchemaError(f"{name}: {width} columns outside [1, {self.max_cols}]",
                                      "range")
            if len(r) != width:
                raise SchemaError(f"{name}[{i}]: expected {width} values, got {len(r)}")
            out.append(tuple(_to_float(f"{name}[{i}][{j}]", x, wire) for j, x in enumerate(r)))
        return tuple(out)


@dataclass(frozen=True)
class StrList:
    max_items: int
    max_len: int = MAX_NAME_CHARS
    min_items: int = 0
    unique: bool = False
    choices: tuple[str, ...] | None = None

    def check(self, name: str, v: Any, wire: bool) -> tuple[str, ...]:
        seq = _as_sequence(name, v, wire)
        if not self.min_items <= len(seq) <= self.max_items:
            raise SchemaError(f"{name}: {len(seq)} items outside [{self.min_items}, "
                              f"{self.max_items}]", "range")
        item = Str(self.max_len, 1, self.choices)
        out = tuple(item.check(f"{name}[{i}]", s, wire) for i, s in enumerate(seq))
        if self.unique and len(set(out)) != len(out):
            raise SchemaError(f"{name}: names must be unique")
        return out


@dataclass(frozen=True)
class FloatDict:
    max_items: int = MAX_METRICS
    key_len: int = MAX_NAME_CHARS

    def check(self, name: str, v: Any, wire: bool) -> dict[str, float]:
        if not isinstance(v, dict if wire else Mapping):
            raise SchemaError(f"{name}: expected an object, got {type(v).__name__}")
        if len(v) > self.max_items:
            raise SchemaError(f"{name}: {len(v)} entries > {self.max_items}", "range")
        key_spec = Str(self.key_len, 1)
        return {key_spec.check(f"{name} key", k, wire): _to_float(f"{name}[{k!r:.32}]", x, wire)
                for k, x in v.items()}


def _f(spec: Any, default: Any = dataclasses.MISSING) -> Any:
    return field(default=default, metadata={"spec": spec})


T_US = Int(0, INT64_MAX)
VEHICLE = Str(32, 1)   # the regex check runs in __post_init__


class Message:
    """Base of every bus message: validates and normalises its fields on construction."""

    TYPE: ClassVar[str] = ""
    TOPIC: ClassVar[str] = ""
    t_us: int
    vehicle_id: str

    def __post_init__(self) -> None:
        self._normalise(wire=False)

    def _normalise(self, wire: bool) -> None:
        for f in dataclasses.fields(self):  # type: ignore[arg-type]
            value = getattr(self, f.name)
            if f.name == "vehicle_id":
                value = validate_vehicle_id(value)
            else:
                value = f.metadata["spec"].check(f.name, value, wire)
            object.__setattr__(self, f.name, value)
        self._validate()

    def _validate(self) -> None:
        """Cross-field checks (subclasses)."""

    def to_data(self) -> dict[str, Any]:
        """The ``data`` object of the encoding (every field but vehicle_id)."""
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self):  # type: ignore[arg-type]
            if f.name != "vehicle_id":
                v = getattr(self, f.name)
                out[f.name] = dict(v) if isinstance(v, dict) else v
        return out


def _arr(v: Sequence[float]) -> np.ndarray:
    return np.asarray(v, dtype=float)


# --------------------------------------------------------------------------- messages


@dataclass(frozen=True)
class StateMsg(Message):
    """Estimated vehicle state at t_us (the controller's x)."""

    TYPE: ClassVar[str] = "state"
    TOPIC: ClassVar[str] = "state"
    t_us: int = _f(T_US)
    vehicle_id: str = _f(VEHICLE)
    pos_ned_m: tuple[float, ...] = _f(Vec(3))
    vel_ned_m_s: tuple[float, ...] = _f(Vec(3))
    euler_rad: tuple[float, ...] = _f(Vec(3))          # ZYX (phi, theta, psi)
    rates_frd_rad_s: tuple[float, ...] = _f(Vec(3))    # (p, q, r)

    @classmethod
    def from_x(cls, t_us: int, vehicle_id: str, x: Any) -> StateMsg:
        x = _state12("x", x)
        return cls(t_us, vehicle_id, x[0:3], x[3:6], x[6:9], x[9:12])

    @property
    def x(self) -> np.ndarray:
        return _arr(self.pos_ned_m + self.vel_ned_m_s + self.euler_rad + self.rates_frd_rad_s)


def _state12(name: str, x: Any) -> np.ndarray:
    try:
        arr = np.asarray(x, dtype=float)
    except (TypeError, ValueError) as exc:
        raise SchemaError(f"{name}: not a numeric vector") from exc
    if arr.shape != (12,):
        raise SchemaError(f"{name}: expected 12 values, got shape {arr.shape}")
    return arr


@dataclass(frozen=True)
class ReferenceMsg(Message):
    """The reference state at t_us, and optionally a short preview of the reference path."""

    TYPE: ClassVar[str] = "reference"
    TOPIC: ClassVar[str] = "reference"
    t_us: int = _f(T_US)
    vehicle_id: str = _f(VEHICLE)
    pos_ned_m: tuple[float, ...] = _f(Vec(3))
    vel_ned_m_s: tuple[float, ...] = _f(Vec(3))
    euler_rad: tuple[float, ...] = _f(Vec(3))
    rates_frd_rad_s: tuple[float, ...] = _f(Vec(3))
    source: str = _f(Str(MAX_NAME_CHARS), "")                  # e.g. 'hold', 'helix'
    preview_dt_s: float = _f(Float(0.0, 10.0), 0.0)             # spacing of the preview
    preview_pos_ned_m: tuple[tuple[float, ...], ...] = _f(Matrix(MAX_PATH_POINTS, 3, cols=3), ())

    def _validate(self) -> None:
        if self.preview_pos_ned_m and not self.preview_dt_s > 0:
            raise SchemaError("preview_dt_s must be > 0 when a preview is given", "range")

    @classmethod
    def from_x(cls, t_us: int, vehicle_id: str, x_ref: Any, source: str = "",
               preview_x: Any = None, preview_dt_s: float = 0.0) -> ReferenceMsg:
        x = _state12("x_ref", x_ref)
        preview: tuple = ()
        if preview_x is not None:
            p = np.asarray(preview_x, dtype=float)
            if p.ndim != 2 or p.shape[1] < 3:
                raise SchemaError(f"preview_x must be (n, >=3), got shape {p.shape}")
            preview = tuple(map(tuple, p[:MAX_PATH_POINTS, 0:3]))
        return cls(t_us, vehicle_id, x[0:3], x[3:6], x[6:9], x[9:12], source,
                   preview_dt_s if preview else 0.0, preview)

    @property
    def x(self) -> np.ndarray:
        return _arr(self.pos_ned_m + self.vel_ned_m_s + self.euler_rad + self.rates_frd_rad_s)


@dataclass(frozen=True)
class ActuatorMsg(Message):
    """Actuator targets, the model input they stand for, and what they achieve.

    ``u = [T (N), u11, u12, u13 (m rad, the paper's vane moment inputs)]`` split into thrust
    and u_s2 so every field has one unit; ``u_cmd``/``u_achieved`` give the 4-vectors.
    """

    TYPE: ClassVar[str] = "actuators"
    TOPIC: ClassVar[str] = "actuators"
    t_us: int = _f(T_US)
    vehicle_id: str = _f(VEHICLE)
    omega_r_rad_s: float = _f(Float(0.0, 1e5))
    delta_rad: tuple[float, ...] = _f(Vec(4))
    thrust_cmd_n: float = _f(Float())
    u_s2_cmd_m_rad: tuple[float, ...] = _f(Vec(3))
    thrust_achieved_n: float = _f(Float())
    u_s2_achieved_m_rad: tuple[float, ...] = _f(Vec(3))
    saturated: tuple[str, ...] = _f(StrList(MAX_SATURATED, MAX_NAME_CHARS), ())

    @classmethod
    def from_inputs(cls, t_us: int, vehicle_id: str, omega_r_rad_s: float, delta_rad: Any,
                    u_cmd: Any, u_achieved: Any, saturated: Sequence[str] = ()) -> ActuatorMsg:
        uc, ua = np.asarray(u_cmd, dtype=float), np.asarray(u_achieved, dtype=float)
        if uc.shape != (4,) or ua.shape != (4,):
            raise SchemaError(f"u_cmd/u_achieved must be 4 values, got {uc.shape}/{ua.shape}")
        return cls(t_us, vehicle_id, omega_r_rad_s, delta_rad, uc[0], uc[1:4], ua[0], ua[1:4],
                   tuple(saturated))

    @property
    def u_cmd(self) -> np.ndarray:
        return _arr((self.thrust_cmd_n, *self.u_s2_cmd_m_rad))

    @property
    def u_achieved(self) -> np.ndarray:
        return _arr((self.thrust_achieved_n, *self.u_s2_achieved_m_rad))


@dataclass(frozen=True)
class DiagnosticsMsg(Message):
    """What the controller did this step (Algorithm 1 path, solver figures, model version)."""

    TYPE: ClassVar[str] = "diagnostics"
    TOPIC: ClassVar[str] = "diagnostics"
    t_us: int = _f(T_US)
    vehicle_id: str = _f(VEHICLE)
    mode: str = _f(Str(choices=CONTROLLER_MODES))
    reason: str = _f(Str(MAX_TEXT_CHARS))
    solve_ms: float = _f(Float(0.0, 1e7))
    compute_ms: float = _f(Float(0.0, 1e7))
    iterations: int = _f(Int(0, 1_000_000))
    cost: float | None = _f(Float(optional=True))      # None when no MPC solve (LQR)
    error_norm: float = _f(Float(0.0))
    model_version: int = _f(Int(0, INT32_MAX))
    slack_max: float | None = _f(Float(optional=True), 0.0)
    plan_pos_ned_m: tuple[tuple[float, ...], ...] = _f(Matrix(MAX_PATH_POINTS, 3, cols=3), ())


@dataclass(frozen=True)
class MeasurementMsg(Message):
    """One learner sample: ``x`` is the 12-state (layout of StateMsg.x, SI), ``u_applied`` the
    model input applied since this sample [T (N), u11, u12, u13 (m rad)]."""

    TYPE: ClassVar[str] = "measurement"
    TOPIC: ClassVar[str] = "measurement"
    t_us: int = _f(T_US)
    vehicle_id: str = _f(VEHICLE)
    x: tuple[float, ...] = _f(Vec(12))
    u_applied: tuple[float, ...] = _f(Vec(4))
    specific_force_frd_m_s2: tuple[float, ...] = _f(Vec(3))
    gyro_frd_rad_s: tuple[float, ...] = _f(Vec(3))


@dataclass(frozen=True)
class WindMsg(Message):
    """Simulation truth for the viewer: wind as air velocity in body axes (the paper's
    Delta_B; the relative air velocity is V_B - Delta_B)."""

    TYPE: ClassVar[str] = "wind"
    TOPIC: ClassVar[str] = "wind"
    t_us: int = _f(T_US)
    vehicle_id: str = _f(VEHICLE)
    wind_frd_m_s: tuple[float, ...] = _f(Vec(3))


@dataclass(frozen=True)
class LearnerEvent(Message):
    """A learner life-cycle event; ``detection_latency_s`` from divergence onset to alarm
    (divergence) or to the accepted update (update_accepted after a recovery)."""

    TYPE: ClassVar[str] = "learner_event"
    TOPIC: ClassVar[str] = "learner"
    t_us: int = _f(T_US)
    vehicle_id: str = _f(VEHICLE)
    kind: str = _f(Str(choices=LEARNER_EVENT_KINDS))
    reason: str = _f(Str(MAX_TEXT_CHARS), "")
    version: int | None = _f(Int(0, INT32_MAX, optional=True), None)
    detection_latency_s: float | None = _f(Float(0.0, 1e6, optional=True), None)


@dataclass(frozen=True)
class ModelUpdate(Message):
    """An accepted learned discrepancy model: coefficients (n_features, n_outputs), the
    learner's registry version and parent, scalar metrics, and the payload's sha256.

    ``learner_id`` and ``epoch_us`` (the publishing learner's name and its start, wall
    clock) bind the version to one run of one learner: the model gate orders versions
    within it. ``signature`` is HMAC-SHA256 (:func:`model_signature`) with the bus's model
    key over everything else; a receiver refuses an update without a valid one.
    """

    TYPE: ClassVar[str] = "model_update"
    TOPIC: ClassVar[str] = "model"
    t_us: int = _f(T_US)
    vehicle_id: str = _f(VEHICLE)
    version: int = _f(Int(1, INT32_MAX))
    parent: int | None = _f(Int(1, INT32_MAX, optional=True))
    feature_names: tuple[str, ...] = _f(StrList(MAX_FEATURES, MAX_NAME_CHARS, 1, unique=True))
    output_names: tuple[str, ...] = _f(StrList(MAX_OUTPUTS, MAX_NAME_CHARS, 1, unique=True))
    coefficients: tuple[tuple[float, ...], ...] = _f(Matrix(MAX_FEATURES, MAX_OUTPUTS, 1))
    metrics: dict[str, float] = _f(FloatDict())
    checksum: str = _f(Str(64, 0))
    learner_id: str = _f(Str(MAX_NAME_CHARS, 0), "")
    epoch_us: int = _f(T_US, 0)
    signature: str = _f(Str(64, 0), "")

    def _validate(self) -> None:
        n_f, n_o = len(self.feature_names), len(self.output_names)
        if len(self.coefficients) != n_f or any(len(r) != n_o for r in self.coefficients):
            raise SchemaError(f"coefficients must be ({n_f}, {n_o}) for the given names")
        if self.parent is not None and self.parent >= self.version:
            raise SchemaError(f"parent {self.parent} must be older than version "
                              f"{self.version}", "range")
        if _HEX64_RE.fullmatch(self.checksum) is None:
            raise SchemaError("checksum must be 64 lowercase hex digits (sha256)", "field")
        if self.signature and _HEX64_RE.fullmatch(self.signature) is None:
            raise SchemaError("signature must be empty or 64 lowercase hex digits", "field")

    @property
    def source(self) -> tuple[str, int]:
        """(learner_id, epoch_us): what the model gate orders versions within."""
        return (self.learner_id, self.epoch_us)

    def signed(self, key: bytes) -> ModelUpdate:
        """This update with its HMAC-SHA256 signature under ``key``."""
        return dataclasses.replace(self, signature=model_signature(self, key))

    def verify_signature(self, key: bytes) -> bool:
        return bool(self.signature) and hmac.compare_digest(self.signature,
                                                            model_signature(self, key))

    @staticmethod
    def payload_checksum(vehicle_id: str, version: int, parent: int | None,
                         feature_names: Sequence[str], output_names: Sequence[str],
                         coefficients: Sequence[Sequence[float]]) -> str:
        """sha256 of the canonical JSON of identity + payload (floats as repr: exact)."""
        payload = {"vehicle_id": vehicle_id, "version": int(version),
                   "parent": None if parent is None else int(parent),
                   "feature_names": list(feature_names), "output_names": list(output_names),
                   "coefficients": [[float(c) for c in row] for row in coefficients]}
        text = json.dumps(payload, sort_keys=True, separators=(",", ":"), allow_nan=False)
        return hashlib.sha256(text.encode("utf-8")).hexdigest()

    def compute_checksum(self) -> str:
        return self.payload_checksum(self.vehicle_id, self.version, self.parent,
                                     self.feature_names, self.output_names, self.coefficients)

    def verify_checksum(self) -> bool:
        return self.checksum == self.compute_checksum()

    @classmethod
    def create(cls, t_us: int, vehicle_id: str, version: int, parent: int | None,
               feature_names: Sequence[str], output_names: Sequence[str], coefficients: Any,
               metrics: Mapping[str, float] | None = None, *, learner_id: str = "",
               epoch_us: int = 0) -> ModelUpdate:
        """Build an update with its checksum filled in (unsigned: see :meth:`signed`)."""
        msg = cls(t_us, vehicle_id, version, parent, tuple(feature_names), tuple(output_names),
                  coefficients, dict(metrics or {}), "0" * 64, learner_id, epoch_us)
        return dataclasses.replace(msg, checksum=msg.compute_checksum())

    @property
    def coef(self) -> np.ndarray:
        """Coefficients as an (n_features, n_outputs) array."""
        return np.asarray(self.coefficients, dtype=float).reshape(
            len(self.feature_names), len(self.output_names))


def model_signature(msg: ModelUpdate, key: bytes) -> str:
    """HMAC-SHA256 under ``key`` of the canonical JSON of every field but the signature."""
    if len(key) < 16:
        raise ValueError("a model signing key needs at least 16 bytes")
    doc = {"vehicle_id": msg.vehicle_id, **msg.to_data()}
    doc.pop("signature")
    text = json.dumps(doc, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hmac.new(key, text.encode("utf-8"), hashlib.sha256).hexdigest()


MESSAGE_TYPES: tuple[type[Message], ...] = (ModelUpdate, StateMsg, ReferenceMsg, ActuatorMsg,
                                            DiagnosticsMsg, LearnerEvent, MeasurementMsg,
                                            WindMsg)
TYPE_BY_NAME: dict[str, type[Message]] = {c.TYPE: c for c in MESSAGE_TYPES}
TYPE_BY_TOPIC: dict[str, type[Message]] = {c.TOPIC: c for c in MESSAGE_TYPES}
assert set(TYPE_BY_TOPIC) == set(TOPICS)


# --------------------------------------------------------------------------- encoding


def encode(msg: Message) -> bytes:
    """The wire form of a message (compact UTF-8 JSON, schema ``dfav/1``)."""
    if not isinstance(msg, MESSAGE_TYPES):
        raise SchemaError(f"not a bus message: {type(msg).__name__}", "type")
    doc = {"schema": SCHEMA, "type": msg.TYPE, "vehicle_id": msg.vehicle_id,
           "data": msg.to_data()}
    return json.dumps(doc, separators=(",", ":"), allow_nan=False,
                      ensure_ascii=False).encode("utf-8")


def _reject_constant(name: str) -> Any:
    raise SchemaError(f"non-finite literal {name} is not allowed", "nonfinite")


def _no_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in pairs:
        if k in out:
            raise SchemaError(f"duplicate key {k!r:.48}", "parse")
        out[k] = v
    return out


def _parse_int(text: str) -> int:
    if len(text) > 20:     # beyond int64: refuse before int() does quadratic work
        raise SchemaError(f"integer literal too long ({len(text)} digits)", "range")
    return int(text)


_HEADER_KEYS = frozenset(("schema", "type", "vehicle_id", "data"))


def decode(data: Any, expected_type: type[Message] | None = None) -> Message:
    """Parse and validate one message; ``expected_type`` (a message class) or any type.

    Raises ``SchemaError`` (``ChecksumError`` for a model update that fails its checksum)
    for every malformed input, and nothing else.
    """
    try:
        return _decode(data, expected_type)
    except SchemaError:
        raise
    except RecursionError as exc:
        raise SchemaError("payload nested too deeply", "parse") from exc
    except Exception as exc:  # belt and braces: nothing but SchemaError leaves decode
        raise SchemaError(f"invalid payload ({type(exc).__name__}: {exc})"[:300],
                          "parse") from exc


def _decode(data: Any, expected_type: type[Message] | None) -> Message:
    if not isinstance(data, bytes | bytearray | memoryview):
        raise SchemaError(f"payload must be bytes, got {type(data).__name__}", "parse")
    if len(data) > MAX_MESSAGE_BYTES:
        raise SchemaError(f"payload of {len(data)} bytes exceeds {MAX_MESSAGE_BYTES}", "parse")
    try:
        text = bytes(data).decode("utf-8")
    except UnicodeDecodeError as exc:
        raise SchemaError(f"payload is not UTF-8 ({exc.reason})", "parse") from exc
    try:
        doc = json.loads(text, parse_constant=_reject_constant, parse_int=_parse_int,
                         object_pairs_hook=_no_duplicates)
    except json.JSONDecodeError as exc:
        raise SchemaError(f"payload is not JSON ({exc.msg} at {exc.pos})", "parse") from exc
    except ValueError as exc:   # e.g. int() limits
        if isinstance(exc, SchemaError):
            raise
        raise SchemaError(f"payload is not valid JSON ({exc})"[:300], "parse") from exc
    if not isinstance(doc, dict):
        raise SchemaError(f"payload must be a JSON object, got {type(doc).__name__}", "parse")
    if set(doc) != _HEADER_KEYS:
        raise SchemaError(f"header keys must be {sorted(_HEADER_KEYS)}, got "
                          f"{sorted(map(str, doc))[:8]}", "field")
    if doc["schema"] != SCHEMA:
        raise SchemaError(f"unsupported schema {doc['schema']!r:.32} (this build speaks "
                          f"{SCHEMA!r})", "version")
    name = doc["type"]
    cls = TYPE_BY_NAME.get(name) if isinstance(name, str) else None
    if cls is None:
        raise SchemaError(f"unknown message type {name!r:.48}", "type")
    if expected_type is not None and cls is not expected_type:
        raise SchemaError(f"expected a {expected_type.TYPE!r} message, got {name!r}", "type")
    vehicle_id = validate_vehicle_id(doc["vehicle_id"])
    body = doc["data"]
    if not isinstance(body, dict):
        raise SchemaError(f"data must be an object, got {type(body).__name__}", "field")
    fields = [f for f in dataclasses.fields(cls) if f.name != "vehicle_id"]
    names = {f.name for f in fields}
    if set(body) != names:
        missing, extra = names - set(body), set(body) - names
        raise SchemaError(f"{name}: missing fields {sorted(missing)}, unexpected "
                          f"{sorted(map(str, extra))[:8]}", "field")
    values = {f.name: f.metadata["spec"].check(f.name, body[f.name], True) for f in fields}
    msg = cls(vehicle_id=vehicle_id, **values)
    if isinstance(msg, ModelUpdate) and not msg.verify_checksum():
        raise ChecksumError(f"model update v{msg.version} for {vehicle_id}: checksum mismatch "
                            "(payload corrupted or altered)")
    return msg


def topic_of(msg: Message) -> str:
    return msg.TOPIC
