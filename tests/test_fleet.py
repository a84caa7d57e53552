"""A fleet on one Zenoh bus: separate namespaces per vehicle, and opt-in model adoption.

* three lockstep vehicles fly concurrently through ``dfav-gcs demo --vehicles 3``, each
  tracks its own (offset) trajectory, and a wildcard subscriber sees every vehicle on its
  own key only;
* a controller adopts another vehicle's model only when configured to (``adopt_from`` /
  ``dfav-fc run --adopt-from``), through the same receiver + sink checks as its own;
  otherwise foreign updates are refused and counted.
"""

import dataclasses
import json
import os
import subprocess
import sys
import threading

import numpy as np
import pytest
from helpers import fifo_refusal, free_port, wait_until

from dfav_fc.adapters.zenoh_bus import Bus, BusConfig, parse_adopt_from
from dfav_fc.bus_link import BusLink
from dfav_fc.core.library import OUTPUT_NAMES
from dfav_fc.schema import ModelUpdate
from dfav_fc.stack import FlightStack, StackConfig

A, B = "dfav1", "dfav2"


# --------------------------------------------------------------------------- adoption


@pytest.fixture()
def stacks():
    """Two flight stacks (vehicle A's and vehicle B's) with learned models applied."""
    out = []
    for _ in range(2):
        st = FlightStack(StackConfig(controller="proposed", apply_models=True))
        st.build_controller()
        out.append(st)
    return out


@pytest.fixture()
def fleet_bus():
    """Vehicle A's session (the hub) and vehicle B's (a spoke), linked on loopback."""
    port = free_port()
    bus_a = Bus(BusConfig.hub(port), A)
    bus_b = Bus(BusConfig.spoke(port), B)
    try:
        assert bus_a.wait_for_peers(1, 10.0) and bus_b.wait_for_peers(1, 10.0)
        yield bus_a, bus_b
    finally:
        bus_b.close()
        bus_a.close()


def model_for(vid: str, controller, version: int) -> ModelUpdate:
    names = controller.problem.discrepancy.library.names
    coef = np.zeros((len(names), len(OUTPUT_NAMES)))
    coef[0, 2] = -0.01 * version                      # a small constant az offset
    return ModelUpdate.create(1000 * version, vid, version, None, names, OUTPUT_NAMES, coef,
                              {"score": 0.5})


def link_for(bus, stack, adopt_from=None) -> BusLink:
    # learner='off': the receiver into the stack's hand-off and gate, and telemetry, exactly
    # as the daemon wires them with --learned-models apply
    return BusLink(bus, bus.vehicle_id, stack, learner_mode="off", adopt_from=adopt_from)


def test_parse_adopt_from():
    assert parse_adopt_from(None) == parse_adopt_from("") == ()
    assert parse_adopt_from("dfav1, dfav2,dfav1") == ("dfav1", "dfav2")
    assert parse_adopt_from("dfav1,*") == ("*",)
    with pytest.raises(ValueError):
        parse_adopt_from("dfav1,bad/id")


def test_daemon_flag_parses_adopt_from():
    import argparse

    from dfav_fc import daemon

    p = argparse.ArgumentParser()
    daemon.add_arguments(p)

    def adopt(argv):
        return daemon.resolve_options(p.parse_args(argv))["adopt_from"]

    assert adopt([]) == ()
    assert adopt(["--adopt-from", "dfav1,dfav3"]) == ("dfav1", "dfav3")
    assert adopt(["--adopt-from", "*"]) == ("*",)
    with pytest.raises(SystemExit):
        p.parse_args(["--adopt-from", "no/slash"])


