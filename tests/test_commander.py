"""The pure commander and the setpoint checks: arming, modes, failsafes with explicit times."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from dfav_fc.core.modes import (
    ACCEPTED,
    CONTROL,
    DENIED,
    FAILSAFE_TRIM,
    GROUND_IDLE,
    HOLD_LAST,
    OFF,
    Commander,
    CommanderConfig,
    Mode,
    RampReference,
    SetpointReference,
    VehicleState,
    trapezoid,
)
from dfav_fc.core.params import VehicleParams
from dfav_fc.core.reference import make_trajectory
from dfav_fc.core.safety import (
    Envelope,
    OffboardSetpoint,
    check_position,
    check_setpoint,
    check_trajectory,
)


def state(pos=(0.0, 0.0, 0.0), vel=(0.0, 0.0, 0.0), yaw=0.0, valid=True) -> VehicleState:
    return VehicleState(valid, np.array(pos, float), np.array(vel, float), yaw)


def feed(c: Commander, t: float, st: VehicleState) -> None:
    c.update_state(t, st)
    c.tick(t)


def airborne(alt: float = 5.0) -> tuple[Commander, float]:
    c = Commander()
    feed(c, 0.0, state())
    assert c.arm(0.0).accepted
    air = state((0.0, 0.0, -alt))
    feed(c, 0.1, air)
    assert c.goto(0.1, (0.0, 0.0, -alt)).accepted
    feed(c, 0.2, air)
    return c, 0.2


def test_land_and_hold_from_a_moving_vehicle_brake_first_without_a_velocity_step():
    """A landing (or hold) entered at 1.2 m/s starts at that velocity and brakes to rest at
    brake_accel_m_s2; a rest-to-rest ramp from there made the MPC bang the fan 0 <-> full
    thrust and once lost the demo's vehicle during the landing."""
    cfg = CommanderConfig()
    for enter in ("land", "hold"):
        c, t = airborne(5.0)
        moving = state((1.0, 2.0, -5.0), vel=(1.2, -0.5, 0.0))
        feed(c, t, moving)
        if enter == "land":
            assert c.land(t).accepted and c.mode == Mode.LAND
        else:   # hold from another mode (set_mode(HOLD) in HOLD changes nothing)
            assert c.land(t).accepted
            t += 0.05
            feed(c, t, moving)
            assert c.set_mode(t, Mode.HOLD).accepted and c.mode == Mode.HOLD
        ref = c.guidance(t).reference
        assert isinstance(ref, RampReference)
        w = ref.window(t, 40, 0.05)
        assert np.allclose(w.x_ref[0, 0:3], (1.0, 2.0, -5.0))
        assert np.allclose(w.x_ref[0, 3:6], (1.2, -0.5, 0.0))       # no velocity step
        acc = np.diff(w.x_ref[:, 3:6], axis=0) / 0.05
        assert np.max(np.linalg.norm(acc, axis=1)) <= cfg.brake_accel_m_s2 + 1e-9
        tb = 1.3 / cfg.brake_accel_m_s2                            # |v| = 1.3 m/s
        stop = np.array([1.0, 2.0, -5.0]) + np.array([1.2, -0.5, 0.0]) * tb / 2
        x_stop = ref.window(t + tb, 1, 0.05).x_ref[0]
        assert np.allclose(x_stop[0:3], stop) and np.allclose(x_stop[3:6], 0.0)
        x_end = ref.window(t + ref.duration_s + 1.0, 1, 0.05).x_ref[0]
        if enter == "land":   # lands below where it stopped
            assert np.allclose(x_end[0:2], stop[0:2]) and x_end[2] > 0
        else:
            assert np.allclose(x_end[0:3], stop) and np.allclose(x_end[3:6], 0.0)
    c, t = airborne(5.0)            # slower than brake_min_speed_m_s: as before, no brake
    feed(c, t, state((0.0, 0.0, -5.0), vel=(0.1, 0.0, 0.0)))
    assert c.land(t).accepted
    w = c.guidance(t).reference.window(t, 1, 0.05)
    assert np.allclose(w.x_ref[0, 3:6], 0.0)


