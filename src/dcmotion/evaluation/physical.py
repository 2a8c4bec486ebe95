"""Physical plausibility of joint motions: foot skating, ground penetration, floating and jerk.

Inputs are joint positions (T, J, 3) or (B, T, J, 3) in metres with Y up (HumanML3D's
convention), e.g. `features_to_joints` output. KIT-ML joints must first be scaled to metres with
`KIT.unit_scale`, since every threshold here is in metres. For a batch padded to a common T, pass
`lengths` (B,) so that padding frames are not measured.

A batch value is the mean of the per-clip values (each clip counts once, as GMD averages its
per-clip skate ratio), except `skate_speed`, which is pooled over all contact entries.

The floor is the plane y = `floor_height` (0 by default). HumanML3D translates every clip so its
lowest joint over the clip is at y = 0, so ground-truth clips have zero penetration by
construction; joints recovered from generated features carry the generated root height and can
go below it.
"""

from __future__ import annotations

import numpy as np
from scipy.ndimage import uniform_filter1d

from dcmotion.evaluation.metrics import as_float_array
from dcmotion.motion.skeleton import T2M

__all__ = [
    "foot_skating",
    "skating_entries",
    "floating",
    "ground_penetration",
    "jerk",
    "DEFAULT_FOOT_JOINTS",
]

# The toe joints ("left_foot", "right_foot" in SMPL naming: 10, 11 for t2m), the joints GMD's
# skate ratio measures; the ankles are the first entries of the skeleton's foot pairs.
DEFAULT_FOOT_JOINTS: tuple[int, int] = (T2M.foot_joints_left[1], T2M.foot_joints_right[1])


def _clips(joints, lengths, min_frames: int, metric: str) -> list[np.ndarray]:
    """Valid (T_i, J, 3) clips of a (T, J, 3) or (B, T, J, 3) array."""
    x = as_float_array(joints, "joints")
    if x.ndim not in (3, 4) or x.shape[-1] != 3:
        raise ValueError(f"joints: expected (T, J, 3) or (B, T, J, 3) positions, got {x.shape}")
    if x.ndim == 3:
        if lengths is not None:
            raise ValueError("lengths: only meaningful for a (B, T, J, 3) batch")
        x = x[None]
    batch, frames = x.shape[:2]
    if lengths is None:
        lengths = [frames] * batch
    else:
        if hasattr(lengths, "detach"):
            lengths = lengths.detach().cpu().numpy()
        lengths = np.asarray(lengths)
        if lengths.shape != (batch,) or not np.issubdtype(lengths.dtype, np.integer):
            raise ValueError(
                f"lengths: expected ({batch},) integers, got shape {lengths.shape} {lengths.dtype}"
            )
        if (lengths < 1).any() or (lengths > frames).any():
            raise ValueError(f"lengths: expected values in [1, {frames}], got {lengths.tolist()}")
    for i, n in enumerate(lengths):
        if n < min_frames:
            raise ValueError(
                f"joints: {metric} needs at least {min_frames} frames, clip {i} has {n}"
            )
    return [x[i, : int(n)] for i, n in enumerate(lengths)]


def _positive(value: float, name: str, unit: str) -> float:
    if not np.isfinite(value) or value <= 0:
        raise ValueError(f"{name}: expected a positive number ({unit}), got {value!r}")
    return float(value)


def _finite(value: float, name: str) -> float:
    if not np.isfinite(value):
        raise ValueError(f"{name}: expected a finite number (metres), got {value!r}")
    return float(value)


def _foot_indices(foot_joints, num_joints: int) -> list[int]:
    feet = [int(j) for j in np.atleast_1d(np.asarray(foot_joints))]
    if not feet or any(not 0 <= j < num_joints for j in feet):
        raise ValueError(f"foot_joints: expected joint indices in [0, {num_joints}), got {feet}")
    return feet


def _lowest_height(clip: np.ndarray, floor_height: float) -> np.ndarray:
    """(T,) height of the lowest joint above the floor, in metres (negative below it)."""
    return clip[..., 1].min(axis=-1) - floor_height


