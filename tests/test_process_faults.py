"""Process faults on loopback, with real processes: kill -9 of the virtual vehicle and of the
external learner in flight. What is asserted is behaviour: the daemon notices and says so,
stays alive, keeps answering every lockstep step, and resumes when the process comes back.
In the second learner test the model the daemon flies on after the kill was learned by
that learner process in the same flight.

(kill -9 during a model write is covered by tests/test_registry.py.)
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

os.environ["MAVLINK20"] = "1"

from helpers import free_port  # noqa: E402
from helpers import seed_registry as _seed_registry  # noqa: E402

from ground_tools.client import GroundClient, arm_and_take_off  # noqa: E402
from ground_tools.launcher import REPO, Stack  # noqa: E402

pytestmark = pytest.mark.filterwarnings("ignore::ResourceWarning")


def _steps(stack: Stack) -> int:
    assert stack.tap is not None
    return len(stack.tap.answer_ns)


def _hold(gcs: GroundClient, stack: Stack, target, steps: int,
          timeout_s: float = 180.0) -> float:
    """Hold for ``steps`` more answered lockstep steps (vehicle time: 50 ms each); the
    largest distance of LOCAL_POSITION_NED from target meanwhile. A condition, not a wall
    duration: ``timeout_s`` only bounds a hang (the steps not answered then fail)."""
    worst = 0.0
    n0 = _steps(stack)
    t_end = time.monotonic() + timeout_s
    n = 0
    while _steps(stack) - n0 < steps and time.monotonic() < t_end:
        for m in gcs.poll(0.1):
            if m.get_type() == "LOCAL_POSITION_NED":
                n += 1
                worst = max(worst, math.dist((m.x, m.y, m.z), target))
    assert _steps(stack) - n0 >= steps, f"steps stopped being answered: {stack.logs()}"
    assert n > 0, "no LOCAL_POSITION_NED"
    return worst


@pytest.mark.slow
def test_vehicle_killed_mid_flight_then_restarted_on_the_same_port():
    stack = Stack(daemon_args=("--log-level", "warning")).start()
    gcs = GroundClient(stack.ground_addr)
    try:
        gcs.heartbeat()
        arm_and_take_off(gcs, 2.5)
        ok, last = gcs.wait_position((0.0, 0.0, -2.5), 0.3, 20, settle_s=0.3)
        assert ok, (last, stack.logs())
        mark = gcs.mark()
        stack.sim.send_signal(signal.SIGKILL)              # no goodbye, no stats
        stack.sim.wait(timeout=10)
        silent = gcs.wait_text("vehicle link silent", 10, since=mark)
        assert silent is not None, (gcs.statustexts, stack.logs())
        assert stack.daemon.poll() is None                # the daemon lives on
        hb = gcs.wait_for(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1,
                          3)
        assert hb is not None                             # and still talks to the ground

        # a new vehicle process on the same port: its time starts again at 0
        mark = gcs.mark()
        stack.sim = subprocess.Popen(stack.sim_cmd, cwd=stack.cwd, stdout=subprocess.PIPE,
                                     stderr=stack._sim_err, text=True)
        restarted = gcs.wait_text("vehicle restarted", 20, since=mark)
        assert restarted is not None, (gcs.statustexts, stack.logs())
        assert gcs.wait_text("vehicle link resumed", 10, since=mark) is not None
        # the estimator follows the new vehicle (on the ground at 0, 0, 0) ...
        ok, last = gcs.wait_position((0.0, 0.0, 0.0), 0.3, 20)
        assert ok, (last, gcs.statustexts)
        # ... `status` shows it, and it flies again
        r = subprocess.run([sys.executable, "-m", "ground_tools.cli", "status", "--connect",
                            f"udpout:127.0.0.1:{stack.ground_port}"], cwd=REPO,
                           capture_output=True, text=True, timeout=60)
        assert r.returncode == 0, (r.stdout, r.stderr)
        arm_and_take_off(gcs, 2.0)
        ok, last = gcs.wait_position((0.0, 0.0, -2.0), 0.3, 20, settle_s=0.3)
        assert ok, (last, gcs.statustexts)
    finally:
        gcs.close()
        daemon, vehicle = stack.stop()
    assert stack.daemon_returncode == 0, stack.logs()
    assert daemon["counters"]["vehicle_restarts"] == 1
    assert daemon["counters"]["vehicle_silences"] >= 1
    assert daemon["actuator_bounds_violations"] == 0
    assert stack.tap.actuator_violations == []
    assert vehicle["actuators_rejected"] == 0 and not vehicle["stalled"]   # see below
    assert vehicle["lockstep_steps"] > 40


# ---------------------------------------------------------------------- learner
def _stop_all(stack: Stack, procs: list) -> tuple[dict, dict]:
    """Kill the learner processes and stop the stack; (daemon, vehicle) exit stats."""
    for p in procs:
        if p.poll() is None:
            p.kill()
            p.communicate()
        p._err_file.close()
    return stack.stop()


def _assert_clean_exit(stack: Stack, stats: tuple[dict, dict]) -> None:
    """The daemon exited cleanly; no actuator command was out of bounds or refused."""
    daemon, vehicle = stats
    assert stack.daemon_returncode == 0, stack.logs()
    assert daemon["actuator_bounds_violations"] == 0
    # (a "stall" is 2 s of wall time without an answer: a loaded machine can cause one, and
    # in lockstep it costs nothing; asserted is that none is pending at the end)
    assert vehicle["actuators_rejected"] == 0 and not vehicle["stalled"]


def _bus_status(stack: Stack) -> dict:
    """The daemon's ``dfav-fc bus:`` exit line as a dict."""
    line = next(ln for ln in stack.daemon_out.splitlines() if ln.startswith("dfav-fc bus: "))
    return json.loads(line[len("dfav-fc bus: "):])


