"""Foot-contact clean-up of generated motion: planted feet stop sliding.

Generated features often move the root a little faster or slower than the legs step, so a foot
that the model itself marks as planted (the `foot_contact` channels) slides over the floor.
`remove_foot_sliding` moves the whole body instead: for every frame pair (t, t+1) it subtracts
the planted feet's horizontal displacement from the root's, so the planted foot stays where it
is and the pose, the heading, the root height and the contact labels are unchanged. Only the
root trajectory (`root_linear_velocity`) changes, and the redundant `local_velocity` channels are
rewritten to match it, so every consumer of the features (joints, BVH, the evaluator) sees one
consistent motion.

This is the root-correction half of the usual contact clean-up (the other half, an IK foot lock
that bends the legs, changes the pose and is not done here); the idea of using the
representation's own contact labels for it follows HumanML3D's design of those channels (Guo et
al. 2022, "Generating Diverse and Natural 3D Human Motions from Text", Sec. 3) and the
foot-lock post-processing common in character animation.

Per frame pair t and foot joint j (ankle and toe of each foot, `Skeleton.foot_joints`):
- w_j(t) = clip((c_j(t) - low) / (high - low), 0, 1), c_j(t) the contact channel of row t
  (HumanML3D labels row t from the displacement t -> t+1, so row t belongs to the pair);
- the pivot p(t): of the joints with w_j(t) > 0, the one whose world XZ displacement d_j(t)
  is smallest (a rolling foot turns about its heel, then its toe, while the other joint lifts
  off; in double support the steadier foot); delta(t) = w_p(t) d_p(t), 0 when nothing is
  planted. On real walks this moves the root by 1-2.4 % of the distance walked (taking the
  mean of all planted joints instead moved it by 5-10 %: the lifting joints count as planted
  under HumanML3D's loose contact threshold);
- delta is smoothed in time (Gaussian, `sigma` frames) so that contact switches do not jolt the
  root, and the new root displacement is the old one minus delta(t).

Shapes: features (..., T, F) raw (de-normalised) HumanML3D features; numpy in, numpy out.
"""

from __future__ import annotations

import torch

from dcmotion.motion.features import (
    _check_features,
    _to_tensor,
    features_to_joints,
    features_to_root,
)
from dcmotion.motion.kinematics import gaussian_smooth_time
from dcmotion.motion.layout import feature_layout
from dcmotion.motion.rotation import qrot
from dcmotion.motion.skeleton import Skeleton, get_skeleton

__all__ = ["remove_foot_sliding", "planted_weights"]


def planted_weights(contacts: torch.Tensor, low: float = 0.3, high: float = 0.7) -> torch.Tensor:
    """How firmly each foot joint is planted, in [0, 1], from contact channels in (..., 4).

    A linear ramp from `low` (0: free) to `high` (1: planted), so that a generated contact value
    near the 0.5 decision threshold does not switch the correction on and off between frames.
    """
    if not 0.0 <= low < high <= 1.0:
        raise ValueError(f"contact thresholds: expected 0 <= low < high <= 1, got {low}, {high}")
    return ((contacts - low) / (high - low)).clamp(0.0, 1.0)


def remove_foot_sliding(
    features,
    skeleton: str | Skeleton = "t2m",
    *,
    low: float = 0.3,
    high: float = 0.7,
    sigma: float = 1.0,
):
    """Correct the root trajectory so that feet marked as planted do not slide (module docstring).

    Args:
        features: (..., T, F) raw HumanML3D features, T >= 2.
        skeleton: `"t2m"` or `"kit"` (or a `Skeleton`).
        low, high: contact-channel values at which a foot joint starts to count as planted and
            counts fully (see `planted_weights`).
        sigma: Gaussian smoothing of the correction along time, in frames (0: none).
    Returns:
        features of the same shape and kind, with `root_linear_velocity` and `local_velocity`
        rewritten and everything else unchanged.
    """
    skel = get_skeleton(skeleton)
    x, restore = _to_tensor(features, "features")
    _check_features(x, skel)
    if x.shape[-2] < 2:
        raise ValueError(f"features: foot clean-up needs at least 2 frames, got {x.shape[-2]}")
    if sigma < 0:
        raise ValueError(f"sigma: expected >= 0 frames, got {sigma}")
    layout = feature_layout(skel)
    r_rot, root = features_to_root(x, skel)  # (..., T, 4) world -> facing, (..., T, 3)
    joints = features_to_joints(x, skel)  # (..., T, J, 3)
    feet = list(skel.foot_joints)

    step = joints[..., 1:, feet, :] - joints[..., :-1, feet, :]  # (..., T-1, 4, 3)
    step = step * step.new_tensor([1.0, 0.0, 1.0])  # horizontal only
    w = planted_weights(x[..., :-1, layout["foot_contact"]], low, high)  # (..., T-1, 4)
    # the pivot: of the planted joints, the one that moves least (a rolling foot turns about
    # its heel, then its toe; the other planted joint of that foot is lifting off)
    speed = step.norm(dim=-1).masked_fill(w <= 0, float("inf"))  # (..., T-1, 4)
    pivot = speed.argmin(-1, keepdim=True)  # (..., T-1, 1)
    w_pivot = w.gather(-1, pivot)  # (..., T-1, 1); 0 where nothing is planted
    step_pivot = step.gather(-2, pivot[..., None].expand(*pivot.shape, 3)).squeeze(-2)
    delta = w_pivot * step_pivot  # (..., T-1, 3)
    if sigma > 0 and delta.shape[-2] > 1:
        delta = gaussian_smooth_time(delta, sigma)

    out = x.clone()
    # row t of root_linear_velocity: root displacement t -> t+1 in the facing frame of t+1
    # (features.joints_to_features); the last row is not read by the recovery and is kept.
    disp = root[..., 1:, :] - root[..., :-1, :] - delta
    lin = qrot(r_rot[..., 1:, :], disp)
    out[..., :-1, layout["root_linear_velocity"]] = lin[..., [0, 2]]
    # row t of local_velocity: every joint's displacement t -> t+1 in the facing frame of t;
    # the whole body moved by -delta(t) more.
    shift = qrot(r_rot[..., :-1, :], delta)  # (..., T-1, 3)
    vel = out[..., :-1, layout["local_velocity"]].reshape(
        *x.shape[:-2], x.shape[-2] - 1, skel.num_joints, 3
    )
    vel = vel - shift[..., None, :]
    out[..., :-1, layout["local_velocity"]] = vel.reshape(*vel.shape[:-2], -1)
    return restore(out)
