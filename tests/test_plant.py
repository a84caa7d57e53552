"""True plant: open-loop trim hold, determinism, sub-stepping, faults, input validation."""

import math

import numpy as np
import pytest

from dfav_fc.core.params import ActuatorLimits, VehicleParams
from dfav_fc.core.trim import trim_hover, trim_level
from sim_bridge.plant import ActuatorCommand, FaultConfig, Plant, PlantConfig, PlantInputError
from sim_bridge.scenario import plant_config

P = VehicleParams()


def hover_plant(config: PlantConfig) -> tuple[Plant, ActuatorCommand]:
    tr = trim_hover(P)
    plant = Plant(config)
    x0 = tr.x.copy()
    x0[2] = -50.0
    plant.reset(x0, tr.omega_r_rad_s, tr.delta_rad)
    return plant, ActuatorCommand(tr.omega_r_rad_s, tuple(tr.delta_rad))


def test_nominal_hover_trim_holds_open_loop():
    plant, cmd = hover_plant(PlantConfig())
    x0 = plant.x.copy()
    for _ in range(40):
        plant.step(cmd, 0.05)
    assert plant.t_s == pytest.approx(2.0)
    assert np.linalg.norm(plant.x[:3] - x0[:3]) < 0.01


def test_rk4_runs_at_500_hz_with_substeps():
    plant_a, cmd = hover_plant(plant_config(2, seed=3))
    plant_b, _ = hover_plant(plant_config(2, seed=3))
    plant_a.step(cmd, 0.05)
    for _ in range(25):
        plant_b.step(cmd, 0.002)
    assert plant_a._steps == 25
    assert np.array_equal(plant_a.x, plant_b.x)


def test_same_seed_same_flight_different_seed_different():
    def fly(seed: int) -> np.ndarray:
        plant, cmd = hover_plant(plant_config(2, seed=seed))
        for _ in range(20):
            plant.step(cmd, 0.05)
        return plant.x

    assert np.array_equal(fly(7), fly(7))
    assert not np.allclose(fly(7), fly(8))


def test_uncertain_plant_drifts_from_nominal_trim():
    plant, cmd = hover_plant(plant_config(1, seed=0))
    for _ in range(20):
        plant.step(cmd, 0.05)
    assert np.linalg.norm(plant.x[3:6]) > 0.05  # 30 % uncertainty: the nominal trim is wrong


def test_wing_fault_changes_forward_flight_at_fault_time():
    tr = trim_level(P, 10.0)
    cmd = ActuatorCommand(tr.omega_r_rad_s, tuple(tr.delta_rad))

    def fly(fault: FaultConfig | None) -> Plant:
        plant = Plant(PlantConfig(fault=fault))
        plant.reset(tr.x, tr.omega_r_rad_s, tr.delta_rad)
        for _ in range(10):
            plant.step(cmd, 0.05)
        return plant

    healthy, late, early = fly(None), fly(FaultConfig(time_s=1.0)), fly(FaultConfig(time_s=0.2))
    assert np.array_equal(healthy.x, late.x)  # before the fault nothing differs
    assert not late.faulted and early.faulted
    assert abs(early.x[9] - healthy.x[9]) > 1e-2  # roll rate from the lost wing's lift


def test_actuator_lag_is_first_order():
    lim = ActuatorLimits()
    plant = Plant(PlantConfig())
    plant.reset(np.zeros(12), 0.0)
    plant.step(ActuatorCommand(500.0, (0.0, 0.0, 0.0, 0.0)), lim.tau_fan_s)
    assert plant.omega_r_rad_s == pytest.approx(500.0 * (1 - np.exp(-1)), rel=1e-9)


@pytest.mark.parametrize("cmd, match", [
    (ActuatorCommand(float("nan"), (0, 0, 0, 0)), "not finite|NaN"),
    (ActuatorCommand(2000.0, (0, 0, 0, 0)), "fan speed"),
    (ActuatorCommand(-1.0, (0, 0, 0, 0)), "fan speed"),
    (ActuatorCommand(700.0, (0.0, 0.5, 0.0, 0.0)), "vane deflection"),
    (ActuatorCommand(700.0, (0.0, float("inf"), 0.0, 0.0)), "NaN or Inf"),
])
def test_invalid_commands_raise_and_integrate_nothing(cmd, match):
    plant, _ = hover_plant(PlantConfig())
    x_before = plant.x.copy()
    with pytest.raises(PlantInputError, match=match):
        plant.step(cmd, 0.05)
    assert np.array_equal(plant.x, x_before) and plant.t_s == 0.0


