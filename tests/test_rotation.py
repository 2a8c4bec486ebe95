"""Rotation conversions invert each other and follow the documented conventions."""

import numpy as np
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from dcmotion.motion.rotation import (
    axis_angle_to_quat,
    cont6d_to_matrix,
    cont6d_to_quat,
    matrix_to_cont6d,
    matrix_to_quat,
    qbetween,
    qfix,
    qinv,
    qmul,
    qnormalize,
    qrot,
    qrot_many,
    quat_to_axis_angle,
    quat_to_cont6d,
    quat_to_matrix,
    yaw_quat,
)

finite = st.floats(-1.0, 1.0, allow_nan=False, width=64)
quats = arrays(np.float64, (16, 4), elements=finite).filter(
    lambda q: (np.linalg.norm(q, axis=-1) > 0.1).all()
)
vecs = arrays(np.float64, (16, 3), elements=finite).filter(
    lambda v: (np.linalg.norm(v, axis=-1) > 0.1).all()
)


def unit(q):
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def same_rotation(q1, q2, atol=1e-9):
    return np.allclose(np.abs((unit(q1) * unit(q2)).sum(-1)), 1.0, atol=atol)


@settings(max_examples=50, deadline=None)
@given(quats)
def test_quat_matrix_round_trip(q):
    q = unit(q)
    m = quat_to_matrix(q)
    assert np.allclose(m @ np.swapaxes(m, -1, -2), np.eye(3), atol=1e-9)
    assert np.allclose(np.linalg.det(m), 1.0, atol=1e-9)
    assert same_rotation(matrix_to_quat(m), q)
    assert (matrix_to_quat(m)[..., 0] >= 0).all()


@settings(max_examples=50, deadline=None)
@given(quats)
def test_cont6d_round_trip(q):
    q = unit(q)
    c = quat_to_cont6d(q)
    assert np.allclose(cont6d_to_matrix(c), quat_to_matrix(q), atol=1e-9)
    assert same_rotation(cont6d_to_quat(c), q)
    # the 6-D vector is the first two columns
    m = quat_to_matrix(q)
    assert np.allclose(c, np.concatenate([m[..., :, 0], m[..., :, 1]], -1))


@settings(max_examples=50, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_any_6d_vector_gives_a_rotation(seed):
    c = np.random.default_rng(seed).normal(size=(64, 6))
    keep = (np.linalg.norm(np.cross(c[:, :3], c[:, 3:]), axis=-1) > 1e-3) & (
        np.linalg.norm(c[:, :3], axis=-1) > 1e-3
    )
    c = c[keep]
    m = cont6d_to_matrix(c)
    assert np.allclose(m @ np.swapaxes(m, -1, -2), np.eye(3), atol=1e-9)
    assert np.allclose(np.linalg.det(m), 1.0, atol=1e-9)
    # idempotent on its own output
    assert np.allclose(cont6d_to_matrix(matrix_to_cont6d(m)), m, atol=1e-9)


@settings(max_examples=50, deadline=None)
@given(quats, quats, vecs)
def test_qmul_composes_rotations(q, r, v):
    q, r = unit(q), unit(r)
    assert np.allclose(qrot(qmul(q, r), v), qrot(q, qrot(r, v)), atol=1e-9)
    assert np.allclose(quat_to_matrix(qmul(q, r)), quat_to_matrix(q) @ quat_to_matrix(r), atol=1e-9)
    assert np.allclose(qrot(qinv(q), qrot(q, v)), v, atol=1e-9)
    assert np.allclose(qrot(q, v), (quat_to_matrix(q) @ v[..., None])[..., 0], atol=1e-9)


@settings(max_examples=50, deadline=None)
@given(vecs, vecs)
def test_qbetween_maps_a_onto_b(a, b):
    q = qbetween(a, b)
    assert (q[..., 0] >= -1e-12).all()
    rotated = qrot(q, a)
    assert np.allclose(unit(rotated), unit(b), atol=1e-7)


def test_qbetween_opposite_directions_is_a_half_turn():
    a = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.3, 0.4, 0.5]])
    q = qbetween(a, -a)
    assert np.isfinite(q).all()
    assert np.allclose(qrot(q, a), -a, atol=1e-12)


def test_qbetween_opposite_directions_in_float32_is_a_half_turn():
    """In float32 a·b of opposite vectors rounds to about 1e-7 |a||b|, far above float64's
    tolerance: the degenerate case is still found, and near-opposite ones stay accurate."""
    a = torch.tensor([[0.3, 0.4, 0.5], [0.1, -0.7, 0.2], [1e-3, 2.0, -0.37]])
    for b in (-a, -1.7 * a, -a + 1e-7):
        q = qbetween(a, b)
        assert q.dtype == torch.float32
        turned = qrot(q, a) / a.norm(dim=-1, keepdim=True)
        torch.testing.assert_close(turned, b / b.norm(dim=-1, keepdim=True), atol=1e-6, rtol=0)


@settings(max_examples=50, deadline=None)
@given(arrays(np.float64, (16, 3), elements=st.floats(-3.0, 3.0, width=64)))
def test_axis_angle_round_trip(aa):
    q = axis_angle_to_quat(aa)
    assert np.allclose(np.linalg.norm(q, axis=-1), 1.0)
    assert same_rotation(axis_angle_to_quat(quat_to_axis_angle(q)), q)


def test_known_answers():
    # 90° about +Y takes +Z to +X (right-handed, Y up)
    q = yaw_quat(np.array(np.pi / 2))
    assert np.allclose(qrot(q, np.array([0.0, 0.0, 1.0])), [1.0, 0.0, 0.0])
    assert np.allclose(q, [np.cos(np.pi / 4), 0, np.sin(np.pi / 4), 0])
    assert np.allclose(axis_angle_to_quat(np.array([0.0, np.pi / 2, 0.0])), q)
    assert np.allclose(quat_to_matrix(q), [[0, 0, 1], [0, 1, 0], [-1, 0, 0]], atol=1e-12)


def test_qfix_makes_sequences_continuous():
    rng = np.random.default_rng(0)
    q = unit(rng.normal(size=(50, 3, 4)) * 0.05 + np.array([1.0, 0, 0, 0]))
    flips = rng.random((50, 3)) < 0.5
    flipped = np.where(flips[..., None], -q, q)
    fixed = qfix(flipped, dim=0)
    assert ((fixed[1:] * fixed[:-1]).sum(-1) > 0).all()
    assert same_rotation(fixed.reshape(-1, 4), q.reshape(-1, 4))


def test_torch_dtype_and_device_preserved():
    q = torch.randn(5, 4, dtype=torch.float32)
    out = quat_to_matrix(q)
    assert isinstance(out, torch.Tensor) and out.dtype == torch.float32
    assert isinstance(quat_to_matrix(q.numpy()), np.ndarray)


def test_qrot_many_equals_qrot_broadcast_over_the_group():
    """One quaternion per frame applied to every joint: the matrix form equals qrot."""
    g = torch.Generator().manual_seed(5)
    q = qnormalize(torch.randn(3, 7, 4, generator=g, dtype=torch.float64))
    v = torch.randn(3, 7, 22, 3, generator=g, dtype=torch.float64)
    assert torch.allclose(qrot_many(q, v), qrot(q[..., None, :], v), atol=1e-12)
    one = q[:, :1]  # one quaternion for a whole clip, broadcast over its frames
    assert torch.allclose(qrot_many(one, v), qrot(one[..., None, :], v), atol=1e-12)
