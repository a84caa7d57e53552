"""Update gate and crash-safe registry: rejects, versions, torn writes, SIGKILL, checksums."""

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from dfav_fc.core.library import N_OUT
from dfav_fc.core.registry import (
    ModelRegistry,
    RegistryError,
    compose_per_output,
    gate,
    model_checksum,
)
from dfav_fc.core.sindy import SparseModel

NAMES = ("1", "a", "b")
ROOT = Path(__file__).resolve().parents[1]


def model(coef: np.ndarray, noise: float = 0.1) -> SparseModel:
    return SparseModel(coef, NAMES, (0.05,) * N_OUT, np.ones(3), np.ones(N_OUT),
                       np.full(N_OUT, noise), 100)


@pytest.fixture()
def holdout():
    rng = np.random.default_rng(0)
    theta = np.column_stack([np.ones(200), rng.normal(size=(200, 2))])
    truth = np.zeros((3, N_OUT))
    truth[1, :] = 0.5
    truth[2, 3] = -1.0
    y = theta @ truth + rng.normal(0, 0.1, (200, N_OUT))
    return theta, y, truth


def test_compose_takes_each_output_from_the_simplest_candidate_that_earns_it(holdout):
    theta, y, truth = holdout
    const_only = model(np.zeros((3, N_OUT)))            # a fit that found nothing
    probe = np.array([[1.0, 0.0, 100.0]])               # a state where only b is large
    limit = np.full(N_OUT, 10.0)
    cm, chosen, m = compose_per_output([const_only, model(truth)], None, theta, y, 1e3,
                                       probe, limit)
    # Output 3 uses b (|-1 * 100| > 3 max|y_3| at the probe): it stays physics alone;
    # the other outputs take the fit.
    assert chosen == [1, 1, 1, None, 1, 1]
    keep = [0, 1, 2, 4, 5]
    assert np.array_equal(cm.coef[:, keep], truth[:, keep]) and not np.any(cm.coef[:, 3])
    assert "extrapolates" in m["kept_because"]["p_dot_rad_s2"]
    assert cm.noise_rms[3] > 0.5                        # physics alone is that noisy there
    # A richer candidate must beat the simpler choice by the margin on the holdout.
    near = truth.copy()
    near[0, :] += 1e-4                                  # same accuracy, one more term
    _, chosen, _ = compose_per_output([model(truth), model(near)], None, theta, y, 1e3)
    assert chosen == [0] * N_OUT
    # The term cap refuses a column with more active terms than the window supports.
    _, chosen, m = compose_per_output([model(truth)], None, theta, y, 1e3, max_terms=1)
    assert chosen == [0, 0, 0, None, 0, 0]              # output 3 needs two terms
    assert "more than 1 terms" in m["kept_because"]["p_dot_rad_s2"]
    # Starting from a current model: an equal candidate changes nothing.
    cm, chosen, _ = compose_per_output([model(truth)], model(truth), theta, y, 1e3)
    assert cm is None and chosen == [None] * N_OUT


def test_gate_rejects_nan_huge_and_worse(holdout):
    theta, y, truth = holdout
    current = model(truth * 0.8)
    better = model(truth)
    nan = truth.copy()
    nan[0, 0] = np.nan
    huge = truth.copy()
    huge[2, 2] = 1e9
    ok, reason, _ = gate(model(nan), current, theta, y, 1e3)
    assert not ok and "non-finite" in reason
    ok, reason, m = gate(model(huge), current, theta, y, 1e3)
    assert not ok and "bound" in reason and m["max_abs_coef"] == 1e9
    ok, reason, m = gate(model(truth * 0.5), current, theta, y, 1e3)
    assert not ok and "not lower" in reason
    assert m["score_candidate"] > m["score_current"]
    ok, reason, _ = gate(current, current, theta, y, 1e3)        # equal is not better
    assert not ok
    ok, reason, m = gate(better, current, theta, y, 1e3)
    assert ok and m["score_candidate"] < m["score_current"]
    ok, reason, _ = gate(better, None, theta, y, 1e3)
    assert ok and "first" in reason
    bad_theta = theta.copy()
    bad_theta[3, 1] = np.inf
    assert not gate(better, current, bad_theta, y, 1e3)[0]
    assert not gate(better, current, theta[:0], y[:0], 1e3)[0]


