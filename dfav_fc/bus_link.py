"""The daemon's Zenoh side: telemetry out, a copy of every learned model out, and models
from outside in.

The built-in learner hands its models to the flight stack in-process (``dfav_fc.handoff``);
the bus carries a copy for viewers, the registry and other vehicles, and nothing of ours
comes back. Models from the bus reach the stack only from an external learner
(``--learner external``) or from vehicles named in ``--adopt-from``: ``ModelUpdateReceiver``
decodes and authenticates them (signed with the model key), and hands them to the stack's
hand-off, whose one gate checks them like any other. Nothing here may stop the control
loop: every call is guarded and counted.
"""

from __future__ import annotations

import logging
import threading
import time

import numpy as np

from dfav_fc.adapters.zenoh_bus import Bus, ModelUpdateReceiver
from dfav_fc.core.discrepancy import Measurement
from dfav_fc.telemetry import LearnerPublisher, TelemetryPublisher

log = logging.getLogger("dfav_fc.bus_link")
LEARNER_MODES = ("builtin", "external", "off")


class BusLink:
    def __init__(self, bus: Bus, vehicle_id: str, stack, learner_mode: str = "builtin",
                 learner=None, adopt_from: str | tuple[str, ...] | None = None) -> None:
        if learner_mode not in LEARNER_MODES:
            raise ValueError(f"learner must be one of {LEARNER_MODES}, got {learner_mode!r}")
        self.bus, self.vehicle_id, self.stack = bus, vehicle_id, stack
        self.controller = stack.loop.controller
        self.apply_models = stack.config.apply_models
        self.rx = None
        external = learner_mode == "external"
        if external or adopt_from:
            # Only these models come from the bus; our own learner's never do.
            self.rx = ModelUpdateReceiver(bus, stack.handoff, vehicle_id=vehicle_id,
                                          fetch_latest_s=0.5 if external else None,
                                          adopt_from=adopt_from, own=external)
        self.tele = TelemetryPublisher(bus, vehicle_id)
        self.counters = {"errors": 0, "measurements_published": 0}
        self.learner = learner
        self.lp = LearnerPublisher(bus, vehicle_id, learner) if learner is not None else None
        self.handoff = stack.handoff if external else None
        if external:
            stack.sample_sinks.append(self.on_sample)
            if self.handoff is not None:
                # Its models take effect at their fit time, and lockstep waits for its
                # reported progress, as for the built-in thread (dfav_fc.handoff); no
                # sample may be dropped then.
                self.handoff.attach_remote()
                if self.handoff.config.lockstep:
                    bus.reliable_topics.add("measurement")
                bus.subscribe("learner", self._on_learner_event, vehicle_id)
        # Whether the learner (thread or process) is alive, and the changes not yet reported
        # to the ground (``learner_reports``); an external learner is watched through its
        # liveliness token, which Zenoh drops with the session even on kill -9.
        self.learner_alive: bool | None = None
        self._learner_changes: list[bool] = []
        self._changes_lock = threading.Lock()
        if external:
            bus.watch_role("learner", self._on_learner_alive)
        bus.announce("controller")
        self._next_poll = 0.0

    def _on_learner_event(self, msg) -> None:
        if msg.kind == "progress" and self.handoff is not None:
            self.handoff.remote_progress(msg.t_us, msg.version)

    def _on_learner_alive(self, alive: bool) -> None:
        if self.handoff is not None and self.learner is None:
            self.handoff.remote_alive(alive)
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

    def after_step(self, t_s: float, x: np.ndarray, out) -> None:
        self._guard("telemetry", self.tele.publish_step, t_s, x, out,
                    model_version=self.controller.model_version)
        now = time.monotonic()
        if self.lp is not None and now >= self._next_poll:
            self._next_poll = now + 0.2
            self._guard("learner poll", self.lp.poll)

    def on_sample(self, m: Measurement) -> None:
        """An IMU-rate sample for an external learner (over the bus)."""
        if self._guard("measurement", self.tele.publish_measurement, m) is not None:
            self.counters["measurements_published"] += 1
            if self.handoff is not None:
                self.handoff.remote_sample(m.t_us)

    def status(self) -> dict:
        gate = self.stack.gate
        handoff = self.stack.handoff
        out = {"sink": ({**gate.counters, "gust_refits": gate.gust_refits}
                        if gate is not None else {}),
               "handoff": handoff.status() if handoff is not None else {},
               "bus": self.bus.counters(), **self.counters,
               "receiver": self.rx.counters() if self.rx is not None else {},
               "adopt_from": list(self.rx.adopt_from) if self.rx is not None else [],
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
        if self.rx is not None:
            self._guard("receiver close", self.rx.close)
        self._guard("bus close", self.bus.close)