# ------------------------------------------------------------------ arming
def test_arming_needs_state_and_disarm_in_air_needs_force():
    c = Commander()
    d = c.arm(0.0)
    assert d.result == DENIED and "no vehicle state" in d.reason
    feed(c, 0.0, state(valid=False))
    assert not c.arm(0.0).accepted
    feed(c, 0.1, state())
    assert c.arm(0.1).accepted and c.armed
    assert c.arm(0.2).accepted and c.armed            # idempotent
    assert c.guidance(0.2).action == GROUND_IDLE       # armed on the ground, HOLD
    feed(c, 0.3, state((0, 0, -3.0)))
    d = c.disarm(0.3)
    assert d.result == DENIED and "in the air" in d.reason and c.armed
    assert c.disarm(0.3, force=True).accepted and not c.armed
    assert c.disarm(0.4).accepted                     # already disarmed: idempotent
    assert c.guidance(0.4).action == OFF
    assert [e.text for e in c.drain_events()][:1] == ["armed"]


def test_idle_on_the_ground_auto_disarms():
    c = Commander(CommanderConfig(idle_disarm_s=10.0))
    feed(c, 0.0, state())
    c.arm(0.0)
    feed(c, 9.9, state())
    assert c.armed
    feed(c, 10.05, state())
    assert not c.armed and "auto-disarm" in c.drain_events()[-1].text


# ------------------------------------------------------------------ takeoff / land
def test_takeoff_ramps_up_then_holds_and_land_disarms():
    c = Commander()
    feed(c, 0.0, state())
    assert c.takeoff(0.0, 3.0).result == DENIED        # not armed
    c.arm(0.0)
    assert c.takeoff(0.0, 3.0).accepted and c.mode == Mode.TAKEOFF
    assert c.takeoff(0.0, 3.0).reason == "already taking off"
    g = c.guidance(0.0)
    assert g.action == CONTROL and isinstance(g.reference, RampReference)
    w = g.reference.window(0.0, 20, 0.05)
    assert np.allclose(w.x_ref[0, 0:3], 0) and w.x_ref[-1, 2] < 0 and np.all(w.u_ref[:, 0] > 0)
    end = g.reference.duration_s
    feed(c, end + 0.1, state((0, 0, -2.95)))
    assert c.mode == Mode.HOLD and c.landed_state == "in_air"
    assert any("takeoff complete" in e.text for e in c.drain_events())
    assert c.land(end + 0.2).accepted and c.mode == Mode.LAND
    assert c.landed_state == "landing"
    feed(c, 20.0, state((0, 0, 0.0)))
    assert c.armed
    feed(c, 21.01, state((0, 0, 0.0)))
    assert not c.armed and c.mode == Mode.HOLD


def test_takeoff_default_altitude_and_geofence():
    c = Commander(CommanderConfig(takeoff_alt_m=2.5, envelope=Envelope(max_altitude_m=10.0)))
    feed(c, 0.0, state())
    c.arm(0.0)
    assert c.takeoff(0.0, 50.0).result == DENIED
    assert "ceiling" in c.takeoff(0.0, 50.0).reason
    assert c.takeoff(0.0, None).accepted
    assert c._takeoff[0][2] == pytest.approx(-2.5)


def test_trapezoid_profile():
    tau = np.linspace(0, 10, 1001)
    s, v, a, total = trapezoid(4.0, 1.0, 1.0, tau)
    assert total == pytest.approx(5.0) and s[-1] == pytest.approx(4.0)
    assert np.max(v) == pytest.approx(1.0) and np.all(np.diff(s) >= -1e-12)
    s, v, _, total = trapezoid(0.5, 1.0, 1.0, tau)   # triangle
    assert s[-1] == pytest.approx(0.5) and np.max(v) < 1.0


