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
- Euler angles (`euler_to_matrix`, `matrix_to_euler`): the order string names the axes in the
  order they are multiplied, R = R_{order[0]}(a0) R_{order[1]}(a1) R_{order[2]}(a2), i.e.
  intrinsic rotations about the moving axes. This is the BVH channel order ("Zrotation Xrotation
  Yrotation" is "ZXY") and scipy's upper-case orders; Blender names the same rotation by the
  reversed string.

All functions take torch tensors or numpy arrays with any leading batch shape; numpy in gives
numpy out (computed in float64), torch in gives torch out (same dtype and device).
"""

from __future__ import annotations

import functools

import numpy as np
import torch

__all__ = [
    "as_tensor_fn",
    "qmul",
    "qrot",
    "qrot_many",
    "qinv",
    "qnormalize",
    "qbetween",
    "qfix",
    "quat_to_matrix",
    "matrix_to_quat",
    "matrix_to_cont6d",
    "cont6d_to_matrix",
    "quat_to_cont6d",
    "cont6d_to_quat",
    "axis_angle_to_quat",
    "quat_to_axis_angle",
    "yaw_quat",
    "qslerp",
    "euler_to_matrix",
    "matrix_to_euler",
    "unwrap_euler",
    "best_fit_rotation",
]

_EPS = 1e-12


def as_tensor_fn(fn):
    """Let a torch function accept numpy arrays: numpy in -> float64 torch -> numpy out."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        if not any(isinstance(a, np.ndarray) for a in args):
            return fn(*args, **kwargs)
        targs = [
            torch.from_numpy(np.asarray(a, dtype=np.float64)) if isinstance(a, np.ndarray) else a
            for a in args
        ]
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
def qrot_many(q: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Rotate (..., J, 3) vectors by one (..., 4) unit quaternion each group of J: `qrot(q[...,
    None, :], v)` computed as one matrix product per quaternion (several times faster than the
    cross-product form when J is large, equal to rounding)."""
    _check_last(q, 4, "qrot_many q")
    _check_last(v, 3, "qrot_many v")
    return v @ quat_to_matrix(q).transpose(-1, -2)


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
    to a, so the result is always a valid rotation. "Opposite" is decided relative to the
    rounding of the dtype (|q| below 1e-9 |a||b| in float64, 64 eps |a||b| in float32, where the
    rounding of a·b alone is about 1e-7 |a||b|).
    """
    _check_last(a, 3, "qbetween a")
    _check_last(b, 3, "qbetween b")
    a, b = torch.broadcast_tensors(a, b)
    scale = a.norm(dim=-1, keepdim=True) * b.norm(dim=-1, keepdim=True)
    q = torch.cat((scale + (a * b).sum(-1, keepdim=True), torch.linalg.cross(a, b, dim=-1)), -1)
    norm = q.norm(dim=-1, keepdim=True)
    tolerance = max(1e-9, 64 * torch.finfo(q.dtype).eps)
    degenerate = norm <= tolerance * scale.clamp_min(_EPS)
    if degenerate.any():
        # axis perpendicular to a: a × e, with e the basis vector least aligned with a
        basis = torch.eye(3, dtype=a.dtype, device=a.device)
        e = basis[a.abs().argmin(dim=-1)]
        axis = torch.linalg.cross(a, e, dim=-1)
        axis = axis / axis.norm(dim=-1, keepdim=True).clamp_min(_EPS)
        flip = torch.cat((torch.zeros_like(scale), axis), dim=-1)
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
        1 - s * (y * y + z * z),
        s * (x * y - z * w),
        s * (x * z + y * w),
        s * (x * y + z * w),
        1 - s * (x * x + z * z),
        s * (y * z - x * w),
        s * (x * z - y * w),
        s * (y * z + x * w),
        1 - s * (x * x + y * y),
    )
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


# --- interpolation, Euler angles, best-fit rotations ----------------------------------------------
@as_tensor_fn
def qslerp(q0: torch.Tensor, q1: torch.Tensor, t) -> torch.Tensor:
    """Spherical linear interpolation from q0 (t = 0) to q1 (t = 1) along the shorter arc.

    Args:
        q0, q1: (..., 4) unit quaternions (broadcasting).
        t: a float or a (...) tensor of fractions (broadcasting against the batch shape).
    Returns:
        (..., 4) unit quaternions; constant angular velocity in t.
    """
    _check_last(q0, 4, "qslerp q0")
    _check_last(q1, 4, "qslerp q1")
    t = torch.as_tensor(t, dtype=q0.dtype, device=q0.device)[..., None]
    dot = (q0 * q1).sum(-1, keepdim=True)
    q1 = torch.where(dot < 0, -q1, q1)  # q and -q are the same rotation: take the short way
    dot = dot.abs().clamp(max=1.0)
    theta = torch.acos(dot)
    sin = torch.sin(theta)
    small = sin < 1e-6  # nearly equal: the linear blend is exact to second order
    safe = torch.where(small, torch.ones_like(sin), sin)
    w0 = torch.where(small, 1 - t, torch.sin((1 - t) * theta) / safe)
    w1 = torch.where(small, t, torch.sin(t * theta) / safe)
    return qnormalize(w0 * q0 + w1 * q1)


def _euler_axes(order: str, *, tait_bryan: bool) -> tuple[int, ...]:
    axes = tuple("XYZ".find(c) for c in str(order).upper())
    ok = len(axes) >= 1 and -1 not in axes
    if tait_bryan:
        ok = ok and len(axes) == 3 and len(set(axes)) == 3
    if not ok:
        kind = "three different axes, e.g. 'ZXY'" if tait_bryan else "axes from 'XYZ', e.g. 'ZXY'"
        raise ValueError(f"Euler order {order!r}: expected {kind}")
    return axes


def _axis_matrix(axis: int, angle: torch.Tensor) -> torch.Tensor:
    """(...,) angles -> (..., 3, 3) rotations about one coordinate axis."""
    c, s = torch.cos(angle), torch.sin(angle)
    one, zero = torch.ones_like(angle), torch.zeros_like(angle)
    if axis == 0:
        rows = (one, zero, zero, zero, c, -s, zero, s, c)
    elif axis == 1:
        rows = (c, zero, s, zero, one, zero, -s, zero, c)
    else:
        rows = (c, -s, zero, s, c, zero, zero, zero, one)
    return torch.stack(rows, dim=-1).reshape(*angle.shape, 3, 3)


@as_tensor_fn
def euler_to_matrix(angles: torch.Tensor, order: str) -> torch.Tensor:
    """(..., n) Euler angles in radians -> (..., 3, 3), R = R_{order[0]}(a0) ... R_{order[n-1]}.

    `order` is any string of n axes from "XYZ" ("ZXY", "XZ", "Y", even "ZXZ"), matching the
    angles' last dimension; see the module docstring for the convention.
    """
    axes = _euler_axes(order, tait_bryan=False)
    _check_last(angles, len(axes), f"euler_to_matrix order {order!r}")
    out = _axis_matrix(axes[0], angles[..., 0])
    for k, axis in enumerate(axes[1:], start=1):
        out = out @ _axis_matrix(axis, angles[..., k])
    return out


@as_tensor_fn
def matrix_to_euler(m: torch.Tensor, order: str) -> torch.Tensor:
    """(..., 3, 3) rotations -> (..., 3) Euler angles in radians for a Tait-Bryan order.

    The inverse of `euler_to_matrix` for the six orders with three different axes ("XYZ",
    "ZXY", ...). Returns the principal solution: the middle angle in [-π/2, π/2], the others in
    (-π, π]. At gimbal lock (middle angle ±π/2) only a0 ± a2 is defined; a2 is set to 0 there.
    Use `unwrap_euler` to make a sequence continuous in time.
    """
    if m.shape[-2:] != (3, 3):
        raise ValueError(f"matrix_to_euler: expected (..., 3, 3), got {tuple(m.shape)}")
    i, j, k = _euler_axes(order, tait_bryan=True)
    # +1 for the cyclic orders (XYZ, YZX, ZXY), -1 for the others
    s = 1.0 if (j - i) % 3 == 1 else -1.0
    r_ik, r_jk, r_kk = m[..., i, k], m[..., j, k], m[..., k, k]
    r_ij, r_ii = m[..., i, j], m[..., i, i]
    cos_b = torch.sqrt(r_ii * r_ii + r_ij * r_ij)
    b = torch.atan2(s * r_ik, cos_b)
    locked = cos_b < 1e3 * torch.finfo(m.dtype).eps
    a = torch.where(
        locked, torch.atan2(s * m[..., k, j], m[..., j, j]), torch.atan2(-s * r_jk, r_kk)
    )
    c = torch.where(locked, torch.zeros_like(b), torch.atan2(-s * r_ij, r_ii))
    return torch.stack((a, b, c), dim=-1)


@as_tensor_fn
def unwrap_euler(angles: torch.Tensor, dim: int = -2) -> torch.Tensor:
    """Make a sequence of Tait-Bryan angle triples continuous along a time dimension.

    Every rotation has two Tait-Bryan triples, (a, b, c) and (a + π, π - b, c + π), each up to
    multiples of 2π per angle (for any order of three different axes). Frame by frame, this picks
    the one nearest the previous frame's, so a turn through ±180° or a pass near gimbal lock
    gives no 360° spin. Sequential over time (a loop over frames, vectorised over the rest).
    A frame exactly at gimbal lock keeps `matrix_to_euler`'s split of a0 ± a2 (a2 = 0), which
    can differ from its neighbours' split: the rotation is right, the curve has a one-frame
    blip (such frames have measure zero in real data).

    Args:
        angles: (..., T, ..., 3) radians; `dim` indexes T (default: the dimension before last).
    Returns:
        The same shape; each frame the same rotation as the input's.
    """
    _check_last(angles, 3, "unwrap_euler")
    x = angles.movedim(dim, 0)
    if x.shape[0] == 0:
        return angles.clone()
    two_pi = 2 * torch.pi
    flip = x.new_tensor([torch.pi, torch.pi, torch.pi])
    sign = x.new_tensor([1.0, -1.0, 1.0])
    out = [x[0]]
    prev = x[0]
    for cur in x[1:]:
        best, best_dist = None, None
        for cand in (cur, flip + sign * cur):
            cand = cand - two_pi * torch.round((cand - prev) / two_pi)
            dist = ((cand - prev) ** 2).sum(-1, keepdim=True)
            if best is None:
                best, best_dist = cand, dist
            else:
                best = torch.where(dist < best_dist, cand, best)
        out.append(best)
        prev = best
    return torch.stack(out, dim=0).movedim(0, dim)


@as_tensor_fn
def best_fit_rotation(src: torch.Tensor, dst: torch.Tensor, weights=None) -> torch.Tensor:
    """The rotation R minimising sum_i w_i |R src_i - dst_i|² (Kabsch / Wahba's problem).

    Args:
        src, dst: (..., N, 3) vectors (broadcasting), N >= 2 not all parallel for a unique answer.
        weights: optional (N,) or (..., N) non-negative weights.
    Returns:
        (..., 3, 3) proper rotations (det +1).
    """
    _check_last(src, 3, "best_fit_rotation src")
    _check_last(dst, 3, "best_fit_rotation dst")
    src, dst = torch.broadcast_tensors(src, dst)
    if weights is not None:
        w = torch.as_tensor(weights, dtype=src.dtype, device=src.device)
        dst = dst * w[..., None]
    h = dst.transpose(-1, -2) @ src  # (..., 3, 3) = sum_i w_i dst_i src_i^T
    u, _, vt = torch.linalg.svd(h)
    det = torch.linalg.det(u @ vt)
    d = torch.ones_like(h[..., 0])
    d[..., 2] = torch.sign(det) + (det == 0).to(det.dtype)
    return (u * d[..., None, :]) @ vt
