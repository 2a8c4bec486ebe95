"""Joint positions <-> HumanML3D's redundant features (263-d t2m, 251-d kit).

`joints_to_features` is HumanML3D's `process_file` (motion_process.py) as a pure, batched
function; `features_to_joints` is its `recover_from_ric`. The quirks of the released data are
kept on purpose so that features computed here match HumanML3D's (docs/representation.md lists
them); the one that breaks recovery, the yaw-velocity sign flip at ±180° (Q5), can be turned off
with `fix_heading_wrap=True`, which dcmotion's own dataset builders use.

Shapes: joints (..., T, J, 3) in the skeleton's units (metres for t2m); features (..., T', F).
Both functions accept numpy arrays (float32 computed in float32, as HumanML3D's own processing
is, which reproduces the released features to the same bounds as float64; every other dtype in
float64; returned in the input's float dtype) or torch tensors (computed and returned in their
dtype and device).
"""

from __future__ import annotations

import warnings

import numpy as np
import torch

from dcmotion.motion.errors import MotionShapeError
from dcmotion.motion.kinematics import (
    facing_direction,
    forward_kinematics,
    inverse_kinematics,
    root_heading,
    set_bone_lengths,
)
from dcmotion.motion.layout import feature_layout
from dcmotion.motion.rotation import (
    cont6d_to_quat,
    qbetween,
    qinv,
    qmul,
    qrot,
    qrot_many,
    quat_to_cont6d,
    yaw_quat,
)
from dcmotion.motion.skeleton import Skeleton, get_skeleton

__all__ = [
    "MotionShapeError",
    "HeadingWrapWarning",
    "canonicalize_joints",
    "joints_to_features",
    "features_to_joints",
    "features_to_root",
    "heading_wrap_frames",
    "rigid_features",
]

#: Heading smoothing of HumanML3D's IK, in frames (gaussian sigma).
HEADING_SMOOTH_SIGMA = 20.0
#: Frames of a float64 batch `joints_to_features` converts at once (a float32 batch: twice as
#: many, the same bytes): clips are independent, and pieces of about this size keep the
#: per-joint intermediates in the CPU cache (larger batches run slower per frame;
#: benchmarks/bench_motion.py).
CONVERT_FRAMES = 8192


class HeadingWrapWarning(UserWarning):
    """The facing yaw crosses ±180°, where HumanML3D's yaw velocity flips sign (quirk Q5)."""


# --- input handling ------------------------------------------------------------------------------
def _to_tensor(x, name: str) -> tuple[torch.Tensor, object]:
    """Return (float tensor, restore) where restore(out) converts back to the input's kind:
    torch as given (integers as float64), numpy float32 as float32, other numpy as float64."""
    if isinstance(x, torch.Tensor):
        if not x.is_floating_point():
            x = x.double()
        return x, lambda out: out
    arr = np.asarray(x)
    if not np.issubdtype(arr.dtype, np.number):
        raise MotionShapeError(f"{name}: expected a numeric array, got dtype {arr.dtype}")
    out_dtype = arr.dtype if np.issubdtype(arr.dtype, np.floating) else np.dtype(np.float32)
    work = np.float32 if arr.dtype == np.float32 else np.float64
    return torch.from_numpy(arr.astype(work)), lambda out: out.numpy().astype(out_dtype)


def _check_finite(x: torch.Tensor, name: str) -> None:
    if not torch.isfinite(x).all():
        bad = (~torch.isfinite(x)).nonzero()[0].tolist()
        raise MotionShapeError(f"{name}: contains NaN or Inf (first at index {tuple(bad)})")


def _check_joints(joints: torch.Tensor, skel: Skeleton, min_frames: int) -> None:
    if joints.ndim < 3 or joints.shape[-1] != 3 or joints.shape[-2] != skel.num_joints:
        raise MotionShapeError(
            f"joints: expected shape (..., T, {skel.num_joints}, 3) for skeleton {skel.name!r}, "
            f"got {tuple(joints.shape)}"
        )
    if joints.shape[-3] < min_frames:
        raise MotionShapeError(
            f"joints: motion has {joints.shape[-3]} frames, at least {min_frames} are needed"
        )
    _check_finite(joints, "joints")


def _check_features(features: torch.Tensor, skel: Skeleton) -> None:
    dim = feature_layout(skel).dim
    if features.ndim < 2 or features.shape[-1] != dim:
        other = {feature_layout(s).dim: s for s in ("t2m", "kit")}.get(features.shape[-1])
        hint = f" (that is the {other!r} size)" if other and other != skel.name else ""
        raise MotionShapeError(
            f"features: expected shape (..., T, {dim}) for skeleton {skel.name!r}, got "
            f"{tuple(features.shape)}{hint}"
        )
    if features.shape[-2] < 1:
        raise MotionShapeError("features: motion has 0 frames")
    _check_finite(features, "features")