# ------------------------------------------------------------------ offboard
def test_offboard_needs_a_live_stream_and_loss_holds_then_lands():
    cfg = CommanderConfig(offboard_timeout_s=1.0, offboard_loss_land_s=5.0)
    c = Commander(cfg)
    c, t = airborne()
    c.replace_config(cfg)
    d = c.set_mode(t, Mode.OFFBOARD)
    assert d.result == DENIED and "setpoint" in d.reason
    sp = OffboardSetpoint(pos_ned_m=(1.0, 2.0, -4.0), yaw_rad=0.5)
    assert c.offboard_setpoint(t, sp).accepted
    assert c.set_mode(t, Mode.OFFBOARD).accepted and c.mode == Mode.OFFBOARD
    assert c.set_mode(t, Mode.OFFBOARD).accepted      # idempotent
    g = c.guidance(t)
    assert isinstance(g.reference, SetpointReference)
    # approached along a ramp from where the vehicle is (a step would upset the MPC)
    w = g.reference.window(t, 5, 0.05)
    assert np.allclose(w.x_ref[0, 0:3], [0.0, 0.0, -5.0]) and np.allclose(w.x_ref[:, 8], 0.5)
    w = g.reference.window(t + 10.0, 5, 0.05)
    assert np.allclose(w.x_ref[:, 0:3], [1.0, 2.0, -4.0]) and np.allclose(w.x_ref[:, 3:6], 0)
    # the stream lives: no failsafe
    for k in range(1, 20):
        c.offboard_setpoint(t + 0.1 * k, sp)
        feed(c, t + 0.1 * k, state((0, 0, -5)))
    assert c.mode == Mode.OFFBOARD
    t_last = t + 1.9
    feed(c, t_last + 0.99, state((1, 2, -4)))
    assert c.mode == Mode.OFFBOARD
    feed(c, t_last + 1.01, state((1, 2, -4)))            # offboard loss -> hold
    assert c.mode == Mode.HOLD and c.armed
    assert "offboard setpoints lost" in c.drain_events()[-1].text
    feed(c, t_last + 1.01 + 4.9, state((1, 2, -4)))
    assert c.mode == Mode.HOLD
    feed(c, t_last + 1.01 + 5.01, state((1, 2, -4)))     # ... then land
    assert c.mode == Mode.LAND


def test_lockstep_offboard_loss_needs_a_stream_stale_on_the_wall_clock_too():
    """In lockstep (the daemon gives the commander its wall clock) control time may run
    10x the wall's: a ground station starved for 0.3 s of wall time is 3 s of flight
    without setpoints, and the stream still counts as live; one that stops is lost once
    it is stale on both clocks. The switch into OFFBOARD follows the same rule."""
    cfg = CommanderConfig(offboard_timeout_s=1.0, offboard_loss_land_s=5.0)
    c, t = airborne()
    c.replace_config(cfg)
    wall = [100.0]
    c.wall_clock = lambda: wall[0]
    sp = OffboardSetpoint(pos_ned_m=(1.0, 2.0, -4.0))
    assert c.offboard_setpoint(t, sp).accepted
    wall[0] += 0.3
    assert c.set_mode(t + 3.0, Mode.OFFBOARD).accepted    # 3 s of flight, 0.3 s of wall
    feed(c, t + 3.0, state((0, 0, -5)))
    assert c.mode == Mode.OFFBOARD
    c.offboard_setpoint(t + 3.0, sp)
    wall[0] += 0.9
    feed(c, t + 12.0, state((0, 0, -5)))                  # 9 s of flight, 0.9 s of wall
    assert c.mode == Mode.OFFBOARD
    wall[0] += 0.2                                        # 1.1 s of wall: stale on both
    feed(c, t + 14.0, state((0, 0, -5)))
    assert c.mode == Mode.HOLD and "offboard setpoints lost" in c.drain_events()[-1].text
    # without the wall clock (every in-process flight) control time alone decides
    c2, t2 = airborne()
    c2.replace_config(cfg)
    assert c2.offboard_setpoint(t2, sp).accepted
    assert c2.set_mode(t2 + 1.01, Mode.OFFBOARD).result == DENIED


def test_operator_mode_change_cancels_the_offboard_loss_landing():
    c, t = airborne()
    c.offboard_setpoint(t, OffboardSetpoint(pos_ned_m=(0.0, 0.0, -5.0)))
    c.set_mode(t, Mode.OFFBOARD)
    feed(c, t + 1.5, state((0, 0, -5)))
    assert c.mode == Mode.HOLD
    assert c.set_mode(t + 1.6, Mode.HOLD).accepted
    feed(c, t + 20.0, state((0, 0, -5)))
    assert c.mode == Mode.HOLD


