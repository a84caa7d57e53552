"""Every Rerun call of the project: bus messages -> one explicit ``rr.RecordingStream``.

Written against rerun-sdk 0.41 (``set_time(..., duration=)``, ``Scalars``/``SeriesLines``,
``GrpcServerSink``, ``rerun.chunk.RrdReader`` to read files back); the global recording is
never touched. Time: timeline ``vehicle_time`` (seconds of vehicle time, from ``t_us``).

Entity layout (``<vid>`` = vehicle id, so ``--all`` puts vehicles side by side):

* ``world`` (NED, z down) / ``<vid>``: ``vehicle`` (Transform3D pose; ``vehicle/body`` box
  and FRD axes arrows, ``vehicle/thrust`` arrow), ``path`` (flown, accumulated),
  ``reference_path`` (accumulated), ``reference`` (point now), ``reference_preview``,
  ``plan`` (the MPC's predicted positions), ``divergence`` (points where the learner
  raised divergence);
* ``tracking/<axis>/<vid>/{actual,reference}`` for pos_n_m, pos_e_m, pos_d_m, phi_rad,
  theta_rad, psi_rad;
* ``errors/pos_ned_m/<vid>`` (3 series), ``errors/euler_rad/<vid>``, ``errors/norm/<vid>``;
* ``actuators/thrust_n/<vid>`` (cmd, achieved), ``actuators/omega_r_rad_s/<vid>``,
  ``actuators/delta_rad/<vid>`` (4), ``actuators/saturated/<vid>``;
* ``model/coefficients/<vid>/<output>/<feature>`` (the nonzero ones; a term that leaves
  the model drops to 0), ``model/version/<vid>``, ``model/active_terms/<vid>``;
* ``solver/solve_ms/<vid>``, ``solver/compute_ms/<vid>``, ``solver/iterations/<vid>``,
  ``solver/mode/<vid>`` (index into ``CONTROLLER_MODES``), ``solver/error_norm/<vid>``;
* ``learner/<kind>/<vid>`` (a 1.0 marker per event), ``events/<vid>`` (TextLog: mode
  changes, model updates, learner events), ``wind/<vid>``.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import quote

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from dfav_fc.core.frames import quat_from_euler_zyx
from dfav_fc.schema import (
    CONTROLLER_MODES,
    ActuatorMsg,
    DiagnosticsMsg,
    LearnerEvent,
    Message,
    ModelUpdate,
    ReferenceMsg,
    StateMsg,
    WindMsg,
)

TIMELINE = "vehicle_time"
AXES = ("pos_n_m", "pos_e_m", "pos_d_m", "phi_rad", "theta_rad", "psi_rad")
_AXIS_INDEX = (0, 1, 2, 6, 7, 8)
_RED, _GREEN, _BLUE = (230, 60, 60), (60, 200, 80), (70, 110, 240)
_PATH_COLOR, _REF_COLOR, _PLAN_COLOR = (255, 170, 30), (120, 200, 255), (200, 120, 255)
_LEVEL = {"divergence": "WARN", "update_rejected": "WARN", "learner_down": "ERROR",
          "update_accepted": "INFO", "learner_up": "INFO"}


def _quat_xyzw(euler_rad: Sequence[float]) -> list[float]:
    """Body FRD -> NED rotation of ZYX Euler angles, as Rerun's (x, y, z, w)."""
    w, x, y, z = quat_from_euler_zyx(*(float(a) for a in euler_rad))
    return [float(x), float(y), float(z), float(w)]


@dataclass
class _Path:
    """Accumulated polyline, decimated by spacing and capped (halved when full)."""

    min_step_m: float = 0.02
    max_points: int = 4000
    points: list[tuple[float, float, float]] = field(default_factory=list)
    dirty: int = 0

    def add(self, p: Sequence[float]) -> bool:
        q = (float(p[0]), float(p[1]), float(p[2]))
        if self.points:
            last = self.points[-1]
            if sum((a - b) ** 2 for a, b in zip(q, last, strict=True)) < self.min_step_m ** 2:
                return False
        self.points.append(q)
        if len(self.points) > self.max_points:
            self.points = self.points[::2] + ([self.points[-1]] if len(self.points) % 2 == 0
                                              else [])
        self.dirty += 1
        return True


