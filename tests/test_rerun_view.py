"""Rerun view: RerunSink and ``dfav-gcs view --save`` during lockstep flights, the .rrd files
read back with Rerun's own reader (``rerun.chunk.RrdReader``)."""

import collections
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import rerun as rr
from helpers import free_port

from dfav_fc.adapters.rerun_view import RerunSink, make_blueprint, open_recording
from dfav_fc.adapters.zenoh_bus import Bus, BusConfig
from dfav_fc.core.library import OUTPUT_NAMES, default_library
from dfav_fc.core.params import VehicleParams
from dfav_fc.core.reference import make_trajectory
from dfav_fc.core.setpoints import TrajectoryReference
from dfav_fc.schema import LearnerEvent, ModelUpdate, WindMsg
from dfav_fc.telemetry import TelemetryPublisher, step_messages
from sim_bridge.lockstep import make_loop, run_lockstep
from sim_bridge.scenario import plant_config

ROOT = Path(__file__).resolve().parents[1]
VID = "rv1"
NAMES = default_library(VehicleParams()).names
DURATION_S, PERIOD_S = 3.0, 0.05
N_STEPS = int(round(DURATION_S / PERIOD_S))


@pytest.fixture()
def loop():
    """A fresh loop per test: each flight changes its controller's state."""
    params = VehicleParams()
    ref = TrajectoryReference(make_trajectory("helix", "feasible", 30.0), params,
                              offset_ned_m=(0.0, 0.0, -50.0))
    return make_loop("proposed", ref, params)


@pytest.fixture(autouse=True)
def strict_rerun():
    """Any Rerun logging problem (bad archetype argument) fails the test, not a warning."""
    rr.set_strict_mode(True)
    yield
    rr.set_strict_mode(False)


def model(version: int, drop: bool = False) -> ModelUpdate:
    coef = np.zeros((len(NAMES), len(OUTPUT_NAMES)))
    coef[0, 2] = -0.4
    coef[NAMES.index("p"), 3] = -0.8
    if not drop:
        coef[NAMES.index("q"), 4] = -0.7
    return ModelUpdate.create(int(version * 1e6), VID, version, version - 1 or None, NAMES,
                              OUTPUT_NAMES, coef, {"score": 0.3})


def read_rrd(path: Path):
    """Rows per entity (non-static), timelines per entity, and the chunks, via Rerun."""
    reader = rr.chunk.RrdReader(path)
    assert len(reader.recordings()) == 1
    store = reader.stream().collect()
    rows: collections.Counter = collections.Counter()
    static: set[str] = set()
    timelines: dict[str, set[str]] = collections.defaultdict(set)
    chunks = collections.defaultdict(list)
    for c in store.stream():
        if c.is_static:
            static.add(c.entity_path)
            continue
        rows[c.entity_path] += c.num_rows
        timelines[c.entity_path].update(c.timeline_names)
        chunks[c.entity_path].append(c)
    return reader, store, rows, static, timelines, chunks


def column(chunks, name: str) -> list:
    out = []
    for c in chunks:
        rb = c.to_record_batch()
        out += rb.column(rb.schema.get_field_index(name)).to_pylist()
    return out


def check_flight_entities(path: Path, n: int, x_last: np.ndarray, *, model_updates: int,
                          divergences: int, wind: bool) -> dict:
    reader, store, rows, static, timelines, chunks = read_rrd(path)
    assert reader.blueprints(), "the blueprint travels with the recording"
    v = f"/world/{VID}"
    # 3D: pose every step, the static body and axes, paths against the reference.
    assert rows[f"{v}/vehicle"] == n
    assert {f"{v}/vehicle/body", f"{v}/vehicle/axes", "/world"} <= static
    assert rows[f"{v}/path"] >= 2 and rows[f"{v}/reference_path"] >= 2
    assert rows[f"{v}/reference"] == n and rows[f"{v}/plan"] >= n // 2
    # Per-axis tracking, errors, actuators, solver: one row per step each.
    for axis in ("pos_n_m", "pos_e_m", "pos_d_m", "phi_rad", "theta_rad", "psi_rad"):
        assert rows[f"/tracking/{axis}/{VID}/actual"] == n
        assert rows[f"/tracking/{axis}/{VID}/reference"] == n
    for e in ("errors/pos_ned_m", "errors/euler_rad", "errors/norm", "actuators/thrust_n",
              "actuators/delta_rad", "actuators/omega_r_rad_s", "actuators/saturated",
              "solver/solve_ms", "solver/compute_ms", "solver/mode", "solver/iterations"):
        assert rows[f"/{e}/{VID}"] == n, e
    assert all("vehicle_time" in t for t in timelines.values())
    # The last logged pose is the last state, and vehicle time ends at (n - 1) * period.
    tr = column(chunks[f"{v}/vehicle"], "Transform3D:translation")
    np.testing.assert_allclose(tr[-1][0], x_last[0:3], atol=1e-4)
    times = column(chunks[f"{v}/vehicle"], "vehicle_time")
    assert times[-1].total_seconds() == pytest.approx((n - 1) * PERIOD_S, abs=1e-6)
    # The path strip holds the flown positions (decimated, last point = last state).
    strip = column(chunks[f"{v}/path"], "LineStrips3D:strips")[-1][0]
    assert len(strip) >= 10
    np.testing.assert_allclose(strip[-1], x_last[0:3], atol=1e-4)
    # Learned coefficients (nonzero ones), model version, learner markers, events.
    coefs = [p for p in rows if p.startswith(f"/model/coefficients/{VID}/")]
    if model_updates:
        assert len(coefs) == 3 and rows[f"/model/version/{VID}"] == model_updates
        assert all(rows[p] >= 1 for p in coefs)
    if divergences:
        assert rows[f"/learner/divergence/{VID}"] == divergences
        assert rows[f"{v}/divergence"] == divergences
    assert rows[f"/events/{VID}"] >= 1 + model_updates + divergences
    if wind:
        assert rows[f"/wind/{VID}"] == n
    return rows


