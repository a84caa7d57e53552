"""Zenoh bus on loopback: typed pub/sub, model updates into the controller without a rebuild,
the receiver's filters, and ``dfav-fc learner`` in its own process closing the loop."""

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from helpers import free_port, wait_until

from dfav_fc import schema
from dfav_fc.adapters.zenoh_bus import Bus, BusConfig, BusError, ModelUpdateReceiver
from dfav_fc.core.library import OUTPUT_NAMES, default_library, flatten_coefficients
from dfav_fc.core.mpc import ProblemOne
from dfav_fc.core.params import VehicleParams
from dfav_fc.core.reference import make_trajectory
from dfav_fc.core.setpoints import HoldReference, TrajectoryReference
from dfav_fc.schema import LearnerEvent, ModelUpdate, StateMsg
from dfav_fc.telemetry import LearnerPublisher, TelemetryPublisher
from sim_bridge.lockstep import make_loop, run_lockstep
from sim_bridge.scenario import plant_config

ROOT = Path(__file__).resolve().parents[1]
VID = "t1"
NAMES = default_library(VehicleParams()).names


@pytest.fixture()
def buses():
    """A hub (controller side) and a spoke (learner / ground side) linked on loopback."""
    port = free_port()
    hub = Bus(BusConfig.hub(port), VID)
    spoke = Bus(BusConfig.spoke(port), VID)
    try:
        assert hub.wait_for_peers(1, 10.0) and spoke.wait_for_peers(1, 10.0)
        yield hub, spoke
    finally:
        spoke.close()
        hub.close()


@pytest.fixture()
def loop():
    """A fresh controller per test: the tests set model versions and coefficients on it."""
    return make_loop("proposed", HoldReference((0.0, 0.0, -50.0)), VehicleParams())


def update(version: int, parent: int | None = None, *, vid: str = VID, names=NAMES,
           outputs=OUTPUT_NAMES, coef=None, scale: float = 1e-3) -> ModelUpdate:
    if coef is None:
        coef = np.zeros((len(names), len(outputs)))
        coef[0, 2] = -0.05 * version          # constant az offset
        coef[names.index("p") if "p" in names else 1, 3] = -scale * version
    return ModelUpdate.create(1000 * version, vid, version, parent, names, outputs, coef,
                              {"score": 0.5})


# --------------------------------------------------------------------------- config


def test_config_is_loopback_without_multicast():
    c = BusConfig()
    assert c.mode == "peer" and not c.multicast_scouting and c.connect == ()
    assert all("127.0.0.1" in e for e in c.listen)
    z = json.loads(c.to_zenoh().get_json("scouting/multicast/enabled"))
    assert z is False
    assert json.loads(BusConfig.spoke(7447).to_zenoh().get_json("connect/endpoints")) == [
        "tcp/127.0.0.1:7447"]
    tls = BusConfig(overrides=(("transport/link/tls/enable_mtls", "true"),)).to_zenoh()
    assert json.loads(tls.get_json("transport/link/tls/enable_mtls")) is True
    for bad in ({"mode": "boss"}, {"listen": ("127.0.0.1:7447",)}, {"mode": "client"},
                {"overrides": (("a",),)}):
        with pytest.raises(ValueError):
            BusConfig(**bad)
    with pytest.raises(ValueError):
        BusConfig(overrides=(("no/such/key", "1"),)).to_zenoh()


def test_taken_hub_port_is_a_clear_error():
    port = free_port()
    with Bus(BusConfig.hub(port), VID), pytest.raises(BusError, match="cannot open"):
        Bus(BusConfig.hub(port), VID)


# --------------------------------------------------------------------------- pub/sub


