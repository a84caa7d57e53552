"""A lockstep flight of the shipped stack is the same on a busy machine as on a quiet one.

The study's run (``ground_tools.evaluation.run_one``: virtual vehicle's MAVLink sensor
messages, estimator, commander, the learner thread behind the deterministic hand-off) is
flown twice on the same seed, the second time with a CPU-bound process beside it. Every
logged number must be identical, and the learner must have changed the model (else the
hand-off is not what is tested).
"""

import subprocess
import sys

import numpy as np

from ground_tools.evaluation import RunSpec, run_one


def _fly() -> dict:
    # The first baseline after 4 s (a registry setting; the stack's default is 8 s), so
    # that models are handed over within the 8 s flight.
    return run_one(RunSpec("helix", "feasible", 3, "proposed", 0, duration_s=8.0,
                           fault_time_s=4.0, preflight_s=0.0, keep_trace=True,
                           settings=(("learner_baseline_samples", 400),)))


def test_lockstep_flight_is_identical_under_load():
    quiet = _fly()
    hog = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        busy = _fly()
    finally:
        hog.kill()
        hog.wait()
    assert quiet["status"] == busy["status"] == "ok", (quiet["reason"], busy["reason"])
    assert quiet["learner"]["applied"] >= 1            # the learner's models were flown
    assert quiet["learner"]["handoff"]["wait_timeouts"] == 0
    assert quiet["learner"]["handoff"]["samples_dropped"] == 0
    assert quiet["mae"] == busy["mae"]
    assert quiet["trace"]["model_version"] == busy["trace"]["model_version"]
    np.testing.assert_array_equal(np.asarray(quiet["trace"]["x"]),
                                  np.asarray(busy["trace"]["x"]))


def _demo(learner: str, out) -> dict:
    import json

    res = subprocess.run([sys.executable, "-m", "ground_tools.cli", "demo", "--quick",
                          "--no-viewer", "--json", "--learner", learner, "--out", str(out)],
                         capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stderr[-3000:]
    return json.loads(res.stdout)["vehicles"][0]


def test_learner_process_flies_as_the_thread_even_under_load(tmp_path):
    """The daemon in lockstep with ``--learner external`` (a ``dfav-fc learner`` process
    over Zenoh, waited for through its progress reports) and with its built-in learner in
    its worker process (the default, dfav_fc.learner_worker) fly bit for bit the flight of
    the built-in learner in a thread, with a CPU-bound process beside them."""
    thread = _demo("thread", tmp_path / "thread")
    hog = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        process = _demo("external", tmp_path / "process")
        worker = _demo("builtin", tmp_path / "worker")
    finally:
        hog.kill()
        hog.wait()
    # Learning is what is tested: the learner published more than one model, and at least
    # one flew (the machine this test was written on accepted 2; an AMD EPYC of 2026-12-20
    # accepts the first and its governance refuses the second, the same before the braking
    # landing: the CPU's floating-point code changes the digits, docs/results.md,
    # determinism).
    assert thread["models_published"] >= 2, thread
    assert thread["model_updates_accepted"] >= 1, thread
    for key in ("mae_m", "model_versions_flown", "models_published",
                "model_updates_accepted", "model_rollbacks", "divergences", "modes",
                "samples"):
        assert process[key] == thread[key], key
        assert worker[key] == thread[key], key
    assert process["mae_m"] == thread["mae_m"]
    assert process["model_versions_flown"] == thread["model_versions_flown"]
    assert process["samples"] == thread["samples"]