def test_velocity_setpoint_integrates_and_stops_at_the_fence():
    env = Envelope(max_horizontal_m=10.0)
    # (the reference already moves at 2 m/s: a stream; a step from rest is ramped, below)
    ref = SetpointReference(OffboardSetpoint(vel_ned_m_s=(2.0, 0.0, 0.0)), 0.0, (0.0, 0.0, -5.0),
                            0.0, env, VehicleParams(), 1.0, anchor_vel_ned_m_s=(2.0, 0.0, 0.0))
    w = ref.window(0.5, 10, 0.1)
    assert w.x_ref[0, 0] == pytest.approx(1.0) and w.x_ref[5, 0] == pytest.approx(2.0)
    assert np.allclose(w.x_ref[:, 3], 2.0)
    far = SetpointReference(OffboardSetpoint(vel_ned_m_s=(2.0, 0.0, 0.0)), 0.0, (9.5, 0.0, -5.0),
                            0.0, env, VehicleParams(), 1.0, anchor_vel_ned_m_s=(2.0, 0.0, 0.0))
    w = far.window(1.0, 10, 0.1)
    assert np.max(w.x_ref[:, 0]) <= 10.0 and w.x_ref[-1, 3] == 0.0


def test_pos_vel_acc_setpoint_extrapolates_with_a_cap():
    sp = OffboardSetpoint((0.0, 0.0, -5.0), (1.0, 0.0, 0.0), (1.0, 0.0, 0.0), None, 0.2)
    ref = SetpointReference(sp, 0.0, (0.0, 0.0, -5.0), 0.0, Envelope(), VehicleParams(), 1.0)
    w = ref.window(0.0, 30, 0.1)
    assert w.x_ref[10, 0] == pytest.approx(1.5)                 # p + v t + a t^2 / 2 at 1 s
    assert w.x_ref[30, 0] == pytest.approx(1.5)                 # capped
    assert w.x_ref[5, 8] == pytest.approx(0.1) and w.x_ref[5, 11] == pytest.approx(0.2)
    assert w.u_ref[0, 0] > VehicleParams().mass_kg * VehicleParams().g_m_s2


# ------------------------------------------------------------------ state loss
def test_state_loss_holds_last_then_trim_then_cut():
    cfg = CommanderConfig(state_loss_timeout_s=0.5, failsafe_trim_s=2.0)
    c, t = airborne()
    c.replace_config(cfg)
    lost = state(valid=False)
    feed(c, t + 0.3, lost)
    assert c.guidance(t + 0.3).action == HOLD_LAST and c.mode == Mode.HOLD
    feed(c, t + 0.49, lost)
    assert c.mode == Mode.HOLD
    feed(c, t + 0.51, lost)
    assert c.mode == Mode.FAILSAFE and c.guidance(t + 0.51).action == FAILSAFE_TRIM
    assert c.drain_events()[-1].severity == "critical"
    assert not c.set_mode(t + 0.6, Mode.LAND).accepted and not c.takeoff(t + 0.6, 9).accepted
    feed(c, t + 2.5, lost)
    assert c.armed
    feed(c, t + 2.52, lost)
    assert not c.armed and c.guidance(t + 2.6).action == OFF
    assert "motors cut" in c.drain_events()[-1].text


def test_state_back_during_failsafe_holds_where_it_is():
    c, t = airborne()
    feed(c, t + 0.6, state(valid=False))
    assert c.mode == Mode.FAILSAFE
    feed(c, t + 1.0, state((3.0, 0.0, -4.0)))
    assert c.mode == Mode.HOLD and c.armed
    w = c.guidance(t + 1.0).reference.window(t + 1.0, 2, 0.05)
    assert np.allclose(w.x_ref[0, 0:3], [3.0, 0.0, -4.0])


def test_state_loss_on_the_ground_disarms_at_once():
    c = Commander()
    feed(c, 0.0, state())
    c.arm(0.0)
    feed(c, 0.1, state())
    feed(c, 0.7, state(valid=False))
    assert not c.armed


