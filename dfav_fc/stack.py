"""The flight stack: sensor messages in, actuator commands out, the one place the core meets.

It holds the estimator, the commander, the control loop (Algorithm 1), the one model gate
with its deterministic hand-off, and the built-in learner's sample feed. It has no sockets
and no clock of its own: time comes in with every call. The daemon (``dfav_fc.daemon``)
drives it from its MAVLink links and the wall or vehicle clock; the in-process harness
(``sim_bridge.harness``) drives it with the virtual vehicle's own sensor messages, so the
study, the demo and the daemon fly the same system.

Lockstep ground hold: in lockstep, while the vehicle is on the ground and not taking off
(disarmed, or armed at ground idle), :meth:`FlightStack.holding` is true and the daemon
asks the vehicle to hold its time (``HIL_FLAG_HOLD``). Every ground command of a flight
that starts on the ground therefore meets the vehicle at one defined vehicle time, and the
flight from the take-off on (wind, faults, learner) is the same on every run.
"""

from __future__ import annotations

import logging
import math
import sys
import time
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from dfav_fc.core.discrepancy import Measurement
from dfav_fc.core.estimator import Estimator, EstimatorConfig, StateEstimate
from dfav_fc.core.governance import GovernanceConfig
from dfav_fc.core.model_gate import ModelGate
from dfav_fc.core.modes import (
    CONTROL,
    FAILSAFE_TRIM,
    GROUND_IDLE,
    OFF,
    Commander,
    CommanderConfig,
    Guidance,
    Mode,
    VehicleState,
)
from dfav_fc.handoff import HandoffConfig, ModelHandoff
from dfav_fc.loop import LoopOutput

log = logging.getLogger("dfav_fc.stack")
COMPUTE_RING = 20_000      # step times kept for the stats (the newest)
# Control steps after which the process has imported what it needs: any module imported
# later is reported (``FlightStack.imported_in_flight``).
IMPORTS_SETTLED_STEPS = 20


@dataclass(frozen=True)
class StackConfig:
    period_us: int = 50_000
    controller: str = "learned-dob"
    horizon: int = 20
    solver: str = "sqp"                 # "sqp" (SQP-RTI + HPIPM) | "ipopt" (the reference)
    lockstep: bool = True
    ground_hold: bool = True            # lockstep: vehicle time holds on the ground
    idle_fan_fraction: float = 0.4      # ground idle: this fraction of the hover fan speed
    commander: CommanderConfig = field(default_factory=CommanderConfig)
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    handoff_budget_s: float = 0.1
    apply_models: bool = True           # False: shadow mode (learn, check, never fly)
    # Learning governance of the gate (dfav_fc.core.governance); None: off (the gate's
    # post-update position watchdog only).
    governance: GovernanceConfig | None = field(default_factory=GovernanceConfig)
    controller_config: object = None    # ControllerConfig (kind/horizon/solver above win)
    controller_fault: tuple = ()        # tests only: dfav_fc.fault_injection schedule

    def __post_init__(self) -> None:
        if not 10_000 <= self.period_us <= 100_000:
            raise ValueError(f"control period must be 10..100 ms, got {self.period_us} us")
        if not (0.0 < self.idle_fan_fraction < 1.0):
            raise ValueError("idle_fan_fraction must be in (0, 1)")


@dataclass(frozen=True)
class StackCommand:
    """What the vehicle gets for one step (fan speed rad/s, vane angles rad, armed)."""

    omega_r_rad_s: float
    delta_rad: np.ndarray
    armed: bool
    hold: bool
    out: LoopOutput | None
    estimate: StateEstimate


class FlightLog:
    """Per control step while the controller flies: the stack's own record of a flight."""

    # gust_refits, model_rollbacks: the gate's running counts (dfav_fc.core.governance)
    # reason: why the controller fell back ('' when the MPC or the LQR law answered)
    FIELDS = ("t_us", "x_est", "x_ref", "u", "mode", "reason", "commander_mode",
              "model_version", "compute_ms", "gust_refits", "model_rollbacks")

    def __init__(self) -> None:
        self.rows: dict[str, list] = {k: [] for k in self.FIELDS}

    def append(self, **row) -> None:
        for k in self.FIELDS:
            self.rows[k].append(row[k])

    def __len__(self) -> int:
        return len(self.rows["t_us"])

    def arrays(self) -> dict[str, np.ndarray]:
        out = {}
        for k, v in self.rows.items():
            out[k] = np.asarray(v) if v else np.zeros((0,))
        return out

    def save(self, path: str) -> None:
        np.savez_compressed(path, **self.arrays())


