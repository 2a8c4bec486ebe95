"""Euler angles, slerp and best-fit rotations in dcmotion.motion.rotation.

scipy's Rotation serves as an independent reference: its upper-case orders are intrinsic, the
same convention as ours and as BVH channel order.
"""

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from dcmotion.motion.rotation import (
    axis_angle_to_quat,
    best_fit_rotation,
    euler_to_matrix,
    matrix_to_euler,
    matrix_to_quat,
    qmul,
    qslerp,
    quat_to_axis_angle,
    quat_to_matrix,
    unwrap_euler,
)

TAIT_BRYAN = ("XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX")


def _random_angles(n, seed=0):
    rng = np.random.default_rng(seed)
    a = rng.uniform(-np.pi, np.pi, (n, 3))
    a[:, 1] /= 2  # principal range of the middle angle
    return a


@pytest.mark.parametrize("order", TAIT_BRYAN)
def test_euler_to_matrix_matches_scipy_intrinsic(order):
    a = _random_angles(200)
    np.testing.assert_allclose(
        euler_to_matrix(a, order), Rotation.from_euler(order, a).as_matrix(), atol=1e-12
    )


def test_euler_known_answers():
    # R = Rz(90°): x -> y; the order is the multiplication order, Rz(90) Rx(90) maps z -> x
    rz = euler_to_matrix(np.array([np.pi / 2]), "Z")
    np.testing.assert_allclose(rz @ [1.0, 0, 0], [0, 1, 0], atol=1e-12)
    zx = euler_to_matrix(np.array([np.pi / 2, np.pi / 2]), "ZX")
    np.testing.assert_allclose(zx @ [0, 0, 1.0], [1, 0, 0], atol=1e-12)
    xz = euler_to_matrix(np.array([np.pi / 2, np.pi / 2]), "XZ")
    np.testing.assert_allclose(xz @ [0, 0, 1.0], [0, -1, 0], atol=1e-12)


def test_euler_to_matrix_any_axis_sequence_is_the_product():
    a = np.array([0.3, -1.1, 0.7])
    z0, x1, z2 = (euler_to_matrix(a[k : k + 1], axis) for k, axis in enumerate("ZXZ"))
    expected = z0 @ x1 @ z2
    np.testing.assert_allclose(euler_to_matrix(a, "ZXZ"), expected, atol=1e-12)
    assert euler_to_matrix(np.zeros((4, 5, 2)), "yx").shape == (4, 5, 3, 3)  # lower case too


@pytest.mark.parametrize("order", TAIT_BRYAN)
def test_matrix_to_euler_inverts_in_the_principal_range(order):
    a = _random_angles(500, seed=1)
    out = matrix_to_euler(euler_to_matrix(a, order), order)
    np.testing.assert_allclose(out, a, atol=1e-10)
    np.testing.assert_allclose(
        out, Rotation.from_matrix(euler_to_matrix(a, order)).as_euler(order), atol=1e-9
    )


@pytest.mark.parametrize("order", TAIT_BRYAN)
def test_matrix_to_euler_at_gimbal_lock_gives_the_same_rotation(order):
    a = _random_angles(100, seed=2)
    a[:, 1] = np.where(a[:, 1] > 0, np.pi / 2, -np.pi / 2)
    m = euler_to_matrix(a, order)
    out = matrix_to_euler(m, order)
    np.testing.assert_allclose(euler_to_matrix(out, order), m, atol=1e-9)
    np.testing.assert_allclose(np.abs(out[:, 1]), np.pi / 2, atol=1e-6)


@pytest.mark.parametrize("order", TAIT_BRYAN)
def test_every_rotation_has_a_second_triple(order):
    a = _random_angles(50, seed=3)
    other = np.stack((a[:, 0] + np.pi, np.pi - a[:, 1], a[:, 2] + np.pi), axis=-1)
    np.testing.assert_allclose(euler_to_matrix(other, order), euler_to_matrix(a, order), atol=1e-12)


def test_bad_orders_are_rejected():
    with pytest.raises(ValueError, match="three different axes"):
        matrix_to_euler(np.eye(3), "ZXZ")
    with pytest.raises(ValueError, match="Euler order"):
        euler_to_matrix(np.zeros(3), "ABC")
    with pytest.raises(ValueError, match="last dimension"):
        euler_to_matrix(np.zeros(2), "ZXY")


def test_torch_in_torch_out():
    a = torch.tensor(_random_angles(3), dtype=torch.float32)
    m = euler_to_matrix(a, "ZXY")
    assert isinstance(m, torch.Tensor) and m.dtype == torch.float32
    assert matrix_to_euler(m, "ZXY").dtype == torch.float32