def _remember(d: dict[int, np.ndarray], t_us: int, x: np.ndarray, keep: int = 32) -> None:
    """Bounded t_us -> vector map (oldest dropped): pairs a step's state and reference."""
    d[t_us] = x
    while len(d) > keep:
        del d[min(d)]


@dataclass
class _Vehicle:
    path: _Path = field(default_factory=_Path)
    ref_path: _Path = field(default_factory=_Path)
    last_pos: tuple[float, ...] | None = None
    refs: dict[int, np.ndarray] = field(default_factory=dict)            # t_us -> x_ref
    states_waiting: dict[int, np.ndarray] = field(default_factory=dict)  # t_us -> x
    last_mode: str | None = None
    coef_keys: set[str] = field(default_factory=set)
    states: int = 0
    n_refs: int = 0
    last_t_us: int = 0


def make_blueprint() -> rrb.Blueprint:
    """3D view | tracking, errors, actuators, coefficients, solver; events below the 3D."""
    def ts(origin: str, name: str) -> rrb.TimeSeriesView:
        return rrb.TimeSeriesView(origin=origin, name=name)

    tracking = rrb.Tabs(
        rrb.Horizontal(ts("/tracking/pos_n_m", "north (m)"), ts("/tracking/pos_e_m", "east (m)"),
                       ts("/tracking/pos_d_m", "down (m)"), name="position"),
        rrb.Horizontal(ts("/tracking/phi_rad", "roll (rad)"),
                       ts("/tracking/theta_rad", "pitch (rad)"),
                       ts("/tracking/psi_rad", "yaw (rad)"), name="attitude"),
        name="tracking")
    errors = rrb.Horizontal(ts("/errors/pos_ned_m", "position error NED (m)"),
                            ts("/errors/euler_rad", "attitude error (rad)"),
                            ts("/errors/norm", "||x - x_target||"), name="errors")
    actuators = rrb.Horizontal(ts("/actuators/thrust_n", "thrust (N)"),
                               ts("/actuators/delta_rad", "vane deflection (rad)"),
                               ts("/actuators/omega_r_rad_s", "fan speed (rad/s)"),
                               name="actuators")
    model = rrb.Horizontal(ts("/model/coefficients", "learned coefficients"),
                           ts("/learner", "learner events"), column_shares=[3, 1],
                           name="model")
    solver = rrb.Horizontal(ts("/solver/solve_ms", "solve (ms)"),
                            ts("/solver/compute_ms", "control action (ms)"),
                            ts("/solver/mode", "mode (0 lqr, 1 mpc, 2-4 fallbacks)"),
                            name="solver")
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(rrb.Spatial3DView(origin="/world", name="path vs reference (NED)"),
                         rrb.TextLogView(origin="/events", name="events"), row_shares=[3, 1]),
            rrb.Vertical(tracking, errors, actuators, model, solver),
            column_shares=[2, 3]),
        collapse_panels=False)


@dataclass
class RecordingInfo:
    save_path: str | None = None
    grpc_uri: str | None = None
    web_url: str | None = None
    spawned: bool = False


def display_available() -> bool:
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def open_recording(application_id: str = "dfav", *, recording_id: str | None = None,
                   save: str | os.PathLike[str] | None = None, serve: bool = False,
                   spawn: bool | None = None, web_port: int = 9090, grpc_port: int = 9876,
                   bind_ip: str = "127.0.0.1", blueprint: rrb.Blueprint | None = None
                   ) -> tuple[rr.RecordingStream, RecordingInfo]:
    """A recording stream with the chosen sinks (any combination):

    * ``save``: write an .rrd file (headless);
    * ``serve``: host a gRPC server on ``bind_ip:grpc_port`` and a web viewer on
      ``web_port`` (open http://<host>:<web_port>/?url=<grpc uri>);
    * ``spawn``: start a native viewer (default: when a display exists) and stream to it.

    Raises ValueError when no sink was chosen (nothing would ever leave memory).
    """
    spawn = display_available() if spawn is None else spawn
    rec = rr.RecordingStream(application_id, recording_id=recording_id)
    info = RecordingInfo()
    sinks: list[Any] = []
    if save is not None:
        Path(save).parent.mkdir(parents=True, exist_ok=True)
        sinks.append(rr.FileSink(str(save)))
        info.save_path = str(save)
    if serve:
        server = rr.GrpcServerSink(bind_ip=bind_ip, port=grpc_port)
        sinks.append(server)
        info.grpc_uri = server.uri
        rr.serve_web_viewer(web_port=web_port, open_browser=False, connect_to=server.uri)
        info.web_url = f"http://{bind_ip}:{web_port}/?url={quote(server.uri, safe='')}"
    if spawn:
        viewer_port = grpc_port + 1 if serve else grpc_port
        rr.spawn(port=viewer_port, connect=False, recording=rec)
        sinks.append(rr.GrpcSink(f"rerun+http://127.0.0.1:{viewer_port}/proxy"))
        info.spawned = True
    if not sinks:
        raise ValueError("no Rerun sink: give save=FILE, serve=True or spawn=True "
                         "(no display found)")
    rec.set_sinks(*sinks, default_blueprint=blueprint or make_blueprint())
    return rec, info


