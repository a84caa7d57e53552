"""Health bits with hysteresis (dfav_fc.core.health): no chatter at a threshold, one change on
a real one, the ground is not a fence breach."""

import numpy as np

from dfav_fc.core.health import Debounced, FenceHealth, HealthConfig
from dfav_fc.core.safety import Envelope, fence_excess_m

ENV = Envelope(max_horizontal_m=10.0, max_altitude_m=20.0)


def test_fence_excess_ignores_the_floor():
    assert fence_excess_m((0.0, 0.0, 0.0), ENV) == -10.0
    assert fence_excess_m((0.0, 0.0, 0.3), ENV) == -10.0          # 0.3 m below the ground
    assert fence_excess_m((11.0, 0.0, -1.0), ENV) == 1.0
    assert fence_excess_m((0.0, -10.5, -1.0), ENV) == 0.5
    assert fence_excess_m((0.0, 0.0, -21.0), ENV) == 1.0


def test_ground_noise_never_breaches():
    fence = FenceHealth(ENV, HealthConfig())
    rng = np.random.default_rng(0)
    for k in range(20 * 120):                     # 120 s at 20 Hz, altitude +-5 mm around 0
        assert fence.update(k * 0.05, (0.0, 0.0, float(rng.normal(0.0, 0.005))))
    assert fence.changes == 0


def test_noise_at_the_fence_gives_one_breach_and_one_recovery():
    cfg = HealthConfig(fence_hold_s=1.0, fence_enter_margin_m=0.2, fence_exit_margin_m=0.3)
    fence = FenceHealth(ENV, cfg)
    rng = np.random.default_rng(1)
    t, seen = 0.0, []

    def fly(north_m: float, seconds: float) -> None:
        nonlocal t
        for _ in range(int(seconds / 0.05)):
            seen.append(fence.update(t, (north_m + float(rng.normal(0, 0.05)), 0.0, -2.0)))
            t += 0.05

    fly(10.0, 30.0)          # on the fence line, noise +-5 cm: inside the margin
    assert fence.changes == 0 and fence.healthy
    fly(11.0, 0.5)           # 1 m beyond, but not for long enough
    assert fence.healthy
    fly(11.0, 10.0)          # 1 m beyond for 10 s: one breach
    assert not fence.healthy and fence.changes == 1
    fly(9.9, 10.0)           # back, but only 0.1 m inside: still breached (exit margin)
    assert not fence.healthy and fence.changes == 1
    fly(9.0, 10.0)           # 1 m inside: healthy again, once
    assert fence.healthy and fence.changes == 2


def test_breach_needs_the_minimum_time():
    fence = FenceHealth(ENV, HealthConfig(fence_hold_s=1.0))
    assert fence.update(0.0, (12.0, 0.0, -1.0))
    assert fence.update(0.99, (12.0, 0.0, -1.0))
    assert not fence.update(1.0, (12.0, 0.0, -1.0))
    assert not fence.update(2.0, None)            # no position: the last report stands


def test_debounced_flips_only_after_holding():
    d = Debounced(0.5, False)
    assert not d.update(0.0, True) and not d.update(0.4, True)
    assert not d.update(0.45, False)              # a dropout resets the wait
    assert not d.update(0.5, True) and not d.update(0.99, True)
    assert d.update(1.0, True) and d.changes == 1
    for k in range(100):                          # chatter faster than the hold time
        d.update(1.0 + 0.1 * k, k % 2 == 0)
    assert d.value and d.changes == 1
    assert Debounced(0.0, False).update(0.0, True)   # no hold: follows at once