# ------------------------------------------------------------------ trajectories
def test_named_trajectory_is_shifted_checked_and_reports_progress():
    c, t = airborne(5.0)
    traj = make_trajectory("helix", "feasible", 8.0)
    assert c.fly_trajectory(t, traj, 8.0).accepted and c.mode == Mode.TRAJECTORY
    assert c.fly_trajectory(t, traj, 8.0).reason == "already flying it"
    x0 = c.guidance(t).reference.window(t, 1, 0.05).x_ref[0]
    assert np.allclose(x0[0:3], [0.0, 0.0, -5.0], atol=1e-9)
    for k in range(1, 89):       # 8 s plus half the lead-in (1.95 s): not finished yet
        feed(c, t + 0.1 * k, state((0, 0, -5)))
    assert c.mode == Mode.TRAJECTORY
    feed(c, t + 9.0, state((0, 0, -5)))
    texts = [e.text for e in c.drain_events()]
    assert any("25 %" in s for s in texts) and any("finished" in s for s in texts)
    assert any("entered from rest over" in s for s in texts), texts
    assert c.mode == Mode.HOLD
    printed = make_trajectory("helix", "printed", 20.0)   # climbs 50 m/s: refused
    d = c.fly_trajectory(t + 10, printed, 20.0)
    assert d.result == DENIED and ("speed" in d.reason or "geofence" in d.reason)


def test_a_trajectory_that_starts_moving_is_entered_from_rest_on_its_path():
    """The feasible helix starts at 1.3 m/s: flown from a hover, its reference starts at
    rest with no acceleration, adds at most ramp_accel_m_s2 while it speeds up, follows
    the same path, and after the lead-in is the helix delayed by half the lead-in."""
    cfg = CommanderConfig()
    c, t = airborne(5.0)
    traj = make_trajectory("helix", "feasible", 20.0)
    v0 = np.asarray(traj.sample(0.0).vel_ned_m_s)
    assert np.linalg.norm(v0) > 1.0
    assert c.fly_trajectory(t, traj, 20.0).accepted
    ref = c.guidance(t).reference
    start = np.array([0.0, 0.0, -5.0]) - np.asarray(traj.sample(0.0).pos_ned_m)
    w = ref.window(t, 80, 0.05)                      # 4 s of preview from the start
    assert np.allclose(w.x_ref[0, 3:6], 0.0) and np.allclose(w.x_ref[0, 0:3], (0, 0, -5))
    acc = np.diff(w.x_ref[:, 3:6], axis=0) / 0.05
    inner_acc = np.linalg.norm(traj.sample_many(np.linspace(0, 4, 81)).acc_ned_m_s2, axis=1)
    assert np.linalg.norm(acc[0]) < 0.2                  # no step at the start
    assert np.max(np.linalg.norm(acc, axis=1)) <= inner_acc.max() + cfg.ramp_accel_m_s2
    lead = 1.5 * np.linalg.norm(v0) / cfg.ramp_accel_m_s2
    for tau in (1.0, 3.0, 10.0):                     # past the lead-in: delayed by lead/2
        x = ref.window(t + tau + lead / 2, 1, 0.05).x_ref[0]
        s = traj.sample(tau)
        assert np.allclose(x[0:3], np.asarray(s.pos_ned_m) + start, atol=1e-9)
        assert np.allclose(x[3:6], s.vel_ned_m_s, atol=1e-9)
    # a vehicle already moving with the trajectory's start (the study's runs) flies it as
    # it is: a lead-in from rest would be a velocity step the other way
    c, t = airborne(5.0)
    feed(c, t, state((0.0, 0.0, -5.0), vel=tuple(v0)))
    assert c.fly_trajectory(t, traj, 20.0).accepted
    assert c.guidance(t).reference.trajectory is traj
    assert np.allclose(c.guidance(t).reference.window(t, 1, 0.05).x_ref[0, 3:6], v0)
    # a trajectory that starts at rest (the helix without its north swing and its climb)
    # is flown as it is
    c, t = airborne(5.0)
    still = make_trajectory("helix", "feasible", 10.0, amp_north_m=0.0, climb_rate_m_s=0.0)
    assert np.linalg.norm(still.sample(0.0).vel_ned_m_s) <= cfg.brake_min_speed_m_s
    assert c.fly_trajectory(t, still, 10.0).accepted
    assert c.guidance(t).reference.trajectory is still
    assert not any("entered from rest" in e.text for e in c.drain_events())