# --- joints -> features --------------------------------------------------------------------------
def _canonicalize(joints: torch.Tensor, skel: Skeleton) -> torch.Tensor:
    joints = set_bone_lengths(joints, skel)
    # floor: lowest point of the whole clip at y = 0
    floor = joints[..., 1].amin(dim=(-1, -2), keepdim=True)
    joints = joints - torch.stack((torch.zeros_like(floor), floor, torch.zeros_like(floor)), dim=-1)
    # frame-0 root at the origin of the XZ plane
    origin = joints[..., :1, :1, :].clone()
    origin[..., 1] = 0.0
    joints = joints - origin
    # face +Z at frame 0 (true hip order here, unlike the IK heading)
    forward = facing_direction(joints[..., 0, :, :], skel.face_joints)
    forward = forward / forward.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    target = torch.zeros_like(forward)
    target[..., 2] = 1.0
    quat = qbetween(forward, target)  # (..., 4)
    return qrot_many(quat[..., None, :], joints)


def canonicalize_joints(joints, skeleton: str | Skeleton = "t2m"):
    """HumanML3D's canonical frame: target bone lengths, on the floor, at the origin, facing +Z.

    Args:
        joints: (..., T, J, 3).
    Returns:
        (..., T, J, 3), the global positions from which the features are computed.
    """
    skel = get_skeleton(skeleton)
    x, restore = _to_tensor(joints, "joints")
    _check_joints(x, skel, min_frames=1)
    return restore(_canonicalize(x, skel))


def heading_wrap_frames(features, skeleton: str | Skeleton = "t2m") -> list:
    """Rows where the stored yaw velocity looks sign-flipped by the ±180° quirk (Q5).

    Heuristic for released data: a yaw velocity whose magnitude exceeds 1 rad/frame is not a
    human turn. Returns the indices along the time axis (flattened over the batch).
    """
    skel = get_skeleton(skeleton)
    x, _ = _to_tensor(features, "features")
    _check_features(x, skel)
    vel = x[..., feature_layout(skel)["root_rot_velocity"]].squeeze(-1)
    return sorted(set((vel.abs() > 1.0).nonzero()[:, -1].tolist()))


