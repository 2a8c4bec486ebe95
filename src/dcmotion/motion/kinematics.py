"""Inverse and forward kinematics on a `Skeleton`, HumanML3D's way.

HumanML3D's rotations are *swing-only*: the local rotation stored on child joint b is the
shortest arc from the rest direction `raw_offsets[b]` to the observed bone direction, expressed in
the frame accumulated along the chain (`common/skeleton.py`, `inverse_kinematics_np`). Every chain
starts from the root rotation, including the arm chains attached at spine3 (quirk Q3 in
docs/representation.md); forward kinematics does the same, so the pair is self-consistent.

Shapes: joints (..., T, J, 3); quaternions (..., T, J, 4) in (w, x, y, z).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from dcmotion.motion.rotation import qbetween, qinv, qmul, qrot
from dcmotion.motion.skeleton import Skeleton

__all__ = [
    "facing_direction",
    "gaussian_smooth_time",
    "root_heading",
    "inverse_kinematics",
    "forward_kinematics",
    "set_bone_lengths",
    "bone_length_error",
]

_EPS = 1e-12


def _const(array, like: torch.Tensor) -> torch.Tensor:
    """A skeleton constant (read-only numpy) as a tensor of `like`'s dtype and device."""
    return torch.tensor(array, dtype=like.dtype, device=like.device)


def _normalize(v: torch.Tensor) -> torch.Tensor:
    return v / v.norm(dim=-1, keepdim=True).clamp_min(_EPS)


def facing_direction(joints: torch.Tensor, face_joints: tuple[int, int, int, int]) -> torch.Tensor:
    """Horizontal forward direction (not normalised) from hips and shoulders.

    Args:
        joints: (..., J, 3).
        face_joints: (a, b, c, d): across = (p_a - p_b) + (p_c - p_d), normalised; forward =
            +Y × across. With the skeleton's (r_hip, l_hip, r_shoulder, l_shoulder) this is the
            true facing; HumanML3D's IK passes its indices so that the hip term is reversed (Q1).
    Returns:
        (..., 3) forward vectors with zero y, of length |horizontal part of across|.
    """
    a, b, c, d = face_joints
    across = (joints[..., a, :] - joints[..., b, :]) + (joints[..., c, :] - joints[..., d, :])
    across = _normalize(across)
    up = torch.zeros_like(across)
    up[..., 1] = 1.0
    return torch.linalg.cross(up, across, dim=-1)


def gaussian_smooth_time(x: torch.Tensor, sigma: float, truncate: float = 4.0) -> torch.Tensor:
    """Gaussian filter along the time axis -2 of (..., T, C), edges padded with the end values.

    Equivalent to `scipy.ndimage.gaussian_filter1d(x, sigma, axis=-2, mode="nearest",
    truncate=truncate)`: kernel radius int(truncate * sigma + 0.5).
    """
    radius = int(truncate * sigma + 0.5)
    t = torch.arange(-radius, radius + 1, dtype=x.dtype, device=x.device)
    kernel = torch.exp(-0.5 * (t / sigma) ** 2)
    kernel = kernel / kernel.sum()
    lead, (length, channels) = x.shape[:-2], x.shape[-2:]
    flat = x.reshape(-1, length, channels).transpose(1, 2)  # (N, C, T)
    # replicate padding of any width: index clamping works for T < radius as well
    idx = torch.arange(-radius, length + radius, device=x.device).clamp(0, length - 1)
    padded = flat[..., idx]
    weight = kernel.view(1, 1, -1).expand(channels, 1, -1).contiguous()
    out = F.conv1d(padded, weight, groups=channels)
    return out.transpose(1, 2).reshape(*lead, length, channels)


def root_heading(
    joints: torch.Tensor, skeleton: Skeleton, smooth_sigma: float | None = 20.0
) -> torch.Tensor:
    """HumanML3D's root rotation per frame: the yaw that maps the facing direction onto +Z.

    Follows `inverse_kinematics_np(..., smooth_forward=True)` exactly: the hip term of the
    across vector is reversed (Q1), the forward vectors are Gaussian-smoothed over time with
    sigma 20 frames, and frame 0 is set to the identity (Q2).

    Args:
        joints: (..., T, J, 3) global positions.
        smooth_sigma: Gaussian sigma in frames, or None for no smoothing.
    Returns:
        (..., T, 4) unit quaternions (world -> body-facing frame).
    """
    r_hip, l_hip, r_sdr, l_sdr = skeleton.face_joints
    forward = facing_direction(joints, (l_hip, r_hip, r_sdr, l_sdr))
    if smooth_sigma is not None:
        forward = gaussian_smooth_time(forward, smooth_sigma)
    forward = _normalize(forward)
    target = torch.zeros_like(forward)
    target[..., 2] = 1.0
    quat = qbetween(forward, target)
    quat[..., 0, :] = quat.new_tensor([1.0, 0.0, 0.0, 0.0])
    return quat


def inverse_kinematics(
    joints: torch.Tensor, skeleton: Skeleton, root_quat: torch.Tensor
) -> torch.Tensor:
    """Swing-only local rotations of every joint given the root rotation.

    Args:
        joints: (..., T, J, 3) positions.
        root_quat: (..., T, 4) root rotation; stored at index 0 of the output.
    Returns:
        (..., T, J, 4): index 0 is `root_quat`, index b > 0 is the local rotation of the bone
        ending at joint b.
    """
    # Along a chain the accumulated rotation after bone a -> b is qmul(acc, qinv(acc) * swing_b)
    # = swing_b, the bone's global swing, so every bone is expressed in its predecessor's swing
    # (the root rotation for a chain's first bone), all at once instead of bone by bone.
    children, before, order = _ik_order(skeleton)
    raw = _const(skeleton.raw_offsets, joints)
    parents = [skeleton.parents[b] for b in children]
    v = joints[..., children, :] - joints[..., parents, :]  # (..., T, J-1, 3)
    swing = qbetween(raw[children].expand_as(v), v)  # global swing of each bone
    frames = torch.cat((root_quat[..., None, :], swing), dim=-2)[..., before, :]
    local = qmul(qinv(frames), swing)
    return torch.cat((root_quat[..., None, :], local), dim=-2)[..., order, :]


