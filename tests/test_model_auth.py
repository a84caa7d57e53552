"""Forged model updates against the real daemon (``--learner external --learned-models
apply``): a Zenoh session that is not the learner publishes a huge version with a large
offset, unsigned and signed with another key. Neither flies, and the real learner's next
update (signed with the shared model key) is applied: a forged high version cannot block
it. Before signing, the forged update was applied and every later real update refused as
stale (the issue's finding)."""

from __future__ import annotations

import contextlib
import json
import os

import numpy as np
import pytest

os.environ["MAVLINK20"] = "1"

from helpers import free_port, wait_until  # noqa: E402

from dfav_fc import schema  # noqa: E402
from dfav_fc.adapters.zenoh_bus import Bus, BusConfig  # noqa: E402
from dfav_fc.core.library import OUTPUT_NAMES, default_library  # noqa: E402
from dfav_fc.core.params import VehicleParams  # noqa: E402
from dfav_fc.schema import ModelUpdate  # noqa: E402
from ground_tools.client import GroundClient, arm_and_take_off  # noqa: E402
from ground_tools.launcher import Stack  # noqa: E402

pytestmark = pytest.mark.filterwarnings("ignore::ResourceWarning")
NAMES = default_library(VehicleParams()).names


def _model(version: int, az_offset: float, learner_id: str, epoch_us: int) -> ModelUpdate:
    coef = np.zeros((len(NAMES), len(OUTPUT_NAMES)))
    coef[0, 0:3] = az_offset                  # constant specific-force offsets (m/s^2)
    return ModelUpdate.create(1000, "dfav1", version, None, NAMES, OUTPUT_NAMES, coef,
                              learner_id=learner_id, epoch_us=epoch_us)


@contextlib.contextmanager
def _hovering(tmp_path, daemon_args=(), sim_args=()):
    """``dfav-fc run --learner external --learned-models apply`` with a model key, its
    vehicle hovering at 2.5 m; yields (stack, ground client, the learner's side of the bus
    (the shared key), the daemon's model versions from its diagnostics)."""
    key_file = tmp_path / "model.key"
    key_file.write_text("ab" * 32 + "\n")
    zport = free_port()
    stack = Stack(daemon_args=("--log-level", "warning", "--learner", "external",
                               "--learned-models", "apply", "--model-key", str(key_file),
                               "--zenoh-listen", f"tcp/127.0.0.1:{zport}", *daemon_args),
                  sim_args=tuple(sim_args)).start()
    gcs = learner = None
    diag: list[int] = []
    try:
        gcs = GroundClient(stack.ground_addr)
        learner = Bus(BusConfig(connect=(f"tcp/127.0.0.1:{zport}",),
                                model_key_file=str(key_file)), "dfav1")
        learner.subscribe("diagnostics", lambda m: diag.append(m.model_version))
        gcs.heartbeat()
        arm_and_take_off(gcs, 2.5)
        ok, last = gcs.wait_position((0.0, 0.0, -2.5), 0.3, 30, settle_s=0.3)
        assert ok, (last, stack.logs())
        assert learner.wait_for_role("controller", "dfav1", 20.0)
        yield stack, gcs, learner, diag
    finally:
        for part in (gcs, learner):
            if part is not None:
                part.close()
        stack.stop()
    assert stack.daemon_returncode == 0, stack.logs()


def test_forged_updates_are_refused_and_do_not_block_the_learner(tmp_path):
    with _hovering(tmp_path) as (stack, gcs, learner, diag):
        forged = _model(2**31 - 1, 3.0, "dfav1/external", 2**40)
        learner.put_raw("model", schema.encode(forged))                       # unsigned
        learner.put_raw("model", schema.encode(forged.signed(b"\x01" * 32)))  # wrong key
        n = len(diag)
        assert wait_until(lambda: len(diag) > n + 40, 60.0)   # 2 s of vehicle time flown
        assert set(diag[n:]) == {0}, set(diag[n:])           # physics only: nothing applied
        # The real learner (another epoch, small version) publishes: it flies.
        assert learner.publish("model", _model(1, -0.01, "dfav1/external", 1000))
        assert wait_until(lambda: diag and diag[-1] == 1, 60.0), (diag[-5:], stack.logs())
        ok, last = gcs.wait_position((0.0, 0.0, -2.5), 0.3, 30, settle_s=0.3)
        assert ok, last
    line = next(ln for ln in stack.daemon_out.splitlines() if ln.startswith("dfav-fc bus: "))
    status = json.loads(line[len("dfav-fc bus: "):])
    rx = status["receiver"]
    assert rx["unsigned"] == 1 and rx["bad_signature"] == 1 and rx["forwarded"] >= 1, rx
    assert 2**31 - 1 not in diag


def test_a_rolled_back_model_is_told_to_the_ground(tmp_path):
    """The gate's governance rolls back a (signed, authentic) model that predicts worse
    than physics, and the daemon says so in a STATUSTEXT: the ground learns that the vehicle
    stopped flying a learned model, and why. The paper's controller (physics + model, no
    observer) on a case-0 vehicle, whose physics is exact: a 1.5 m/s^2 offset is wrong."""
    with _hovering(tmp_path, ("--controller", "proposed"), ("--case", "0")) as (
            stack, gcs, learner, diag):
        k = len(gcs.statustexts)
        assert gcs.wait_text("rolled back", 1.0, since=k) is None     # none before
        assert learner.publish("model", _model(1, 1.5, "dfav1/external", 1000))
        assert wait_until(lambda: 1 in diag, 60.0), (diag[-5:], stack.logs())
        text = gcs.wait_text("rolled back", 60, since=k)
        assert text is not None, (gcs.statustexts[k:], stack.logs())
        assert text.startswith("model v1 rolled back to physics: its prediction error"), text
        assert wait_until(lambda: diag[-1] == 0, 10.0), diag[-5:]      # physics flies again