def test_typed_round_trip_and_counters(buses):
    hub, spoke = buses
    got, got_all, errors = [], [], []
    spoke.subscribe("state", got.append, on_error=lambda k, e: errors.append((k, e.kind)))
    spoke.subscribe("diagnostics", got.append)
    spoke.subscribe("state", got_all.append, vehicle_id="*")
    spoke.announce("tester")
    assert hub.wait_for_role("tester")                    # so the subscriptions arrived too
    s = StateMsg.from_x(123, VID, np.arange(12.0))
    d = schema.DiagnosticsMsg(123, VID, "mpc", "", 1.0, 2.0, 1, 3.0, 0.1, 0)
    other = StateMsg.from_x(5, "t2", np.zeros(12))
    assert hub.publish("state", s) and hub.publish("diagnostics", d)
    assert hub.publish("state", other)                    # dfav/t2/state
    hub.put_raw("state", b"garbage")
    hub.put_raw("state", schema.encode(other))            # t2's body on t1's key
    # A sentinel last on each subscription's path, from the same session: a subscription
    # delivers in order (two subscriptions need not be in step with each other), so once
    # each has its sentinel every message before it has been delivered and the counts
    # below are final (not a sleep).
    s_end = StateMsg.from_x(999, VID, np.zeros(12))
    d_end = schema.DiagnosticsMsg(999, VID, "lqr", "", 0.0, 0.0, 0, 0.0, 0.0, 0)
    assert hub.publish("state", s_end) and hub.publish("diagnostics", d_end)
    assert wait_until(lambda: s_end in got and d_end in got and s_end in got_all
                      and len(errors) >= 2), (
        [type(m).__name__ for m in got], [m.vehicle_id for m in got_all], errors)
    mine = [m for m in got if m not in (s_end, d_end)]
    assert sorted(mine, key=lambda m: m.TYPE) == [d, s]   # own vehicle only, typed
    assert len(got) == 4 and got_all[-1] == s_end
    assert sorted(m.vehicle_id for m in got_all[:-1]) == ["t1", "t2"]
    assert sorted(k for _, k in errors) == ["parse", "vehicle"]
    c = spoke.counters()
    # two subscriptions see the bad ones; + 3 deliveries of the two sentinels
    assert c["decode_errors"] == 4 and c["received"] == 2 + 2 + 4 + 3
    assert hub.counters()["published"] == 5
    with pytest.raises(schema.SchemaError):
        hub.publish("model", s)                           # wrong type for the topic


# --------------------------------------------------------------------------- model updates


def gate_for(ctrl):
    """The flight stack's path: a hand-off in front of the one model gate."""
    from dfav_fc.core.model_gate import ModelGate
    from dfav_fc.handoff import HandoffConfig, ModelHandoff

    gate = ModelGate(ctrl, NAMES)
    return gate, ModelHandoff(gate, HandoffConfig(lockstep=False))


def test_a_fitted_model_is_due_in_vehicle_time(loop):
    """A model's due time is its fit time (vehicle time) plus the budget; realtime the
    loop's clock counts from the daemon's start, so the step says which vehicle instant it
    is. Compared with the loop's clock, a vehicle booted an hour before the daemon would
    have its models wait an hour."""
    ctrl = loop.controller
    gate, handoff = gate_for(ctrl)
    v = ctrl.model_version + 1
    t_fit_us = 3_600_000_000                              # an hour after the vehicle's boot
    msg = update(v)
    assert handoff.offer(v, msg.feature_names, msg.coef, output_names=msg.output_names,
                         t_fit_us=t_fit_us)
    budget_us = int(round(handoff.config.budget_s * 1e6))
    assert handoff.before_step(2.0, t_fit_us + budget_us - 1) is None    # loop clock: 2 s
    assert handoff.before_step(2.05, t_fit_us + budget_us) == v
    assert ctrl.model_version == v


def test_model_update_applied_without_rebuild(buses, loop):
    hub, spoke = buses
    ctrl = loop.controller
    builds = ProblemOne.builds
    gate, handoff = gate_for(ctrl)
    rx = ModelUpdateReceiver(hub, handoff)
    hub.announce("controller")
    v = ctrl.model_version + 1
    assert spoke.wait_for_role("controller")
    msg = update(v, None)
    assert spoke.publish("model", msg)                    # learner side -> controller side
    assert wait_until(lambda: rx.counters()["forwarded"] == 1)
    assert ctrl.model_version == v - 1                    # nothing applied behind our back
    # The control thread, between steps: an own learner's model takes effect at its fit
    # time (t_us) + the hand-off budget.
    assert handoff.before_step(msg.t_us * 1e-6) is None
    assert handoff.before_step(msg.t_us * 1e-6 + 0.1) == v
    assert ctrl.model_version == v
    np.testing.assert_array_equal(ctrl.coef, flatten_coefficients(msg.coef))
    out = loop.step(0.0, loop.reference.window(0.0, 1, 0.05).x_ref[0])
    assert np.all(np.isfinite(out.action.u))
    assert ProblemOne.builds == builds                    # a parameter change, no rebuild
    assert handoff.before_step(1.0) is None               # nothing left
    c = rx.counters()
    assert c["received"] == c["forwarded"] == 1 and gate.counters["applied"] == 1
    rx.close()