def foot_skating(
    joints,
    fps: float = T2M.fps,
    foot_joints=DEFAULT_FOOT_JOINTS,
    height_threshold: float = 0.05,
    speed_threshold: float = 0.5,
    window: int = 5,
    floor_height: float = 0.0,
    lengths=None,
) -> dict[str, float]:
    """Foot skating: feet that slide while they are on the ground.

    The skate ratio is GMD's `calculate_skating_ratio` (Karunratanakul et al. 2023, "Guided
    Motion Diffusion for Controllable Human Motion Synthesis", korrawe/guided-motion-diffusion
    data_loaders/humanml/utils/metrics.py; OmniControl and later controllable-motion papers reuse
    it), with its constants as the defaults. For each pair of consecutive frames (t, t+1) and
    each foot joint:
    - contact: the foot is below `height_threshold` above the floor in both frames;
    - speed: its horizontal (XZ) displacement times fps, in m/s; `speed_avg` is that speed
      averaged over a centred window of `window` frame pairs, zero-padded at the clip ends (as
      scipy's uniform_filter1d mode="constant" in the reference, so the first and last pairs
      read lower: with window 5 the end pair sees 3/5 of a constant speed);
    - skating: contact and speed > `speed_threshold` and speed_avg > `speed_threshold`.
    A frame pair skates when any foot skates; the clip's ratio is the skating fraction of its
    T - 1 pairs (the reference divides by the padded length; `lengths` avoids that).

    `skate_speed` is the mean of speed_avg over all (frame pair, foot) entries in contact, i.e.
    GMD's `skate_vel = contact * speed_avg` averaged over the contact entries instead of
    returned as an array: the typical sliding speed of a planted foot (0 for a still planted
    foot; 0.0 when no foot ever touches the ground).

    Args:
        joints: (T, J, 3) or (B, T, J, 3) positions in metres, Y up, T >= 2.
        fps: frames per second (20 for HumanML3D; `KIT.fps` is 12.5).
        foot_joints: indices of the foot joints (default the t2m toes, `DEFAULT_FOOT_JOINTS`).
        height_threshold: contact height in metres above the floor (default 0.05 m).
        speed_threshold: sliding speed in m/s (default 0.5 m/s).
        window: frame pairs in the speed average (default 5, as GMD).
        floor_height: y of the floor in metres.
        lengths: optional (B,) valid frames per clip.
    Returns:
        {"skate_ratio": mean per-clip fraction in [0, 1], "skate_speed": m/s}.
    """
    fps, height_threshold, speed_threshold, floor_height = _skating_settings(
        fps, height_threshold, speed_threshold, window, floor_height
    )
    clips = _clips(joints, lengths, 2, "foot skating")
    feet = _foot_indices(foot_joints, clips[0].shape[1])

    ratios, contact_speed_sum, contact_count = [], 0.0, 0
    for clip in clips:
        speed, speed_avg, _, contact, skating = _skating_entries(
            clip, feet, fps, height_threshold, speed_threshold, window, floor_height
        )
        ratios.append(skating.any(axis=1).mean())
        contact_speed_sum += float(speed_avg[contact].sum())
        contact_count += int(contact.sum())
    return {
        "skate_ratio": float(np.mean(ratios)),
        "skate_speed": contact_speed_sum / contact_count if contact_count else 0.0,
    }


def _skating_settings(fps, height_threshold, speed_threshold, window, floor_height):
    """The checked (fps, height_threshold, speed_threshold, floor_height) of the skating
    metrics; ValueError naming a bad one."""
    if not isinstance(window, (int, np.integer)) or window < 1:
        raise ValueError(f"window: expected a positive number of frame pairs, got {window!r}")
    return (
        _positive(fps, "fps", "frames per second"),
        _positive(height_threshold, "height_threshold", "metres"),
        _positive(speed_threshold, "speed_threshold", "m/s"),
        _finite(floor_height, "floor_height"),
    )


def _skating_entries(clip, feet, fps, height_threshold, speed_threshold, window, floor_height):
    """The (T-1, F) arrays of `foot_skating` for one (T, J, 3) clip: speed (m/s), speed_avg,
    height above the floor at the pair's first frame (m), contact and skating (bool)."""
    foot = clip[:, feet]  # (T, F, 3)
    speed = np.linalg.norm(np.diff(foot[..., [0, 2]], axis=0), axis=-1) * fps  # (T-1, F)
    speed_avg = uniform_filter1d(speed, size=window, axis=0, mode="constant", origin=0)
    height = foot[..., 1] - floor_height  # (T, F)
    low = height < height_threshold
    contact = low[:-1] & low[1:]
    skating = contact & (speed > speed_threshold) & (speed_avg > speed_threshold)
    return speed, speed_avg, height[:-1], contact, skating