# ------------------------------------------------------------------ safety
@pytest.mark.parametrize("sp, fragment", [
    (OffboardSetpoint(pos_ned_m=(600.0, 0.0, -5.0)), "geofence"),
    (OffboardSetpoint(pos_ned_m=(0.0, 0.0, -130.0)), "ceiling"),
    (OffboardSetpoint(pos_ned_m=(0.0, 0.0, 2.0)), "below the floor"),
    (OffboardSetpoint(pos_ned_m=(math.nan, 0.0, -5.0)), "not finite"),
    (OffboardSetpoint(vel_ned_m_s=(20.0, 0.0, 0.0)), "velocity"),
    (OffboardSetpoint(vel_ned_m_s=(math.inf, 0.0, 0.0)), "not finite"),
    (OffboardSetpoint((0.0, 0.0, -5.0), (1.0, 0, 0), (30.0, 0.0, 0.0)), "acceleration"),
    (OffboardSetpoint(pos_ned_m=(0.0, 0.0, -5.0), yaw_rate_rad_s=9.0), "yaw rate"),
    (OffboardSetpoint(), "neither"),
])
def test_setpoints_outside_the_envelope_are_refused(sp, fragment):
    assert fragment in check_setpoint(sp, Envelope())


def test_envelope_accepts_inside_and_checks_trajectories():
    env = Envelope()
    assert check_position((499.0, -499.0, -119.0), env) == ""
    assert check_setpoint(OffboardSetpoint((1.0, 2.0, -3.0), (1.0, 0.0, 0.0)), env) == ""
    traj = make_trajectory("straight_level", "feasible", 60.0)   # 10 m/s for 60 s
    start = np.asarray(traj.sample(0.0).pos_ned_m)
    assert "geofence" in check_trajectory(traj, -start + [0, 0, -5], 60.0, env)
    assert check_trajectory(traj, -start + [0, 0, -5], 20.0, env) == ""
    c = Commander(CommanderConfig(envelope=env))
    feed(c, 0.0, state())
    c.arm(0.0)
    assert c.offboard_setpoint(0.0, OffboardSetpoint(pos_ned_m=(600.0, 0, -5))).result == DENIED
    assert c.offboard_setpoint(0.0, OffboardSetpoint(pos_ned_m=(6.0, 0, -5))).result == ACCEPTED


# ------------------------------------------------------------------ setpoint sanity (issue 15)
def _offboard(c: Commander, t: float, sp: OffboardSetpoint) -> None:
    assert c.offboard_setpoint(t, sp).accepted
    assert c.set_mode(t, Mode.OFFBOARD).accepted


def _profile(c: Commander, t0: float, t1: float, dt: float = 0.05) -> np.ndarray:
    """The reference state the controller is given at each step from t0 to t1."""
    return np.array([c.guidance(t).reference.window(t, 1, dt).x_ref[0]
                     for t in np.arange(t0, t1, dt)])


def test_a_400m_position_velocity_step_is_ramped_within_the_limits():
    c, t = airborne()
    cfg = c.config
    sp = OffboardSetpoint(pos_ned_m=(400.0, 0.0, -5.0), vel_ned_m_s=(2.0, 0.0, 0.0))
    _offboard(c, t, sp)
    x = _profile(c, t, t + 2.0)
    assert np.linalg.norm(x[0, 0:3] - [0.0, 0.0, -5.0]) < 1e-6          # no step
    speed = np.linalg.norm(x[:, 3:6], axis=1)
    assert np.max(speed) <= cfg.goto_speed_m_s + 1e-9
    acc = np.diff(x[:, 3:6], axis=0) / 0.05
    assert np.max(np.linalg.norm(acc, axis=1)) <= cfg.ramp_accel_m_s2 + 1e-6
    # The stream goes on (the target moves at 2 m/s): the ramp is kept, not restarted.
    for k in range(1, 40):
        tk = t + 0.05 * k
        assert c.offboard_setpoint(tk, OffboardSetpoint((400.0 + 2.0 * 0.05 * k, 0.0, -5.0),
                                                        (2.0, 0.0, 0.0))).accepted
    x2 = _profile(c, t + 2.0, t + 4.0)
    assert np.all(np.diff(x2[:, 0]) > 0) and np.max(np.linalg.norm(x2[:, 3:6], axis=1)) <= \
        cfg.goto_speed_m_s + 1e-9
    # Close to the reference (within setpoint_step_m), pos+vel is flown as sent.
    c2, t2 = airborne()
    _offboard(c2, t2, OffboardSetpoint((0.5, 0.0, -5.0), (1.0, 0.0, 0.0)))
    w = c2.guidance(t2).reference.window(t2, 10, 0.1)
    assert w.x_ref[0, 0] == pytest.approx(0.5) and w.x_ref[0, 3] == pytest.approx(1.0)


