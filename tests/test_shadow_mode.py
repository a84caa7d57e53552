"""The daemon's default shadow mode for learned models (dfav_fc/bus_link.py)."""

import numpy as np

from dfav_fc.bus_link import BusLink
from dfav_fc.core.params import VehicleParams


def test_shadow_mode_learns_but_never_applies():
    """The daemon's default: updates are received and checked, the controller stays put."""
    from dfav_fc.adapters.zenoh_bus import Bus, BusConfig
    from dfav_fc.core.setpoints import HoldReference
    from sim_bridge.lockstep import make_loop

    loop = make_loop("proposed", HoldReference((0.0, 0.0, -50.0)), VehicleParams())
    bus = Bus(BusConfig(), "shadow1")
    try:
        link = BusLink(bus, "shadow1", loop.controller, VehicleParams(), learner="off")
        names = link.sink.feature_names
        coef = np.zeros((len(names), 6))
        coef[names.index("1"), 2] = 0.5
        assert link.sink.offer(3, names, coef)      # accepted by the gate ...
        link.before_step(0.0)
        assert loop.controller.model_version == 0    # ... but never flown in shadow mode
        assert link.status()["learned_models"] == "shadow"
        link.close()
    finally:
        bus.close()
