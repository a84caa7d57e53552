"""Control-loop and learner output onto the bus (the daemon and the lockstep harness use it).

* ``TelemetryPublisher.publish_step``: per control step, the reference, state, actuator and
  diagnostics messages (optionally rate-limited in vehicle time) and, every step, the
  measurement an external learner needs (``dfav-fc learner``).
* ``LearnerPublisher``: a ``LearnerThread``'s accepted models as ``ModelUpdate`` and its
  life cycle (divergence, rejections, up/down) as ``LearnerEvent``; it also answers
  late joiners' queries for the current model.
* Conversions between the core's types and the schema's messages.

Nothing here raises into the control loop: a message that cannot be built (a non-finite
value) or sent is counted and skipped.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import threading
import time
from collections.abc import Mapping
from typing import Any, Protocol

import numpy as np

from dfav_fc.handoff import fit_time_us
from dfav_fc.schema import (
    MAX_METRICS,
    MAX_NAME_CHARS,
    MAX_PATH_POINTS,
    MAX_TEXT_CHARS,
    ActuatorMsg,
    DiagnosticsMsg,
    LearnerEvent,
    MeasurementMsg,
    Message,
    ModelUpdate,
    ReferenceMsg,
    SchemaError,
    StateMsg,
    WindMsg,
    validate_vehicle_id,
)

log = logging.getLogger(__name__)


class Publisher(Protocol):
    def publish(self, topic: str, msg: Message) -> bool: ...


def to_t_us(t_s: float) -> int:
    return int(round(float(t_s) * 1e6))


# --------------------------------------------------------------------------- conversions


def measurement_msg(vehicle_id: str, m: Any) -> MeasurementMsg:
    """From the core's ``discrepancy.Measurement`` (t_us, x, u, specific force, gyro)."""
    return MeasurementMsg(int(m.t_us), vehicle_id, np.asarray(m.x, float), np.asarray(m.u, float),
                          np.asarray(m.specific_force_frd_m_s2, float),
                          np.asarray(m.gyro_frd_rad_s, float))


def core_measurement(msg: MeasurementMsg) -> Any:
    """The learner's input type (``dfav_fc.core.discrepancy.Measurement``)."""
    from dfav_fc.core.discrepancy import Measurement

    return Measurement(msg.t_us, np.asarray(msg.x), np.asarray(msg.u_applied),
                       np.asarray(msg.specific_force_frd_m_s2), np.asarray(msg.gyro_frd_rad_s))


def flatten_metrics(metrics: Mapping[str, Any], limit: int = MAX_METRICS) -> dict[str, float]:
    """Finite numeric scalars of a (nested) metrics dict as ``{'a.b[0]': x}``; the rest is
    dropped (strings, None, NaN). Keys are cut to the schema's name length."""
    out: dict[str, float] = {}

    def walk(prefix: str, v: Any) -> None:
        if len(out) >= limit:
            return
        if isinstance(v, Mapping):
            for k, x in v.items():
                walk(f"{prefix}.{k}" if prefix else str(k), x)
        elif isinstance(v, list | tuple | np.ndarray):
            for i, x in enumerate(list(v)[:16]):
                walk(f"{prefix}[{i}]", x)
        elif isinstance(v, bool | np.bool_):
            out[prefix[:MAX_NAME_CHARS]] = float(v)
        elif isinstance(v, int | float | np.integer | np.floating):
            f = float(v)
            if math.isfinite(f) and prefix:
                out[prefix[:MAX_NAME_CHARS]] = f

    walk("", metrics)
    return out


def model_update_from_record(vehicle_id: str, record: Any, learner_id: str = "",
                             epoch_us: int = 0) -> ModelUpdate:
    """A registry ``ModelRecord`` (version, parent_version, created_t_us, model, metrics) as
    the bus message of learner ``learner_id``'s run ``epoch_us``, checksum filled in (the
    bus signs it)."""
    model = record.model
    return ModelUpdate.create(int(record.created_t_us), vehicle_id, int(record.version),
                              None if record.parent_version is None
                              else int(record.parent_version),
                              tuple(model.feature_names), tuple(model.output_names),
                              np.asarray(model.coef, dtype=float),
                              flatten_metrics(record.metrics or {}),
                              learner_id=learner_id, epoch_us=epoch_us)


def _plan_positions(x_plan: Any) -> np.ndarray | tuple:
    if x_plan is None:
        return ()
    p = np.asarray(x_plan, dtype=float)
    if p.ndim != 2 or p.shape[1] < 3 or not np.all(np.isfinite(p[:, 0:3])):
        return ()
    return p[:MAX_PATH_POINTS, 0:3]


