"""Attitude helpers: the conventions every other module relies on (ZYX, NED/FRD, w-x-y-z)."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dfav_fc.core.frames import (
    cross3,
    euler_rate_matrix,
    euler_zyx_from_quat,
    euler_zyx_from_rotation,
    quat_from_euler_zyx,
    rotation_from_euler_zyx,
    rotation_from_quat,
)

roll = st.floats(-math.pi + 1e-6, math.pi - 1e-6)
pitch = st.floats(-math.pi / 2 + 1e-3, math.pi / 2 - 1e-3)
yaw = st.floats(-math.pi + 1e-6, math.pi - 1e-6)


def _rx(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _ry(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


@settings(max_examples=200, deadline=None)
@given(roll, pitch, yaw)
def test_rotation_is_rz_ry_rx_and_orthonormal(phi: float, theta: float, psi: float) -> None:
    r_nb = rotation_from_euler_zyx(phi, theta, psi)
    np.testing.assert_allclose(r_nb, _rz(psi) @ _ry(theta) @ _rx(phi), atol=1e-12)
    np.testing.assert_allclose(r_nb @ r_nb.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(r_nb) == pytest.approx(1.0, abs=1e-12)


@settings(max_examples=200, deadline=None)
@given(roll, pitch, yaw)
def test_euler_rotation_round_trip(phi: float, theta: float, psi: float) -> None:
    out = euler_zyx_from_rotation(rotation_from_euler_zyx(phi, theta, psi))
    np.testing.assert_allclose(out, [phi, theta, psi], atol=1e-8)


@settings(max_examples=200, deadline=None)
@given(roll, pitch, yaw)
def test_euler_quat_round_trip_and_same_rotation(phi: float, theta: float, psi: float) -> None:
    q = quat_from_euler_zyx(phi, theta, psi)
    assert np.linalg.norm(q) == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(euler_zyx_from_quat(q), [phi, theta, psi], atol=1e-8)
    np.testing.assert_allclose(
        rotation_from_quat(q), rotation_from_euler_zyx(phi, theta, psi), atol=1e-12
    )


def test_quat_known_values_hamilton_body_to_ned() -> None:
    # 90 deg yaw: body x (forward) points east, q = (cos 45, 0, 0, sin 45).
    q = quat_from_euler_zyx(0.0, 0.0, math.pi / 2)
    np.testing.assert_allclose(q, [math.sqrt(0.5), 0, 0, math.sqrt(0.5)], atol=1e-15)
    np.testing.assert_allclose(rotation_from_quat(q) @ [1, 0, 0], [0, 1, 0], atol=1e-15)
    # Positive pitch (nose up) tilts body x towards -down (up).
    r_nb = rotation_from_euler_zyx(0.0, 0.3, 0.0)
    assert (r_nb @ [1, 0, 0])[2] < 0.0
    # A denormalised quaternion (as over the wire) still decodes.
    np.testing.assert_allclose(euler_zyx_from_quat(2.0 * q), [0, 0, math.pi / 2], atol=1e-12)


def test_vectorised_shapes() -> None:
    phi = np.linspace(-0.5, 0.5, 7)
    r_nb = rotation_from_euler_zyx(phi, 0.1, 0.2)
    assert r_nb.shape == (7, 3, 3)
    assert euler_zyx_from_rotation(r_nb).shape == (7, 3)
    assert quat_from_euler_zyx(phi, 0.1, 0.2).shape == (7, 4)
    assert euler_rate_matrix(phi, 0.1).shape == (7, 3, 3)


def test_gimbal_lock_extraction_rebuilds_rotation() -> None:
    r_nb = rotation_from_euler_zyx(0.3, math.pi / 2, -0.4)
    phi, theta, psi = euler_zyx_from_rotation(r_nb)
    assert phi == 0.0
    assert theta == pytest.approx(math.pi / 2)
    np.testing.assert_allclose(rotation_from_euler_zyx(phi, theta, psi), r_nb, atol=1e-9)


@settings(max_examples=100, deadline=None)
@given(roll, st.floats(-1.2, 1.2), yaw)
def test_euler_rate_matrix_matches_rotation_kinematics(
    phi: float, theta: float, psi: float
) -> None:
    # R_dot = R [omega]x must equal d/dt R(Theta) with Theta_dot = W omega.
    omega_frd = np.array([0.3, -0.7, 0.5])
    theta_dot = euler_rate_matrix(phi, theta) @ omega_frd
    h = 1e-6
    ang = np.array([phi, theta, psi])
    r_dot = (
        rotation_from_euler_zyx(*(ang + h * theta_dot))
        - rotation_from_euler_zyx(*(ang - h * theta_dot))
    ) / (2 * h)
    p, q, r = omega_frd
    skew = np.array([[0, -r, q], [r, 0, -p], [-q, p, 0]])
    np.testing.assert_allclose(r_dot, rotation_from_euler_zyx(phi, theta, psi) @ skew, atol=1e-7)


def test_bad_inputs_raise() -> None:
    with pytest.raises(ValueError):
        euler_rate_matrix(0.0, math.pi / 2)
    with pytest.raises(ValueError):
        euler_zyx_from_quat([0.0, 0.0, 0.0, 0.0])
    with pytest.raises(ValueError):
        euler_zyx_from_quat([1.0, 0.0, 0.0])
    with pytest.raises(ValueError):
        euler_zyx_from_rotation(np.eye(2))


def test_one_quaternion_or_rotation_converts_as_the_broadcast_path_to_the_bit() -> None:
    """The estimator's single-sample fast paths (scalar arithmetic) are the vectorised
    conversion exactly: the flights' figures do not move by a bit."""
    rng = np.random.default_rng(7)
    qs = rng.normal(size=(3000, 4)) * rng.uniform(0.5, 1.5, size=(3000, 1))
    qs[0] = [1.0, 0.0, 0.0, 0.0]
    rot_many = rotation_from_quat(qs)
    eul_many = euler_zyx_from_quat(qs)
    for q, r, e in zip(qs, rot_many, eul_many, strict=True):
        np.testing.assert_array_equal(rotation_from_quat(q), r)
        np.testing.assert_array_equal(euler_zyx_from_quat(q), e)
        np.testing.assert_array_equal(euler_zyx_from_rotation(r), euler_zyx_from_rotation(
            r[None])[0])
    locked = rotation_from_euler_zyx(0.3, np.pi / 2, 0.2)
    np.testing.assert_array_equal(euler_zyx_from_rotation(locked),
                                  euler_zyx_from_rotation(locked[None])[0])
    with pytest.raises(ValueError):
        rotation_from_quat(np.zeros(4))
    with pytest.raises(ValueError):
        rotation_from_quat(np.array([np.nan, 0.0, 0.0, 1.0]))