def test_configured_vehicle_adopts_a_foreign_model_through_the_gate(fleet_bus, stacks):
    bus_a, bus_b = fleet_bus
    ctrl_b = stacks[1].loop.controller
    link = link_for(bus_b, stacks[1], adopt_from=A)        # dfav-fc run --adopt-from dfav1
    try:
        assert link.rx.adopt_from == (A,)
        assert bus_a.wait_for_role("controller", B)
        v = ctrl_b.model_version + 1
        msg = model_for(A, stacks[0].loop.controller, v)
        assert bus_a.publish("model", msg)                # on dfav/dfav1/model
        assert wait_until(lambda: link.rx.counters()["forwarded"] == 1)
        assert ctrl_b.model_version == v - 1              # applied only between steps
        stacks[1].take_models(1.0)
        assert ctrl_b.model_version == v                  # B now flies A's model
        assert stacks[1].gate.counters["applied"] == 1
        c = link.rx.counters()
        assert c["adopted"] == 1 and c["foreign_vehicle"] == 0

        # Same gate as an own update: a replay is stale, a tampered one fails its checksum,
        # an out-of-bound one is refused; one signed with another key never gets in.
        assert bus_a.publish("model", msg)
        bad = dataclasses.replace(model_for(A, stacks[0].loop.controller, v + 1), checksum="0" * 64)
        assert bus_a.publish("model", bad)
        huge = model_for(A, stacks[0].loop.controller, v + 2)
        coef = huge.coef
        coef[0, 0] = 1e9
        huge = ModelUpdate.create(huge.t_us, A, huge.version, None, huge.feature_names,
                                  huge.output_names, coef)
        assert bus_a.publish("model", huge)
        forged = model_for(A, stacks[0].loop.controller, v + 3).signed(b"k" * 32)
        assert bus_a.publish("model", forged)
        assert wait_until(lambda: link.rx.counters()["received"] >= 5)
        c = link.rx.counters()
        assert c["bad_checksum"] == 1 and c["bad_signature"] == 1 and c["forwarded"] == 3
        gate = stacks[1].gate.counters
        before = dict(gate)
        stacks[1].take_models(1.05)
        assert ctrl_b.model_version == v
        assert gate["refused_stale"] - before["refused_stale"] == 1
        assert gate["refused_bounds"] - before["refused_bounds"] == 1

        # Vehicles not listed stay foreign, even with a valid update.
        assert link.rx.offer(model_for("dfav3", stacks[0].loop.controller, v + 3)) == \
            "foreign_vehicle"
        assert link.status()["receiver"]["foreign_vehicle"] == 1
        assert link.status()["adopt_from"] == [A]
    finally:
        link.close()


def test_wildcard_adopts_any_vehicle_and_own_updates_count_once(fleet_bus, stacks):
    bus_a, bus_b = fleet_bus
    ctrl_b = stacks[1].loop.controller
    link = link_for(bus_b, stacks[1], adopt_from="*")
    try:
        assert bus_a.wait_for_role("controller", B)
        v = ctrl_b.model_version + 1
        assert bus_a.publish("model", model_for("dfav7", stacks[0].loop.controller, v))
        assert wait_until(lambda: link.rx.counters()["forwarded"] == 1)
        stacks[1].take_models(2.0)
        assert ctrl_b.model_version == v
        # B's own key, which '*' also matches, is not B's learner's path (its built-in
        # learner hands over in-process): a model there is not taken. Absence cannot be
        # waited for, so a sentinel follows it from the same session on the same
        # subscription ('*'), which delivers in order: once the sentinel is in, the model
        # before it has been delivered (and dropped) too.
        assert bus_a.publish("model", model_for(B, stacks[0].loop.controller, v + 1))
        assert bus_a.publish("model", model_for("dfav8", stacks[0].loop.controller, v + 2))
        assert wait_until(lambda: link.rx.counters()["received"] >= 2)
        c = link.rx.counters()
        assert c["received"] == 2 and c["adopted"] == 2 and c["forwarded"] == 2
        stacks[1].take_models(2.05)
        assert ctrl_b.model_version == v + 2           # the sentinel, never B's own key's
        # A malformed payload on B's own key is counted once (not by both subscriptions):
        # a malformed sentinel on another key follows, and the count is exactly two.
        bus_a.put_raw("model", b"not json", vehicle_id=B)
        bus_a.put_raw("model", b"not json either", vehicle_id="dfav9")
        assert wait_until(lambda: link.rx.counters()["decode_errors"] >= 2)
        assert link.rx.counters()["decode_errors"] == 2
    finally:
        link.close()


def test_without_the_option_no_model_is_taken_from_the_bus(fleet_bus, stacks):
    """Default (built-in or no learner, no --adopt-from): the daemon takes no model from
    the bus at all, neither another vehicle's nor one pushed onto its own key."""
    bus_a, bus_b = fleet_bus
    ctrl_b = stacks[1].loop.controller
    link = link_for(bus_b, stacks[1])                   # default: adopt from no one
    try:
        assert link.rx is None
        assert bus_a.wait_for_role("controller", B)
        before = ctrl_b.model_version
        # B's session does get both messages (a test subscriber says so), so a model
        # taken from the bus would have had its chance before the check below.
        got: list[int] = []
        probe = bus_b.subscribe("model", lambda m: got.append(m.version), "*")
        msg = model_for(A, stacks[0].loop.controller, before + 1)
        # The probe's subscription reaches A's session after a moment: A re-publishes until
        # the probe has its model (a repeat is harmless: nothing is taken either way).
        assert wait_until(lambda: bus_a.publish("model", msg) and got, 10.0), got
        own = model_for(B, stacks[0].loop.controller, before + 2)
        assert bus_a.publish("model", own)               # forged onto B's own key
        assert wait_until(lambda: before + 2 in got), got
        probe.close()
        stacks[1].take_models(3.0)
        assert ctrl_b.model_version == before            # never applied
        assert stacks[1].gate.counters["offered"] == 0
    finally:
        link.close()


# --------------------------------------------------------------------------- fleet flight