def _start_learner(port: int, registry: Path, log: Path,
                   extra: tuple[str, ...] = (), gcs: GroundClient | None = None
                   ) -> subprocess.Popen:
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    err = open(log, "w")   # noqa: SIM115 - closed with the process
    proc = subprocess.Popen(
        [sys.executable, "-m", "dfav_fc.cli", "learner", "--vehicle-id", "dfav1",
         "--zenoh-connect", f"tcp/127.0.0.1:{port}", "--registry", str(registry), *extra],
        cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=err, text=True)
    proc._err_file = err   # type: ignore[attr-defined]
    t_end = time.monotonic() + 60
    while time.monotonic() < t_end:
        if "ready" in log.read_text():
            return proc
        assert proc.poll() is None, log.read_text()
        if gcs is not None:
            gcs.poll(0.1)       # keeps the ground link alive (heartbeats) while it starts
        else:
            time.sleep(0.1)
    raise AssertionError(f"learner not ready: {log.read_text()}")


def test_learner_killed_mid_flight_daemon_flies_on_and_restart_resumes_registry(tmp_path):
    registry = tmp_path / "registry"
    _seed_registry(registry, 2)
    zport = free_port()                               # Zenoh listens on TCP
    stack = Stack(daemon_args=("--log-level", "warning", "--learner", "external",
                               "--zenoh-listen", f"tcp/127.0.0.1:{zport}")).start()
    gcs = GroundClient(stack.ground_addr)
    procs = []
    try:
        gcs.heartbeat()
        learner = _start_learner(zport, registry, tmp_path / "learner1.err", gcs=gcs)
        procs.append(learner)
        arm_and_take_off(gcs, 2.5)
        ok, last = gcs.wait_position((0.0, 0.0, -2.5), 0.3, 20, settle_s=0.3)
        assert ok, (last, stack.logs())
        learner.send_signal(signal.SIGKILL)
        learner.wait(timeout=10)
        # steps keep being answered (20 s of vehicle time) and it holds position
        worst = _hold(gcs, stack, (0.0, 0.0, -2.5), 400)
        assert worst < 0.3, worst
        assert stack.daemon.poll() is None

        # the learner comes back with the same registry: it resumes the last good model
        learner2 = _start_learner(zport, registry, tmp_path / "learner2.err", gcs=gcs)
        procs.append(learner2)
        worst = _hold(gcs, stack, (0.0, 0.0, -2.5), 200)
        assert worst < 0.3, worst
        learner2.send_signal(signal.SIGINT)
        out, _ = learner2.communicate(timeout=30)
        assert learner2.returncode == 0, (tmp_path / "learner2.err").read_text()
        status = json.loads(out.strip().splitlines()[-1])
        assert status["learner"]["current_version"] >= 2, status   # not back to 0
        assert status["input"]["measurements"] > 0, status   # it was fed by the daemon
    finally:
        gcs.close()
        stats = _stop_all(stack, procs)
    _assert_clean_exit(stack, stats)
    assert "dfav-fc bus:" in stack.daemon_out