def skating_entries(
    joints,
    fps: float = T2M.fps,
    foot_joints=DEFAULT_FOOT_JOINTS,
    height_threshold: float = 0.05,
    speed_threshold: float = 0.5,
    window: int = 5,
    floor_height: float = 0.0,
    lengths=None,
) -> dict[str, np.ndarray]:
    """What `foot_skating`'s ratio counts: every (frame pair, foot) entry it calls skating,
    pooled over the clips, with the same definition and arguments.

    A foot that stays within `height_threshold` of the floor while it swings forward counts as
    skating as much as a planted foot that slides; their speeds tell them apart (a swing moves
    at walking pace or faster, about 1.5-4 m/s, a sliding stance slower).

    Returns:
        {"speed": (K,) horizontal speeds in m/s, "height": (K,) heights above the floor in
        metres} of the K skating entries.
    """
    fps, height_threshold, speed_threshold, floor_height = _skating_settings(
        fps, height_threshold, speed_threshold, window, floor_height
    )
    clips = _clips(joints, lengths, 2, "foot skating")
    feet = _foot_indices(foot_joints, clips[0].shape[1])
    speeds, heights = [], []
    for clip in clips:
        speed, _, height, _, skating = _skating_entries(
            clip, feet, fps, height_threshold, speed_threshold, window, floor_height
        )
        speeds.append(speed[skating])
        heights.append(height[skating])
    return {"speed": np.concatenate(speeds), "height": np.concatenate(heights)}


def ground_penetration(joints, floor_height: float = 0.0, lengths=None) -> float:
    """Mean depth of the lowest joint below the floor, in metres.

    Per frame: max(0, -(lowest joint height above the floor)); averaged over every frame of the
    clip (frames above the floor count as 0), then over clips. After PhysDiff's "Penetrate"
    (Yuan et al. 2023), which measures the lowest body-mesh vertex; here the lowest joint, so a
    foot whose joint centre is at the floor already has its sole slightly below it.

    Args:
        joints: (T, J, 3) or (B, T, J, 3) positions in metres, Y up.
        floor_height: y of the floor in metres.
        lengths: optional (B,) valid frames per clip.
    """
    floor_height = _finite(floor_height, "floor_height")
    clips = _clips(joints, lengths, 1, "ground penetration")
    return float(np.mean([np.maximum(-_lowest_height(c, floor_height), 0.0).mean() for c in clips]))


def floating(joints, threshold: float = 0.05, floor_height: float = 0.0, lengths=None) -> float:
    """Mean height of the lowest joint above the floor while it floats, in metres.

    Per frame: the lowest joint's height h above the floor if h > `threshold`, else 0; averaged
    over every frame of the clip, then over clips. After PhysDiff's "Float" (Yuan et al. 2023),
    on joints instead of mesh vertices. The threshold absorbs the height of a planted joint
    centre above the floor (a t2m toe or ankle sits ~0-5 cm up); airborne phases of a jump count
    as floating too, as in PhysDiff.

    Args:
        joints: (T, J, 3) or (B, T, J, 3) positions in metres, Y up.
        threshold: height in metres above which the body floats (default 0.05 m).
        floor_height: y of the floor in metres.
        lengths: optional (B,) valid frames per clip.
    """
    threshold = _finite(threshold, "threshold")
    if threshold < 0:
        raise ValueError(f"threshold: expected a non-negative height (metres), got {threshold}")
    floor_height = _finite(floor_height, "floor_height")
    clips = _clips(joints, lengths, 1, "floating")
    per_clip = []
    for clip in clips:
        height = _lowest_height(clip, floor_height)
        per_clip.append(np.where(height > threshold, height, 0.0).mean())
    return float(np.mean(per_clip))


def jerk(joints, fps: float = T2M.fps, lengths=None) -> float:
    """Mean jerk magnitude (third time derivative of position), in m/s³.

    The third finite difference x[t+3] - 3 x[t+2] + 3 x[t+1] - x[t], times fps³, exact for a
    cubic trajectory; its L2 norm is averaged over the T - 3 windows and all joints of a clip,
    then over clips. Global positions are used, so root motion counts.

    Args:
        joints: (T, J, 3) or (B, T, J, 3) positions in metres, T >= 4.
        fps: frames per second (20 for HumanML3D).
        lengths: optional (B,) valid frames per clip.
    """
    fps = _positive(fps, "fps", "frames per second")
    clips = _clips(joints, lengths, 4, "jerk")
    per_clip = [np.linalg.norm(np.diff(c, n=3, axis=0), axis=-1).mean() * fps**3 for c in clips]
    return float(np.mean(per_clip))