@pytest.mark.slow
def test_three_vehicles_fly_concurrently_on_separate_topics(tmp_path):
    """``dfav-gcs demo --vehicles 3`` in lockstep on loopback: dfav1 and dfav3 fly the helix,
    dfav2 the take-off bank turn, all at once; a wildcard subscriber on the fleet's hub sees
    each vehicle's state on its own key only, and the different trajectories apart."""
    port = free_port()
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    out_dir = tmp_path / "fleet"
    seen: dict[str, list] = {}
    lock = threading.Lock()

    def on_state(msg) -> None:
        with lock:
            seen.setdefault(msg.vehicle_id, []).append((msg.t_us, msg.pos_ned_m))

    # The hub comes up with the first daemon; a spoke retries its connect until then.
    with Bus(BusConfig.spoke(port), "fleet-test") as bus:
        bus.subscribe("state", on_state, "*")              # dfav/*/state
        res = subprocess.run(
            [sys.executable, "-m", "ground_tools.cli", "demo", "--vehicles", "3", "--quick",
             "--no-viewer", "--json", "--case", "0", "--trajectories", "helix,takeoff_bank_turn",
             "--zenoh-port", str(port), "--out", str(out_dir)],
            capture_output=True, text=True, timeout=900, env=env)
        counters = bus.counters()
    logs = "".join(p.read_text()[-2000:] for p in sorted(out_dir.glob("*.log")))
    assert res.returncode == 0, res.stderr[-3000:] + logs
    summary = json.loads(res.stdout)
    vehicles = {v["vehicle_id"]: v for v in summary["vehicles"]}
    assert list(vehicles) == ["dfav1", "dfav2", "dfav3"]
    assert [vehicles[v]["trajectory"] for v in vehicles] == \
        ["helix", "takeoff_bank_turn", "helix"]
    # Deterministic in lockstep, measured (largest axis MAE): dfav1 3.14 cm, dfav2 1.64 cm,
    # dfav3 2.91 cm. Honest margins over those.
    worst_mae_m = {"dfav1": 0.04, "dfav2": 0.022, "dfav3": 0.04}
    for vid, v in vehicles.items():
        assert v["samples"] >= 160, vid             # the whole 8 s trajectory at 20 Hz
        assert max(v["mae_m"].values()) < worst_mae_m[vid], (vid, v["mae_m"])   # its own
        # Case 0: the plant is the controller's model. Each learner fits baselines and its
        # gate refuses them all (none beats physics), so no model flies: before the
        # learner's samples carried the actuators' lags, each fitted the lag and flew it.
        assert v["models_published"] == 0 and v["model_versions_flown"] == [0], (vid, v)
        assert v["foreign_messages"] == 0, vid        # its topics carried only its own id
        assert v["compute_median_ms"] is not None, vid
        # Each daemon's control thread under SCHED_FIFO (the demo's --rt-priority 20, as
        # the deployment's): taken where this machine grants it, else refused and said.
        ct = v["control_thread"]
        if not fifo_refusal():
            assert ct == "SCHED_FIFO priority 20", (vid, ct)
        else:
            assert ct.startswith("ordinary scheduling (SCHED_FIFO 20 refused: "), (vid, ct)

    # The wildcard subscription: every vehicle's state, each on its own key (the bus drops
    # and counts a payload whose vehicle id differs from its key: none did).
    assert set(seen) == {"dfav1", "dfav2", "dfav3"}
    assert counters["decode_errors"] == 0
    assert all(len(s) > 200 for s in seen.values())
    # Same take-off spot, different flights: the helix climbs ~4 m while circling 3 m wide,
    # the bank turn climbs ~1 m while turning 4 m east. Each vehicle's own key shows its own.
    track = {vid: np.array([p for _, p in sorted(s, key=lambda e: e[0])]) for vid, s in
             seen.items()}
    top = {vid: float(-P[:, 2].min()) for vid, P in track.items()}     # highest altitude, m
    east = {vid: float(np.ptp(P[:, 1])) for vid, P in track.items()}
    assert top["dfav1"] - top["dfav2"] > 1.5 and top["dfav3"] - top["dfav2"] > 1.5, top
    assert abs(top["dfav1"] - top["dfav3"]) < 0.5, top          # the same helix twice
    assert east["dfav2"] - max(east["dfav1"], east["dfav3"]) > 0.5, east
    # Each daemon's own flight log: the reference it was given over its trajectory is its own
    # (helix 3 m wide, bank turn 4 m east), and it tracked it (per-axis MAE above).
    ref_east = {}
    for vid in ("dfav1", "dfav2", "dfav3"):
        with np.load(out_dir / f"flight-{vid}.npz") as z:
            fly = z["commander_mode"] == "trajectory"
            ref_east[vid] = float(np.ptp(z["x_ref"][fly, 1]))
    assert abs(ref_east["dfav1"] - 3.0) < 0.05 and abs(ref_east["dfav3"] - 3.0) < 0.05, ref_east
    assert abs(ref_east["dfav2"] - 4.0) < 0.3, ref_east