# The learner that learns in flight: a baseline after 150 samples (1.5 s of vehicle time
# at the 100 Hz IMU rate) instead of the default 400, and a recovery window (after a divergence
# alarm) longer than the whole test, so the baseline is the one model it learns. With short
# recovery windows it refits every few seconds of hover, and under load the daemon's
# watchdog once rolled a refit back to physics: a moving target, not the fault tested here.
LEARN_ONCE = ("--baseline-samples", "150", "--recovery-samples", "20000",
              "--recovery-max-samples", "20000")
# The vehicle time at which the external learner joins the flight (held there while it
# starts): in the hover after the take-off, whatever the machine's load, so the flight is
# the same on every machine. Its hover model is a marginal one for the governance: joined
# at 7 or 10 s, the model it fitted was rolled back (1.26-1.28 x physics' prediction
# error, the limit is 1.25) on every run, busy or quiet; at 8, 9 and 12 s it flies.
LEARNER_JOINS_US = 12_000_000


class _BusWatch:
    """A ground-side Zenoh session on the daemon's hub: what the daemon and learner say."""

    def __init__(self, port: int, gcs: GroundClient | None = None) -> None:
        from dfav_fc.adapters.zenoh_bus import Bus, BusConfig

        # While it waits, the ground client keeps polling (and so heartbeating): a wait on
        # the bus longer than the ground-loss timeout (10 s of wall time, easily reached on
        # a loaded machine) would otherwise trigger the daemon's ground-link failsafe.
        self.gcs = gcs
        # a spoke: it also listens, so the learner's session can link to it directly
        self.bus = Bus(BusConfig.spoke(port), "dfav1")
        self.diag: list[tuple[int, int]] = []        # (vehicle t_us, model_version) per step
        self.models: list[int] = []                   # versions published on dfav/dfav1/model
        self.events: list[tuple[str, int | None, str]] = []
        self.bus.subscribe("diagnostics",
                           lambda m: self.diag.append((m.t_us, m.model_version)))
        self.bus.subscribe("model", lambda m: self.models.append(m.version))
        self.bus.subscribe("learner",
                           lambda m: self.events.append((m.kind, m.version, m.reason)))

    def wait(self, pred, timeout_s: float) -> bool:
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end:
            if pred():
                return True
            if self.gcs is not None:
                self.gcs.poll(0.05)
            else:
                time.sleep(0.05)
        return pred()

    def served_model_versions(self) -> list[int]:
        """Versions the learner answers a query for its current model with."""
        return [m.version for m in self.bus.query_latest("model", timeout_s=1.0)]

    def learner_alive(self) -> bool:
        return any(k.endswith("/learner") for k in self.bus.roles_alive("dfav1"))

    def close(self) -> None:
        self.bus.close()