def test_cross3_is_np_cross_bit_for_bit():
    """The estimator's cross product: the same bits as ``np.cross``, over magnitudes from
    1e-8 to 1e8 and with zeros, infinities and NaN passed through the same way."""
    rng = np.random.default_rng(3)
    for _ in range(20000):
        a = rng.standard_normal(3) * 10.0 ** rng.uniform(-8, 8)
        b = rng.standard_normal(3) * 10.0 ** rng.uniform(-8, 8)
        np.testing.assert_array_equal(cross3(a, b), np.cross(a, b))
    for a, b in (((0.0, 0.0, 0.0), (1.0, 2.0, 3.0)), ((math.inf, 0.0, 1.0), (1.0, 1.0, 1.0)),
                 ((math.nan, 1.0, 0.0), (0.0, 1.0, 2.0))):
        np.testing.assert_array_equal(cross3(a, b), np.cross(a, b))


def test_one_attitude_gives_the_bits_of_the_batch():
    """rotation_from_euler_zyx and quat_from_euler_zyx take a float path for one attitude
    (the simulator's sensors): bit for bit what the broadcast path gives that row."""
    rng = np.random.default_rng(11)
    ang = rng.uniform(-4.0, 4.0, (5000, 3))
    ang[:10] = [[0.0, math.pi / 2, 0.0], [math.pi, -math.pi / 2, -math.pi]] * 5
    rot = rotation_from_euler_zyx(ang[:, 0], ang[:, 1], ang[:, 2])
    quat = quat_from_euler_zyx(ang[:, 0], ang[:, 1], ang[:, 2])
    for i, (phi, theta, psi) in enumerate(ang):
        np.testing.assert_array_equal(rotation_from_euler_zyx(phi, theta, psi), rot[i])
        np.testing.assert_array_equal(quat_from_euler_zyx(phi, theta, psi), quat[i])
        np.testing.assert_array_equal(rotation_from_euler_zyx(float(phi), float(theta),
                                                              float(psi)), rot[i])