class RerunSink:
    """Bus messages -> Rerun entities (see the module docstring); thread-safe.

    ``path_every``: the accumulated path strips are re-logged every that many accepted
    points (and on ``flush``), so a long flight does not log O(n^2) data per point.
    """

    def __init__(self, recording: rr.RecordingStream, *, path_every: int = 5,
                 body_half_size_m: tuple[float, float, float] = (0.12, 0.12, 0.2)) -> None:
        if not isinstance(recording, rr.RecordingStream):
            raise TypeError("RerunSink needs an explicit rr.RecordingStream")
        self.rec = recording
        self.path_every = max(1, int(path_every))
        self._half = body_half_size_m
        self._lock = threading.Lock()
        self._vehicles: dict[str, _Vehicle] = {}
        self.counters: dict[str, int] = {}
        self._static_done: set[str] = set()
        self.rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_DOWN, static=True)

    # ---------------------------------------------------------------- helpers
    def _v(self, vid: str) -> _Vehicle:
        v = self._vehicles.get(vid)
        if v is None:
            v = self._vehicles[vid] = _Vehicle()
            self._log_static(vid)
        return v

    def _time(self, t_us: int) -> None:
        self.rec.set_time(TIMELINE, duration=t_us * 1e-6)

    def _count(self, name: str) -> None:
        self.counters[name] = self.counters.get(name, 0) + 1

    def _series(self, path: str, names: Sequence[str], points: bool = False) -> None:
        if path in self._static_done:
            return
        self._static_done.add(path)
        style = (rr.SeriesPoints(names=list(names), markers=["cross"] * len(names),
                                 marker_sizes=[6.0] * len(names)) if points
                 else rr.SeriesLines(names=list(names)))
        self.rec.log(path, style, static=True)

    def _scalars(self, path: str, values: Sequence[float], names: Sequence[str] | None = None,
                 points: bool = False) -> None:
        if names is not None:
            self._series(path, names, points)
        self.rec.log(path, rr.Scalars([float(v) for v in values]))

    def _log_static(self, vid: str) -> None:
        hx, hy, hz = self._half
        base = f"world/{vid}/vehicle"
        self.rec.log(f"{base}/body", rr.Boxes3D(
            half_sizes=[[hx, hy, hz]], colors=[(180, 180, 190)],
            fill_mode=rr.components.FillMode.MajorWireframe), static=True)
        axis = 2.5 * max(hx, hy)
        self.rec.log(f"{base}/axes", rr.Arrows3D(
            origins=[[0, 0, 0]] * 3, vectors=[[axis, 0, 0], [0, axis, 0], [0, 0, axis]],
            colors=[_RED, _GREEN, _BLUE], labels=["F", "R", "D"]), static=True)
        for axis_name in AXES:
            self._series(f"tracking/{axis_name}/{vid}/actual", [f"{vid} actual"])
            self._series(f"tracking/{axis_name}/{vid}/reference", [f"{vid} reference"])

    # ---------------------------------------------------------------- per message
    def log(self, msg: Message) -> None:
        """Dispatch any bus message to its ``log_*`` method (unknown types are ignored)."""
        fn = {StateMsg: self.log_state, ReferenceMsg: self.log_reference,
              ActuatorMsg: self.log_actuators, DiagnosticsMsg: self.log_diagnostics,
              ModelUpdate: self.log_model, LearnerEvent: self.log_learner_event,
              WindMsg: self.log_wind}.get(type(msg))
        if fn is not None:
            fn(msg)   # type: ignore[operator]

    def log_state(self, msg: StateMsg) -> None:
        vid = msg.vehicle_id
        with self._lock:
            v = self._v(vid)
            self._time(msg.t_us)
            pos = list(msg.pos_ned_m)
            self.rec.log(f"world/{vid}/vehicle", rr.Transform3D(
                translation=pos, quaternion=rr.Quaternion(xyzw=_quat_xyzw(msg.euler_rad))))
            x = msg.x
            for name, i in zip(AXES, _AXIS_INDEX, strict=True):
                self.rec.log(f"tracking/{name}/{vid}/actual", rr.Scalars([float(x[i])]))
            x_ref = v.refs.pop(msg.t_us, None)
            if x_ref is not None:
                self._log_errors(vid, x, x_ref)
            else:                       # its reference may still be on its way (other key)
                _remember(v.states_waiting, msg.t_us, x)
            v.last_pos = tuple(pos)
            v.last_t_us = max(v.last_t_us, msg.t_us)
            if v.path.add(pos) and v.path.dirty >= self.path_every:
                self._log_path(vid, v)
            v.states += 1
            self._count("state")

    def _log_errors(self, vid: str, x: np.ndarray, x_ref: np.ndarray) -> None:
        """Tracking error of one step (state and reference of the same t_us)."""
        e = x - x_ref
        e[8] = (e[8] + np.pi) % (2 * np.pi) - np.pi
        self._scalars(f"errors/pos_ned_m/{vid}", e[0:3],
                      [f"{vid} north", f"{vid} east", f"{vid} down"])
        self._scalars(f"errors/euler_rad/{vid}", e[6:9],
                      [f"{vid} roll", f"{vid} pitch", f"{vid} yaw"])

    def _log_path(self, vid: str, v: _Vehicle) -> None:
        if len(v.path.points) >= 2:
            self.rec.log(f"world/{vid}/path", rr.LineStrips3D(
                [v.path.points], colors=[_PATH_COLOR], radii=[0.02]))
        v.path.dirty = 0
        if len(v.ref_path.points) >= 2:
            self.rec.log(f"world/{vid}/reference_path", rr.LineStrips3D(
                [v.ref_path.points], colors=[_REF_COLOR], radii=[0.015]))
        v.ref_path.dirty = 0

    def log_reference(self, msg: ReferenceMsg) -> None:
        vid = msg.vehicle_id
        with self._lock:
            v = self._v(vid)
            self._time(msg.t_us)
            x = msg.x
            for name, i in zip(AXES, _AXIS_INDEX, strict=True):
                self.rec.log(f"tracking/{name}/{vid}/reference", rr.Scalars([float(x[i])]))
            self.rec.log(f"world/{vid}/reference", rr.Points3D(
                [list(msg.pos_ned_m)], colors=[_REF_COLOR], radii=[0.06]))
            if msg.preview_pos_ned_m:
                self.rec.log(f"world/{vid}/reference_preview", rr.LineStrips3D(
                    [list(msg.preview_pos_ned_m)], colors=[_REF_COLOR], radii=[0.01]))
            if v.ref_path.add(msg.pos_ned_m) and v.ref_path.dirty >= self.path_every:
                self._log_path(vid, v)
            x_state = v.states_waiting.pop(msg.t_us, None)
            if x_state is not None:
                self._log_errors(vid, x_state, x)
            else:
                _remember(v.refs, msg.t_us, x)
            v.n_refs += 1
            self._count("reference")

    def log_actuators(self, msg: ActuatorMsg) -> None:
        vid = msg.vehicle_id
        with self._lock:
            self._v(vid)
            self._time(msg.t_us)
            self._scalars(f"actuators/thrust_n/{vid}", [msg.thrust_cmd_n, msg.thrust_achieved_n],
                          [f"{vid} cmd", f"{vid} achieved"])
            self._scalars(f"actuators/omega_r_rad_s/{vid}", [msg.omega_r_rad_s], [vid])
            self._scalars(f"actuators/delta_rad/{vid}", msg.delta_rad,
                          [f"{vid} delta{i + 1}" for i in range(4)])
            self._scalars(f"actuators/saturated/{vid}", [float(bool(msg.saturated))], [vid])
            self.rec.log(f"world/{vid}/vehicle/thrust", rr.Arrows3D(
                origins=[[0, 0, 0]], vectors=[[0, 0, -0.02 * msg.thrust_achieved_n]],
                colors=[_PATH_COLOR]))
            self._count("actuators")

    def log_diagnostics(self, msg: DiagnosticsMsg) -> None:
        vid = msg.vehicle_id
        with self._lock:
            v = self._v(vid)
            self._time(msg.t_us)
            self._scalars(f"solver/solve_ms/{vid}", [msg.solve_ms], [vid])
            self._scalars(f"solver/compute_ms/{vid}", [msg.compute_ms], [vid])
            self._scalars(f"solver/iterations/{vid}", [msg.iterations], [vid])
            self._scalars(f"solver/mode/{vid}", [CONTROLLER_MODES.index(msg.mode)], [vid])
            self._scalars(f"solver/error_norm/{vid}", [msg.error_norm], [vid])
            self._scalars(f"errors/norm/{vid}", [msg.error_norm], [vid])
            if msg.plan_pos_ned_m:
                self.rec.log(f"world/{vid}/plan", rr.LineStrips3D(
                    [list(msg.plan_pos_ned_m)], colors=[_PLAN_COLOR], radii=[0.012]))
            if msg.mode != v.last_mode:
                text = f"{vid}: controller mode {v.last_mode} -> {msg.mode}"
                if msg.reason:
                    text += f" ({msg.reason})"
                level = "INFO" if msg.mode in ("lqr", "mpc") else "WARN"
                self.rec.log(f"events/{vid}", rr.TextLog(text, level=level))
                v.last_mode = msg.mode
            self._count("diagnostics")

    def log_model(self, msg: ModelUpdate) -> None:
        vid = msg.vehicle_id
        with self._lock:
            v = self._v(vid)
            self._time(msg.t_us)
            coef = msg.coef
            now: set[str] = set()
            for j, out in enumerate(msg.output_names):
                for i, feat in enumerate(msg.feature_names):
                    if coef[i, j] != 0.0:
                        k = (f"{rr.escape_entity_path_part(out)}/"
                             f"{rr.escape_entity_path_part(feat)}")
                        now.add(k)
                        self.rec.log(f"model/coefficients/{vid}/{k}",
                                     rr.Scalars([float(coef[i, j])]))
            for gone in v.coef_keys - now:     # a deleted term drops to zero
                self.rec.log(f"model/coefficients/{vid}/{gone}", rr.Scalars([0.0]))
            v.coef_keys = now
            self._scalars(f"model/version/{vid}", [msg.version], [vid])
            self._scalars(f"model/active_terms/{vid}", [len(now)], [vid])
            self.rec.log(f"events/{vid}", rr.TextLog(
                f"{vid}: model v{msg.version} (parent {msg.parent}) with {len(now)} active "
                f"terms", level="INFO"))
            self._count("model")

    def log_learner_event(self, msg: LearnerEvent) -> None:
        vid = msg.vehicle_id
        with self._lock:
            v = self._v(vid)
            self._time(msg.t_us)
            self._scalars(f"learner/{msg.kind}/{vid}", [1.0], [f"{vid} {msg.kind}"], points=True)
            text = f"{vid}: learner {msg.kind}"
            if msg.version is not None:
                text += f" (model v{msg.version})"
            if msg.detection_latency_s is not None:
                text += f", latency {msg.detection_latency_s:.3f} s"
            if msg.reason:
                text += f": {msg.reason}"
            self.rec.log(f"events/{vid}", rr.TextLog(text, level=_LEVEL.get(msg.kind, "INFO")))
            if msg.kind == "divergence" and v.last_pos is not None:
                self.rec.log(f"world/{vid}/divergence", rr.Points3D(
                    [list(v.last_pos)], colors=[_RED], radii=[0.15], labels=["divergence"]))
            self._count("learner")

    def log_wind(self, msg: WindMsg) -> None:
        vid = msg.vehicle_id
        with self._lock:
            self._v(vid)
            self._time(msg.t_us)
            self._scalars(f"wind/{vid}", msg.wind_frd_m_s, [f"{vid} {a}" for a in "FRD"])
            self._count("wind")

    def flush(self) -> None:
        """Log the accumulated paths in full and flush the recording's sinks."""
        with self._lock:
            for vid, v in self._vehicles.items():
                if v.path.dirty or v.ref_path.dirty:
                    self._time(v.last_t_us)
                    self._log_path(vid, v)
        self.rec.flush()

    def close(self) -> None:
        """Flush and detach every sink (the .rrd file is complete afterwards)."""
        self.flush()
        self.rec.disconnect()