@pytest.mark.slow
def test_learner_learns_in_flight_killed_daemon_keeps_the_learned_model_restart_resumes(
        tmp_path):
    """The model the daemon flies on after the kill was learned in this flight.

    Empty registry; Case 1 vehicle (30 % parametric uncertainty: a real discrepancy);
    ``--learned-models apply``. The external learner, started in the hover, fits its
    baseline and publishes it; the daemon applies it (its diagnostics on the bus carry the
    version). Then kill -9 of the learner; the daemon flies on with that version; a
    restarted learner resumes it from the registry. (Started before takeoff, the learner
    fits partly on climb data, and that model flew badly in runs under load: see
    docs/reliability.md.)"""
    registry = tmp_path / "registry"                  # empty: nothing learned before
    zport = free_port()                               # Zenoh listens on TCP
    # The paper's controller, which flies the learned model alone (as the registry tests
    # below: what is tested is the learner's kill and resume; learned-dob's governance rolls
    # a hover model back to physics + observer, docs/learner.md).
    stack = Stack(daemon_args=("--log-level", "warning", "--learner", "external",
                               "--learned-models", "apply", "--controller", "proposed",
                               "--zenoh-listen", f"tcp/127.0.0.1:{zport}"),
                  sim_args=("--case", "1", "--seed", "0")).start()
    gcs = GroundClient(stack.ground_addr)
    watch = _BusWatch(zport, gcs)
    procs = []
    try:
        gcs.heartbeat()
        arm_and_take_off(gcs, 2.5)
        ok, last = gcs.wait_position((0.0, 0.0, -2.5), 0.3, 20, settle_s=0.3)
        assert ok, (last, stack.logs())
        # started in the hover, so its baseline is fitted on hover data, not the climb.
        # Vehicle time is held while it starts (the tap's leash): how much hover it misses
        # would otherwise depend on the machine's speed, and with it the model it fits.
        # Held at a fixed vehicle time (not at whenever the wait above returned, which the
        # machine's load decides) until the daemon has seen the learner's liveliness token:
        # it is declared after the learner's subscription, so from then on every sample
        # reaches it. Held where the wait returned and released at the learner's "ready"
        # line, a loaded machine gave the learner other hover data, it fitted another
        # model, and the gate's governance rolled that one back (1.3 x physics' prediction
        # error) in about one run of four.
        stack.tap.hold_triggers_after_us = LEARNER_JOINS_US
        assert stack.tap.newest_trigger_us <= LEARNER_JOINS_US, stack.tap.newest_trigger_us
        assert watch.wait(lambda: stack.tap.newest_trigger_us == LEARNER_JOINS_US, 60), \
            stack.tap.newest_trigger_us
        k_up = len(gcs.statustexts)
        learner = _start_learner(zport, registry, tmp_path / "learner1.err", LEARN_ONCE, gcs=gcs)
        procs.append(learner)
        assert gcs.wait_text("learner up", 60, since=k_up) is not None, gcs.statustexts[-8:]
        stack.tap.hold_triggers_after_us = None
        assert not (registry / "latest.json").exists()    # it starts from nothing

        # 1. the learner learns and publishes; the daemon applies it
        def applied() -> int:
            return max((v for _, v in watch.diag[-20:]), default=0)

        assert watch.wait(lambda: applied() > 0, 60), (
            watch.events, watch.models, (tmp_path / "learner1.err").read_text(), stack.logs())
        v = applied()
        assert v in watch.models                       # published on the bus in this flight
        assert any(k == "update_accepted" and ev == v for k, ev, _ in watch.events), \
            watch.events
        # fly on it for 4 s of vehicle time, past the sink's 3 s watchdog window
        t_applied = next(t for t, mv in watch.diag if mv == v)
        assert watch.wait(lambda: watch.diag[-1][0] - t_applied > 4_000_000, 30)
        assert {mv for t, mv in watch.diag if t >= t_applied} == {v}, \
            (watch.diag[-40:], gcs.statustexts[-8:], (tmp_path / "learner1.err").read_text(),
             stack.logs())
        ok, last = gcs.wait_position((0.0, 0.0, -2.5), 0.3, 20, settle_s=0.3)
        assert ok, (last, stack.logs())

        # 2. kill -9 of the learner in flight
        assert watch.learner_alive()
        learner.send_signal(signal.SIGKILL)
        learner.wait(timeout=10)
        # A killed learner sends no learner_down event; its liveliness token goes with its
        # session, and the daemon (watching the token) tells the ground.
        assert watch.wait(lambda: not watch.learner_alive(), 30), watch.bus.roles_alive()
        down = gcs.wait_text("learner down", 60, since=0)
        assert down is not None and "v1" in down, gcs.statustexts[-8:]
        published = max(watch.models)                  # the model it learned
        assert published == v == 1, (watch.models, v)
        k0 = len(watch.diag)
        # steps keep being answered (10 s of vehicle time) and it holds position
        worst = _hold(gcs, stack, (0.0, 0.0, -2.5), 200)
        assert worst < 0.3, (worst, watch.diag[k0:k0 + 200:10], gcs.statustexts[-10:],
                             stack.logs())
        assert stack.daemon.poll() is None
        # every step since flew the last learned version, or physics (0) if the gate's
        # governance watchdog judged it worse than physics (counted below): the kill itself
        # changes nothing
        assert watch.wait(lambda: len(watch.diag) - k0 >= 40, 60), len(watch.diag) - k0
        after = {mv for _, mv in watch.diag[k0:]}
        assert after <= {published, 0} and published in after, (after, published)

        # 3. the learner comes back on the same registry: it resumes the learned version
        assert (registry / "latest.json").exists()
        # (LEARN_ONCE: it publishes no newer version, so what it serves and ends with is
        # what it resumed)
        gcs.poll(0.2)
        k_txt = len(gcs.statustexts)
        learner2 = _start_learner(zport, registry, tmp_path / "learner2.err", LEARN_ONCE, gcs=gcs)
        procs.append(learner2)
        served: list[int] = []

        def query() -> bool:
            served.extend(watch.served_model_versions())
            return bool(served)

        assert watch.wait(query, 30), (watch.events, (tmp_path / "learner2.err").read_text())
        assert gcs.wait_text("learner up", 60, since=k_txt) is not None, gcs.statustexts[-8:]
        assert set(served) == {published}, (served, published)    # the stored version
        k1 = len(watch.diag)
        worst = _hold(gcs, stack, (0.0, 0.0, -2.5), 100)
        assert worst < 0.3, worst
        # its republication (a new learner run: a new epoch) is the same version
        assert {mv for _, mv in watch.diag[k1:]} <= {published, 0}, watch.diag[-40:]
        learner2.send_signal(signal.SIGINT)
        out, _ = learner2.communicate(timeout=30)
        assert learner2.returncode == 0, (tmp_path / "learner2.err").read_text()
        status = json.loads(out.strip().splitlines()[-1])
        assert status["learner"]["current_version"] == published, status
        assert status["input"]["measurements"] > 0, status   # fed by the daemon again
        assert len(watch.diag) > k1
    finally:
        watch.close()
        gcs.close()
        stats = _stop_all(stack, procs)
    _assert_clean_exit(stack, stats)
    bus = _bus_status(stack)
    assert bus["learned_models"] == "apply" and bus["sink"]["applied"] >= 1, bus
    # Physics flew again after the learned model only by a rollback the gate counted.
    flown = {mv for t, mv in watch.diag if t >= t_applied}
    assert (bus["sink"]["rollbacks"] >= 1) == (0 in flown), (bus["sink"], flown)


