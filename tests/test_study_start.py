"""The feasible level flights start in steady level flight (ground_tools.study.grid.
start_trim_speed_m_s, docs/results.md item 4): the true vehicle's trim attitude and
actuators at the reference's speed, an equilibrium of the simulated plant. Started at
zero attitude with the hover actuators, every controller was 20-33 cm off at 0.5 s."""

from __future__ import annotations

import numpy as np
import pytest

from dfav_fc.core.params import VehicleParams
from ground_tools.study.grid import initial_state, make_reference, start_trim_speed_m_s
from sim_bridge import harness
from sim_bridge.plant import ActuatorCommand
from sim_bridge.scenario import plant_config


@pytest.mark.parametrize(("trajectory", "form", "speed"), [
    ("straight_level", "feasible", 10.0), ("straight_level_6ms", "feasible", 6.0),
    ("straight_level", "printed", None), ("helix", "feasible", None),
    ("takeoff_bank_turn", "feasible", None)])
def test_which_runs_start_trimmed(trajectory, form, speed):
    ref = make_reference(trajectory, form, 10.0, VehicleParams())
    got = start_trim_speed_m_s(trajectory, form, ref)
    if speed is None:
        assert got is None
    else:
        assert got == pytest.approx(speed)


def test_the_trimmed_start_is_an_equilibrium_of_the_true_plant():
    ref = make_reference("straight_level", "feasible", 10.0, VehicleParams())
    pcfg = plant_config(1, seed=3)                      # a 30 % wrong vehicle, calm air
    assert initial_state("straight_level", "feasible", ref) is None   # on the reference
    x0 = np.asarray(ref.state_at(0.0), dtype=float).copy()
    # The feasible form starts climbing at 1 m/s (to its 40 m, as the paper's 1 m low
    # start): without that climb the start is exactly the level trim.
    x0[5] = 0.0
    trimmed = harness.study_vehicle(pcfg, x0, level_trim_m_s=10.0)
    hover = harness.study_vehicle(pcfg, x0)
    drift = {}
    for name, v in (("trimmed", trimmed), ("hover", hover)):
        plant = v.plant
        start = plant.x.copy()
        if name == "trimmed":       # pitched down to the true vehicle's trim, not level
            assert np.degrees(start[7]) < -10.0, np.degrees(start[7])
        assert np.allclose(start[0:6], x0[0:6])          # position and velocity as given
        cmd = ActuatorCommand(plant.omega_r_rad_s, tuple(plant.delta_rad))
        end = plant.step(cmd, 0.5)                      # the start's inputs, held 0.5 s
        drift[name] = float(np.linalg.norm(end[3:6] - start[3:6]))
    assert drift["trimmed"] < 1e-6, drift               # m/s in 0.5 s: it flies on steadily
    assert drift["hover"] > 1.0, drift                  # the old start: far from it
