"""Does a motion do the action it was asked for? Geometric checks, no learned model.

The T2M evaluator scores a distribution; a user asks whether *this* motion bows. Each action of
the Bandai-Namco labels gets a plain sentence (`Action.prompt`) and a rule on a few numbers
measured from the joints (`describe`): the root's displacement in the body's own frame at the
first frame, the heading change, how far the torso pitches, how high the wrists rise above the
shoulders and the head, how often a raised wrist swings from side to side, how high the ankles
lift, how far and fast a wrist reaches. The thresholds were set from the real clips of each
label (`tests/test_prepare_bandai_namco.py` checks that every rule accepts most clips of its
own label and rejects the clips of labels it must tell apart), so the checks say what the data
shows, not what a model makes.

Conventions: joints (T, J, 3) in metres, Y up (HumanML3D's `new_joints`, t2m skeleton); frame
rate in frames per second. "Forward" and "left" are the body's at frame 0 (facing from the hips
and shoulders, as HumanML3D's `face_joint_indx`); left = up x forward.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from dcmotion.motion.skeleton import Skeleton, get_skeleton

__all__ = ["Descriptors", "Action", "ACTIONS", "describe", "does_action", "swings"]

UP = np.array([0.0, 1.0, 0.0])
#: A side-to-side swing of a wrist counts when it covers at least this much (m) ...
SWING_M = 0.05
#: ... while the wrist is higher than this below its shoulder (m): chest height, so that low,
#: small waves count and the arms' swing of a walk does not.
SWING_BELOW_SHOULDER_M = 0.25


@dataclass(frozen=True)
class Descriptors:
    """What the checks read from one motion (metres, seconds, degrees).

    seconds: duration. forward / left: root displacement from the first to the last frame in
    the body frame of frame 0. path: horizontal root path length; speed: path / seconds.
    turn: heading change first -> last frame (positive: to the left). pitch: the largest forward
    lean of the pelvis -> neck line beyond its first-frame value. wrist_over_shoulder /
    wrist_over_head: (left, right) highest wrist height above its shoulder / above the head.
    swings: (left, right) side-to-side swings of at least SWING_M while that wrist is at chest
    height or above (SWING_BELOW_SHOULDER_M). ankle_lift: the highest ankle above the lowest
    foot point of the clip. reach: the farthest horizontal wrist distance from the pelvis;
    forward_reach: the farthest a wrist gets in front of the pelvis along the body's facing at
    that frame. wrist_speed: the fastest wrist (m/s).
    """

    seconds: float
    forward: float
    left: float
    path: float
    speed: float
    turn: float
    pitch: float
    wrist_over_shoulder: tuple[float, float]
    wrist_over_head: tuple[float, float]
    swings: tuple[int, int]
    ankle_lift: float
    reach: float
    forward_reach: float
    wrist_speed: float


def _facing(joints: np.ndarray, skel: Skeleton) -> np.ndarray:
    """(T, 3) unit horizontal facing directions from the hips and shoulders."""
    r_hip, l_hip, r_sh, l_sh = skel.face_joints
    across = (joints[:, r_hip] - joints[:, l_hip]) + (joints[:, r_sh] - joints[:, l_sh])
    forward = np.cross(UP, across)
    forward[:, 1] = 0.0
    return forward / np.maximum(np.linalg.norm(forward, axis=-1, keepdims=True), 1e-9)


def swings(signal: np.ndarray, minimum: float) -> int:
    """How many times a 1-D signal reverses after moving at least `minimum` (a zig-zag count
    with hysteresis: wiggles smaller than `minimum` never count)."""
    signal = np.asarray(signal, dtype=np.float64)
    if len(signal) < 2:
        return 0
    count, direction = 0, 0
    low = high = extreme = signal[0]
    for value in signal[1:]:
        if direction == 0:  # until the first move of `minimum`, in either direction
            low, high = min(low, value), max(high, value)
            if high - low >= minimum:
                direction, extreme = (1 if value == high else -1), value
        elif direction > 0:
            if value > extreme:
                extreme = value
            elif extreme - value >= minimum:
                count, direction, extreme = count + 1, -1, value
        else:
            if value < extreme:
                extreme = value
            elif value - extreme >= minimum:
                count, direction, extreme = count + 1, 1, value
    return count


def describe(joints, fps: float = 20.0, skeleton: str | Skeleton = "t2m") -> Descriptors:
    """The `Descriptors` of joints (T, J, 3) metres (T >= 2) at `fps`."""
    skel = skeleton if isinstance(skeleton, Skeleton) else get_skeleton(skeleton)
    j = np.asarray(joints, dtype=np.float64) * skel.unit_scale
    if j.ndim != 3 or j.shape[1:] != (len(skel.joint_names), 3) or len(j) < 2:
        raise ValueError(f"joints must be (T >= 2, {len(skel.joint_names)}, 3), got {j.shape}")
    if not np.isfinite(j).all():
        raise ValueError("joints hold NaN or infinite values")
    idx = {name: i for i, name in enumerate(skel.joint_names)}
    root = j[:, 0]
    facing = _facing(j, skel)
    forward0, left0 = facing[0], np.cross(UP, facing[0])
    disp = root[-1] - root[0]
    path = float(np.linalg.norm(np.diff(root[:, [0, 2]], axis=0), axis=1).sum())
    seconds = len(j) / fps
    turn = float(np.degrees(np.arctan2(np.cross(forward0, facing[-1])[1], forward0 @ facing[-1])))
    spine = j[:, idx["neck"]] - root
    lean = np.degrees(np.arccos(np.clip(spine[:, 1] / np.linalg.norm(spine, axis=-1), -1, 1)))
    head = j[:, idx["head"], 1]
    over_shoulder, over_head, swing = [], [], []
    for side in ("left", "right"):
        wrist, shoulder = j[:, idx[f"{side}_wrist"]], j[:, idx[f"{side}_shoulder"]]
        above = wrist[:, 1] - shoulder[:, 1]
        over_shoulder.append(float(above.max()))
        over_head.append(float((wrist[:, 1] - head).max()))
        lateral = (wrist - shoulder) @ left0
        raised = above > -SWING_BELOW_SHOULDER_M
        swing.append(swings(lateral[raised], SWING_M) if raised.sum() > 1 else 0)
    feet = [idx[n] for n in ("left_foot", "right_foot", "left_ankle", "right_ankle")]
    floor = j[:, feet, 1].min()
    ankle_lift = float(j[:, [idx["left_ankle"], idx["right_ankle"]], 1].max() - floor)
    wrists = j[:, [idx["left_wrist"], idx["right_wrist"]]]
    reach = float(np.linalg.norm((wrists - root[:, None])[..., [0, 2]], axis=-1).max())
    forward_reach = float(np.einsum("tkc,tc->tk", wrists - root[:, None], facing).max())
    wrist_speed = float(np.linalg.norm(np.diff(wrists, axis=0), axis=-1).max() * fps)
    return Descriptors(
        seconds=seconds,
        forward=float(disp @ forward0),
        left=float(disp @ left0),
        path=path,
        speed=path / seconds,
        turn=turn,
        pitch=float(lean.max() - lean[: max(1, int(fps // 4))].mean()),
        wrist_over_shoulder=tuple(over_shoulder),
        wrist_over_head=tuple(over_head),
        swings=tuple(swing),
        ankle_lift=ankle_lift,
        reach=reach,
        forward_reach=forward_reach,
        wrist_speed=wrist_speed,
    )


@dataclass(frozen=True)
class Action:
    """An action label: the plain sentence that asks for it and the rule that says it was done."""

    prompt: str
    rule: str  # the rule in words
    check: Callable[[Descriptors], bool]


def _raised(d: Descriptors, side: int, margin: float = 0.05) -> bool:
    return d.wrist_over_shoulder[side] >= margin


def _lowered(d: Descriptors, side: int) -> bool:
    return d.wrist_over_shoulder[side] < 0.0


def _in_place(d: Descriptors) -> bool:
    return d.path < 1.0


def _straight(d: Descriptors) -> bool:
    return abs(d.turn) < 45.0


LEFT, RIGHT = 0, 1

#: Every content label of the Bandai-Namco data, its plain sentence and its rule.
ACTIONS: dict[str, Action] = {
    "walk": Action(
        "a person walks forward.",
        "moves >= 2 m forward at 0.5-2.2 m/s, turns < 45 deg, an ankle lifts >= 12 cm",
        lambda d: (
            d.forward >= 2.0 and 0.5 <= d.speed <= 2.2 and _straight(d) and d.ankle_lift >= 0.12
        ),
    ),
    "run": Action(
        "a person runs forward.",
        "moves >= 3 m forward at >= 1.8 m/s",
        lambda d: d.forward >= 3.0 and d.speed >= 1.8,
    ),
    "dash": Action(
        "a person dashes forward.",
        "moves >= 4 m forward at >= 2.4 m/s",
        lambda d: d.forward >= 4.0 and d.speed >= 2.4,
    ),
    "walk-back": Action(
        "a person walks backwards.", "moves >= 1.5 m backwards", lambda d: d.forward <= -1.5
    ),
    "walk-left": Action(
        "a person walks diagonally forward to the left.",
        "moves >= 1 m forward and >= 1 m to its left, turns < 45 deg",
        lambda d: d.forward >= 1.0 and d.left >= 1.0 and _straight(d),
    ),
    "walk-right": Action(
        "a person walks diagonally forward to the right.",
        "moves >= 1 m forward and >= 1 m to its right, turns < 45 deg",
        lambda d: d.forward >= 1.0 and d.left <= -1.0 and _straight(d),
    ),
    "walk-turn-left": Action(
        "a person walks forward and turns left.",
        "walks >= 1.5 m and turns >= 45 deg to the left",
        lambda d: d.path >= 1.5 and d.turn >= 45.0,
    ),
    "walk-turn-right": Action(
        "a person walks forward and turns right.",
        "walks >= 1.5 m and turns >= 45 deg to the right",
        lambda d: d.path >= 1.5 and d.turn <= -45.0,
    ),
    "bow": Action(
        "a person bows.",
        "leans the torso >= 20 deg further forward, stays in place",
        lambda d: d.pitch >= 20.0 and _in_place(d),
    ),
    "raise-up-left-hand": Action(
        "a person raises the left hand.",
        "left wrist >= 5 cm above its shoulder, right wrist below its own",
        lambda d: _raised(d, LEFT) and _lowered(d, RIGHT),
    ),
    "raise-up-right-hand": Action(
        "a person raises the right hand.",
        "right wrist >= 5 cm above its shoulder, left wrist below its own",
        lambda d: _raised(d, RIGHT) and _lowered(d, LEFT),
    ),
    "raise-up-both-hands": Action(
        "a person raises both hands.",
        "both wrists >= 5 cm above their shoulders",
        lambda d: _raised(d, LEFT) and _raised(d, RIGHT),
    ),
    "wave-left-hand": Action(
        "a person waves the left hand.",
        "the raised left wrist swings side to side >= 2 times, right wrist below its shoulder",
        lambda d: _raised(d, LEFT) and d.swings[LEFT] >= 2 and _lowered(d, RIGHT),
    ),
    "wave-right-hand": Action(
        "a person waves the right hand.",
        "the raised right wrist swings side to side >= 2 times, left wrist below its shoulder",
        lambda d: _raised(d, RIGHT) and d.swings[RIGHT] >= 2 and _lowered(d, LEFT),
    ),
    "wave-both-hands": Action(
        "a person waves both hands.",
        "both raised wrists swing side to side >= 2 times",
        lambda d: min(d.swings) >= 2 and _raised(d, LEFT) and _raised(d, RIGHT),
    ),
    "bye": Action(
        "a person waves goodbye.",
        "a wrist at chest height or above swings side to side >= 2 times, in place",
        lambda d: max(d.swings) >= 2 and _in_place(d),
    ),
    "byebye": Action(
        "a person waves goodbye energetically.",
        "a wrist at chest height or above swings side to side >= 2 times, near its place (< 1.5 m)",
        lambda d: max(d.swings) >= 2 and d.path < 1.5,
    ),
    "guide": Action(
        "a person shows the way with an arm.",
        "a wrist reaches >= 0.5 m from the pelvis, in place",
        lambda d: d.reach >= 0.5 and _in_place(d),
    ),
    "call": Action(
        "a person calls someone over with a hand.",
        "a wrist reaches >= 0.35 m from the pelvis and moves >= 1.5 m/s, in place",
        lambda d: d.reach >= 0.35 and d.wrist_speed >= 1.5 and _in_place(d),
    ),
    "respond": Action(
        "a person responds to someone.",
        "a wrist rises above its shoulder, in place",
        lambda d: max(d.wrist_over_shoulder) >= 0.05 and _in_place(d),
    ),
    "punch": Action(
        "a person punches forward.",
        "a wrist reaches >= 0.4 m in front of the pelvis at >= 3.5 m/s",
        lambda d: d.forward_reach >= 0.4 and d.wrist_speed >= 3.5,
    ),
    "kick": Action(
        "a person kicks with the right leg.",
        "an ankle lifts >= 0.5 m above the floor without running (< 2 m/s)",
        lambda d: d.ankle_lift >= 0.5 and d.speed < 2.0,
    ),
    "slash": Action(
        "a person slashes with a sword.",
        "a wrist above its shoulder and a wrist reaching >= 0.45 m at >= 4 m/s",
        lambda d: max(d.wrist_over_shoulder) >= 0.05 and d.reach >= 0.45 and d.wrist_speed >= 4.0,
    ),
    "dance-short": Action(
        "a person dances.",
        "wrists reach >= 0.5 m at >= 4 m/s and an ankle lifts >= 0.4 m",
        lambda d: d.reach >= 0.5 and d.wrist_speed >= 4.0 and d.ankle_lift >= 0.4,
    ),
}
ACTIONS["dance-long"] = ACTIONS["dance-short"]


def does_action(label: str, joints, fps: float = 20.0, skeleton: str | Skeleton = "t2m") -> bool:
    """Whether joints (T, J, 3) metres do the action `label` (a key of ACTIONS)."""
    if label not in ACTIONS:
        raise ValueError(f"unknown action {label!r}; known: {sorted(ACTIONS)}")
    return bool(ACTIONS[label].check(describe(joints, fps, skeleton)))