def _registry_stack(registry: Path) -> tuple[Stack, int]:
    """``dfav-fc run --registry DIR --learned-models apply`` (built-in learner, its own
    Zenoh hub) and a Case 1 vehicle (seed 0), started; (stack, Zenoh port).

    The paper's controller, which flies the learned model alone: what these tests check is
    the registry (resume, kill -9). The default, learned-dob, also flies its observer, and
    its governance rolls the identified model back in this hover, where the model does not
    predict better than physics + observer (docs/learner.md, governance)."""
    zport = free_port()                               # Zenoh listens on TCP
    stack = Stack(daemon_args=("--log-level", "warning", "--learned-models", "apply",
                               "--controller", "proposed",
                               "--registry", str(registry),
                               "--zenoh-listen", f"tcp/127.0.0.1:{zport}"),
                  sim_args=("--case", "1", "--seed", "0")).start()
    return stack, zport


@pytest.mark.slow
def test_daemon_starts_from_an_identified_baseline_in_its_registry(tmp_path):
    """The workflow of docs/learner.md: ``dfav-sim identify --registry DIR`` (here its
    function), then ``dfav-fc run --registry DIR --learned-models apply``: the built-in
    learner resumes the identified model and the controller flies it from the start."""
    from dfav_fc.core.registry import ModelRegistry
    from sim_bridge.identification import IdentificationConfig, identification_flight
    from sim_bridge.scenario import plant_config

    registry = tmp_path / "registry"
    rec, report = identification_flight(plant_config(1, seed=0),
                                        config=IdentificationConfig(duration_s=20.0))
    assert rec is not None, report
    stored = ModelRegistry(registry).store(rec.model, None, {"source": "test"}, 0)
    stack, zport = _registry_stack(registry)
    gcs = GroundClient(stack.ground_addr)
    watch = _BusWatch(zport, gcs)
    try:
        gcs.heartbeat()
        arm_and_take_off(gcs, 2.5)
        assert watch.wait(lambda: len(watch.diag) > 20, 30), stack.logs()
        ok, last = gcs.wait_position((0.0, 0.0, -2.5), 0.1, 20, settle_s=0.5)
        assert ok, (last, stack.logs())
        # flown from the first step on: the identified version, or a newer one the
        # learner adapted from it; never physics alone
        assert watch.diag[0][1] == stored.version, watch.diag[:5]
        assert min(v for _, v in watch.diag) >= stored.version
    finally:
        watch.close()
        gcs.close()
        daemon, vehicle = stack.stop()
    assert stack.daemon_returncode == 0, stack.logs()
    assert daemon["actuator_bounds_violations"] == 0
    bus = _bus_status(stack)
    assert bus["learner"]["version"] is not None and bus["learner"]["version"] >= 1, bus
    assert bus["sink"]["rollbacks"] == 0, bus


