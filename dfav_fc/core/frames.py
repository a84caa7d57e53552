"""Attitude conventions shared by the controller, the references and the MAVLink adapter.

Conventions (fixed project-wide so that no module has to guess):

* Inertial frame NED, body frame FRD.
* Euler angles are intrinsic ZYX (yaw psi, then pitch theta, then roll phi), so the
  body->NED rotation is ``R_nb = Rz(psi) @ Ry(theta) @ Rx(phi)`` and ``v_ned = R_nb @ v_frd``.
* Quaternions are Hamilton, scalar first ``(w, x, y, z)``, and rotate body->NED, which is
  what MAVLink ``ATTITUDE_QUATERNION`` carries.

All functions broadcast: scalar angles give ``(3, 3)`` / ``(4,)`` / ``(3,)`` results, angle
arrays of shape ``S`` give ``S + (3, 3)`` etc. Pure numpy, no I/O.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]

# Below this |cos(theta)| the ZYX parameterisation is treated as gimbal-locked.
GIMBAL_LOCK_COS_EPS = 1e-9


def cross3(a: npt.ArrayLike, b: npt.ArrayLike) -> FloatArray:
    """``a x b`` of two 3-vectors: the products and differences ``np.cross`` takes, so the
    same bits, in a twentieth of its time (36 us against 1.3 here; the estimator takes one
    per IMU sample)."""
    a0, a1, a2 = np.asarray(a, dtype=float).tolist()
    b0, b1, b2 = np.asarray(b, dtype=float).tolist()
    return np.array((a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0))


def _broadcast(*a: np.ndarray) -> tuple[np.ndarray, ...]:
    """``np.broadcast_arrays``, skipped for three scalars (one attitude, the simulator's
    every sample: 6 us of a 12 us call); the values are the same either way."""
    if all(np.ndim(v) == 0 for v in a):
        return a
    return tuple(np.broadcast_arrays(*a))


def rotation_from_euler_zyx(
    phi_rad: npt.ArrayLike, theta_rad: npt.ArrayLike, psi_rad: npt.ArrayLike
) -> FloatArray:
    """Body(FRD)->NED rotation ``Rz(psi) Ry(theta) Rx(phi)``; broadcasts over the angles."""
    phi, theta, psi = _broadcast(np.asarray(phi_rad, dtype=float),
                                 np.asarray(theta_rad, dtype=float),
                                 np.asarray(psi_rad, dtype=float))
    c_phi, s_phi = np.cos(phi), np.sin(phi)
    c_th, s_th = np.cos(theta), np.sin(theta)
    c_psi, s_psi = np.cos(psi), np.sin(psi)
    if phi.ndim == 0:
        # One attitude (the simulator's sensors, at every sample): the same sines and the
        # same products in the same order on floats, so the same bits without the stacks.
        cf, sf, ct, st, cs, ss = (float(v) for v in (c_phi, s_phi, c_th, s_th, c_psi, s_psi))
        return np.array([[cs * ct, cs * st * sf - ss * cf, cs * st * cf + ss * sf],
                         [ss * ct, ss * st * sf + cs * cf, ss * st * cf - cs * sf],
                         [-st, ct * sf, ct * cf]])
    rows = [
        [c_psi * c_th, c_psi * s_th * s_phi - s_psi * c_phi, c_psi * s_th * c_phi + s_psi * s_phi],
        [s_psi * c_th, s_psi * s_th * s_phi + c_psi * c_phi, s_psi * s_th * c_phi - c_psi * s_phi],
        [-s_th, c_th * s_phi, c_th * c_phi],
    ]
    return np.stack([np.stack(row, axis=-1) for row in rows], axis=-2)


def euler_zyx_from_rotation(r_nb: npt.ArrayLike) -> FloatArray:
    """ZYX Euler angles ``[..., (phi, theta, psi)]`` of a body->NED rotation ``(..., 3, 3)``.

    theta is in [-pi/2, pi/2], phi and psi in (-pi, pi]. At gimbal lock (|cos theta| ~ 0)
    roll is not observable separately from yaw, so phi is set to 0 and psi absorbs it.
    """
    r = np.asarray(r_nb, dtype=float)
    if r.shape == (3, 3):
        # One rotation: scalar arithmetic, the same to the bit as the broadcast path.
        (r00, r01, _), (r10, r11, _), (r20, r21, r22) = r.tolist()
        # numpy's own arcsin/arctan2 (its SIMD loops differ from libm's in the last bit).
        rr = np.array([min(max(-r20, -1.0), 1.0), r21, r10, -r01])
        den = np.array([1.0, r22, r00, r11])
        ang = np.arctan2(rr, den)
        theta = float(np.arcsin(rr[:1])[0])
        if math.sqrt(r00 ** 2 + r10 ** 2) < GIMBAL_LOCK_COS_EPS:
            return np.array([0.0, theta, ang[3]])
        return np.array([ang[1], theta, ang[2]])
    if r.shape[-2:] != (3, 3):
        raise ValueError(f"rotation must have shape (..., 3, 3), got {r.shape}")
    s_th = np.clip(-r[..., 2, 0], -1.0, 1.0)
    theta = np.arcsin(s_th)
    locked = np.sqrt(r[..., 0, 0] ** 2 + r[..., 1, 0] ** 2) < GIMBAL_LOCK_COS_EPS
    phi = np.where(locked, 0.0, np.arctan2(r[..., 2, 1], r[..., 2, 2]))
    psi = np.where(
        locked,
        np.arctan2(-r[..., 0, 1], r[..., 1, 1]),
        np.arctan2(r[..., 1, 0], r[..., 0, 0]),
    )
    return np.stack([phi, theta, psi], axis=-1)


def quat_from_euler_zyx(
    phi_rad: npt.ArrayLike, theta_rad: npt.ArrayLike, psi_rad: npt.ArrayLike
) -> FloatArray:
    """Unit quaternion ``[..., (w, x, y, z)]`` (Hamilton, body->NED) of ZYX Euler angles."""
    phi, theta, psi = _broadcast(np.asarray(phi_rad, dtype=float) / 2.0,
                                 np.asarray(theta_rad, dtype=float) / 2.0,
                                 np.asarray(psi_rad, dtype=float) / 2.0)
    c_phi, s_phi = np.cos(phi), np.sin(phi)
    c_th, s_th = np.cos(theta), np.sin(theta)
    c_psi, s_psi = np.cos(psi), np.sin(psi)
    if phi.ndim == 0:      # one attitude: as in rotation_from_euler_zyx, floats, same bits
        cf, sf, ct, st, cs, ss = (float(v) for v in (c_phi, s_phi, c_th, s_th, c_psi, s_psi))
        return np.array([cf * ct * cs + sf * st * ss, sf * ct * cs - cf * st * ss,
                         cf * st * cs + sf * ct * ss, cf * ct * ss - sf * st * cs])
    w = c_phi * c_th * c_psi + s_phi * s_th * s_psi
    x = s_phi * c_th * c_psi - c_phi * s_th * s_psi
    y = c_phi * s_th * c_psi + s_phi * c_th * s_psi
    z = c_phi * c_th * s_psi - s_phi * s_th * c_psi
    return np.stack([w, x, y, z], axis=-1)


def _unit_quat(quat_wxyz: npt.ArrayLike) -> FloatArray:
    """Normalise so that slightly denormalised MAVLink quaternions are accepted."""
    q = np.asarray(quat_wxyz, dtype=float)
    if q.shape == (4,):
        # One quaternion (the estimator, 100 times a second): scalar arithmetic in the
        # order numpy's norm uses, so the result is the same to the bit, ~5x faster.
        w, x, y, z = q.tolist()
        norm = math.sqrt(w * w + x * x + y * y + z * z)
        if not math.isfinite(norm) or norm < 1e-12:
            raise ValueError("quaternion must be finite and non-zero")
        return q / norm
    if q.shape[-1:] != (4,):
        raise ValueError(f"quaternion must have shape (..., 4) as (w, x, y, z), got {q.shape}")
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    if not np.all(np.isfinite(norm)) or np.any(norm < 1e-12):
        raise ValueError("quaternion must be finite and non-zero")
    return q / norm


def euler_zyx_from_quat(quat_wxyz: npt.ArrayLike) -> FloatArray:
    """ZYX Euler angles ``[..., (phi, theta, psi)]`` of a body->NED ``(w, x, y, z)`` quaternion.

    Goes through the rotation matrix so both conversions share one gimbal-lock rule.
    """
    return euler_zyx_from_rotation(rotation_from_quat(_unit_quat(quat_wxyz)))


def rotation_from_quat(quat_wxyz: npt.ArrayLike) -> FloatArray:
    """Body->NED rotation ``(..., 3, 3)`` of a Hamilton ``(w, x, y, z)`` quaternion."""
    q = _unit_quat(quat_wxyz)
    if q.shape == (4,):
        w, x, y, z = q.tolist()
        return np.array([
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ])
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    return np.stack([np.stack(row, axis=-1) for row in rows], axis=-2)


def euler_rate_matrix(phi_rad: npt.ArrayLike, theta_rad: npt.ArrayLike) -> FloatArray:
    """``W`` with ``d/dt (phi, theta, psi) = W @ (p, q, r)`` for ZYX angles and FRD body rates.

    Raises ValueError at gimbal lock, where W is unbounded and no Euler rate exists.
    """
    phi, theta = np.broadcast_arrays(
        np.asarray(phi_rad, dtype=float), np.asarray(theta_rad, dtype=float)
    )
    c_th = np.cos(theta)
    if np.any(np.abs(c_th) < GIMBAL_LOCK_COS_EPS):
        raise ValueError("euler_rate_matrix is singular at theta = +-pi/2 (gimbal lock)")
    c_phi, s_phi = np.cos(phi), np.sin(phi)
    t_th = np.tan(theta)
    one, zero = np.ones_like(phi), np.zeros_like(phi)
    rows = [
        [one, s_phi * t_th, c_phi * t_th],
        [zero, c_phi, -s_phi],
        [zero, s_phi / c_th, c_phi / c_th],
    ]
    return np.stack([np.stack(row, axis=-1) for row in rows], axis=-2)