def test_first_baseline_must_beat_physics_alone(holdout):
    theta, y, truth = holdout
    worse_than_nothing = model(-truth)  # predicts the discrepancy with the wrong sign
    ok, reason, m = gate(worse_than_nothing, None, theta, y, 1e3)
    assert not ok and "physics alone" in reason
    assert m["score_candidate"] >= m["score_physics_only"]


def test_gate_refuses_models_that_blow_up_next_to_the_data(holdout):
    theta, y, truth = holdout
    current = model(truth * 0.8)
    # Two huge opposite terms: predictions far beyond anything the data show.
    wild = truth.copy()
    wild[1, 0], wild[2, 0] = 400.0, -400.0
    probe = theta[:20].copy()
    probe[:, 1] += 0.5  # states a little beyond the data
    limit = np.full(N_OUT, 6.0)
    ok, reason, m = gate(model(wild), current, theta, y, 1e3, probe, limit)
    assert not ok and "extrapolates" in reason and m["probe_worst_ratio"] > 1
    ok, _, m = gate(model(truth), current, theta, y, 1e3, probe, limit)
    assert ok and m["probe_worst_ratio"] <= 1


def test_versions_monotonic_with_parents_and_resume(tmp_path, holdout):
    _, _, truth = holdout
    reg = ModelRegistry(tmp_path)
    assert reg.load_latest() is None
    parent = None
    for k in range(4):
        rec = reg.store(model(truth * (1 + k)), parent, {"k": k, "rmse": np.float64(0.1)},
                        t_us=1_000 * k)
        assert rec.version == k + 1 and rec.parent_version == parent
        parent = rec.version
    again = ModelRegistry(tmp_path)                      # a restart
    latest = again.load_latest()
    assert latest.version == 4 and latest.parent_version == 3 and latest.created_t_us == 3000
    np.testing.assert_array_equal(latest.model.coef, truth * 4)   # exact round trip
    assert latest.model.feature_names == NAMES
    assert latest.checksum == model_checksum(latest.model)
    assert again.store(model(truth), 4, {}, 9_000).version == 5
    assert [again.load(v).parent_version for v in again.versions()] == [None, 1, 2, 3, 4]