def test_invalid_durations_and_states_raise():
    plant, cmd = hover_plant(PlantConfig())
    for bad in (0.0, -0.05, float("nan"), 0.003):
        with pytest.raises(PlantInputError):
            plant.step(cmd, bad)
    with pytest.raises(PlantInputError, match="NaN"):
        plant.reset(np.full(12, np.nan))
    with pytest.raises(ValueError, match="500 Hz"):
        PlantConfig(dt_s=0.01)


def test_ground_holds_a_vehicle_without_thrust():
    plant = Plant(PlantConfig(ground_z_ned_m=0.0))
    plant.reset(np.zeros(12))
    plant.step(ActuatorCommand(0.0, (0, 0, 0, 0)), 0.5)
    assert plant.x[2] == 0.0 and np.all(plant.x[3:6] == 0.0)
    assert plant.specific_force_frd_m_s2() == pytest.approx([0, 0, -P.g_m_s2])


def test_accelerometer_reads_specific_force_at_hover():
    plant, _ = hover_plant(PlantConfig())
    assert plant.specific_force_frd_m_s2() == pytest.approx([0, 0, -P.g_m_s2], abs=1e-9)


def test_substeps_are_the_models_rk4_bit_for_bit():
    """The in-place sub-step loop evaluates the same function on the same numbers as a
    plain call of the model's RK4 with the lagged actuators and the wind of each step."""
    from dfav_fc.core.actuators import inputs_from_actuators
    from dfav_fc.core.model import model_functions
    from sim_bridge.wind import Wind

    cfg = plant_config(3, seed=4, fault_time_s=0.02)     # wind, and the fault mid-step
    plant, cmd = hover_plant(cfg)
    cmd = ActuatorCommand(cmd.omega_r_rad_s * 1.02, tuple(d + 0.01 for d in cmd.delta_rad))
    x, w, d = plant.x.copy(), plant.omega_r_rad_s, plant.delta_rad.copy()
    wind = Wind(cfg.wind, cfg.seed)
    rk4, dt, lim = model_functions().rk4, cfg.dt_s, cfg.limits
    a_fan, a_vane = 1 - math.exp(-dt / lim.tau_fan_s), 1 - math.exp(-dt / lim.tau_vane_s)
    p_fault = cfg.params.replace(**{f"wing_{cfg.fault.wing}_eff": 0.0}).to_vector()
    for k in range(25):
        w += a_fan * (cmd.omega_r_rad_s - w)
        d = d + a_vane * (np.asarray(cmd.delta_rad) - d)
        p = p_fault if k * dt >= cfg.fault.time_s else cfg.params.to_vector()
        x = np.asarray(rk4(x, inputs_from_actuators(w, d, cfg.params), wind.at(k * dt), p,
                           dt)).ravel()
    assert np.array_equal(plant.step(cmd, 0.05), x)


def test_a_non_finite_state_raises_quietly_and_keeps_the_last_good_one(recwarn):
    plant, cmd = hover_plant(PlantConfig())
    plant.step(cmd, 0.01)
    good = plant.x.copy()
    plant._p_healthy = np.full_like(plant._p_healthy, np.nan)   # physics gone bad
    with pytest.raises(FloatingPointError, match="non-finite at t=0.010"):
        plant.step(cmd, 0.01)
    assert np.array_equal(plant.x, good)
    assert not [w for w in recwarn if issubclass(w.category, RuntimeWarning)]


def test_a_command_is_checked_once_and_a_new_one_again():
    plant, cmd = hover_plant(PlantConfig())
    w1, d1 = plant.validate(cmd)
    w2, d2 = plant.validate(cmd)
    assert w1 == w2 and d2 is d1 and not d1.flags.writeable
    bad = ActuatorCommand(cmd.omega_r_rad_s, (0.0, float("nan"), 0.0, 0.0))
    with pytest.raises(PlantInputError, match="NaN"):
        plant.validate(bad)
    with pytest.raises(PlantInputError, match="NaN"):
        plant.step(bad, 0.05)