def test_receiver_refuses_unauthentic_and_the_gate_bad_updates(buses, loop):
    """The receiver refuses what is not authentic (checksum, signature, vehicle); the gate
    refuses the rest (stale, library, outputs, values), each counted under its reason."""
    hub, spoke = buses
    ctrl = loop.controller
    ctrl.set_coefficients(np.zeros(ctrl.n_coef), max(ctrl.model_version, 3))
    v0 = ctrl.model_version
    gate, handoff = gate_for(ctrl)
    rx = ModelUpdateReceiver(hub, handoff)
    hub.announce("controller")
    assert spoke.wait_for_role("controller")
    other = Bus(BusConfig.spoke(int(hub.config.listen[0].rsplit(":", 1)[1])), "t2")
    try:
        assert other.wait_for_role("controller", VID)
        to_gate = [
            ("refused_stale", update(v0)),                                  # == current
            ("refused_stale", update(v0 - 1)),
            ("refused_features", update(v0 + 5, names=tuple(reversed(NAMES)))),
            ("refused_shape", update(v0 + 6, outputs=OUTPUT_NAMES[:5],
                                     coef=np.zeros((len(NAMES), 5)))),
            ("refused_features", update(v0 + 7, names=NAMES[:10], coef=np.zeros((10, 6)))),
            ("refused_bounds", update(v0 + 8, coef=np.full((len(NAMES), 6), 1e6))),
        ]
        for item in to_gate:
            assert spoke.publish("model", item[1])
        # Another vehicle's learner publishes on dfav/t2/model: never reaches t1's receiver.
        assert other.publish("model", update(v0 + 9, vid="t2"))
        key = hub.model_key
        # t2's update pushed onto t1's key, a corrupted checksum, a NaN payload, an
        # unsigned update and one signed with another key.
        spoke.put_raw("model", schema.encode(update(v0 + 10, vid="t2").signed(key)))
        doc = json.loads(schema.encode(update(v0 + 11).signed(key)))
        doc["data"]["coefficients"][0][2] = 42.0
        spoke.put_raw("model", json.dumps(doc).encode())
        doc["data"]["coefficients"][0][2] = float("nan")
        spoke.put_raw("model", json.dumps(doc).encode())
        spoke.put_raw("model", schema.encode(update(v0 + 12)))
        spoke.put_raw("model", schema.encode(update(v0 + 13).signed(b"x" * 32)))
        n = len(to_gate) + 5
        # A stale (so harmless) authentic update last, from the same session and
        # subscription: once it is in, every one before it has been delivered, so the
        # counts below are final (not a sleep). The gate refuses it as stale.
        assert spoke.publish("model", update(v0))
        assert wait_until(lambda: rx.counters()["received"] >= n + 1)
        c = rx.counters()
        assert c["foreign_vehicle"] == 1 and c["bad_checksum"] == 1 and c["non_finite"] == 1
        assert c["unsigned"] == 1 and c["bad_signature"] == 1
        assert c["received"] == n + 1 and c["forwarded"] == len(to_gate) + 1
        assert handoff.before_step(1.0) is None
        to_gate.append(("refused_stale", update(v0)))
        expect: dict[str, int] = {}
        for item in to_gate:
            expect[item[0]] = expect.get(item[0], 0) + 1
        for k, count in expect.items():
            assert gate.counters[k] == count, (k, gate.counters)
        assert gate.counters["applied"] == 0 and ctrl.model_version == v0
        # A newer good update supersedes an unapplied one; only the newest is applied.
        assert spoke.publish("model", update(v0 + 20, v0 or None))
        assert spoke.publish("model", update(v0 + 21, v0 + 20))
        assert wait_until(lambda: rx.counters()["forwarded"] == len(to_gate) + 2)
        assert handoff.before_step(1.0) == v0 + 21
        assert ctrl.model_version == v0 + 21 and gate.counters["applied"] == 1
    finally:
        other.close()
        rx.close()


