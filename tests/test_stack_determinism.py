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
    return run_one(RunSpec("helix", "feasible", 3, "proposed", 0, duration_s=8.0,
                           fault_time_s=4.0, preflight_s=0.0, keep_trace=True))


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
