"""Quaternions, rotation matrices and the continuous 6-D rotation representation.

Glossary of conventions (the ones HumanML3D's `common/quaternion.py` uses, so that features
computed here are bit-compatible with the released data):

- A quaternion is stored as (w, x, y, z), scalar first, in the last dimension: shape (..., 4).
- `qmul(q, r)` is the Hamilton product q ⊗ r: applying `qmul(q, r)` to a vector applies r first,
  then q.
- `qrot(q, v)` rotates vector v by unit quaternion q, i.e. q v q*.
- `qinv(q)` is the conjugate (w, -x, -y, -z); it is the inverse only for unit quaternions.
- `qbetween(a, b)` is the shortest-arc rotation taking direction a onto direction b; its w is
  always >= 0. For exactly opposite directions we return a 180° turn about an axis perpendicular
  to a (HumanML3D's formula divides by zero there).
- Rotation matrices act on column vectors: v' = R v, shape (..., 3, 3).
- The 6-D representation (Zhou et al., CVPR 2019, "On the Continuity of Rotation
  Representations") is the first two *columns* of R concatenated: (R00, R10, R20, R01, R11, R21).
  `cont6d_to_matrix` orthonormalises with Gram-Schmidt: x = normalise(a), z = normalise(x × b),
  y = z × x, R = [x y z].
- World frame: Y up; yaw is a rotation about +Y.

All functions take torch tensors or numpy arrays with any leading batch shape; numpy in gives
numpy out (computed in float64), torch in gives torch out (same dtype and device).
"""

from __future__ import annotations

import functools

import numpy as np
import torch

__all__ = [
    "as_tensor_fn", "qmul", "qrot", "qinv", "qnormalize", "qbetween", "qfix", "quat_to_matrix",
    "matrix_to_quat", "matrix_to_cont6d", "cont6d_to_matrix", "quat_to_cont6d", "cont6d_to_quat",
    "axis_angle_to_quat", "quat_to_axis_angle", "yaw_quat",
]  # fmt: skip

_EPS = 1e-12


def as_tensor_fn(fn):
    """Let a torch function accept numpy arrays: numpy in -> float64 torch -> numpy out."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        if not any(isinstance(a, np.ndarray) for a in args):
            return fn(*args, **kwargs)
        targs = [torch.from_numpy(np.asarray(a, dtype=np.float64)) if isinstance(a, np.ndarray)
                 else a for a in args]  # fmt: skip
        out = fn(*targs, **kwargs)
        if isinstance(out, tuple):
            return tuple(o.numpy() if isinstance(o, torch.Tensor) else o for o in out)
        return out.numpy()

    return wrapper


def _check_last(x: torch.Tensor, size: int, what: str) -> None:
    if x.shape[-1] != size:
        raise ValueError(f"{what}: expected last dimension {size}, got shape {tuple(x.shape)}")


@as_tensor_fn
def qnormalize(q: torch.Tensor) -> torch.Tensor:
    """(..., 4) -> unit quaternions."""
    return q / q.norm(dim=-1, keepdim=True).clamp_min(_EPS)


@as_tensor_fn
def qmul(q: torch.Tensor, r: torch.Tensor) -> torch.Tensor:
    """Hamilton product q ⊗ r of (..., 4) quaternions (broadcasting)."""
    _check_last(q, 4, "qmul q")
    _check_last(r, 4, "qmul r")
    w1, x1, y1, z1 = q.unbind(-1)
    w2, x2, y2, z2 = r.unbind(-1)
    return torch.stack(
        (
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ),
        dim=-1,
    )


@as_tensor_fn
def qrot(q: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Rotate (..., 3) vectors by (..., 4) unit quaternions (broadcasting): q v q*."""
    _check_last(q, 4, "qrot q")
    _check_last(v, 3, "qrot v")
    shape = torch.broadcast_shapes(q.shape[:-1], v.shape[:-1])
    q = q.expand(*shape, 4)
    v = v.expand(*shape, 3)
    w, u = q[..., :1], q[..., 1:]
    uv = torch.linalg.cross(u, v, dim=-1)
    uuv = torch.linalg.cross(u, uv, dim=-1)
    return v + 2 * (w * uv + uuv)