def step_messages(vehicle_id: str, t_s: float, x: Any, out: Any, *, model_version: int = 0,
                  reference_source: str = "", reference_preview: Any = None,
                  preview_dt_s: float = 0.0) -> list[tuple[str, Message]]:
    """(topic, message) of one control step, reference first (a viewer that sees the state
    then already has the step's reference)."""
    t_us = to_t_us(t_s)
    act = out.action
    ref = ReferenceMsg.from_x(t_us, vehicle_id, out.x_ref, reference_source[:MAX_NAME_CHARS],
                              reference_preview, preview_dt_s)
    state = StateMsg.from_x(t_us, vehicle_id, x)
    alloc = out.allocation
    acts = ActuatorMsg.from_inputs(t_us, vehicle_id, out.omega_r_rad_s, out.delta_rad,
                                   act.u, out.u_achieved, tuple(alloc.saturated)[:16])
    diag = DiagnosticsMsg(t_us, vehicle_id, act.mode, str(act.reason)[:MAX_TEXT_CHARS],
                          act.solve_time_s * 1e3, act.compute_time_s * 1e3, int(act.iterations),
                          act.cost, act.error_norm, int(model_version), act.slack_max,
                          _plan_positions(act.x_plan))
    return [("reference", ref), ("state", state), ("actuators", acts), ("diagnostics", diag)]


# --------------------------------------------------------------------------- control loop


class TelemetryPublisher:
    """Publishes what one control step did.

    ``period_s`` rate-limits state/reference/actuators/diagnostics in vehicle time (0 =
    every step); measurements for an external learner go out every step (the learner's
    differentiator needs consecutive samples) unless ``publish_measurements`` is False.
    """

    def __init__(self, bus: Publisher, vehicle_id: str, *, period_s: float = 0.0,
                 publish_measurements: bool = True, preview_points: int = 0) -> None:
        if not (math.isfinite(period_s) and period_s >= 0):
            raise ValueError(f"telemetry period must be >= 0 s, got {period_s}")
        self.bus = bus
        self.vehicle_id = validate_vehicle_id(vehicle_id)
        self.period_s = float(period_s)
        self.publish_measurements = publish_measurements
        self.preview_points = int(preview_points)
        self._last_t_s: float | None = None
        self.counters = dict.fromkeys(("steps", "published", "skipped_rate", "build_errors",
                                       "publish_failures", "measurements"), 0)
        self._warned = False

    def _send(self, topic: str, msg: Message) -> None:
        if self.bus.publish(topic, msg):
            self.counters["published"] += 1
        else:
            self.counters["publish_failures"] += 1

    def _build_error(self, what: str, exc: Exception) -> None:
        self.counters["build_errors"] += 1
        if not self._warned:
            log.warning("telemetry: cannot build %s: %s", what, exc)
            self._warned = True

    def publish_measurement(self, measurement: Any) -> bool:
        """One learner sample (e.g. from ``run_lockstep(on_measurement=...)`` at IMU rate);
        use it instead of ``publish_step(..., measurement=...)``, not in addition."""
        try:
            msg = measurement_msg(self.vehicle_id, measurement)
        except (SchemaError, AttributeError, TypeError, ValueError) as exc:
            self._build_error("measurement", exc)
            return False
        before = self.counters["published"]
        self._send("measurement", msg)
        self.counters["measurements"] += 1
        return self.counters["published"] > before

    def publish_step(self, t_s: float, x: Any, loop_output: Any, measurement: Any = None, *,
                     model_version: int | None = None, wind_frd_m_s: Any = None,
                     reference_preview: Any = None, reference_source: str = "",
                     preview_dt_s: float = 0.0) -> int:
        """Publish one step; returns the number of messages sent. Never raises."""
        self.counters["steps"] += 1
        before = self.counters["published"]
        if measurement is not None and self.publish_measurements:
            self.publish_measurement(measurement)
        due = (self._last_t_s is None or self.period_s == 0.0
               or t_s - self._last_t_s >= self.period_s - 1e-9 or t_s < self._last_t_s)
        if not due:
            self.counters["skipped_rate"] += 1
            return self.counters["published"] - before
        self._last_t_s = t_s
        if reference_preview is not None and self.preview_points > 0:
            xr = getattr(reference_preview, "x_ref", reference_preview)
            reference_preview = np.asarray(xr)[: self.preview_points]
        try:
            msgs = step_messages(self.vehicle_id, t_s, x, loop_output,
                                 model_version=int(model_version or 0),
                                 reference_source=reference_source,
                                 reference_preview=reference_preview,
                                 preview_dt_s=preview_dt_s)
            if wind_frd_m_s is not None:
                msgs.append(("wind", WindMsg(to_t_us(t_s), self.vehicle_id,
                                             np.asarray(wind_frd_m_s, float))))
        except (SchemaError, AttributeError, TypeError, ValueError) as exc:
            self._build_error("step messages", exc)
            return self.counters["published"] - before
        for topic, msg in msgs:
            self._send(topic, msg)
        return self.counters["published"] - before


# --------------------------------------------------------------------------- learner


