"""Thin adapter over eclipse-zenoh 1.x: typed publish/subscribe of ``dfav_fc.schema`` messages.

Network defaults are loopback only and never multicast:

* multicast scouting is OFF (no UDP 224.0.0.224 traffic leaves the host);
* a session listens on ``tcp/127.0.0.1:<port>`` and/or connects to explicit endpoints;
* gossip scouting (on by default) only travels over links that already exist, so peers
  that connected to the same hub find each other and link directly: the mesh survives
  the hub going away. Gossip advertises the listen locators, which are loopback here.

Topology on one machine: the daemon is the hub (``BusConfig.hub()``: listen on
``tcp/127.0.0.1:7447``); ground tools and an external learner are spokes
(``BusConfig.spoke()``: connect to it, listen on an ephemeral loopback port). Peers retry
a connect endpoint in the background, so start order does not matter. Across machines:
run a Zenoh router (``zenohd``) and point every session's ``connect`` at it
(``--zenoh-connect tcp/<router>:7447``), or let the daemon listen on its vehicle network
address (``--zenoh-listen tcp/10.0.0.5:7447``).

TLS and access control pass straight through to Zenoh: either a Zenoh JSON5 config file
(``config_file`` / ``--zenoh-config``; our mode, endpoints and scouting settings are applied
on top of it), or single keys in ``overrides`` (``--zenoh-set KEY=JSON5``), applied last::

    BusConfig(listen=("tls/0.0.0.0:7447",), overrides=(
        ("transport/link/tls/listen_certificate", '"/etc/dfav/vehicle.pem"'),
        ("transport/link/tls/listen_private_key", '"/etc/dfav/vehicle.key"'),
        ("transport/link/tls/root_ca_certificate", '"/etc/dfav/ca.pem"'),
        ("transport/link/tls/enable_mtls", "true"),
        ("access_control", '{"enabled": true, "default_permission": "deny", ...}')))

Model updates are signed: ``Bus.publish`` signs every ``ModelUpdate`` with the model key
(HMAC-SHA256, ``dfav_fc.adapters.model_key``; ``--model-key FILE``), and
``ModelUpdateReceiver``, the controller's side, refuses and counts one that is unsigned or
wrongly signed. The receiver only decodes, authenticates and routes (its own vehicle, and
with ``adopt_from`` those named: ``dfav-fc run --adopt-from dfav2,dfav3`` or ``'*'``); the
flight stack's one model gate (``dfav_fc.core.model_gate``) checks the model itself.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import re
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh

from dfav_fc.adapters.model_key import load_model_key
from dfav_fc.schema import (
    TYPE_BY_TOPIC,
    Message,
    ModelUpdate,
    SchemaError,
    decode,
    encode,
    key,
    key_expr,
    parse_key,
    validate_vehicle_id,
)

log = logging.getLogger(__name__)

DEFAULT_PORT = 7447
LIVELINESS_PREFIX = "dfav-live"
MODES = ("peer", "client", "router")
_ENDPOINT_RE = re.compile(r"[a-z][a-z0-9+-]*/\S+")
# Topics whose messages must not be dropped under congestion (rare, important).
_RELIABLE_TOPICS = frozenset(("model", "learner"))


@dataclass(frozen=True)
class BusConfig:
    """Zenoh session settings; the defaults are a loopback-only peer that talks to no one."""

    mode: str = "peer"
    listen: tuple[str, ...] = ("tcp/127.0.0.1:0",)
    connect: tuple[str, ...] = ()
    multicast_scouting: bool = False
    gossip_scouting: bool = True
    connect_retry_max_ms: int = 1000
    config_file: str | None = None
    overrides: tuple[tuple[str, str], ...] = ()
    model_key_file: str | None = None     # None: dfav_fc.adapters.model_key's default

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"zenoh mode must be one of {MODES}, got {self.mode!r}")
        object.__setattr__(self, "listen", tuple(self.listen))
        object.__setattr__(self, "connect", tuple(self.connect))
        object.__setattr__(self, "overrides", tuple(tuple(o) for o in self.overrides))
        for ep in self.listen + self.connect:
            if not isinstance(ep, str) or _ENDPOINT_RE.fullmatch(ep) is None:
                raise ValueError(f"zenoh endpoint must look like 'tcp/127.0.0.1:7447', got {ep!r}")
        if self.mode == "client" and not self.connect:
            raise ValueError("a zenoh client needs at least one connect endpoint")
        if not 10 <= self.connect_retry_max_ms <= 600_000:
            raise ValueError("connect_retry_max_ms must be in [10, 600000]")
        for o in self.overrides:
            if len(o) != 2 or not all(isinstance(s, str) and s for s in o):
                raise ValueError(f"override must be (json5 key path, json5 value), got {o!r}")

    @staticmethod
    def hub(port: int = DEFAULT_PORT, host: str = "127.0.0.1") -> BusConfig:
        """Listen on a known loopback port: the session others connect to (the daemon)."""
        return BusConfig(listen=(f"tcp/{host}:{int(port)}",))

    @staticmethod
    def spoke(port: int = DEFAULT_PORT, host: str = "127.0.0.1") -> BusConfig:
        """Connect to a hub; listen on an ephemeral loopback port for direct gossip links."""
        return BusConfig(listen=("tcp/127.0.0.1:0",), connect=(f"tcp/{host}:{int(port)}",))

    def to_zenoh(self) -> zenoh.Config:
        conf = zenoh.Config.from_file(self.config_file) if self.config_file else zenoh.Config()
        retry = {"period_init_ms": min(100, self.connect_retry_max_ms),
                 "period_max_ms": self.connect_retry_max_ms, "period_increase_factor": 2}
        settings = [
            ("mode", json.dumps(self.mode)),
            ("scouting/multicast/enabled", json.dumps(self.multicast_scouting)),
            ("scouting/gossip/enabled", json.dumps(self.gossip_scouting)),
            ("listen/endpoints", json.dumps(list(self.listen))),
            ("connect/endpoints", json.dumps(list(self.connect))),
            ("connect/retry", json.dumps(retry)),
            *self.overrides,
        ]
        for path, value in settings:
            try:
                conf.insert_json5(path, value)
            except zenoh.ZError as exc:
                raise ValueError(f"zenoh config {path}={value}: {exc}") from exc
        return conf


def parse_adopt_from(value: str | Sequence[str] | None) -> tuple[str, ...]:
    """``--adopt-from`` text ('dfav1,dfav2', '*', '' or None) -> validated vehicle ids;
    ``('*',)`` means every vehicle."""
    if value is None:
        return ()
    items = value.split(",") if isinstance(value, str) else list(value)
    ids = tuple(dict.fromkeys(i.strip() for i in items if i.strip()))
    if "*" in ids:
        return ("*",)
    return tuple(validate_vehicle_id(i) for i in ids)


def add_bus_arguments(p: argparse.ArgumentParser, role: str = "spoke") -> None:
    """``--zenoh-*`` options; ``role`` 'hub' (listen on the port) or 'spoke' (connect to it)."""
    g = p.add_argument_group("zenoh bus")
    g.add_argument("--zenoh-mode", choices=MODES, default="peer")
    g.add_argument("--zenoh-port", type=int, default=DEFAULT_PORT,
                   help=f"loopback hub port (default {DEFAULT_PORT}); ignored with explicit "
                        "--zenoh-listen/--zenoh-connect")
    g.add_argument("--zenoh-listen", action="append", default=None, metavar="ENDPOINT",
                   help="listen endpoint, e.g. tcp/127.0.0.1:7447 (repeatable)")
    g.add_argument("--zenoh-connect", action="append", default=None, metavar="ENDPOINT",
                   help="connect endpoint, e.g. tcp/192.168.1.10:7447 (repeatable)")
    g.add_argument("--zenoh-config", default=None, metavar="FILE",
                   help="Zenoh JSON5 config (TLS, access control), our settings on top")
    g.add_argument("--zenoh-set", action="append", default=[], metavar="KEY=JSON5",
                   help="one Zenoh config key, applied last (repeatable)")
    g.add_argument("--zenoh-multicast", action="store_true",
                   help="enable multicast scouting (off by default: it leaves the host)")
    g.add_argument("--model-key", default=None, metavar="FILE",
                   help="key signing model updates on the bus: 64 hex digits or a passphrase "
                        "(default ~/.config/dfav/model.key, created on first use)")
    p.set_defaults(_zenoh_role=role)


def bus_config_from_args(args: argparse.Namespace) -> BusConfig:
    role = getattr(args, "_zenoh_role", "spoke")
    base = BusConfig.hub(args.zenoh_port) if role == "hub" else BusConfig.spoke(args.zenoh_port)
    listen = tuple(args.zenoh_listen) if args.zenoh_listen else base.listen
    connect = tuple(args.zenoh_connect) if args.zenoh_connect else base.connect
    if args.zenoh_listen and not args.zenoh_connect and role == "spoke":
        connect = ()     # explicit listen only: the user builds the topology
    overrides = []
    for item in args.zenoh_set:
        k, sep, v = item.partition("=")
        if not sep:
            raise ValueError(f"--zenoh-set expects KEY=JSON5, got {item!r}")
        overrides.append((k.strip(), v.strip()))
    if args.zenoh_config and not Path(args.zenoh_config).is_file():
        raise ValueError(f"zenoh config file not found: {args.zenoh_config}")
    return BusConfig(mode=args.zenoh_mode, listen=listen, connect=connect,
                     multicast_scouting=args.zenoh_multicast, config_file=args.zenoh_config,
                     overrides=tuple(overrides), model_key_file=args.model_key)


# --------------------------------------------------------------------------- bus


class BusError(RuntimeError):
    """The session could not be opened (e.g. the listen port is taken)."""


MessageCallback = Callable[[Message], None]
ErrorCallback = Callable[[str, SchemaError], None]


class Subscription:
    def __init__(self, bus: Bus, sub: Any, key_expression: str) -> None:
        self._bus, self._sub, self.key_expr = bus, sub, key_expression

    def close(self) -> None:
        sub, self._sub = self._sub, None
        if sub is not None:
            with contextlib.suppress(zenoh.ZError):   # session already closed
                sub.undeclare()
            self._bus._forget(self)


class Bus:
    """One Zenoh session speaking ``dfav/1`` for ``vehicle_id`` (default for subscriptions).

    ``publish`` never raises on transport errors (telemetry must not stop the control loop):
    it returns False and counts. Callbacks run on Zenoh's threads; an exception in one is
    caught and counted. ``counters()``: published, publish_errors, received, decode_errors,
    callback_errors.
    """

    def __init__(self, config: BusConfig | None = None, vehicle_id: str = "dfav1") -> None:
        self.vehicle_id = validate_vehicle_id(vehicle_id)
        self.config = config or BusConfig()
        self._lock = threading.Lock()
        self._counters = dict.fromkeys(("published", "publish_errors", "received",
                                        "decode_errors", "callback_errors"), 0)
        self._publishers: dict[str, Any] = {}
        self._subs: list[Subscription] = []
        self._queryables: list[Any] = []
        self._closed = False
        self._model_key: bytes | None = None
        self.reliable_topics = set(_RELIABLE_TOPICS)    # before their first publish
        try:
            self._session = zenoh.open(self.config.to_zenoh())
        except zenoh.ZError as exc:
            raise BusError(f"cannot open the zenoh session (listen {list(self.config.listen)}"
                           f", connect {list(self.config.connect)}): {exc}") from exc

    # ---------------------------------------------------------------- life cycle
    def __enter__(self) -> Bus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def model_key(self) -> bytes:
        """The model signing key (read, or created, on first use; ``ModelKeyError``)."""
        if self._model_key is None:
            self._model_key = load_model_key(self.config.model_key_file)
        return self._model_key

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
            subs, self._subs = list(self._subs), []
            pubs, self._publishers = list(self._publishers.values()), {}
            qs, self._queryables = list(self._queryables), []
        for s in subs:
            s._sub, sub = None, s._sub
            if sub is not None:
                with contextlib.suppress(zenoh.ZError):
                    sub.undeclare()
        for obj in pubs + qs:
            with contextlib.suppress(zenoh.ZError):
                obj.undeclare()
        with contextlib.suppress(zenoh.ZError):
            self._session.close()

    def _forget(self, sub: Subscription) -> None:
        with self._lock:
            if sub in self._subs:
                self._subs.remove(sub)

    def _count(self, name: str, n: int = 1) -> None:
        with self._lock:
            self._counters[name] += n

    def counters(self) -> dict[str, int]:
        with self._lock:
            return dict(self._counters)

    def peers(self) -> int:
        """Number of Zenoh peers and routers this session is linked to now."""
        info = self._session.info
        return len(info.peers_zid()) + len(info.routers_zid())

    def wait_for_peers(self, n: int = 1, timeout_s: float = 5.0) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.peers() >= n:
                return True
            time.sleep(0.02)
        return self.peers() >= n

    # ---------------------------------------------------------------- publish
    def _publisher(self, k: str, topic: str) -> Any:
        pub = self._publishers.get(k)
        if pub is None:
            cc = (zenoh.CongestionControl.BLOCK if topic in self.reliable_topics
                  else zenoh.CongestionControl.DROP)
            pub = self._session.declare_publisher(
                k, encoding=zenoh.Encoding.APPLICATION_JSON, congestion_control=cc)
            self._publishers[k] = pub
        return pub

    def publish(self, topic: str, msg: Message) -> bool:
        """Publish ``msg`` on ``dfav/<msg.vehicle_id>/<topic>``; False on transport failure.

        A message of the wrong type for the topic is a programming error (SchemaError)."""
        cls = TYPE_BY_TOPIC.get(topic)
        if cls is None or not isinstance(msg, cls):
            raise SchemaError(f"topic {topic!r} carries {cls.__name__ if cls else 'nothing'}, "
                              f"got {type(msg).__name__}", "type")
        payload = self._wire(msg)
        k = key(msg.vehicle_id, topic)
        try:
            with self._lock:
                if self._closed:
                    raise RuntimeError("bus closed")
                pub = self._publisher(k, topic)
            pub.put(payload)
        except (zenoh.ZError, RuntimeError) as exc:
            self._count("publish_errors")
            log.debug("publish %s failed: %s", k, exc)
            return False
        self._count("published")
        return True

    def _wire(self, msg: Message) -> bytes:
        """The encoding of ``msg``; a model update signed with the model key first."""
        if isinstance(msg, ModelUpdate) and not msg.signature:
            msg = msg.signed(self.model_key)
        return encode(msg)

    # ---------------------------------------------------------------- presence
    def announce(self, role: str, vehicle_id: str | None = None) -> None:
        """Declare a liveliness token ``dfav-live/<vehicle_id>/<role>`` (until ``close``).

        Call it after subscribing: declarations travel in order, so whoever sees the token
        also knows the subscriptions (``wait_for_role``), i.e. a publisher that waits for
        it loses no message to a subscription still in flight."""
        role = validate_vehicle_id(role)       # same alphabet as vehicle ids
        k = f"{LIVELINESS_PREFIX}/{validate_vehicle_id(vehicle_id or self.vehicle_id)}/{role}"
        token = self._session.liveliness().declare_token(k)
        with self._lock:
            self._queryables.append(token)

    def watch_role(self, role: str, callback: Callable[[bool], None],
                   vehicle_id: str | None = None) -> None:
        """``callback(True)`` when some session announces ``role`` for ``vehicle_id``, and
        ``callback(False)`` when its token goes (a clean close or a killed process: the
        router or peer drops the token with the session). Runs on Zenoh's threads; the
        current state is delivered at once (history)."""
        role = validate_vehicle_id(role)
        k = f"{LIVELINESS_PREFIX}/{validate_vehicle_id(vehicle_id or self.vehicle_id)}/{role}"

        def on_sample(sample: Any) -> None:
            try:
                callback(sample.kind == zenoh.SampleKind.PUT)
            except Exception:  # noqa: BLE001
                self._count("callback_errors")
                log.exception("liveliness callback for %s failed", k)

        sub = self._session.liveliness().declare_subscriber(k, on_sample, history=True)
        with self._lock:
            self._queryables.append(sub)

    def roles_alive(self, vehicle_id: str = "*", timeout_s: float = 0.5) -> list[str]:
        """Liveliness keys currently announced for ``vehicle_id`` ('*' = any)."""
        ke = f"{LIVELINESS_PREFIX}/{vehicle_id}/*"
        out = []
        for reply in self._session.liveliness().get(ke, timeout=timeout_s):
            if reply.ok is not None:
                out.append(str(reply.ok.key_expr))
        return out

    def wait_for_role(self, role: str, vehicle_id: str | None = None,
                      timeout_s: float = 10.0) -> bool:
        """Until some session announced ``role`` for ``vehicle_id`` ('*' for any vehicle)."""
        vid = vehicle_id or self.vehicle_id
        deadline = time.monotonic() + timeout_s
        while True:
            left = deadline - time.monotonic()
            if any(k.endswith(f"/{role}") for k in self.roles_alive(
                    vid, timeout_s=max(0.05, min(0.5, left)))):
                return True
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.02)

    def put_raw(self, topic: str, payload: bytes, vehicle_id: str | None = None) -> None:
        """Publish raw bytes (tests and tools: lets one inject malformed payloads)."""
        self._session.put(key(vehicle_id or self.vehicle_id, topic), payload)

    # ---------------------------------------------------------------- subscribe
    def _decoder(self, topic: str, callback: MessageCallback,
                 on_error: ErrorCallback | None) -> Callable[[Any], None]:
        cls = TYPE_BY_TOPIC[topic]

        def handle(sample: Any) -> None:
            k = str(sample.key_expr)
            self._count("received")
            try:
                vid, _ = parse_key(k)
                msg = decode(sample.payload.to_bytes(), cls)
                if msg.vehicle_id != vid:
                    raise SchemaError(f"message for vehicle {msg.vehicle_id!r} published on "
                                      f"{k!r}", "vehicle")
            except SchemaError as exc:
                self._count("decode_errors")
                log.debug("dropping %s: %s", k, exc)
                if on_error is not None:
                    try:
                        on_error(k, exc)
                    except Exception:  # noqa: BLE001 - a broken handler must not kill zenoh
                        self._count("callback_errors")
                return
            try:
                callback(msg)
            except Exception:  # noqa: BLE001
                self._count("callback_errors")
                log.exception("callback for %s failed", k)

        return handle

    def subscribe(self, topic: str, callback: MessageCallback, vehicle_id: str | None = None,
                  on_error: ErrorCallback | None = None) -> Subscription:
        """Decoded messages of ``topic`` for this bus's vehicle, ``vehicle_id``, or '*' (all).

        Malformed payloads are dropped, counted (decode_errors) and passed to ``on_error``.
        """
        if topic not in TYPE_BY_TOPIC:
            raise SchemaError(f"unknown topic {topic!r}", "type")
        ke = key_expr(self.vehicle_id if vehicle_id is None else vehicle_id, topic)
        with self._lock:
            if self._closed:
                raise RuntimeError("bus closed")
        sub = self._session.declare_subscriber(ke, self._decoder(topic, callback, on_error))
        s = Subscription(self, sub, ke)
        with self._lock:
            self._subs.append(s)
        return s

    # ---------------------------------------------------------------- latest-value queries
    def serve_latest(self, topic: str, latest: Callable[[], Message | None],
                     vehicle_id: str | None = None) -> None:
        """Answer Zenoh queries on ``dfav/<id>/<topic>`` with ``latest()`` (if not None), so a
        late joiner (a restarted controller) can fetch, e.g., the current model."""
        k = key(vehicle_id or self.vehicle_id, topic)

        def on_query(query: Any) -> None:
            try:
                msg = latest()
                if msg is not None:
                    query.reply(k, self._wire(msg), encoding=zenoh.Encoding.APPLICATION_JSON)
            except Exception:  # noqa: BLE001
                self._count("callback_errors")
                log.exception("query handler for %s failed", k)

        q = self._session.declare_queryable(k, on_query)
        with self._lock:
            self._queryables.append(q)

    def query_latest(self, topic: str, vehicle_id: str | None = None,
                     timeout_s: float = 1.0) -> list[Message]:
        """Ask every ``serve_latest`` responder for ``topic``; decoded, valid replies only."""
        cls = TYPE_BY_TOPIC[topic]
        k = key(vehicle_id or self.vehicle_id, topic)
        out: list[Message] = []
        for reply in self._session.get(k, timeout=timeout_s):
            sample = reply.ok
            if sample is None:
                continue
            try:
                msg = decode(sample.payload.to_bytes(), cls)
            except SchemaError:
                self._count("decode_errors")
                continue
            out.append(msg)
        return out


# --------------------------------------------------------------------------- model updates


RECEIVER_COUNTERS = ("received", "forwarded", "adopted", "foreign_vehicle", "unsigned",
                     "bad_signature", "bad_checksum", "non_finite", "decode_errors")


class ModelUpdateReceiver:
    """Model updates from the bus to the flight stack: decode, authenticate, route.

    Subscribes to our own ``dfav/<id>/model`` (``own``: an external learner) and to the
    ``adopt_from`` vehicles'. An update is forwarded to ``sink.offer`` (the stack's
    ``ModelHandoff``, in front of its one ``ModelGate``) with its source (learner id and
    epoch) only if it decodes, passes its checksum, carries a valid signature under the
    bus's model key, and names a vehicle we take models from. Everything about the model
    itself (library, shape, values, version order) is the gate's to check. Runs on Zenoh's
    threads; ``sink.offer`` must be thread-safe (the hand-off is).
    """

    def __init__(self, bus: Bus, sink: Any, *, vehicle_id: str | None = None,
                 fetch_latest_s: float | None = None,
                 adopt_from: str | Sequence[str] | None = None, own: bool = True,
                 key: bytes | None = None) -> None:
        """``own=False``: only the ``adopt_from`` vehicles' models (the built-in learner
        hands ours over in-process; the bus copy must not come back). ``key``: the model
        key (default: the bus's)."""
        self.vehicle_id = validate_vehicle_id(vehicle_id or bus.vehicle_id)
        self.adopt_from = tuple(i for i in parse_adopt_from(adopt_from) if i != self.vehicle_id)
        self.sink = sink
        self._key = key if key is not None else bus.model_key
        self._lock = threading.Lock()
        self._counters = dict.fromkeys(RECEIVER_COUNTERS, 0)
        self.last_reject: str | None = None
        self._sub = None
        self._adopt_subs: list[Subscription] = []
        if own:
            self._sub = bus.subscribe("model", self.offer, self.vehicle_id,
                                      on_error=self._on_error)
        for other in self.adopt_from:
            self._adopt_subs.append(bus.subscribe("model", self._offer_adopted, other,
                                                  on_error=self._on_adopted_error))
        if fetch_latest_s and own:
            for msg in bus.query_latest("model", self.vehicle_id, fetch_latest_s):
                self.offer(msg)

    def close(self) -> None:
        if self._sub is not None:
            self._sub.close()
            self._sub = None
        subs, self._adopt_subs = self._adopt_subs, []
        for sub in subs:
            sub.close()

    def adopts(self, vehicle_id: str) -> bool:
        """Whether updates published by ``vehicle_id`` may be applied to this controller."""
        return vehicle_id == self.vehicle_id or "*" in self.adopt_from or \
            vehicle_id in self.adopt_from

    def _offer_adopted(self, msg: Message) -> None:
        # A '*' subscription also delivers our own updates, which the own one already does.
        # Without one (own=False: the built-in learner), our own copy must not come back.
        if getattr(msg, "vehicle_id", None) != self.vehicle_id:
            self.offer(msg)

    def _on_adopted_error(self, k: str, exc: SchemaError) -> None:
        # Own key: counted by the own subscription, when there is one.
        if k != key(self.vehicle_id, "model") or self._sub is None:
            self._on_error(k, exc)

    def _count(self, name: str, reason: str | None = None) -> str:
        with self._lock:
            self._counters["received"] += 1
            self._counters[name] += 1
            if reason is not None:
                self.last_reject = reason
        return name

    def counters(self) -> dict[str, int]:
        with self._lock:
            return dict(self._counters)

    def _on_error(self, k: str, exc: SchemaError) -> None:
        name = {"checksum": "bad_checksum", "vehicle": "foreign_vehicle",
                "nonfinite": "non_finite"}.get(exc.kind, "decode_errors")
        self._count(name, f"{k}: {exc}")

    def offer(self, msg: Message) -> str:
        """One decoded update; returns 'forwarded' or the counter it was refused under."""
        if not isinstance(msg, ModelUpdate):
            return self._count("decode_errors", f"not a model update: {type(msg).__name__}")
        what = f"{msg.vehicle_id} v{msg.version}"
        if not self.adopts(msg.vehicle_id):
            return self._count("foreign_vehicle", f"{what}: a vehicle we do not adopt from")
        if not msg.verify_checksum():
            return self._count("bad_checksum", f"{what}: checksum mismatch")
        if not msg.signature:
            return self._count("unsigned", f"{what}: unsigned")
        if not msg.verify_signature(self._key):
            return self._count("bad_signature", f"{what}: signature does not verify "
                               "under our model key")
        # Our own learner's models take effect at their fit time (msg.t_us) + the hand-off
        # budget; a fleet's when they arrive.
        own = msg.vehicle_id == self.vehicle_id
        self.sink.offer(msg.version, msg.feature_names, msg.coef,
                        output_names=msg.output_names, source=msg.source,
                        **({"t_fit_us": msg.t_us} if own else {}))
        with self._lock:
            self._counters["received"] += 1
            self._counters["forwarded"] += 1
            self._counters["adopted"] += msg.vehicle_id != self.vehicle_id
        return "forwarded"
