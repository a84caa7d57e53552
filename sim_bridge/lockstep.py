"""In-process lockstep closed loop: control loop + true plant + simulated clock, no sockets.

This is the harness of the tests, the benchmarks and the evaluation. Each period the loop
sees the plant state (optionally with sensor noise), returns actuator commands, and the
plant integrates them over the period at its own 500 Hz step. A ``step_hook`` sees every
measurement (the learner's feed) and may apply model updates before the next period.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from dfav_fc.core.controller import Controller, ControllerConfig
from dfav_fc.core.discrepancy import Measurement
from dfav_fc.core.learned import LibraryDiscrepancy
from dfav_fc.core.library import default_library
from dfav_fc.core.mpc import Discrepancy
from dfav_fc.core.params import ActuatorLimits, VehicleParams
from dfav_fc.core.setpoints import ReferenceSource
from dfav_fc.core.trim import trim_hover
from dfav_fc.loop import ControlLoop, LoopOutput
from sim_bridge.plant import ActuatorCommand, Plant, PlantConfig


@dataclass
class FlightLog:
    t_s: list = field(default_factory=list)
    x: list = field(default_factory=list)
    x_ref: list = field(default_factory=list)
    u_cmd: list = field(default_factory=list)
    u_applied: list = field(default_factory=list)
    mode: list = field(default_factory=list)
    solve_ms: list = field(default_factory=list)
    compute_ms: list = field(default_factory=list)
    iterations: list = field(default_factory=list)
    wind_frd_m_s: list = field(default_factory=list)
    model_version: list = field(default_factory=list)
    events: list = field(default_factory=list)

    def arrays(self) -> dict[str, np.ndarray]:
        return {k: np.asarray(v) for k, v in self.__dict__.items() if k != "events"}

    def position_mae_m(self, after_s: float = 0.0) -> np.ndarray:
        """Eq. 67 per axis (north, east, down) for t >= after_s."""
        t = np.asarray(self.t_s)
        m = t >= after_s
        err = np.asarray(self.x)[m, 0:3] - np.asarray(self.x_ref)[m, 0:3]
        return np.mean(np.abs(err), axis=0)


def make_loop(kind: str, reference: ReferenceSource, nominal: VehicleParams | None = None,
              limits: ActuatorLimits | None = None, config: ControllerConfig | None = None,
              discrepancy: Discrepancy | None = None, period_s: float = 0.05) -> ControlLoop:
    nominal = nominal or VehicleParams()
    limits = limits or ActuatorLimits()
    # One problem for all three controllers: the library's coefficients are parameters
    # (zero for nominal MPC and MPC-CFC), so they share one compiled artefact.
    discrepancy = discrepancy or LibraryDiscrepancy(default_library(nominal))
    cfg = config or ControllerConfig(kind=kind)
    if cfg.kind != kind:
        cfg = ControllerConfig(**{**cfg.__dict__, "kind": kind})
    ctrl = Controller(cfg, nominal, limits, discrepancy)
    return ControlLoop(ctrl, reference, nominal, limits, period_s)


def _measure(plant: Plant, u_commanded: np.ndarray) -> Measurement:
    """Sensors now, with the input the flight controller knows it commanded.

    The true thrust and moments (``plant.inputs()``, true coefficients) are not observable
    on a real vehicle; the learner must see the commanded input through the nominal
    actuator map, so that actuator-coefficient errors show up as discrepancy.
    """
    x = plant.x.copy()
    return Measurement(int(round(plant.t_s * 1e6)), x, np.asarray(u_commanded, float).copy(),
                       plant.specific_force_frd_m_s2(), x[9:12].copy())


def run_lockstep(loop: ControlLoop, plant_config: PlantConfig, duration_s: float,
                 x0: np.ndarray | None = None,
                 step_hook: Callable[[Measurement, LoopOutput], None] | None = None,
                 progress: Callable[[float], None] | None = None,
                 measurement_rate_hz: float | None = None,
                 on_measurement: Callable[[Measurement], None] | None = None,
                 before_step: Callable[[float], None] | None = None) -> FlightLog:
    """Fly ``duration_s`` of simulated time.

    The vehicle starts on the reference (or at ``x0``) with the actuators at the nominal
    hover trim. ``on_measurement`` sees the sensors at ``measurement_rate_hz`` (the IMU rate;
    default: once per control period), ``before_step`` runs at the top of each period (where
    model updates are applied), ``step_hook`` sees each period's measurement and output.
    """
    plant = Plant(plant_config)
    hover = trim_hover(loop.params, loop.limits)
    if x0 is None:
        x0 = loop.reference.window(0.0, 1, loop.period_s).x_ref[0].copy()
    plant.reset(np.asarray(x0, float), hover.omega_r_rad_s, hover.delta_rad)
    log = FlightLog()
    n_steps = int(round(duration_s / loop.period_s))
    rate = measurement_rate_hz or 1.0 / loop.period_s
    n_sub = max(1, int(round(loop.period_s * rate)))
    if abs(n_sub / rate - loop.period_s) > 1e-9:
        raise ValueError(f"measurement rate {rate} Hz must divide the control period")
    for k in range(n_steps):
        t = k * loop.period_s
        if before_step is not None:
            before_step(t)
        meas = _measure(plant, loop.u_applied)
        x = meas.x
        out = loop.step(t, x)
        if step_hook is not None:
            step_hook(meas, out)
        log.t_s.append(t)
        log.x.append(x)
        log.x_ref.append(out.x_ref)
        log.u_cmd.append(out.action.u)
        log.u_applied.append(out.u_achieved)
        log.mode.append(out.action.mode)
        log.solve_ms.append(out.action.solve_time_s * 1e3)
        log.compute_ms.append(out.action.compute_time_s * 1e3)
        log.iterations.append(out.action.iterations)
        log.wind_frd_m_s.append(plant.wind_frd_m_s)
        log.model_version.append(loop.controller.model_version)
        cmd = ActuatorCommand(out.omega_r_rad_s, tuple(out.delta_rad))
        for j in range(n_sub):
            if on_measurement is not None:
                on_measurement(meas if j == 0 else _measure(plant, loop.u_applied))
            plant.step(cmd, loop.period_s / n_sub)
        if progress is not None:
            progress((k + 1) / n_steps)
    return log


@dataclass
class InlineLearner:
    """The learner wired into the lockstep harness: samples in, models to the controller.

    ``synchronous`` runs the learner inline (deterministic, for tests and the evaluation);
    otherwise its background thread consumes the samples, as in the daemon. Either way the
    controller takes a new model only at the top of a control period.
    """

    learner: object
    sink: object
    synchronous: bool = True

    def on_measurement(self, m: Measurement) -> None:
        if self.synchronous:
            self.learner.process(m)
        else:
            self.learner.offer(m)

    def before_step(self, t_s: float) -> None:
        self.sink.apply_pending(t_s)

    def step_hook(self, _m: Measurement, out: LoopOutput) -> None:
        """Feeds the model watchdog with the tracking error."""
        self.sink.monitor(out.t_s, float(np.linalg.norm(_m.x[0:3] - out.x_ref[0:3])))


def attach_learner(loop: ControlLoop, config=None, synchronous: bool = True,
                   registry=None, initial=None) -> InlineLearner:
    """A learner on the loop controller's own library, handing models to its controller.

    ``initial`` (a ``ModelRecord``, e.g. from ``sim_bridge.identification``) is flown from
    the start: the controller takes it, the watchdog counts it as proven, and the learner
    adapts from it instead of waiting for its own baseline.
    """
    from dfav_fc.core.library import flatten_coefficients
    from dfav_fc.core.model_gate import ModelGate
    from dfav_fc.learner import LearnerConfig, LearnerThread

    library = loop.controller.problem.discrepancy.library
    if initial is not None:
        loop.controller.set_coefficients(flatten_coefficients(initial.model.coef),
                                         initial.version)
    sink = ModelGate(loop.controller, library.names)
    learner = LearnerThread(loop.params, config or LearnerConfig(baseline_samples=400,
                                                                 recovery_samples=60),
                            registry=registry, on_update=[sink.offer_record], library=library)
    if initial is not None:
        learner.adopt(initial, calibrate=False)   # identified on this same measurement path
    if not synchronous:
        learner.start()
    return InlineLearner(learner, sink, synchronous)