def test_daemon_kill_9_while_learning_then_restart_flies_the_last_good_model(tmp_path):
    """kill -9 of the daemon itself while its built-in learner stores models (the kill
    lands wherever it lands: between or inside writes); a new daemon on the same registry
    loads an intact last model and flies it from its first step."""
    from dfav_fc.core.registry import ModelRegistry

    registry = tmp_path / "registry"
    stack, _ = _registry_stack(registry)
    gcs = GroundClient(stack.ground_addr)
    try:
        gcs.heartbeat()
        arm_and_take_off(gcs, 2.5)
        t_end = time.monotonic() + 60
        while time.monotonic() < t_end and not list(registry.glob("model_v*.json")):
            gcs.poll(0.2)
        assert list(registry.glob("model_v*.json")), stack.logs()
        _hold(gcs, stack, (0.0, 0.0, -2.5), 100)  # it keeps learning and writing
        stack.daemon.send_signal(signal.SIGKILL)
        stack.daemon.wait(timeout=10)
    finally:
        gcs.close()
        stack.stop()
    assert stack.daemon_returncode == -signal.SIGKILL
    rec = ModelRegistry(registry).load_latest()   # verifies the checksum
    assert rec is not None and rec.version >= 1
    assert not list(registry.glob("*.corrupt")), list(registry.iterdir())

    stack, zport = _registry_stack(registry)
    gcs = GroundClient(stack.ground_addr)
    watch = _BusWatch(zport, gcs)
    try:
        gcs.heartbeat()
        arm_and_take_off(gcs, 2.5)
        assert watch.wait(lambda: len(watch.diag) > 10, 30), stack.logs()
        assert watch.diag[0][1] == rec.version, (watch.diag[:5], rec.version)
    finally:
        watch.close()
        gcs.close()
        stack.stop()
    assert stack.daemon_returncode == 0, stack.logs()