def joints_to_features(joints, skeleton: str | Skeleton = "t2m", *, fix_heading_wrap: bool = False):
    """Joint positions -> HumanML3D features, as HumanML3D's `process_file` computes them.

    Steps: retarget to the target bone lengths, put on the floor, move frame-0 root to the XZ
    origin, rotate so the body faces +Z at frame 0, then per frame: foot contacts, the smoothed
    IK root heading, swing-only 6-D local rotations, root velocities, root-relative positions
    (ric) and local velocities.

    Args:
        joints: (..., T, J, 3) positions in the skeleton's units (metres for t2m), Y up, T >= 2.
        skeleton: `"t2m"` (J = 22 -> F = 263) or `"kit"` (J = 21 -> F = 251).
        fix_heading_wrap: HumanML3D takes arcsin of the y component of the frame-to-frame root
            rotation without making its w positive, so at a frame where the heading crosses
            ±180° the yaw velocity has the wrong sign and everything recovered after it is
            rotated (quirk Q5). False keeps the released data's behaviour (and warns when it
            happens); True makes the rotation's w positive first, so recovery stays exact.
    Returns:
        (..., T - 1, F) features; the last frame survives only through the velocities.
    """
    skel = get_skeleton(skeleton)
    x, restore = _to_tensor(joints, "joints")
    _check_joints(x, skel, min_frames=2)
    lead, (frames, num_joints) = x.shape[:-3], x.shape[-3:-1]
    flat = x.reshape(-1, frames, num_joints, 3)
    budget = CONVERT_FRAMES * 8 // x.element_size()  # frames of this dtype per piece
    per = max(1, budget // frames)  # clips per piece
    pieces = [
        _joints_to_features(flat[i : i + per], skel, fix_heading_wrap)
        for i in range(0, flat.shape[0], per)
    ]
    wrapped = torch.cat([w for _, w in pieces])
    if not fix_heading_wrap and bool(wrapped.any()):
        at = wrapped.nonzero()[:, -1].unique().tolist()[:5]
        warnings.warn(
            f"joints_to_features: the facing yaw crosses ±180° at frame(s) {at}; like "
            "HumanML3D, the yaw velocity there has the wrong sign and features_to_joints will "
            "not recover the motion after it. Pass fix_heading_wrap=True to avoid this.",
            HeadingWrapWarning,
            stacklevel=2,
        )
    feats = torch.cat([f for f, _ in pieces])
    return restore(feats.reshape(*lead, frames - 1, -1))


def _joints_to_features(
    x: torch.Tensor, skel: Skeleton, fix_heading_wrap: bool
) -> tuple[torch.Tensor, torch.Tensor]:
    """`joints_to_features` of (B, T, J, 3) float64 positions -> (features (B, T - 1, F),
    (B, T - 1) bool: the frames where the heading wraps, quirk Q5; their yaw velocity has the
    wrong sign unless fix_heading_wrap)."""
    g = _canonicalize(x, skel)  # (B, T, J, 3) global positions

    # foot contacts: squared displacement below the threshold (units²)
    feet = list(skel.foot_joints)
    disp2 = ((g[..., 1:, feet, :] - g[..., :-1, feet, :]) ** 2).sum(-1)
    contacts = (disp2 < skel.contact_threshold).to(g.dtype)  # (..., T-1, 4)

    r_rot = root_heading(g, skel, HEADING_SMOOTH_SIGMA)  # (..., T, 4)

    # root linear velocity in the facing frame of t+1 (Q4), keep (x, z)
    root_disp = g[..., 1:, 0, :] - g[..., :-1, 0, :]
    lin_vel = qrot(r_rot[..., 1:, :], root_disp)[..., [0, 2]]
    # root angular velocity: arcsin of the y part of r_rot[t+1] r_rot[t]^-1 = half the yaw step
    q_vel = qmul(r_rot[..., 1:, :], qinv(r_rot[..., :-1, :]))
    wrapped = q_vel[..., 0] < 0  # (B, T-1)
    if fix_heading_wrap:
        q_vel = torch.where(wrapped[..., None], -q_vel, q_vel)
    rot_vel = torch.asin(q_vel[..., 2].clamp(-1.0, 1.0))[..., None]
    root_y = g[..., :-1, 0, 1:2]

    feats = torch.cat((rot_vel, lin_vel, root_y, _pose_features(g, r_rot, skel), contacts), dim=-1)
    assert feats.shape[-1] == feature_layout(skel).dim
    return feats, wrapped


def _pose_features(g: torch.Tensor, r_rot: torch.Tensor, skel: Skeleton) -> torch.Tensor:
    """The ric, rotations and local-velocity groups, (..., T-1, F_pose), of global positions g
    (..., T, J, 3) in the facing frames r_rot (..., T, 4)."""
    # ric: root-relative in x and z (y absolute), rotated into the facing frame of t
    rel = g.clone()
    rel[..., 0] = rel[..., 0] - g[..., 0:1, 0]
    rel[..., 2] = rel[..., 2] - g[..., 0:1, 2]
    ric = qrot_many(r_rot, rel)[..., :-1, 1:, :]
    # swing-only local rotations, 6-D (the root's own rotation is not stored here)
    rot6d = quat_to_cont6d(inverse_kinematics(g, skel, r_rot)[..., :-1, 1:, :])
    # local velocity of all joints in the facing frame of t (Q4: t, not t+1)
    local_vel = qrot_many(r_rot[..., :-1, :], g[..., 1:, :, :] - g[..., :-1, :, :])
    lead, rows = g.shape[:-3], g.shape[-3] - 1
    return torch.cat(
        (
            ric.reshape(*lead, rows, -1),
            rot6d.reshape(*lead, rows, -1),
            local_vel.reshape(*lead, rows, -1),
        ),
        dim=-1,
    )


def rigid_features(features, skeleton: str | Skeleton = "t2m"):
    """Features whose joints have exactly the skeleton's bone lengths, the root kept.

    A decoder's features need not describe a rigid body: the joints recovered from their ric
    positions (`features_to_joints`) can have bones centimetres off the skeleton's. This keeps
    the root (yaw velocity, linear velocity, height: the trajectory) and the foot contacts, gives
    every bone of the recovered joints its target length along its own direction
    (`set_bone_lengths` without scaling the root), and recomputes the ric positions, the 6-D
    rotations and the local velocities from those joints in the features' own facing frames, as
    `joints_to_features` does. The last row keeps its local velocities (they reach a frame the
    features do not hold). Features of a rigid body (every prepared clip) come back unchanged up
    to rounding.

    Args:
        features: (..., T, F) raw (not normalised) features, T >= 2.
    Returns:
        (..., T, F) features.
    """
    skel = get_skeleton(skeleton)
    x, restore = _to_tensor(features, "features")
    _check_features(x, skel)
    if x.shape[-2] < 2:
        raise MotionShapeError(
            f"features: rigid_features needs at least 2 frames, got {x.shape[-2]}"
        )
    layout = feature_layout(skel)
    r_rot, _ = _recover_root(x, skel)
    joints = set_bone_lengths(features_to_joints(x, skel), skel, scale_root=False)
    joints = torch.cat((joints, 2 * joints[..., -1:, :, :] - joints[..., -2:-1, :, :]), dim=-3)
    r_rot = torch.cat((r_rot, r_rot[..., -1:, :]), dim=-2)
    out = x.clone()
    pose = slice(layout["ric"].start, layout["local_velocity"].stop)
    out[..., pose] = _pose_features(joints, r_rot, skel)
    out[..., -1, layout["local_velocity"]] = x[..., -1, layout["local_velocity"]]
    return restore(out)


# --- features -> joints --------------------------------------------------------------------------
def _recover_root(features: torch.Tensor, skel: Skeleton) -> tuple[torch.Tensor, torch.Tensor]:
    """HumanML3D's `recover_root_rot_pos`.

    Returns (root rotation (..., T, 4), root position (..., T, 3)).
    """
    layout = feature_layout(skel)
    rot_vel = features[..., layout["root_rot_velocity"]].squeeze(-1)
    # exclusive cumulative sum: theta[0] = 0, theta[t] = sum_{k<t} rot_vel[k]
    theta = torch.cumsum(rot_vel, dim=-1) - rot_vel
    # r_rot = (cos θ, 0, sin θ, 0): a yaw of 2θ, world -> facing frame
    r_rot = yaw_quat(2.0 * theta)
    lin = features[..., layout["root_linear_velocity"]]
    disp = torch.zeros(*features.shape[:-1], 3, dtype=features.dtype, device=features.device)
    disp[..., 1:, 0] = lin[..., :-1, 0]
    disp[..., 1:, 2] = lin[..., :-1, 1]
    disp = qrot(qinv(r_rot), disp)
    root = torch.cumsum(disp, dim=-2)
    root[..., 1] = features[..., layout["root_height"]].squeeze(-1)
    return r_rot, root


def features_to_root(features, skeleton: str | Skeleton = "t2m"):
    """Root rotation (..., T, 4) and root position (..., T, 3) from (..., T, F) features."""
    skel = get_skeleton(skeleton)
    x, restore = _to_tensor(features, "features")
    _check_features(x, skel)
    r_rot, root = _recover_root(x, skel)
    return restore(r_rot), restore(root)


def features_to_joints(features, skeleton: str | Skeleton = "t2m", *, method: str = "ric"):
    """HumanML3D features -> joint positions.

    Args:
        features: (..., T, F) raw (not normalised) features; F = 263 (t2m) or 251 (kit).
        method: `"ric"` (HumanML3D's `recover_from_ric`, the standard; exact for the released
            `new_joints`) or `"rot"` (`recover_from_rot`: forward kinematics of the 6-D
            rotations with the target bone lengths, so bone lengths are exact even for
            generated features).
    Returns:
        (..., T, J, 3) positions in the skeleton's units.
    """
    skel = get_skeleton(skeleton)
    x, restore = _to_tensor(features, "features")
    _check_features(x, skel)
    layout = feature_layout(skel)
    r_rot, root = _recover_root(x, skel)
    if method == "ric":
        ric = x[..., layout["ric"]].reshape(*x.shape[:-1], skel.num_joints - 1, 3)
        ric = qrot_many(qinv(r_rot), ric)
        ric[..., 0] = ric[..., 0] + root[..., None, 0]
        ric[..., 2] = ric[..., 2] + root[..., None, 2]
        joints = torch.cat((root[..., None, :], ric), dim=-2)
    elif method == "rot":
        rot6d = x[..., layout["rotations"]].reshape(*x.shape[:-1], skel.num_joints - 1, 6)
        # the root's rotation enters as r_rot itself, not its inverse
        # (HumanML3D motion_process.py, `recover_root_rot_pos`)
        local = torch.cat((r_rot[..., None, :], cont6d_to_quat(rot6d)), dim=-2)
        joints = forward_kinematics(local, root, skel, skel.target_offsets)
    else:
        raise ValueError(f"unknown recovery method {method!r}; expected 'ric' or 'rot'")
    return restore(joints)
