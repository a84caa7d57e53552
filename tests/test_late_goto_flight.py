"""The README walkthrough's flight in process: what made CI's ``goto`` wander.

The daemon's default stack (learned-dob, the learner behind the lockstep hand-off) on the
walkthrough's vehicle (``dfav-sim run --case 3 --clock lockstep``, from the ground):
arm, take off to 5 m, then the walkthrough's "late" goto (a setpoint and OFFBOARD, and
HOLD 0.3 s later when the command gives up), then the goto to (3, -2, -5). With attitude
terms in the library, the learner's hover models put the vanes' effectiveness error on
roll and pitch (``p_dot = -66 sin(phi)``, ``q_dot = -50 sin(theta)``); the late goto's tilt
broke that relation and the vehicle went into a thrust limit cycle 2-7 m around the goto's
target (docs/learner.md, "Attitude terms"). Lockstep and in process, so deterministic: at
these instants the old library loses it, the default holds.
"""

import dataclasses

import numpy as np

from dfav_fc import settings
from dfav_fc.core.actuators import input_bounds
from dfav_fc.core.modes import Mode
from dfav_fc.core.safety import OffboardSetpoint
from dfav_fc.daemon import stack_config
from dfav_fc.learner import STACK_LEARNER, LearnerThread
from dfav_fc.stack import FlightStack
from sim_bridge import cli as sim_cli
from sim_bridge import harness

TARGET = (3.0, -2.0, -5.0)
T_LATE_S, LATE_S, T_GOTO_S, END_S = 26.0, 0.3, 29.0, 38.0


def fly_walkthrough(**learner) -> dict:
    """The flight; ``learner``: LearnerConfig fields over the daemon's. Returns the
    worst tilt (deg) and the thrust-bound steps from the late goto on, the distance to the
    target at the end (m) and the attitude terms any flown model used."""
    dc = dataclasses.replace(settings.build(settings.defaults()), clock="lockstep",
                             ground_hold=False)
    stack = FlightStack(stack_config(dc))
    stack.build_controller()
    lib = stack.loop.controller.problem.discrepancy.library
    cfg = dataclasses.replace(dc.learner_config or STACK_LEARNER, **learner)
    lrn = LearnerThread(dc.commander.params, cfg, library=lib)
    stack.attach_learner(lrn)
    lrn.start()
    args = sim_cli.build_parser().parse_args(["run", "--case", "3", "--clock", "lockstep"])
    vehicle = harness.InProcessVehicle(*sim_cli.build_run_configs(
        sim_cli.resolve_run_options(args)))
    c, sp = stack.commander, OffboardSetpoint(pos_ned_m=TARGET)
    lo, hi = (b[0] for b in input_bounds(dc.commander.params, stack.limits))
    att = [lib.names.index(n) for n in ("sin(phi)", "cos(phi)", "sin(theta)", "cos(theta)")]
    rec = {"tilt_deg": 0.0, "thrust_bound_steps": 0, "attitude_terms": 0}

    def on_step(t: float, cmd, x: np.ndarray) -> None:
        def near(a: float) -> bool:
            return abs(t - a) < 1e-6

        if near(1.0):
            assert c.arm(t).accepted and c.takeoff(t, 5.0).accepted
        if T_LATE_S - 0.1 - 1e-6 <= t < T_LATE_S + LATE_S or t >= T_GOTO_S - 0.1 - 1e-6:
            c.offboard_setpoint(t, sp)         # the ground's stream, 0.1 s before a switch
        if near(T_LATE_S) or near(T_GOTO_S):
            assert c.set_mode(t, Mode.OFFBOARD).accepted
        if near(T_LATE_S + LATE_S):
            assert c.set_mode(t, Mode.HOLD).accepted
        coef = stack.loop.controller.coef.reshape(lib.n_features, 6, order="F")
        rec["attitude_terms"] += int(np.count_nonzero(coef[att]))
        if t >= T_LATE_S and cmd.out is not None:
            rec["tilt_deg"] = max(rec["tilt_deg"], float(np.degrees(np.max(np.abs(x[6:8])))))
            u0 = cmd.out.u_achieved[0]
            rec["thrust_bound_steps"] += int(u0 <= lo + 1e-6 or u0 >= hi - 1e-6)
        rec["distance_m"] = float(np.linalg.norm(x[0:3] - TARGET))

    try:
        harness.fly(stack, vehicle, END_S, on_step=on_step)
    finally:
        lrn.stop()
    rec["versions"] = stack.loop.controller.model_version
    return rec


def test_the_walkthrough_goto_arrives_and_no_model_flies_an_attitude_term():
    rec = fly_walkthrough()
    assert rec["versions"] >= 5, rec          # the learner did fly its models
    assert rec["attitude_terms"] == 0, rec
    assert rec["tilt_deg"] < 12.0 and rec["thrust_bound_steps"] == 0, rec
    assert rec["distance_m"] < 0.2, rec
