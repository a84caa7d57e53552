"""The daemon's default shadow mode for learned models (dfav_fc/bus_link.py)."""

import numpy as np

from dfav_fc.bus_link import BusLink


def test_shadow_mode_learns_but_never_applies():
    """The daemon's default: updates are received and checked, the controller stays put."""
    from dfav_fc.adapters.zenoh_bus import Bus, BusConfig
    from dfav_fc.stack import FlightStack, StackConfig

    stack = FlightStack(StackConfig(controller="proposed", apply_models=False))
    stack.build_controller()
    bus = Bus(BusConfig(), "shadow1")
    try:
        link = BusLink(bus, "shadow1", stack, learner_mode="off")
        names = stack.gate.feature_names
        coef = np.zeros((len(names), 6))
        coef[names.index("1"), 2] = 0.5
        assert stack.handoff.offer(3, names, coef)   # queued for the gate ...
        assert stack.take_models(0.0) is None
        assert stack.loop.controller.model_version == 0   # ... never flown in shadow mode
        assert link.status()["learned_models"] == "shadow"
        link.close()
    finally:
        bus.close()