class FlightStack:
    """Estimator + commander + control loop + model gate + learner hand-off."""

    def __init__(self, config: StackConfig) -> None:
        from dfav_fc.core.actuators import ActuatorLag
        from dfav_fc.core.params import ActuatorLimits
        from dfav_fc.core.trim import trim_hover

        self.config = cfg = config
        self.estimator = Estimator(cfg.estimator)
        self.commander = Commander(cfg.commander)
        self.limits = ActuatorLimits()
        self._actuator_lag = ActuatorLag(cfg.commander.params, self.limits)
        self._modules_in_flight: set[str] | None = None
        self.trim = trim_hover(cfg.commander.params, self.limits)
        self.loop = None
        self.gate: ModelGate | None = None
        self.handoff: ModelHandoff | None = None
        self.learner = None
        self.flight_log = FlightLog()
        self.modes: Counter[str] = Counter()
        self.actions: Counter[str] = Counter()
        self.fallback_reasons: Counter[str] = Counter()   # why the MPC was not used
        self.counters: Counter[str] = Counter()
        self._observer_grounded = False        # the observer is held off (near the ground)
        self.observers: list = []          # after_step(t_s, x, out): telemetry, no control
        self.sample_sinks: list = []       # Measurement -> None: e.g. an external learner
        self._ref_version = -1
        self._last_cmd: tuple[float, np.ndarray] | None = None
        self._est: StateEstimate | None = None
        self.x_valid: np.ndarray | None = None
        self._compute_ms = np.zeros(COMPUTE_RING)     # each step's compute (no waits)
        self._wall_ms = np.zeros(COMPUTE_RING)        # and its wall time, waits included
        self._n_compute = 0
        self._after_ms = np.zeros(COMPUTE_RING)       # after_command's, per control step
        self._n_after = 0
        self._after = None       # (t_s, position error, x, LoopOutput) for after_command
        self._row: dict | None = None                 # the step's flight-log row, pending
        self.load = 0.0
        self._t_last = 0.0
        # Vehicle time (samples, estimates, fit times) minus the loop's clock, at the newest
        # step: 0 in lockstep (one clock); realtime the loop runs on the daemon's wall clock
        # (seconds since it started) and the vehicle stamps its own (since its boot).
        self._vehicle_ahead_us = 0
        self._last_sample_us = -1
        self._gov_feed = None              # (DiscrepancyEstimator, library row): gate's samples

    # ------------------------------------------------------------------ set-up
    def build_controller(self) -> None:
        """The same ControlLoop class as every test; the library discrepancy makes the
        learner's coefficients fit (the first build compiles, later ones load the cache)."""
        import dataclasses

        from dfav_fc.core.controller import Controller, ControllerConfig
        from dfav_fc.core.learned import LibraryDiscrepancy
        from dfav_fc.core.library import default_library
        from dfav_fc.core.mpc import MpcConfig
        from dfav_fc.core.setpoints import HoldReference
        from dfav_fc.loop import ControlLoop

        cfg = self.config
        params, limits = cfg.commander.params, self.limits
        base = cfg.controller_config or ControllerConfig(mpc=MpcConfig())
        ctrl_cfg = dataclasses.replace(base, kind=cfg.controller, mpc=dataclasses.replace(
            base.mpc, horizon=cfg.horizon, solver=cfg.solver))
        ctrl = Controller(ctrl_cfg, params, limits, LibraryDiscrepancy(default_library(params)))
        self.loop = ControlLoop(ctrl, HoldReference((0.0, 0.0, 0.0), 0.0, params), params,
                                limits, cfg.period_us * 1e-6)
        library = ctrl.problem.discrepancy.library
        self.gate = ModelGate(ctrl, library.names, governance=cfg.governance)
        from dfav_fc.core.kinds import kind

        if cfg.governance is not None and kind(cfg.controller).coefficients:
            from dfav_fc.core.discrepancy import DiscrepancyEstimator

            self._gov_feed = (DiscrepancyEstimator(params), library.row_function())
        self.handoff = ModelHandoff(self.gate, HandoffConfig(budget_s=cfg.handoff_budget_s,
                                                             lockstep=cfg.lockstep))

    def attach_learner(self, learner, initial=None) -> None:
        """The built-in learner: samples from this stack, models through the hand-off.

        ``initial`` (a ``ModelRecord``: identified baseline, registry resume) flies from
        the first step when models are applied."""
        self.learner = learner
        self.handoff.attach_learner(learner)
        if initial is not None:      # shadow mode: handed over, never flown
            self.handoff.offer_record(initial)

    @property
    def wants_learner(self) -> bool:
        from dfav_fc.core.kinds import kind

        return kind(self.config.controller).learner

    def close(self) -> None:
        if self.learner is not None:
            self.learner.stop()

    # ------------------------------------------------------------------ sensors
    def on_vehicle_message(self, msg) -> bool:
        """A decoded vehicle-link message (pymavlink fields); True if its data was taken.

        The daemon passes what arrives on its UDP link, the harness what the virtual
        vehicle sends: the same messages, the same code."""
        name = msg.get_type()
        if name == "HIGHRES_IMU":
            return self.on_imu(int(msg.time_usec), (msg.xacc, msg.yacc, msg.zacc),
                               (msg.xgyro, msg.ygyro, msg.zgyro), (msg.xmag, msg.ymag, msg.zmag))
        if name == "LOCAL_POSITION_NED":
            return self.on_local_position(int(msg.time_boot_ms) * 1000, (msg.x, msg.y, msg.z),
                                          (msg.vx, msg.vy, msg.vz))
        if name == "ATTITUDE_QUATERNION":
            return self.on_attitude(int(msg.time_boot_ms) * 1000,
                                    (msg.q1, msg.q2, msg.q3, msg.q4),
                                    (msg.rollspeed, msg.pitchspeed, msg.yawspeed))
        return False

    def on_imu(self, t_us: int, acc_frd_m_s2, gyro_frd_rad_s, mag_frd_gauss) -> bool:
        ok = self.estimator.on_highres_imu(t_us, acc_frd_m_s2, gyro_frd_rad_s, mag_frd_gauss)
        if ok and self._last_cmd is not None and (self.learner is not None
                                                  or self.sample_sinks
                                                  or self._gov_feed is not None):
            self._learner_sample(t_us, acc_frd_m_s2, gyro_frd_rad_s)
        return ok

    def on_local_position(self, t_us: int, pos_ned_m, vel_ned_m_s) -> bool:
        return self.estimator.on_local_position_ned(t_us, pos_ned_m, vel_ned_m_s)

    def on_attitude(self, t_us: int, q_wxyz, rates_frd_rad_s) -> bool:
        return self.estimator.on_attitude_quaternion(t_us, q_wxyz, rates_frd_rad_s)

    def loop_time_s(self, t_us: int) -> float:
        """A vehicle-time instant on the loop's clock. Realtime the two differ by when the
        vehicle and the daemon started: compared unconverted, every sample paired with the
        command before the one it flew (a vehicle started after the daemon; 40 ms late on
        average, which the learner fitted as extra rate damping) or the newest one too
        early, and fit times scheduled models as far off as that difference."""
        return (int(t_us) - self._vehicle_ahead_us) * 1e-6

    def _learner_sample(self, t_us: int, acc, gyro) -> None:
        """The discrepancy data of Eq. 12 at the IMU rate, with the commanded input."""
        # Only samples in step with vehicle time reach the learner: in order, and (lockstep)
        # not beyond the current control period. A hostile or broken stamp must not flood
        # the learner, whose hand-off the lockstep step waits for.
        period = self.config.period_us
        if t_us <= self._last_sample_us or (
                self.config.lockstep and t_us > int(round(self._t_last * 1e6)) + period):
            self.counters["learner_samples_out_of_step"] += 1
            return
        est = self.estimator.estimate(t_us)
        if not est.valid or self.loop is None:
            return
        if self.commander.touching_down:
            # The ground's reaction is not free-flight dynamics (as for the observer's hold):
            # neither the learner nor the governance learns or judges from it.
            self.counters["learner_samples_touching_down"] += 1
            return
        self._last_sample_us = t_us
        u_act = self._actuator_lag.update(t_us, self.loop.input_at(self.loop_time_s(t_us)))
        m = Measurement(t_us, est.x, u_act,
                        np.asarray(acc, dtype=float), np.asarray(gyro, dtype=float))
        if self._gov_feed is not None:
            # The gate's own Eq. 12 samples, on this thread: its verdicts are a function of
            # the vehicle's data alone (lockstep-deterministic), whatever the learner does.
            ds = self._gov_feed[0].update(m)
            if ds is not None:
                self.gate.observe_sample(ds.t_us, self._gov_feed[1](ds.x, ds.u),
                                         ds.target)
        if self.learner is not None:
            self.handoff.on_sample(m)
        for sink in self.sample_sinks:
            sink(m)

    # ------------------------------------------------------------------ control
    def holding(self) -> bool:
        """Lockstep ground hold (module docstring): on the ground, not taking off."""
        c = self.commander
        # ``landed`` needs a valid state near the ground: a vehicle disarmed in the air (a
        # restart, a failsafe) is never held; its time passes.
        return (self.config.lockstep and self.config.ground_hold and c.landed
                and c.landed_state == "on_ground"
                and c.guidance(self._t_last).action in (OFF, GROUND_IDLE))

    def observe(self, now_s: float, query_us: int) -> StateEstimate:
        """The state estimate for ``query_us``, handed to the commander (no control)."""
        self._t_last = now_s
        if not self.config.lockstep:
            self._vehicle_ahead_us = int(query_us) - int(round(now_s * 1e6))
        est = self.estimator.estimate(query_us)
        self._est = est
        if est.valid:
            self.x_valid = est.x.copy()
        self.commander.update_state(now_s, VehicleState.from_x(est.x, est.valid))
        return est

    def step(self, now_s: float, query_us: int) -> StackCommand:
        """One control period at ``now_s`` with the state estimated for ``query_us``.

        The command's path only: what the step leaves for after it (the model gate's
        verdict, the observers, the flight-log row) runs in :meth:`after_command`, which
        the caller calls once the command is out (here first, if it did not)."""
        if self._after is not None or self._row is not None:
            self.after_command()
        t0 = time.perf_counter()
        waited0 = self._waited_s()
        est = self.observe(now_s, query_us)
        c = self.commander
        c.tick(now_s)
        g = c.guidance(now_s)
        omega, delta, armed, out = self._command_for(g, now_s, est)
        wall_ms = (time.perf_counter() - t0) * 1e3
        # Compute, not the lockstep wait for the learner's progress (a deliberate pause of
        # vehicle and daemon, a learner's fit at most; ``step_wall_ms_*`` keep it).
        dt_ms = max(wall_ms - (self._waited_s() - waited0) * 1e3, 0.0)
        if out is not None:
            self._row = dict(
                t_us=int(round(now_s * 1e6)), x_est=est.x.copy(), x_ref=out.x_ref.copy(),
                u=out.u_achieved.copy(), mode=out.action.mode, reason=out.action.reason,
                commander_mode=c.mode.value, model_version=self.loop.controller.model_version,
                compute_ms=dt_ms)
        # Fixed-size ring of the newest step times: constant memory however long it runs.
        self._compute_ms[self._n_compute % COMPUTE_RING] = dt_ms
        self._wall_ms[self._n_compute % COMPUTE_RING] = wall_ms
        self._n_compute += 1
        self.load += 0.05 * (dt_ms * 1e-3 / (self.config.period_us * 1e-6) - self.load)
        self.counters["control_steps"] += 1
        return StackCommand(omega, delta, armed, self.holding(), out, est)

    def after_command(self) -> None:
        """Once the step's command is out: the model gate's verdict on the step (a rollback
        sets the coefficients the next step flies), the observers, the step's flight-log
        row; then hand the learner its samples (a worker process takes them in batches;
        its wake-up is then off the command's path). Nothing here changes the command
        just sent, so it is not in the step's compute time (``after_command_ms_*``)."""
        t0 = time.perf_counter()
        after, self._after = self._after, None
        if after is not None:
            now, err, x, out = after
            try:
                self.gate.monitor(now, err)
                for obs in self.observers:
                    obs(now, x, out)
            except Exception as exc:   # as in the step: never stops the stack
                self.counters["after_command_errors"] += 1
                log.error("model gate or observer failed after the step: %s: %s",
                          type(exc).__name__, exc)
        row, self._row = self._row, None
        if row is not None:
            self.flight_log.append(**row, gust_refits=self.gate.gust_refits,
                                   model_rollbacks=self.gate.counters["rollbacks"])
        if self.handoff is not None:
            self.handoff.flush_samples(force=False)
        if after is not None:
            self._after_ms[self._n_after % COMPUTE_RING] = (time.perf_counter() - t0) * 1e3
            self._n_after += 1

    def command_latency(self, latency_s: float) -> None:
        """The newest command left this long after its step's instant (the adapter
        measures it: the realtime daemon its compute time; lockstep has none)."""
        if self.loop is not None:
            self.loop.command_latency(latency_s)

    def take_models(self, now_s: float) -> int | None:
        """Models due at ``now_s`` through the hand-off and the gate (top of a period);
        in shadow mode nothing is flown (learned, checked, published only)."""
        self.gate.set_aside(self.commander.mode == Mode.LAND)
        if not self.config.apply_models or self.handoff is None:
            return None
        return self.handoff.before_step(now_s, int(round(now_s * 1e6)) + self._vehicle_ahead_us)

    def _observer_held(self) -> bool:
        """The disturbance observer (MPC-CFC, learned-dob) holds its estimate while a
        landing vehicle may touch the ground (``Commander.touching_down``). Its lumped
        disturbance is a free-flight quantity: the ground's reaction and friction at
        touch-down are not, and an observer that integrates them (clamped at 20 m/s^2)
        makes the MPC tilt against the ground. Measured: a realtime landing after an
        offboard flight to (2, 1, -4) slid 4.5 m sideways at touch-down with learned-dob
        (the MAVProxy test); restarting the observer there instead still kicked it 0.7 m
        (its estimate jumped to 0); with the hold it lands on the spot, as physics alone
        (proposed) does. Not at take-off: holding it there changed the demo's seed-0
        flights from 1.1 cm to 1.3-3.1 m (docs/results.md: the helix starts with a
        1.2 m/s velocity step, a marginal transient that small changes tip over)."""
        if self.loop is None or self.loop.controller.dob is None:
            return False
        near = self.commander.touching_down
        if near and not self._observer_grounded:
            self.counters["observer_ground_holds"] += 1
        self._observer_grounded = near
        return near

    def _control_state(self, est: StateEstimate) -> tuple[np.ndarray, float]:
        """The state the control loop starts from, and how old it is.

        Realtime: the estimate at the instant its attitude describes (the newest
        quaternion), and that instant's age at the query. The loop predicts it to when
        its command lands (``ControlLoop``). Asked at the query instant, the estimator
        would give a position predicted to it but attitude and rates as old as their
        sample. Measured in a realtime flight with one CPU-bound process beside it: up
        to 60 ms. Lockstep: the estimate as it is; every sample is there when the
        vehicle waits."""
        if self.config.lockstep or self.loop is None or not self.loop.latency_aware:
            return est.x, 0.0
        t_att = self.estimator.attitude_time_us()
        if t_att is None or t_att >= est.t_us:
            return est.x, 0.0
        at = self.estimator.estimate(t_att)
        if not at.valid:
            return est.x, 0.0
        return at.x, (est.t_us - t_att) * 1e-6      # the loop clips it to one period

    def _command_for(self, g: Guidance, now: float, est: StateEstimate
                     ) -> tuple[float, np.ndarray, bool, LoopOutput | None]:
        self.actions[g.action] += 1
        zero = np.zeros(4)
        if g.action == OFF:
            self._last_cmd = None
            return 0.0, zero, False, None
        if g.action == FAILSAFE_TRIM:
            return float(self.trim.omega_r_rad_s), zero, True, None
        if g.action == GROUND_IDLE:
            self._last_cmd = None
            return (self.config.idle_fan_fraction * float(self.trim.omega_r_rad_s), zero,
                    True, None)
        if g.action == CONTROL and self.loop is not None:
            try:
                if g.reference_version != self._ref_version:
                    self.loop.set_reference(g.reference)
                    self._ref_version = g.reference_version
                else:
                    self.loop.reference = g.reference
                self.take_models(now)
                x_ctrl, age_s = self._control_state(est)
                out = self.loop.step(now, x_ctrl, hold_observer=self._observer_held(),
                                     state_age_s=age_s)
                if self.config.controller_fault:
                    out = self._inject_fault(now, out)
                # The model gate's verdict on this step (it sets the coefficients the next
                # step flies) and the observers run after the command is out.
                err = float(np.linalg.norm(np.asarray(est.x)[0:3] - out.x_ref[0:3]))
                self._after = (now, err, est.x, out)
                self.modes[out.action.mode] += 1
                if self._modules_in_flight is None and sum(self.modes.values()) >= \
                        IMPORTS_SETTLED_STEPS:
                    self._modules_in_flight = set(sys.modules)
                if out.action.reason:
                    self.fallback_reasons[out.action.reason] += 1
                cmd = (float(out.omega_r_rad_s), np.asarray(out.delta_rad, dtype=float))
                problem = self._command_problem(*cmd)
                if not problem:
                    self._last_cmd = cmd
                    return cmd[0], cmd[1], True, out
                # A controller bug (the allocation clips, so a correct output is always in
                # range): refused and counted, the last good command flies instead.
                self.counters[f"control_{problem}"] += 1
                if self.counters[f"control_{problem}"] == 1:
                    log.error("control output refused (%s): fan %r rad/s, vanes %r rad; "
                              "holding the last good command", problem, cmd[0],
                              cmd[1].tolist())
            except Exception as exc:   # the controller must never stop the stack
                self.counters["control_errors"] += 1
                log.error("control step failed, holding the last command: %s: %s",
                          type(exc).__name__, exc)
        # HOLD_LAST (state briefly missing) or a failed step: repeat the last good command.
        if self._last_cmd is not None:
            return self._last_cmd[0], self._last_cmd[1], True, None
        return float(self.trim.omega_r_rad_s), zero, True, None

    def _command_problem(self, omega_r_rad_s: float, delta_rad: np.ndarray) -> str:
        """'' for a command inside the actuator limits, else 'non_finite'|'out_of_range'."""
        d = np.asarray(delta_rad, dtype=float)
        if not (math.isfinite(omega_r_rad_s) and d.shape == (4,) and np.all(np.isfinite(d))):
            return "non_finite"
        lim, tol = self.limits, 1e-9
        if not (-tol <= omega_r_rad_s <= lim.omega_r_max_rad_s * (1 + tol)
                and float(np.max(np.abs(d))) <= lim.delta_max_rad * (1 + tol)):
            return "out_of_range"
        return ""

    def _inject_fault(self, now_s: float, out: LoopOutput) -> LoopOutput:
        """Tests only (dfav_fc.fault_injection): the controller returns garbage on cue."""
        from dfav_fc import fault_injection

        value = fault_injection.value_at(self.config.controller_fault, now_s)
        if value is None:
            return out
        self.counters["controller_faults_injected"] += 1
        return fault_injection.corrupt(out, value)

    def actuator_controls(self, cmd: StackCommand) -> tuple[list[float], bool]:
        """HIL_ACTUATOR_CONTROLS channels for ``cmd``, checked in the send path.

        Fan speed and vanes inside the actuator limits (encoding clips, so a value beyond
        them must be refused here, or a bug would fly at full fan), then 16 finite channels,
        fan in [0, 1], the rest in [-1, 1], zero when disarmed; a violation (a bug) is
        counted and replaced by the last good command (or off)."""
        from dfav_fc.core.actuator_codec import (
            N_CONTROLS,
            ActuatorBoundsError,
            check_controls,
            encode_controls,
        )

        armed = cmd.armed
        try:
            if armed:
                problem = self._command_problem(float(cmd.omega_r_rad_s), cmd.delta_rad)
                if problem:
                    raise ActuatorBoundsError(f"command {problem}: fan {cmd.omega_r_rad_s!r} "
                                              f"rad/s, vanes {list(cmd.delta_rad)!r} rad")
            controls = (encode_controls(cmd.omega_r_rad_s, cmd.delta_rad, self.limits)
                        if armed else [0.0] * N_CONTROLS)
            check_controls(controls)
        except ValueError as exc:
            self.counters["actuator_bounds_violations"] += 1
            log.error("actuator command refused in the send path (%s); sending the last "
                      "good one", exc)
            last = self._last_cmd
            if last is not None and armed:
                controls = encode_controls(last[0], last[1], self.limits)
            else:
                controls, armed = [0.0] * N_CONTROLS, False
        return controls, armed

    def reset(self) -> None:
        """The vehicle restarted: state and modes start over (the controller stays)."""
        self.estimator.reset()
        self.commander.reset()
        self._ref_version = -1
        self._last_sample_us = -1
        self._actuator_lag.reset()

    # ------------------------------------------------------------------ reporting
    @property
    def last_command(self) -> tuple[float, np.ndarray] | None:
        """The last good (fan rad/s, vanes rad) the controller produced, for fallbacks."""
        return self._last_cmd

    @property
    def estimate(self) -> StateEstimate | None:
        return self._est

    def _waited_s(self) -> float:
        return 0.0 if self.handoff is None else self.handoff.wait_s_total

    def _newest(self, ring: np.ndarray, written: int | None = None) -> np.ndarray:
        """The filled part of a ring (``written`` entries so far; the step rings' count
        unless given)."""
        n = min(self._n_compute if written is None else written, COMPUTE_RING)
        return ring[:n] if n else np.zeros(1)

    def compute_ms(self) -> np.ndarray:
        return self._newest(self._compute_ms)

    def stats(self) -> dict:
        ms, wall = self.compute_ms(), self._newest(self._wall_ms)
        after = self._newest(self._after_ms, self._n_after)
        return {
            "step_compute_ms_median": round(float(np.median(ms)), 3),
            "step_compute_ms_p99": round(float(np.percentile(ms, 99)), 3),
            "step_wall_ms_median": round(float(np.median(wall)), 3),
            "step_wall_ms_p99": round(float(np.percentile(wall, 99)), 3),
            # the work left for after the command (model gate, flight log, hand-off)
            "after_command_ms_median": round(float(np.median(after)), 3),
            "after_command_ms_p99": round(float(np.percentile(after, 99)), 3),
            "armed": self.commander.armed, "mode": self.commander.mode.value,
            "guidance_actions": dict(self.actions), "controller_modes": dict(self.modes),
            "fallback_reasons": dict(self.fallback_reasons),
            "commander": dict(self.commander.counters),
            "estimator": self.estimator.stats(),
            "model_gate": None if self.gate is None else self.gate.status(),
            "handoff": None if self.handoff is None else self.handoff.status(),
            "model_version": None if self.loop is None else self.loop.controller.model_version,
            # the observer restarted after a gap it could not integrate (L x dt >= 2)
            "observer_restarts": None if self.loop is None
            else self.loop.controller.observer_restarts,
            "imported_in_flight": self.imported_in_flight(),
            # the MPC's QP solver ('auto' as it resolved on this machine)
            "qp_solver": None if self.loop is None else self.loop.controller.problem.qp_solver,
        }

    def imported_in_flight(self) -> list[str]:
        """Modules first imported after the first ``IMPORTS_SETTLED_STEPS`` control steps
        (names, at most 20). An import on the control thread in flight stalls it: in
        realtime the vehicle holds its last command meanwhile (a lazy scipy.signal import
        once held it 0.5-2.7 s, and flights were lost; docs/reliability.md)."""
        if self._modules_in_flight is None:
            return []
        return sorted(set(sys.modules) - self._modules_in_flight)[:20]