def test_sink_records_a_lockstep_flight(loop, tmp_path):
    path = tmp_path / "flight.rrd"
    rec, info = open_recording("dfav_test", save=path, spawn=False)
    assert info.save_path == str(path) and not info.spawned
    sink = RerunSink(rec)
    states = []

    def hook(meas, out):
        for _, msg in step_messages(VID, out.t_s, meas.x, out, model_version=0):
            sink.log(msg)
        sink.log(WindMsg(int(round(out.t_s * 1e6)), VID, [0.5, 0.0, 0.0]))
        states.append(meas.x)
        k = len(states)
        if k == 20:
            sink.log_model(model(1))
        if k == 30:
            sink.log_learner_event(LearnerEvent(int(out.t_s * 1e6), VID, "divergence",
                                                "test", 1, 0.12))
        if k == 40:
            sink.log_model(model(2, drop=True))     # q term leaves -> logged as 0

    run_lockstep(loop, plant_config(1, seed=0), DURATION_S, step_hook=hook)
    sink.close()
    assert sink.counters["state"] == N_STEPS
    rows = check_flight_entities(path, N_STEPS, states[-1], model_updates=2, divergences=1,
                                 wind=True)
    dropped = [p for p in rows if p.endswith("/q") and "coefficients" in p]
    assert len(dropped) == 1 and rows[dropped[0]] == 2    # its value, then 0
    _, _, _, _, _, chunks = read_rrd(path)
    assert column(chunks[dropped[0]], "Scalars:scalars")[-1] == [0.0]


def test_blueprint_and_sinks():
    bp = make_blueprint()
    assert isinstance(bp, rr.blueprint.Blueprint)
    with pytest.raises(ValueError):
        open_recording("dfav_test", spawn=False)              # no sink at all
    with pytest.raises(TypeError):
        RerunSink(None)                                        # type: ignore[arg-type]


def test_gcs_view_cli_records_the_bus(loop, tmp_path):
    """``dfav-gcs view --save`` in its own process records what a lockstep flight
    publishes on the bus; stopped with Ctrl-C (SIGINT), it flushes a complete .rrd."""
    port = free_port()
    path = tmp_path / "view.rrd"
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    hub = Bus(BusConfig.hub(port), VID)
    proc = subprocess.Popen(
        [sys.executable, "-m", "ground_tools.cli", "view", "--vehicle-id", VID, "--save",
         str(path), "--zenoh-connect", f"tcp/127.0.0.1:{port}", "--duration", "120"],
        cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert hub.wait_for_role("viewer", timeout_s=60.0), (
            proc.communicate(timeout=5) if proc.poll() is not None else "viewer not up")
        tele = TelemetryPublisher(hub, VID)
        states = []

        def hook(meas, out):
            states.append(meas.x)
            tele.publish_step(out.t_s, meas.x, out, meas, model_version=len(states) // 30,
                              wind_frd_m_s=[0.2, -0.1, 0.0])
            if len(states) == 30:
                hub.publish("model", model(1))
                hub.publish("learner", LearnerEvent(int(out.t_s * 1e6), VID, "divergence",
                                                    "test", 1, 0.1))
            time.sleep(0.002)

        loop.set_reference(loop.reference)
        run_lockstep(loop, plant_config(1, seed=0), DURATION_S, step_hook=hook)
        deadline = time.monotonic() + 10
        time.sleep(0.5)                      # let the last messages arrive
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=max(1.0, deadline - time.monotonic()) + 20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        hub.close()
    assert proc.returncode == 0, err
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["logged"]["state"] == N_STEPS and summary["bus"]["decode_errors"] == 0
    assert summary["sink_errors"] == 0
    check_flight_entities(path, N_STEPS, states[-1], model_updates=1, divergences=1, wind=True)


def test_gcs_view_refuses_without_a_sink(monkeypatch, capsys):
    from ground_tools import cli

    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert cli.main(["view", "--all"]) == 2
    assert "--save" in capsys.readouterr().err