def test_unwrap_euler_turns_a_720_degree_yaw_into_a_ramp():
    yaw = np.linspace(0, 4 * np.pi, 200)
    m = euler_to_matrix(np.stack((yaw, 0 * yaw, 0 * yaw), -1), "YXZ")
    wrapped = matrix_to_euler(m, "YXZ")
    assert np.abs(np.diff(wrapped[:, 0])).max() > np.pi  # the principal branch jumps
    out = unwrap_euler(wrapped, dim=0)
    np.testing.assert_allclose(out[:, 0], yaw, atol=1e-9)
    np.testing.assert_allclose(out[:, 1:], 0.0, atol=1e-9)


def test_unwrap_euler_is_continuous_through_the_middle_angle_limit():
    # pitch about the middle axis from 0 to 150°: past 90° the principal solution flips the
    # other two angles by 180°; the unwrapped sequence keeps the pitch going instead (no sample
    # exactly at 90°, where only a0 ± a2 is defined)
    pitch = np.linspace(0, np.radians(150), 97)
    a = np.stack((0.2 + 0 * pitch, pitch, -0.3 + 0 * pitch), -1)
    m = euler_to_matrix(a, "ZXY")
    principal = matrix_to_euler(m, "ZXY")
    assert np.abs(np.diff(principal, axis=0)).max() > 1.0
    out = unwrap_euler(principal, dim=0)
    np.testing.assert_allclose(euler_to_matrix(out, "ZXY"), m, atol=1e-9)
    assert np.abs(np.diff(out, axis=0)).max() < 0.05
    np.testing.assert_allclose(out, a, atol=1e-6)


def test_unwrap_euler_batches_along_other_dimensions():
    a = _random_angles(30 * 4, seed=4).reshape(30, 4, 3)
    out = unwrap_euler(a, dim=0)
    assert out.shape == a.shape
    np.testing.assert_allclose(euler_to_matrix(out, "XYZ"), euler_to_matrix(a, "XYZ"), atol=1e-9)


def test_qslerp_end_points_and_constant_angular_velocity():
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    q0 = axis_angle_to_quat(np.array([0.1, 0.2, -0.3]))
    step = axis_angle_to_quat(axis * 2.0)
    q1 = qmul(step, q0)
    t = np.linspace(0, 1, 11)
    out = qslerp(np.broadcast_to(q0, (11, 4)).copy(), np.broadcast_to(q1, (11, 4)).copy(), t)
    np.testing.assert_allclose(np.abs((out[0] * q0).sum()), 1.0, atol=1e-12)
    np.testing.assert_allclose(np.abs((out[-1] * q1).sum()), 1.0, atol=1e-12)
    expected = qmul(axis_angle_to_quat(axis[None] * 2.0 * t[:, None]), q0[None])
    np.testing.assert_allclose(quat_to_matrix(out), quat_to_matrix(expected), atol=1e-12)


def test_qslerp_takes_the_shorter_arc_and_handles_equal_inputs():
    q0 = axis_angle_to_quat(np.array([0.0, 0.0, 0.0]))
    q1 = axis_angle_to_quat(np.array([0.0, 1.0, 0.0]))
    half = qslerp(q0, -q1, 0.5)  # -q1 is the same rotation: still a 0.5 rad turn
    np.testing.assert_allclose(np.linalg.norm(quat_to_axis_angle(half)), 0.5, atol=1e-12)
    np.testing.assert_allclose(qslerp(q1, q1, 0.3), q1, atol=1e-12)
    assert np.isfinite(qslerp(q1, q1 + 1e-12, 0.7)).all()


def test_best_fit_rotation_recovers_a_rotation():
    rng = np.random.default_rng(5)
    r = Rotation.random(7, random_state=6).as_matrix()  # (7, 3, 3)
    src = rng.normal(size=(3, 3))
    dst = np.einsum("kab,nb->kna", r, src)
    np.testing.assert_allclose(best_fit_rotation(src, dst), r, atol=1e-10)
    # a reflected target still gives a proper rotation
    out = best_fit_rotation(src, dst * np.array([-1.0, 1, 1]))
    np.testing.assert_allclose(np.linalg.det(out), 1.0, atol=1e-10)


def test_best_fit_rotation_weights_follow_the_heavy_vectors():
    # x stays, y turns 0.4 rad about z: no rotation does both; the weights decide
    src = np.array([[1.0, 0, 0], [0, 1.0, 0]])
    dst = np.array([[1.0, 0, 0], [-np.sin(0.4), np.cos(0.4), 0]])
    heavy_first = best_fit_rotation(src, dst, np.array([1e6, 1.0]))
    np.testing.assert_allclose(heavy_first @ src[0], dst[0], atol=1e-5)
    heavy_second = best_fit_rotation(src, dst, np.array([1.0, 1e6]))
    np.testing.assert_allclose(heavy_second @ src[1], dst[1], atol=1e-5)
    halfway = quat_to_axis_angle(matrix_to_quat(best_fit_rotation(src, dst)))  # equal weights
    np.testing.assert_allclose(halfway, [0, 0, 0.2], atol=1e-9)