def test_torn_or_corrupt_files_leave_previous_model(tmp_path, holdout):
    _, _, truth = holdout
    reg = ModelRegistry(tmp_path)
    reg.store(model(truth), None, {}, 1)
    good = reg.store(model(truth * 2), 1, {}, 2)
    text = (tmp_path / "model_v000002.json").read_text()
    # A crash inside atomic_write_text leaves only a temporary file: ignored.
    (tmp_path / ".model_v000003.json.x1y2.tmp").write_text(text[: len(text) // 2])
    assert reg.load_latest().version == 2
    # A torn version file (as a non-atomic writer would leave) with latest pointing at it.
    (tmp_path / "model_v000003.json").write_text(text[: len(text) // 3])
    (tmp_path / "latest.json").write_text(json.dumps(
        {"format": "dfav-sparse-model/1", "version": 3, "file": "model_v000003.json"}))
    rec = reg.load_latest()
    assert rec.version == 2 and rec.checksum == good.checksum
    np.testing.assert_array_equal(rec.model.coef, truth * 2)
    assert (tmp_path / "model_v000003.json.corrupt").exists()
    assert reg.versions() == [1, 2]
    assert reg.store(model(truth * 3), 2, {}, 3).version == 4    # id 3 is never reused
    # A truncated latest pointer alone: fall back to the newest intact version.
    (tmp_path / "latest.json").write_text('{"version": ')
    assert ModelRegistry(tmp_path).load_latest().version == 4


def test_checksum_mismatch_is_rejected(tmp_path, holdout):
    _, _, truth = holdout
    reg = ModelRegistry(tmp_path)
    reg.store(model(truth), None, {}, 1)
    reg.store(model(truth * 2), 1, {}, 2)
    path = tmp_path / "model_v000002.json"
    raw = json.loads(path.read_text())
    raw["model"]["coef"][1][3] += 1e-9                  # silent bit rot, valid JSON
    path.write_text(json.dumps(raw))
    with pytest.raises(RegistryError, match="checksum"):
        reg.load(2)
    rec = reg.load_latest()
    assert rec.version == 1
    np.testing.assert_array_equal(rec.model.coef, truth)


WRITER = textwrap.dedent("""
    import sys
    import numpy as np
    from dfav_fc.core.registry import ModelRegistry
    from dfav_fc.core.sindy import SparseModel
    reg = ModelRegistry(sys.argv[1])
    prev = reg.load_latest()
    parent = None if prev is None else prev.version
    i = 0 if prev is None else prev.metrics["i"] + 1
    while True:
        coef = np.full((3, 6), float(i)) + np.arange(18).reshape(3, 6) * 1e-3
        m = SparseModel(coef, ("1", "a", "b"), (0.05,) * 6, np.ones(3), np.ones(6),
                        np.full(6, 0.1), 100)
        parent = reg.store(m, parent, {"i": i, "pad": [float(i)] * 2000}, i).version
        i += 1
""")


def test_sigkill_during_write_loop_leaves_a_loadable_intact_model(tmp_path):
    rng = np.random.default_rng(0)
    last_version = 0
    for _round in range(5):
        proc = subprocess.Popen([sys.executable, "-c", WRITER, str(tmp_path)], cwd=ROOT,
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        try:
            deadline = time.monotonic() + 20.0
            while len(list(tmp_path.glob("model_v*.json"))) < last_version + 3:
                assert proc.poll() is None, proc.stderr.read().decode()
                assert time.monotonic() < deadline, "writer made no progress"
                time.sleep(0.005)
            time.sleep(float(rng.uniform(0.0, 0.03)))
        finally:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait()
        reg = ModelRegistry(tmp_path)
        rec = reg.load_latest()
        assert rec is not None and rec.version >= last_version + 2
        i = rec.metrics["i"]
        expected = np.full((3, 6), float(i)) + np.arange(18).reshape(3, 6) * 1e-3
        np.testing.assert_array_equal(rec.model.coef, expected)
        assert rec.checksum == model_checksum(rec.model)
        # Atomic replace: every file carrying a version name is complete and verifies.
        for v in reg.versions():
            assert reg.load(v).version == v
        assert reg.quarantined == []
        last_version = rec.version
    parents = [ModelRegistry(tmp_path).load(v).parent_version for v in reg.versions()]
    assert all(p is None or p < v for p, v in zip(parents, reg.versions(), strict=True))


def _record(reg: ModelRegistry, version: int) -> dict:
    return json.loads(reg._file(version).read_text())


BAD_RECORDS = {
    # name: (what is written to model_v000002.json, as text)
    "json_list": lambda raw: "[]",
    "json_number": lambda raw: "3.5",
    "json_string": lambda raw: '"model"',
    "truncated": lambda raw: json.dumps(raw)[:57],
    "nan_coefficient": lambda raw: json.dumps(
        {**raw, "model": {**raw["model"], "coef": [[float("nan")] * 6] * 3}}),
    "infinite_noise": lambda raw: json.dumps(
        {**raw, "model": {**raw["model"], "noise_rms": ["Infinity"] * 6}}).replace(
        '"Infinity"', "Infinity"),
    "missing_model": lambda raw: json.dumps({k: v for k, v in raw.items() if k != "model"}),
    "model_is_list": lambda raw: json.dumps({**raw, "model": []}),
    "missing_coef": lambda raw: json.dumps(
        {**raw, "model": {k: v for k, v in raw["model"].items() if k != "coef"}}),
    "coef_wrong_shape": lambda raw: json.dumps(
        {**raw, "model": {**raw["model"], "coef": [[0.0] * 6] * 2}}),
    "names_not_strings": lambda raw: json.dumps(
        {**raw, "model": {**raw["model"], "feature_names": [1, 2, 3]}}),
    "created_t_us_string": lambda raw: json.dumps({**raw, "created_t_us": "yesterday"}),
    "created_t_us_float": lambda raw: json.dumps({**raw, "created_t_us": 1e400}).replace(
        "Infinity", "1e400"),
    "created_t_us_bool": lambda raw: json.dumps({**raw, "created_t_us": True}),
    "created_t_us_negative": lambda raw: json.dumps({**raw, "created_t_us": -5}),
    "missing_created_t_us": lambda raw: json.dumps(
        {k: v for k, v in raw.items() if k != "created_t_us"}),
    "version_string": lambda raw: json.dumps({**raw, "version": "2"}),
    "parent_not_older": lambda raw: json.dumps({**raw, "parent_version": 7}),
    "parent_string": lambda raw: json.dumps({**raw, "parent_version": "one"}),
    "metrics_list": lambda raw: json.dumps({**raw, "metrics": [1, 2]}),
    "checksum_number": lambda raw: json.dumps({**raw, "checksum": 12}),
    "not_utf8": lambda raw: "\udcff",
}


@pytest.mark.parametrize("case", sorted(BAD_RECORDS))
def test_any_bad_record_is_quarantined_and_the_last_intact_model_loads(tmp_path, holdout,
                                                                       case, caplog):
    _, _, truth = holdout
    reg = ModelRegistry(tmp_path)
    reg.store(model(truth), None, {}, 1)
    reg.store(model(truth * 2), 1, {}, 2)
    text = BAD_RECORDS[case](_record(reg, 2))
    path = tmp_path / "model_v000002.json"
    if case == "not_utf8":
        path.write_bytes(b"\xff\xfe{")
    else:
        path.write_text(text)
    with pytest.raises(RegistryError):
        reg.load(2)
    caplog.set_level("WARNING", logger="dfav_fc.registry")
    rec = ModelRegistry(tmp_path).load_latest()
    assert rec is not None and rec.version == 1
    np.testing.assert_array_equal(rec.model.coef, truth)
    assert (tmp_path / "model_v000002.json.corrupt").exists() and not path.exists()
    lines = [r.getMessage() for r in caplog.records if "quarantined" in r.getMessage()]
    assert len(lines) == 1 and "model_v000002.json" in lines[0], lines


@pytest.mark.parametrize("pointer", ["[]", '{"version": "x"}', '{"version": 1e999}',
                                     '{"version": true}', "null", '{"version": -3}'])
def test_a_bad_latest_pointer_is_quarantined_and_the_scan_finds_the_newest(tmp_path,
                                                                          holdout, pointer):
    _, _, truth = holdout
    reg = ModelRegistry(tmp_path)
    reg.store(model(truth), None, {}, 1)
    reg.store(model(truth * 2), 1, {}, 2)
    (tmp_path / "latest.json").write_text(pointer)
    rec = ModelRegistry(tmp_path).load_latest()
    assert rec is not None and rec.version == 2
    assert (tmp_path / "latest.json.corrupt").exists()


def test_only_corrupt_records_leave_physics(tmp_path, holdout):
    _, _, truth = holdout
    reg = ModelRegistry(tmp_path)
    reg.store(model(truth), None, {}, 1)
    reg._file(1).write_text("[]")
    fresh = ModelRegistry(tmp_path)
    assert fresh.load_latest() is None and fresh.quarantined == ["model_v000001.json.corrupt"]


def test_a_latest_pointer_to_a_missing_file_falls_back_to_the_newest_intact_version(
        tmp_path, holdout):
    _, _, truth = holdout
    reg = ModelRegistry(tmp_path)
    reg.store(model(truth), None, {}, 1)
    reg.store(model(truth * 2), 1, {}, 2)
    (tmp_path / "latest.json").write_text(json.dumps(
        {"format": "dfav-sparse-model/1", "version": 7, "file": "model_v000007.json"}))
    fresh = ModelRegistry(tmp_path)
    rec = fresh.load_latest()
    assert rec is not None and rec.version == 2
    np.testing.assert_array_equal(rec.model.coef, truth * 2)
    assert fresh.quarantined == []                  # nothing was corrupt, only missing
    assert fresh.store(model(truth * 3), 2, {}, 3).version == 3


def test_every_version_corrupt_leaves_physics_and_no_id_is_reused(tmp_path, holdout):
    _, _, truth = holdout
    reg = ModelRegistry(tmp_path)
    for v in range(1, 4):
        reg.store(model(truth * v), v - 1 or None, {}, v)
    reg._file(1).write_text("[]")
    reg._file(2).write_text('{"format": "dfav-sparse-model/1", "version": 2')
    raw = _record(reg, 3)
    raw["model"]["coef"][0][0] += 1.0               # checksum mismatch
    reg._file(3).write_text(json.dumps(raw))        # latest.json still points at it
    fresh = ModelRegistry(tmp_path)
    assert fresh.load_latest() is None
    assert sorted(fresh.quarantined) == [f"model_v00000{v}.json.corrupt" for v in (1, 2, 3)]
    assert fresh.versions() == []
    assert fresh.store(model(truth), None, {}, 9).version == 4



def _learner_registry(tmp_path: Path, coef_scale: float = 0.0, names=None) -> Path:
    """A registry holding v1..v3 of a model on the learner's library (or ``names``)."""
    from dfav_fc.core.library import default_library
    from dfav_fc.core.params import VehicleParams

    lib = tuple(default_library(VehicleParams()).names)
    names = lib if names is None else names
    reg = ModelRegistry(tmp_path)
    coef = np.zeros((len(names), N_OUT))
    coef[names.index("1") if "1" in names else 0, 2] = 0.1
    for v in range(1, 4):
        c = coef.copy()
        if v == 3:
            c[0, 0] = coef_scale
        reg.store(SparseModel(c, names, (0.05,) * N_OUT, np.ones(len(names)),
                              np.ones(N_OUT), np.full(N_OUT, 0.1), 100), v - 1 or None, {}, v)
    return tmp_path


def test_a_registry_model_on_other_features_is_not_resumed(tmp_path):
    from dfav_fc.core.params import VehicleParams
    from dfav_fc.learner import LearnerThread

    reg = ModelRegistry(_learner_registry(tmp_path, names=("1", "a", "b")))
    learner = LearnerThread(VehicleParams(), registry=reg)
    st = learner.status()
    assert learner.current is None and st["current_version"] is None
    assert st["resume"] == "v3 refused: its features differ from the learner's library"


def _resumed_daemon(registry: Path):
    """The daemon's own start-up path (``_attach_learner``) on ``registry``, models applied,
    flown (in the air, armed) for 10 control steps through its vehicle-link handlers."""
    import argparse

    from dfav_fc.daemon import Daemon, DaemonConfig, _attach_learner
    from ground_tools import fuzz

    d = Daemon(DaemonConfig(vehicle_addr=fuzz.VEHICLE_ADDR, apply_models=True))
    d.build_controller()
    learner = _attach_learner(d, argparse.Namespace(learner="builtin",
                                                    registry=str(registry)))
    learner.start()
    try:
        for _ in range(10):
            fuzz.control_step(d)
    finally:
        d.stack.close()
    return d, learner


def test_the_daemon_flies_a_resumed_model_only_through_the_model_gate(tmp_path):
    d, learner = _resumed_daemon(_learner_registry(tmp_path))
    assert learner.status()["resume"] == "resumed v3"
    gate_counters = d.stack.gate.counters
    assert gate_counters["offered"] == 1 and gate_counters["applied"] == 1, gate_counters
    ctrl = d.loop.controller
    assert ctrl.model_version == 3 and np.any(ctrl.coef)
    assert d.stack.modes["mpc"] + d.stack.modes["lqr"] >= 9       # flown, not just loaded


def test_a_checksum_valid_registry_model_beyond_the_bound_is_not_flown(tmp_path):
    """The file verifies (its checksum matches), but a coefficient of 1e6 is beyond what
    any learner accepts (1e4): the learner refuses to resume it and the controller flies
    physics; handed to the gate anyway (another source), the gate refuses it too."""
    d, learner = _resumed_daemon(_learner_registry(tmp_path, coef_scale=1e6))
    st = learner.status()
    assert st["current_version"] is None
    assert st["resume"] == "v3 refused: coefficient 1e+06 exceeds bound 1e+04"
    assert d.stack.gate.counters["offered"] == 0
    assert d.loop.controller.model_version == 0 and not np.any(d.loop.controller.coef)
    bad = ModelRegistry(tmp_path).load(3)
    assert not d.stack.gate.offer_record(bad)
    assert d.stack.gate.counters["refused_bounds"] == 1
    assert "beyond" in d.stack.gate.last_refusal
