"""``dfav-fc bench sim``: the simulator's own CPU per lockstep control period, in process.

In lockstep the vehicle and the daemon take turns. One control period of the vehicle is
its physics (25 RK4 sub-steps at 500 Hz, the actuator lags, the wind), its sensor samples
(5 HIGHRES_IMU, 2-3 each of LOCAL_POSITION_NED and ATTITUDE_QUATERNION) and their MAVLink
packing. ``period_s / period_ms`` bounds lockstep speed from the vehicle's side
(``lockstep_bound_x``). Measured on the shipped ``VirtualVehicle`` with no peer: every
message is sampled and packed as in flight, only the ``sendto`` is left out. The actuator
command changes every period, near the hover trim.

Side by side, one plant sub-step as the plant runs it (on the RK4's own buffers) and
through CasADi's DM call (``reference_rk4_dm_us_median``, the RK4 alone: what the
buffers replace).

    dfav-fc bench sim [--json] [--case C] [--periods N]
"""

from __future__ import annotations

import argparse
import math
import statistics
import time
from typing import Any

import numpy as np

from dfav_fc.core.model import model_functions
from ground_tools.bench_results import print_figures
from sim_bridge.plant import ActuatorCommand
from sim_bridge.scenario import plant_config
from sim_bridge.vehicle import VehicleConfig, VirtualVehicle


def _p99(v: list[float]) -> float:
    s = sorted(v)
    return s[min(len(s) - 1, math.ceil(0.99 * len(s)) - 1)]


def _command(trim: ActuatorCommand, k: int) -> ActuatorCommand:
    w = trim.omega_r_rad_s * (1.0 + 0.01 * math.sin(0.1 * k))
    d = tuple(float(x) + 0.01 * math.cos(0.07 * k + i) for i, x in enumerate(trim.delta_rad))
    return ActuatorCommand(w, d)


def _substeps(plant, cmd: ActuatorCommand, n: int) -> tuple[float, float]:
    """Median us of one sub-step: as the plant runs it, and through CasADi's DM call."""
    dt = plant.config.dt_s
    shipped, ref = [], []
    rk4 = model_functions().rk4
    u, w, p = plant.inputs(), plant.wind_frd_m_s, plant.params_vector
    for _ in range(n):
        t0 = time.perf_counter()
        plant.step(cmd, dt)
        t1 = time.perf_counter()
        rk4(plant.x, u, w, p, dt)
        t2 = time.perf_counter()
        shipped.append(t1 - t0)
        ref.append(t2 - t1)
    return statistics.median(shipped) * 1e6, statistics.median(ref) * 1e6


def run(case: int = 2, periods: int = 400, seed: int = 0) -> dict[str, Any]:
    if periods < 10:
        raise ValueError("need at least 10 periods")
    cfg = VehicleConfig(clock="lockstep", start="hover", peer=None, learn_peer=True)
    v = VirtualVehicle(cfg, plant_config(case, seed=seed))
    trim = ActuatorCommand(float(v.plant.omega_r_rad_s), tuple(float(d) for d in
                                                           v.plant.delta_rad))
    plant_s: list[float] = []
    step = v.plant.step

    def timed_step(*a, **k):
        t0 = time.perf_counter()
        try:
            return step(*a, **k)
        finally:
            plant_s.append(time.perf_counter() - t0)

    v.plant.step = timed_step          # instance attribute: this bench's vehicle only
    total, physics = [], []
    warm = 20
    for k in range(periods + warm):
        cmd = _command(trim, k)
        plant_s.clear()
        t0 = time.perf_counter()
        v.fly_period(cmd)
        t1 = time.perf_counter()
        if k >= warm:
            total.append(t1 - t0)
            physics.append(sum(plant_s))
    del v.plant.step
    sub_us, ref_us = _substeps(v.plant, cmd, 2000)
    period_ms = statistics.median(total) * 1e3
    return {
        "case": case,
        "periods": periods,
        "control_period_s": cfg.control_period_s,
        "substeps_per_period": round(cfg.control_period_s / v.plant.config.dt_s),
        "period_ms_median": round(period_ms, 4),
        "period_ms_p99": round(_p99(total) * 1e3, 4),
        "physics_ms_median": round(statistics.median(physics) * 1e3, 4),
        "sensors_and_packing_ms_median": round(
            statistics.median(np.subtract(total, physics)) * 1e3, 4),
        "lockstep_bound_x": round(cfg.control_period_s / (period_ms * 1e-3), 1),
        "substep_us_median": round(sub_us, 2),
        "reference_rk4_dm_us_median": round(ref_us, 2),
        "reference": "the RK4 alone through CasADi's DM call, no buffers (a sub-step is more)",
        "messages_per_period": round(v.stats()["not_sent_no_peer"] / (periods + warm), 2),
    }


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.add_argument("--case", type=int, default=2, choices=[0, 1, 2, 3],
                   help="the plant's case (wind, fault; default 2, wind)")
    p.add_argument("--periods", type=int, default=400, help="control periods to time")


def main(args: argparse.Namespace) -> int:
    print_figures(run(args.case, args.periods), args.json)
    return 0
