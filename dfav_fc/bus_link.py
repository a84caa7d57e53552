"""The daemon's Zenoh side: telemetry out, model updates in, and the built-in learner.

Model updates reach the controller only through the bus (``ModelUpdateReceiver`` into a
``ControllerModelSink`` with its watchdog), whether the learner is the thread in this
process or ``dfav-fc learner`` elsewhere: one path, one set of checks. Nothing here may stop
the control loop: every call is guarded and counted.
"""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path

import numpy as np

from dfav_fc.adapters.zenoh_bus import Bus, ModelUpdateReceiver
from dfav_fc.core.controller import Controller
from dfav_fc.core.discrepancy import Measurement
from dfav_fc.core.params import VehicleParams
from dfav_fc.core.registry import ModelRegistry
from dfav_fc.learner import LearnerConfig, LearnerThread
from dfav_fc.model_sink import ControllerModelSink
from dfav_fc.telemetry import LearnerPublisher, TelemetryPublisher

log = logging.getLogger("dfav_fc.bus_link")
LEARNER_MODES = ("builtin", "external", "off")


class BusLink:
    def __init__(self, bus: Bus, vehicle_id: str, controller: Controller,
                 params: VehicleParams, learner: str = "builtin",
                 registry_dir: str | None = None,
                 learner_config: LearnerConfig | None = None,
                 apply_models: bool = False,
                 adopt_from: str | tuple[str, ...] | None = None) -> None:
        if learner not in LEARNER_MODES:
            raise ValueError(f"learner must be one of {LEARNER_MODES}, got {learner!r}")
        self.bus, self.vehicle_id, self.controller = bus, vehicle_id, controller
        # Shadow mode (default): models are learned, checked and published, but the
        # controller flies on physics alone; see docs/learner.md for why.
        self.apply_models = apply_models
        library = controller.problem.discrepancy.library
        self.sink = ControllerModelSink(controller, library.names)
        # adopt_from: other vehicles whose published models this controller may take too,
        # through the same receiver and sink checks as its own (opt-in; default none).
        self.rx = ModelUpdateReceiver(bus, controller, sink=self.sink, fetch_latest_s=0.5,
                                      adopt_from=adopt_from)
        self.tele = TelemetryPublisher(bus, vehicle_id)
        self.counters = {"errors": 0, "samples_offered": 0}
        self.learner = None
        self.lp = None
        if learner == "builtin" and controller.config.kind == "proposed":
            registry = ModelRegistry(Path(registry_dir)) if registry_dir else None
            self.learner = LearnerThread(
                params, learner_config or LearnerConfig(baseline_samples=400,
                                                        recovery_samples=150),
                registry=registry, library=library)
            self.lp = LearnerPublisher(bus, vehicle_id, self.learner)
            if self.learner.current is not None:
                # Resumed from the registry: the controller starts on it (when models are
                # applied), not on physics until the next update.
                self.sink.offer_record(self.learner.current)
            self.learner.start()
        # Whether the learner (thread or process) is alive, and the changes not yet reported
        # to the ground (``learner_reports``); an external learner is watched through its
        # liveliness token, which Zenoh drops with the session even on kill -9.
        self.learner_alive: bool | None = None
        self._learner_changes: list[bool] = []
        self._changes_lock = threading.Lock()
        if learner == "external":
            bus.watch_role("learner", self._on_learner_alive)
        bus.announce("controller")
        self._next_poll = 0.0

    def _on_learner_alive(self, alive: bool) -> None:
        with self._changes_lock:
            if alive != self.learner_alive:
                self.learner_alive = alive
                self._learner_changes.append(alive)

    def learner_reports(self) -> list[tuple[str, str]]:
        """(severity, text) for the ground, once per learner up/down change."""
        if self.learner is not None:
            self._on_learner_alive(self.learner.alive)
        with self._changes_lock:
            changes, self._learner_changes = self._learner_changes, []
        v = self.controller.model_version
        return [("notice", f"learner up; flying model v{v}") if up else
                ("warning", f"learner down; flying on last good model v{v}")
                for up in changes]

    def _guard(self, what: str, fn, *a, **kw):
        try:
            return fn(*a, **kw)
        except Exception as exc:  # the bus must never stop the control loop
            self.counters["errors"] += 1
            log.warning("bus link: %s failed: %s: %s", what, type(exc).__name__, exc)
            return None

    def before_step(self, t_s: float) -> None:
        if self.apply_models:
            self._guard("apply model", self.sink.apply_pending, t_s)

    def after_step(self, t_s: float, x: np.ndarray, out) -> None:
        err = float(np.linalg.norm(np.asarray(x)[0:3] - np.asarray(out.x_ref)[0:3]))
        self._guard("watchdog", self.sink.monitor, t_s, err)
        self._guard("telemetry", self.tele.publish_step, t_s, x, out,
                    model_version=self.controller.model_version)
        now = time.monotonic()
        if self.lp is not None and now >= self._next_poll:
            self._next_poll = now + 0.2
            self._guard("learner poll", self.lp.poll)

    def on_sample(self, m: Measurement) -> None:
        """An IMU-rate sample while flying: to the built-in learner, or to the bus."""
        if self.learner is not None:
            if self.learner.offer(m):
                self.counters["samples_offered"] += 1
            self._guard("learner note", self.lp.note_sample, m.t_us)
        else:
            self._guard("measurement", self.tele.publish_measurement, m)

    def status(self) -> dict:
        out = {"sink": dict(self.sink.counters), "bus": self.bus.counters(), **self.counters,
               "receiver": self.rx.counters(), "adopt_from": list(self.rx.adopt_from),
               "learned_models": "apply" if self.apply_models else "shadow",
               "learner_alive": self.learner_alive}
        if self.learner is not None:
            st = self.learner.status()
            out["learner"] = {"alive": st["alive"], "version": st["current_version"],
                              "counters": st["counters"]}
        return out

    def close(self) -> None:
        if self.learner is not None:
            self._guard("learner stop", self.learner.stop)
            if self.lp is not None:
                self._guard("learner event", self.lp.event, "learner_down", "daemon exiting")
        self._guard("receiver close", self.rx.close)
        self._guard("bus close", self.bus.close)