class LearnerPublisher:
    """A ``LearnerThread`` on the bus: updates, events, and the current model on request.

    Register it before ``learner.start()``. ``note_sample(t_us)`` (called by whoever offers
    samples) gives events without a time of their own the latest vehicle time; ``poll()``
    (a few times a second, any thread) turns status changes into events.
    """

    def __init__(self, bus: Any, vehicle_id: str, learner: Any = None, *,
                 serve_latest: bool = True, role: str = "builtin") -> None:
        self.bus = bus
        self.vehicle_id = validate_vehicle_id(vehicle_id)
        self.learner = learner
        # This learner run's identity: the gate orders versions within it (a restart is a
        # new epoch, so an old run's high version cannot block it).
        self.learner_id = f"{self.vehicle_id}/{role}"
        self.epoch_us = time.time_ns() // 1000
        self._lock = threading.Lock()
        self.latest: ModelUpdate | None = None
        self._t_us = 0
        self._seen: dict[str, int] = {}
        self._alive: bool | None = None
        self.counters = dict.fromkeys(("updates", "events", "publish_failures"), 0)
        self._progress_n = 0
        self._resumed_version = 0
        if learner is not None:
            cur = getattr(learner, "current", None)
            if cur is not None:
                self.latest = model_update_from_record(vehicle_id, cur, self.learner_id,
                                                       self.epoch_us)
                self._resumed_version = int(cur.version)
            learner.add_callback(self.on_update)
        if serve_latest:
            bus.serve_latest("model", lambda: self.latest, self.vehicle_id)

    def note_sample(self, t_us: int) -> None:
        self._t_us = max(self._t_us, int(t_us))

    def _send(self, topic: str, msg: Message) -> None:
        if not self.bus.publish(topic, msg):
            with self._lock:
                self.counters["publish_failures"] += 1

    def progress(self) -> bool:
        """Report the learner's watermark (``LearnerThread.progress``) as a ``progress``
        event: every sample up to its time processed, every version up to its version
        published. False when nothing new was processed since the last report.

        Only versions this run fitted are named: a model resumed from the registry was
        published at start, perhaps before the daemon listened (or before its liveliness
        reached it, which resets what it counts as arrived), and a lockstep daemon that
        waited for it would wait out its 60 s bound (a take-off once did). Its timing is
        not the flight's anyway (``dfav_fc.handoff``: a registry resume)."""
        n, t_us, version = self.learner.progress()
        if t_us is None or n <= self._progress_n:
            return False
        self._progress_n = n
        fitted = version if version is not None and version > self._resumed_version else None
        self._send("learner", LearnerEvent(int(t_us), self.vehicle_id, "progress", "",
                                           fitted))
        return True

    def event(self, kind: str, reason: str = "", version: int | None = None,
              latency_s: float | None = None, t_us: int | None = None) -> LearnerEvent:
        ev = LearnerEvent(self._t_us if t_us is None else int(t_us), self.vehicle_id, kind,
                          reason[:MAX_TEXT_CHARS], version,
                          None if latency_s is None or latency_s < 0 else latency_s)
        self._send("learner", ev)
        with self._lock:
            self.counters["events"] += 1
        return ev

    def publish_current(self) -> bool:
        """(Re)publish the current model, e.g. after a restart resumed it from the registry."""
        msg = self.latest
        if msg is None:
            return False
        self._send("model", msg)
        return True

    def on_update(self, record: Any) -> None:
        """LearnerThread callback (learner thread): publish the accepted model and an event."""
        msg = model_update_from_record(self.vehicle_id, record, self.learner_id, self.epoch_us)
        # Its time is the fit time (what the flight stack's hand-off schedules from).
        msg = dataclasses.replace(msg, t_us=fit_time_us(record, self.learner))
        self.latest = msg
        self.note_sample(msg.t_us)
        self._send("model", msg)
        with self._lock:
            self.counters["updates"] += 1
        metrics = record.metrics or {}
        onset = metrics.get("onset_t_us")
        latency = (msg.t_us - int(onset)) * 1e-6 if isinstance(onset, int | float) else None
        self.event("update_accepted", str(metrics.get("gate", metrics.get("kind", ""))),
                   msg.version, latency, t_us=msg.t_us)

    def poll(self) -> list[LearnerEvent]:
        """Events from status changes since the last poll (divergence, rejection, up/down)."""
        if self.learner is None:
            return []
        st = self.learner.status()
        counters = st.get("counters", {})
        events = []
        version = st.get("current_version")
        # One event per divergence, each at its own detection time: two within one poll
        # period are two (the learner keeps its newest detections for this).
        n_div = int(counters.get("divergences", 0))
        new = n_div - self._seen.get("divergences", 0)
        for det, onset in st.get("detections", [])[-new:] if new > 0 else []:
            latency = None if onset is None else (int(det) - int(onset)) * 1e-6
            events.append(self.event("divergence", "prediction error grows faster than the "
                                     "model's instability", version, latency, t_us=det))
        n_rej = int(counters.get("gate_rejections", 0))
        if n_rej > self._seen.get("gate_rejections", 0):
            events.append(self.event("update_rejected", str(st.get("last_gate_reason") or ""),
                                     version))
        self._seen["divergences"] = n_div
        self._seen["gate_rejections"] = n_rej
        alive = bool(st.get("alive"))
        if self._alive is not None and alive != self._alive:
            if alive:
                events.append(self.event("learner_up", "", version))
            else:
                reason = st.get("stopped_reason") or st.get("last_error") or "stopped"
                events.append(self.event("learner_down", str(reason), version))
        self._alive = alive
        return events
