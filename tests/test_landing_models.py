"""A landing flies physics and the observer (``ModelGate.set_aside``), and the learner gets
no samples near the ground: the shipped stack in process (``harness.fly``), a model flown
in the hover, then a landing."""

import numpy as np

from dfav_fc.core.library import default_library
from dfav_fc.core.modes import CommanderConfig, Mode
from dfav_fc.core.params import VehicleParams
from dfav_fc.stack import FlightStack, StackConfig
from sim_bridge import harness
from sim_bridge.scenario import plant_config
from sim_bridge.sensors import SensorConfig

P = VehicleParams()


def test_a_landing_sets_the_flying_model_aside_and_keeps_ground_samples_from_the_learner():
    stack = FlightStack(StackConfig(controller="learned-dob", ground_hold=False,
                                    commander=CommanderConfig(params=P)))
    stack.build_controller()
    names = tuple(default_library(P).names)
    coef = np.zeros((len(names), 6))
    coef[names.index("1"), 2] = 0.05                 # a small, harmless az offset
    stack.gate.offer(1, names, coef)
    assert stack.gate.apply_pending(0.0) == 1
    got = []
    stack.sample_sinks.append(lambda m: got.append(m.t_us))
    x0 = np.zeros(12)
    x0[2] = -2.0
    vehicle = harness.study_vehicle(plant_config(0, seed=0), x0, SensorConfig(seed=0))
    seen = {"hover": set(), "land": set(), "touching_us": []}

    def start(st, t_s):
        assert st.commander.arm(t_s).accepted

    def on_step(t_s, cmd, x):
        c = stack.commander
        version = stack.loop.controller.model_version   # what this step flew
        if c.mode == Mode.LAND:
            seen["land"].add(version)
        elif not seen["land"]:
            seen["hover"].add(version)
            if t_s >= 2.0:
                assert c.land(t_s).accepted             # the next steps land
        if c.touching_down:
            seen["touching_us"].append(int(round(t_s * 1e6)))

    harness.fly(stack, vehicle, 8.0, on_step=on_step, before_first_step=start)
    assert seen["hover"] == {1}                        # the model flew in the hover
    assert seen["land"] == {0}                         # and not in the landing
    assert stack.gate.counters["set_aside"] == 1 and stack.gate.counters["rollbacks"] == 0
    assert stack.counters["learner_samples_touching_down"] > 0
    first_touch = seen["touching_us"][0]
    assert not [t for t in got if t > first_touch + 50_000], "samples reached the learner"