def test_versions_are_ordered_within_a_learner_run(loop):
    """A forged or stale high version of an earlier run cannot block the running learner:
    versions are ordered per (learner id, epoch), and a new epoch supersedes the old."""
    from dfav_fc.core.model_gate import ModelGate

    ctrl = loop.controller
    ctrl.set_coefficients(np.zeros(ctrl.n_coef), 0)
    gate = ModelGate(ctrl, NAMES)
    coef = update(1).coef
    old, new = ("t1/external", 100), ("t1/external", 200)
    assert gate.offer(2**31 - 1, NAMES, coef, source=old)
    assert gate.apply_pending(0.0) == 2**31 - 1
    assert not gate.offer(5, NAMES, coef, source=old)            # stale within its run
    assert gate.counters["refused_stale"] == 1
    assert gate.offer(1, NAMES, coef * 2, source=new)            # the restarted learner
    assert gate.apply_pending(0.1) == 1 and ctrl.model_version == 1
    assert not gate.offer(2**31 - 2, NAMES, coef, source=old)    # the old run is over
    assert gate.offer(2, NAMES, coef * 3, source=new)
    assert gate.apply_pending(0.2) == 2


def test_offer_and_apply_across_threads_never_half_applied(loop):
    """The learner thread offers while the control thread steps: every step sees exactly
    one complete published coefficient vector."""
    ctrl = loop.controller
    _, handoff = gate_for(ctrl)
    v0 = ctrl.model_version
    msgs = {v0 + i: update(v0 + i, scale=1e-3 * i) for i in range(1, 40)}
    flats = {v: flatten_coefficients(m.coef) for v, m in msgs.items()}
    done = threading.Event()
    first_applied = threading.Event()

    def learner():
        for i, m in enumerate(msgs.values()):
            handoff.offer(m.version, m.feature_names, m.coef, output_names=m.output_names)
            time.sleep(0.0005)
            if i == 19:   # half-way: until the control side took one (a condition)
                first_applied.wait(30.0)
        done.set()

    th = threading.Thread(target=learner)
    th.start()
    seen = set()
    t = 0.0
    while not (done.is_set() and ctrl.model_version == v0 + 39):
        t += 0.02
        handoff.before_step(t)
        if ctrl.model_version in flats:
            np.testing.assert_array_equal(ctrl.coef, flats[ctrl.model_version])
            seen.add(ctrl.model_version)
            first_applied.set()
    th.join()
    # at least one from the first half and the last one: two, by construction
    assert ctrl.model_version == v0 + 39 and len(seen) >= 2 and min(seen) <= v0 + 20


def test_late_joiner_fetches_the_current_model(buses, loop):
    hub, spoke = buses

    class FakeLearner:
        current = None
        callbacks = []

        def add_callback(self, fn):
            self.callbacks.append(fn)

    lp = LearnerPublisher(spoke, VID, FakeLearner())
    spoke.announce("learner")
    assert hub.wait_for_role("learner")
    v = loop.controller.model_version + 100
    msg = update(v)
    lp.latest = msg                                   # as after an accepted update
    _, handoff = gate_for(loop.controller)
    rx = ModelUpdateReceiver(hub, handoff, fetch_latest_s=3.0)
    try:                                              # the responder signed its reply
        assert rx.counters()["forwarded"] == 1
        assert handoff.before_step(1.0) == v
    finally:
        rx.close()


# --------------------------------------------------------------------------- learner process