@as_tensor_fn
def qinv(q: torch.Tensor) -> torch.Tensor:
    """Conjugate (w, -x, -y, -z): the inverse of a unit quaternion."""
    _check_last(q, 4, "qinv")
    return q * q.new_tensor([1.0, -1.0, -1.0, -1.0])


@as_tensor_fn
def qbetween(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Shortest-arc unit quaternion rotating direction a onto direction b, (..., 3) -> (..., 4).

    Same formula as HumanML3D (w = |a||b| + a·b, xyz = a × b, normalised), so w >= 0. Where a
    and b are opposite the formula is 0/0; there we rotate by 180° about an axis perpendicular
    to a, so the result is always a valid rotation.
    """
    _check_last(a, 3, "qbetween a")
    _check_last(b, 3, "qbetween b")
    a, b = torch.broadcast_tensors(a, b)
    cross = torch.linalg.cross(a, b, dim=-1)
    w = (a.norm(dim=-1) * b.norm(dim=-1) + (a * b).sum(-1)).unsqueeze(-1)
    q = torch.cat((w, cross), dim=-1)
    norm = q.norm(dim=-1, keepdim=True)
    scale = a.norm(dim=-1, keepdim=True) * b.norm(dim=-1, keepdim=True)
    degenerate = norm <= 1e-9 * scale.clamp_min(_EPS)
    if degenerate.any():
        # axis perpendicular to a: a × e, with e the basis vector least aligned with a
        basis = torch.eye(3, dtype=a.dtype, device=a.device)
        e = basis[a.abs().argmin(dim=-1)]
        axis = torch.linalg.cross(a, e, dim=-1)
        axis = axis / axis.norm(dim=-1, keepdim=True).clamp_min(_EPS)
        flip = torch.cat((torch.zeros_like(w), axis), dim=-1)
        q = torch.where(degenerate, flip, q)
        norm = q.norm(dim=-1, keepdim=True)
    return q / norm.clamp_min(_EPS)


@as_tensor_fn
def qfix(q: torch.Tensor, dim: int = -2) -> torch.Tensor:
    """Flip signs along a time dimension so consecutive quaternions have a positive dot product.

    q and -q are the same rotation; this makes a sequence continuous (e.g. for interpolation).
    Args:
        q: (..., T, ..., 4); `dim` indexes T (default: the dimension before the last).
    """
    q = q.movedim(dim, 0)
    dots = (q[1:] * q[:-1]).sum(-1)
    flips = torch.cumsum((dots < 0).to(torch.int64), dim=0) % 2
    signs = torch.cat((torch.zeros_like(flips[:1]), flips), dim=0)
    out = torch.where(signs.unsqueeze(-1).bool(), -q, q)
    return out.movedim(0, dim)


@as_tensor_fn
def quat_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """(..., 4) quaternions (any norm) -> (..., 3, 3) rotation matrices (s = 2 / |q|²)."""
    _check_last(q, 4, "quat_to_matrix")
    w, x, y, z = q.unbind(-1)
    s = 2.0 / (q * q).sum(-1).clamp_min(_EPS)
    rows = (
        1 - s * (y * y + z * z), s * (x * y - z * w), s * (x * z + y * w),
        s * (x * y + z * w), 1 - s * (x * x + z * z), s * (y * z - x * w),
        s * (x * z - y * w), s * (y * z + x * w), 1 - s * (x * x + y * y),
    )  # fmt: skip
    return torch.stack(rows, dim=-1).reshape(*q.shape[:-1], 3, 3)


@as_tensor_fn
def matrix_to_quat(m: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) rotation matrices -> (..., 4) unit quaternions with w >= 0.

    Uses the numerically stable branch on the largest of (w, x, y, z) (Shepperd's method).
    """
    if m.shape[-2:] != (3, 3):
        raise ValueError(f"matrix_to_quat: expected (..., 3, 3), got {tuple(m.shape)}")
    m00, m01, m02 = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    m10, m11, m12 = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    m20, m21, m22 = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    # 4 * (w², x², y², z²)
    sq = torch.stack(
        (1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22),
        dim=-1,
    ).clamp_min(0.0)
    # candidate quaternions, each accurate where its own component is the largest
    cands = torch.stack(
        (
            torch.stack((sq[..., 0], m21 - m12, m02 - m20, m10 - m01), -1),
            torch.stack((m21 - m12, sq[..., 1], m10 + m01, m02 + m20), -1),
            torch.stack((m02 - m20, m10 + m01, sq[..., 2], m12 + m21), -1),
            torch.stack((m10 - m01, m20 + m02, m21 + m12, sq[..., 3]), -1),
        ),
        dim=-2,
    )
    best = sq.argmax(dim=-1)
    q = torch.gather(cands, -2, best[..., None, None].expand(*best.shape, 1, 4)).squeeze(-2)
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(_EPS)
    return torch.where(q[..., :1] < 0, -q, q)


@as_tensor_fn
def matrix_to_cont6d(m: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) -> (..., 6): the first two columns, (R00, R10, R20, R01, R11, R21)."""
    return torch.cat((m[..., :, 0], m[..., :, 1]), dim=-1)


@as_tensor_fn
def cont6d_to_matrix(c: torch.Tensor) -> torch.Tensor:
    """(..., 6) -> (..., 3, 3) by Gram-Schmidt; any non-degenerate 6-vector gives a rotation."""
    _check_last(c, 6, "cont6d_to_matrix")
    x = c[..., 0:3]
    x = x / x.norm(dim=-1, keepdim=True).clamp_min(_EPS)
    z = torch.linalg.cross(x, c[..., 3:6], dim=-1)
    z = z / z.norm(dim=-1, keepdim=True).clamp_min(_EPS)
    y = torch.linalg.cross(z, x, dim=-1)
    return torch.stack((x, y, z), dim=-1)


@as_tensor_fn
def quat_to_cont6d(q: torch.Tensor) -> torch.Tensor:
    """(..., 4) -> (..., 6)."""
    return matrix_to_cont6d(quat_to_matrix(q))


@as_tensor_fn
def cont6d_to_quat(c: torch.Tensor) -> torch.Tensor:
    """(..., 6) -> (..., 4) with w >= 0."""
    return matrix_to_quat(cont6d_to_matrix(c))


@as_tensor_fn
def axis_angle_to_quat(aa: torch.Tensor) -> torch.Tensor:
    """(..., 3) axis-angle (axis times angle in radians) -> (..., 4)."""
    _check_last(aa, 3, "axis_angle_to_quat")
    angle = aa.norm(dim=-1, keepdim=True)
    half = 0.5 * angle
    # sin(half)/angle, with its limit 1/2 at angle -> 0
    small = angle < 1e-8
    k = torch.where(small, 0.5 - angle**2 / 48, torch.sin(half) / angle.clamp_min(1e-8))
    return torch.cat((torch.cos(half), aa * k), dim=-1)


@as_tensor_fn
def quat_to_axis_angle(q: torch.Tensor) -> torch.Tensor:
    """(..., 4) unit quaternions -> (..., 3) axis-angle with angle in [0, π]."""
    _check_last(q, 4, "quat_to_axis_angle")
    q = torch.where(q[..., :1] < 0, -q, q)
    v = q[..., 1:]
    s = v.norm(dim=-1, keepdim=True)
    angle = 2 * torch.atan2(s, q[..., :1])
    k = torch.where(s < 1e-8, 2.0 + angle**2 / 12, angle / s.clamp_min(1e-8))
    return v * k


@as_tensor_fn
def yaw_quat(angle: torch.Tensor) -> torch.Tensor:
    """(...,) yaw angles in radians (rotation about +Y, right-handed) -> (..., 4)."""
    half = 0.5 * angle
    zero = torch.zeros_like(half)
    return torch.stack((torch.cos(half), zero, torch.sin(half), zero), dim=-1)