def test_a_velocity_step_is_rate_limited():
    c, t = airborne()
    _offboard(c, t, OffboardSetpoint(vel_ned_m_s=(10.0, 0.0, 0.0)))
    w = c.guidance(t).reference.window(t, 40, 0.1)
    a = c.config.ramp_accel_m_s2
    assert w.x_ref[0, 3] == pytest.approx(0.0) and w.x_ref[1, 3] == pytest.approx(a * 0.1)
    assert np.max(np.diff(w.x_ref[:, 3]) / 0.1) <= a + 1e-9
    assert w.x_ref[0, 0] == pytest.approx(0.0)


@pytest.mark.parametrize("yaw", [3e38, -1001.0, math.inf, math.nan])
def test_absurd_yaw_is_refused_in_setpoints_and_repositions(yaw):
    c, t = airborne()
    d = c.offboard_setpoint(t, OffboardSetpoint(pos_ned_m=(0.0, 0.0, -5.0), yaw_rad=yaw))
    assert not d.accepted and "yaw" in d.reason
    d = c.goto(t, (1.0, 0.0, -5.0), yaw)
    if math.isnan(yaw):
        assert d.accepted                          # NaN: keep the heading (MAVLink)
    else:
        assert not d.accepted and "yaw" in d.reason


def test_yaw_is_wrapped_the_short_way():
    c, t = airborne()
    _offboard(c, t, OffboardSetpoint(pos_ned_m=(0.0, 0.0, -5.0), yaw_rad=7.0))
    w = c.guidance(t).reference.window(t, 2, 0.1)
    assert w.x_ref[0, 8] == pytest.approx(7.0 - 2 * math.pi)
    assert c.goto(t, (1.0, 0.0, -5.0), 999.0).accepted
    yaw = c.guidance(t).reference.window(t, 1, 0.1).x_ref[0, 8]
    assert abs(yaw) <= math.pi and math.isclose(math.cos(yaw), math.cos(999.0), abs_tol=1e-9)


# ------------------------------------------------------------------ ground-link loss (issue 15)
def test_ground_link_loss_holds_then_lands_and_regain_cancels():
    c, t = airborne()
    traj = make_trajectory("helix", "feasible", 8.0)
    assert c.fly_trajectory(t, traj, 8.0).accepted and c.mode == Mode.TRAJECTORY
    c.drain_events()
    c.ground_link(t + 1.0, False)
    assert c.mode == Mode.HOLD and c.counters["ground_link_losses"] == 1
    assert "ground link lost" in c.drain_events()[-1].text
    land_s = c.config.ground_loss_land_s
    feed(c, t + 1.0 + land_s - 0.1, state((0, 0, -5)))
    assert c.mode == Mode.HOLD
    feed(c, t + 1.0 + land_s + 0.1, state((0, 0, -5)))
    assert c.mode == Mode.LAND and "landing" in c.drain_events()[-1].text
    # Regained before the landing time: it stays in hold.
    c, t = airborne()
    c.ground_link(t, False)
    c.ground_link(t + 1.0, True)
    feed(c, t + 100.0, state((0, 0, -5)))
    assert c.mode == Mode.HOLD and "landing cancelled" in c.drain_events()[-1].text


def test_ground_link_loss_actions_land_and_none_and_on_the_ground():
    c, t = airborne()
    c.replace_config(dataclasses.replace(c.config, ground_loss_action=3))
    c.ground_link(t, False)
    assert c.mode == Mode.LAND
    c, t = airborne()
    c.replace_config(dataclasses.replace(c.config, ground_loss_action=0))
    c.ground_link(t, False)
    feed(c, t + 100.0, state((0, 0, -5)))
    assert c.mode == Mode.HOLD and c.armed
    with pytest.raises(ValueError):
        CommanderConfig(ground_loss_action=2)
