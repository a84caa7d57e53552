"""Tracking-error metrics of the evaluation (paper Sec. 4.1.4): pure numpy, no I/O.

State layout (``dfav_fc.core.model``): ``x = [pos_ned (3), vel_ned (3), (phi, theta, psi),
(p, q, r)_frd]``; Euler angles are intrinsic ZYX, ``v_ned = R_nb v_frd``
(``dfav_fc.core.frames``).

* :func:`mae` is Eq. 67, ``sum_j |e(t_j)| / n_obs``, per column.
* :func:`theta_rad` is the pitch angle.
* :func:`alpha_body_x_rad` is the angle of attack about the body x axis,
  ``atan2(w_b, u_b)`` of the velocity in body axes. The controller does not know the wind, so
  the evaluation uses the *ground* velocity for both vehicle and reference (with the wind,
  the paper's Eq. 3 would use ``v_b - wind``); positive when the velocity comes from below
  the nose (nose up in level flight).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from dfav_fc.core.frames import rotation_from_euler_zyx

# Table 2 axes: three positions (m) and two angles (deg).
AXES: tuple[str, ...] = ("xi_x", "xi_y", "xi_z", "theta", "alpha")
POSITION_AXES: tuple[str, ...] = AXES[:3]
UNITS: dict[str, str] = {"xi_x": "m", "xi_y": "m", "xi_z": "m", "theta": "deg", "alpha": "deg"}


def mae(err: npt.ArrayLike) -> np.ndarray | float:
    """Eq. 67: mean absolute value along the first axis (time); NaN for no samples.

    A 1-D signal gives a float, an (n, k) array gives k values.
    """
    e = np.asarray(err, dtype=float)
    if e.ndim == 0:
        return float(abs(e))
    if e.shape[0] == 0:
        return float("nan") if e.ndim == 1 else np.full(e.shape[1:], np.nan)
    out = np.mean(np.abs(e), axis=0)
    return float(out) if np.ndim(out) == 0 else out


def wrap_angle_rad(a: npt.ArrayLike) -> np.ndarray:
    """Angles wrapped to [-pi, pi)."""
    return (np.asarray(a, dtype=float) + np.pi) % (2.0 * np.pi) - np.pi


def _states(x: npt.ArrayLike) -> np.ndarray:
    s = np.asarray(x, dtype=float)
    if s.shape[-1] != 12:
        raise ValueError(f"states must have 12 entries in the last axis, got shape {s.shape}")
    return s


def theta_rad(x: npt.ArrayLike) -> np.ndarray:
    """Pitch angle theta (rad) of one state (12,) or many (n, 12)."""
    return _states(x)[..., 7]


def body_velocity_frd(x: npt.ArrayLike) -> np.ndarray:
    """Velocity in body axes (u, v, w) FRD: ``R_nb^T v_ned``; shape x.shape[:-1] + (3,)."""
    s = _states(x)
    r_nb = rotation_from_euler_zyx(s[..., 6], s[..., 7], s[..., 8])
    return np.einsum("...ji,...j->...i", r_nb, s[..., 3:6])


def alpha_body_x_rad(x: npt.ArrayLike) -> np.ndarray:
    """Body-x angle of attack ``atan2(w_b, u_b)`` of the ground velocity (rad)."""
    v = body_velocity_frd(x)
    return np.arctan2(v[..., 2], v[..., 0])


def tracking_errors(x: npt.ArrayLike, x_ref: npt.ArrayLike,
                    x_att_ref: npt.ArrayLike | None = None) -> dict[str, np.ndarray]:
    """Error signals per Table 2 axis: positions in m, theta and alpha in deg (wrapped).

    ``x_att_ref`` is the reference whose attitude the angles are compared with (default:
    ``x_ref``); the evaluation passes the controller's trimmed (offset-free) target there,
    the position reference stays ``x_ref``. The reference alpha uses the reference velocity
    of ``x_ref`` in the axes of ``x_att_ref``.
    """
    xs, xr = _states(x), _states(x_ref)
    xa = xr if x_att_ref is None else _states(x_att_ref)
    ref_for_alpha = xa.copy()
    ref_for_alpha[..., 3:6] = xr[..., 3:6]
    pos = xs[..., 0:3] - xr[..., 0:3]
    d_theta = wrap_angle_rad(theta_rad(xs) - theta_rad(xa))
    d_alpha = wrap_angle_rad(alpha_body_x_rad(xs) - alpha_body_x_rad(ref_for_alpha))
    return {"xi_x": pos[..., 0], "xi_y": pos[..., 1], "xi_z": pos[..., 2],
            "theta": np.degrees(d_theta), "alpha": np.degrees(d_alpha)}


def mae_per_axis(x: npt.ArrayLike, x_ref: npt.ArrayLike,
                 x_att_ref: npt.ArrayLike | None = None,
                 mask: npt.ArrayLike | None = None) -> dict[str, float]:
    """Eq. 67 for each Table 2 axis, optionally over the samples where ``mask`` is true."""
    errs = tracking_errors(x, x_ref, x_att_ref)
    if mask is not None:
        m = np.asarray(mask, dtype=bool)
        errs = {k: v[m] for k, v in errs.items()}
    return {k: float(mae(v)) for k, v in errs.items()}


def _steps_in_mode(flight: dict, truth: dict, commander_mode: str
                   ) -> tuple[np.ndarray, list[tuple[int, int]]]:
    """The flight log's steps in ``commander_mode``, and (log row, truth row) of those
    whose vehicle time the vehicle recorded."""
    t_f = np.asarray(flight.get("t_us", []), dtype=np.int64)
    t_v = np.asarray(truth.get("t_us", []), dtype=np.int64)
    modes = np.asarray(flight.get("commander_mode", []))
    sel = np.flatnonzero(modes == commander_mode) if len(modes) else np.zeros(0, dtype=int)
    index = {int(t): i for i, t in enumerate(t_v)}
    return sel, [(int(i), index[int(t_f[i])]) for i in sel if int(t_f[i]) in index]


def flight_tracking(flight: dict, truth: dict, commander_mode: str = "trajectory") -> dict:
    """Position tracking of a recorded flight: the stack's log joined with the true states.

    ``flight`` is the stack's flight log (``dfav_fc.stack.FlightLog.arrays()``: t_us,
    x_ref, commander_mode, model_version, ...), ``truth`` the vehicle's (t_us, x) at every
    step. Steps in ``commander_mode`` whose time the vehicle recorded are compared;
    returns per-axis MAE (m), the number of samples and the applied model versions.
    """
    source = "truth"
    if not len(truth.get("t_us", [])) and len(flight.get("t_us", [])):
        # No true states (the vehicle process died before writing them): the stack's own
        # estimate is the best there is, and the result says so.
        truth, source = {"t_us": flight["t_us"], "x": flight["x_est"]}, "estimate"
    sel, pairs = _steps_in_mode(flight, truth, commander_mode)
    # Model changes up to the end of the tracked phase (what follows, e.g. the landing, is
    # not what is tracked).
    versions = np.asarray(flight.get("model_version", []), dtype=np.int64)
    if sel.size:
        versions = versions[:sel[-1] + 1]
    changes = int(np.count_nonzero(np.diff(versions))) if versions.size > 1 else 0
    if not pairs:
        return {"samples": 0, "mae_m": {}, "model_changes": changes, "against": source,
                "versions": sorted({int(v) for v in versions})}
    fi, vi = (np.array(c) for c in zip(*pairs, strict=True))
    err = np.asarray(truth["x"])[vi, 0:3] - np.asarray(flight["x_ref"])[fi, 0:3]
    per_axis = mae(err)
    return {"samples": len(pairs),
            "mae_m": {k: float(v) for k, v in zip(("north", "east", "down"), per_axis,
                                                  strict=True)},
            "mae_mean_m": float(np.mean(per_axis)), "against": source,
            "model_changes": changes, "versions": sorted({int(v) for v in versions})}


# A landing that descends faster than this, or ends farther than this from where it
# began, is a crash, not a landing: the daemon's land reference descends at
# ``land_speed`` (0.7 m/s) after braking to rest within about 0.4 m (1.2 m/s at 2 m/s^2).
LANDING_MAX_DESCENT_M_S = 2.5
LANDING_MAX_DRIFT_M = 2.0


def landing_check(flight: dict, truth: dict) -> dict:
    """The landing of a recorded flight judged on the true states, not on telemetry.

    Why: the demo once reported exit 0 for a vehicle that fell 17 m at 8.7 m/s and bounced
    over the ground for 11 s until the commander saw it landed (no failsafe text was sent,
    so the telemetry check passed). Returns the worst descent speed (m/s, down positive)
    and the horizontal distance from the landing's start to where it ended (m), and ``why``
    ('' for a landing)."""
    rows = [v for _, v in _steps_in_mode(flight, truth, "land")[1]]
    if not rows:
        return {"samples": 0, "max_descent_m_s": None, "drift_m": None, "why": ""}
    x = np.asarray(truth["x"])[rows]
    descent = float(np.max(x[:, 5]))
    drift = float(np.linalg.norm(x[-1, 0:2] - x[0, 0:2]))
    why = []
    if descent > LANDING_MAX_DESCENT_M_S:
        why.append(f"descended at {descent:.1f} m/s (> {LANDING_MAX_DESCENT_M_S:g})")
    if drift > LANDING_MAX_DRIFT_M:
        why.append(f"ended {drift:.1f} m from where it began (> {LANDING_MAX_DRIFT_M:g} m)")
    return {"samples": len(rows), "max_descent_m_s": descent, "drift_m": drift,
            "why": "; ".join(why)}