def _ik_order(skeleton: Skeleton) -> tuple[list[int], list[int], list[int]]:
    """The non-root joints in chain order; for each the slot of the rotation its bone is
    expressed in (0 for the root rotation: a chain's first bone, arms included, quirk Q3; 1 + i
    for the swing of `children[i]`, the bone before it in its chain); and for each joint its slot
    in [root, *children], which puts the result back in joint order."""
    children, before = [], []
    for chain in skeleton.kinematic_chains:
        for i, b in enumerate(chain[1:]):
            before.append(0 if i == 0 else 1 + children.index(chain[i]))
            children.append(b)
    if sorted(children) != sorted(set(range(skeleton.num_joints)) - {skeleton.root}):
        raise ValueError(f"skeleton {skeleton.name!r}: the chains must hold every joint once")
    order = [0] * skeleton.num_joints
    for slot, joint in enumerate(children, start=1):
        order[joint] = slot
    return children, before, order


def forward_kinematics(
    local_quats: torch.Tensor, root_pos: torch.Tensor, skeleton: Skeleton, offsets: torch.Tensor
) -> torch.Tensor:
    """Positions from local rotations (HumanML3D's `forward_kinematics`, root rotation applied).

    Args:
        local_quats: (..., T, J, 4), index 0 the root rotation.
        root_pos: (..., T, 3).
        offsets: (J, 3) bone offsets in the rest pose (e.g. `skeleton.target_offsets`).
    Returns:
        (..., T, J, 3).
    """
    offsets = _const(offsets, local_quats)
    pos = [None] * skeleton.num_joints
    pos[skeleton.root] = root_pos
    for chain in skeleton.kinematic_chains:
        acc = local_quats[..., skeleton.root, :]
        for a, b in zip(chain[:-1], chain[1:]):
            acc = qmul(acc, local_quats[..., b, :])
            pos[b] = qrot(acc, offsets[b].expand(*acc.shape[:-1], 3)) + pos[a]
    return torch.stack(pos, dim=-2)


def set_bone_lengths(
    joints: torch.Tensor, skeleton: Skeleton, *, scale_root: bool = True
) -> torch.Tensor:
    """Retarget to the skeleton's target bone lengths, HumanML3D's `uniform_skeleton`.

    The root trajectory is scaled by (target leg length) / (source leg length at frame 0), the
    legs being the two bones ending at `skeleton.leg_joints`; every bone keeps its direction and
    takes its target length. (HumanML3D does this as IK followed by FK with the target offsets;
    since its rotations are swing-only, the two are the same map.) A zero-length source bone keeps
    the rest direction.

    Args:
        joints: (..., T, J, 3).
        scale_root: False keeps the root where it is (for a body already at the target size
            whose bones are only slightly off, e.g. a decoder's output).
    Returns:
        (..., T, J, 3) with exactly the target bone lengths.
    """
    lengths = _const(skeleton.target_bone_lengths, joints)
    raw = _const(skeleton.raw_offsets, joints)
    parents = skeleton.parents
    out = [None] * skeleton.num_joints
    out[skeleton.root] = joints[..., skeleton.root, :]
    if scale_root:
        src_leg = sum(
            (joints[..., 0, j, :] - joints[..., 0, parents[j], :]).norm(dim=-1)
            for j in skeleton.leg_joints
        )
        tgt_leg = sum(lengths[j] for j in skeleton.leg_joints)
        out[skeleton.root] = (
            out[skeleton.root] * (tgt_leg / src_leg.clamp_min(_EPS))[..., None, None]
        )
    for chain in skeleton.kinematic_chains:
        for a, b in zip(chain[:-1], chain[1:]):
            v = joints[..., b, :] - joints[..., a, :]
            norm = v.norm(dim=-1, keepdim=True)
            direction = torch.where(norm > 1e-9, v / norm.clamp_min(_EPS), raw[b].expand_as(v))
            out[b] = out[a] + direction * lengths[b]
    return torch.stack(out, dim=-2)


def bone_length_error(joints: torch.Tensor, skeleton: Skeleton) -> torch.Tensor:
    """Signed error of every bone's length against the skeleton's target length.

    The target lengths are those every prepared clip is retargeted to (`set_bone_lengths`), so a
    real clip's joints give zeros and a decoder's non-rigid joints do not.

    Args:
        joints: (..., J, 3) positions in the skeleton's units.
    Returns:
        (..., B) with B = J - 1 bones in `skeleton.bones` order, in the skeleton's units.
    """
    parent, child = (list(index) for index in zip(*skeleton.bones))
    lengths = (joints[..., child, :] - joints[..., parent, :]).norm(dim=-1)
    return lengths - _const(skeleton.target_bone_lengths, joints)[child]


def yaw_angle_of(forward: torch.Tensor) -> torch.Tensor:
    """Yaw (radians) of (..., 3) horizontal directions, 0 for +Z, positive towards +X."""
    return torch.atan2(forward[..., 0], forward[..., 2])