def test_learner_process_closes_the_loop(loop, tmp_path):
    """``dfav-fc learner`` in its own process learns from the telemetry of a Case 1 lockstep
    flight (30 % parametric uncertainty: a real discrepancy) and its update is applied.

    The learner's default baseline needs 800 samples (40 s at this harness's 20 Hz); the
    flags lower it to 150 (7.5 s) so the flight stays at 12 s."""
    port = free_port()
    hub = Bus(BusConfig.hub(port), VID)
    events: list[LearnerEvent] = []
    models: list[ModelUpdate] = []
    hub.subscribe("learner", events.append)
    hub.subscribe("model", models.append)
    ctrl = loop.controller
    ctrl.set_coefficients(np.zeros(ctrl.n_coef), 0)      # a fresh vehicle: physics only
    _, handoff = gate_for(ctrl)
    rx = ModelUpdateReceiver(hub, handoff)
    v_before = ctrl.model_version
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    proc = subprocess.Popen(
        [sys.executable, "-m", "dfav_fc.cli", "learner", "--vehicle-id", VID,
         "--zenoh-connect", f"tcp/127.0.0.1:{port}", "--baseline-samples", "150",
         "--recovery-samples", "50", "--recovery-max-samples", "200", "--duration", "90",
         "--registry", str(tmp_path / "registry")],
        cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert wait_until(lambda: any(e.kind == "learner_up" for e in events), 60.0), \
            proc.stderr.read() if proc.poll() is not None else "no learner_up"
        assert hub.wait_for_role("learner")
        tele = TelemetryPublisher(hub, VID)
        builds = ProblemOne.builds
        applied = []

        def hook(meas, out):
            tele.publish_step(out.t_s, meas.x, out, meas, model_version=ctrl.model_version)
            got = handoff.before_step(out.t_s)            # between two steps, as the daemon
            if got is not None:
                applied.append((out.t_s, got))
            time.sleep(0.001)                             # the learner keeps up easily

        # A feasible helix excites the data enough for the learner's gate (a hover does
        # not: its fit extrapolates badly and is refused); same controller, no rebuild.
        loop.set_reference(TrajectoryReference(make_trajectory("helix", "feasible", 30.0),
                                               VehicleParams(), offset_ned_m=(0.0, 0.0, -50.0)))
        log = run_lockstep(loop, plant_config(1, seed=0), 12.0, step_hook=hook)
        assert np.all(np.isfinite(np.asarray(log.x)))
        assert wait_until(lambda: bool(models), 30.0), (events, rx.counters())
        # The learner may still be fitting the flight's last samples: stop it, so the
        # models it published are final before the last one is checked.
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=30)
        assert wait_until(lambda: rx.counters()["forwarded"] >= len(models), 30.0), \
            (events, rx.counters())
        if not applied or applied[-1][1] != models[-1].version:
            applied.append((None, handoff.before_step(13.0)))
        assert ctrl.model_version == applied[-1][1] == models[-1].version > v_before
        np.testing.assert_array_equal(ctrl.coef, flatten_coefficients(models[-1].coef))
        assert ProblemOne.builds == builds
        assert wait_until(lambda: any(e.kind == "update_accepted" for e in events), 10.0)
        accepted = [e for e in events if e.kind == "update_accepted"]
        assert accepted[0].version == models[0].version
        assert models[0].feature_names == NAMES and models[0].verify_checksum()
        assert tele.counters["measurements"] == 240 and tele.counters["build_errors"] == 0
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                out, err = proc.communicate(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()
                out, err = proc.communicate()
        hub.close()
    assert proc.returncode == 0, err
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["input"]["measurements"] >= 200
    assert summary["learner"]["current_version"] >= 1
    assert (tmp_path / "registry" / "latest.json").exists()   # persisted for a restart


def test_two_divergences_between_polls_are_two_events(buses):
    """The demo and the ground station count divergences as the events on the bus; the
    publisher polls the learner's status a few times a second, so two detections within one
    poll period must still arrive as two events, each at its own detection time (CI's
    learner process polled twice as often as the daemon's thread and counted 5 to its 4)."""
    hub, spoke = buses
    got: list[LearnerEvent] = []
    hub.subscribe("learner", got.append)

    class StatusOnly:            # the status() a LearnerThread reports, at two instants
        current = None
        st = {"alive": True, "counters": {"divergences": 0}, "detections": [],
              "current_version": 3}

        def add_callback(self, fn):
            pass

        def status(self):
            return self.st

    learner = StatusOnly()
    lp = LearnerPublisher(spoke, VID, learner, serve_latest=False)
    deadline = time.monotonic() + 10.0
    while not got and time.monotonic() < deadline:   # until the subscription has spread
        lp.event("learner_up")
        time.sleep(0.05)
    assert got
    assert lp.poll() == []
    learner.st = {"alive": True, "counters": {"divergences": 2}, "current_version": 3,
                  "detections": [[1_000_000, 900_000], [1_400_000, 1_300_000]]}
    events = lp.poll()
    assert [(e.kind, e.t_us) for e in events] == [("divergence", 1_000_000),
                                                  ("divergence", 1_400_000)]
    assert [e.detection_latency_s for e in events] == pytest.approx([0.1, 0.1])
    assert lp.poll() == []                               # nothing new: nothing sent
    deadline = time.monotonic() + 5.0
    while len([e for e in got if e.kind == "divergence"]) < 2 and time.monotonic() < deadline:
        time.sleep(0.02)
    assert sorted(e.t_us for e in got if e.kind == "divergence") == [1_000_000, 1_400_000]
