"""A rigid skeleton fitted to joint positions: one motion behind every file format.

Generated joints are not rigid: the model predicts every joint's position, not a pose of a
skeleton, so bone lengths drift (by up to 20 cm on the bundled model's motions) and the hips,
spine3, neck and collars, which SMPL keeps rigid with each other, change shape. Animation files
(BVH, glTF, FBX) store one rotation per joint on a skeleton of fixed bones, so something has to
choose rotations that bring a rigid skeleton as close as possible to the joints. `fit_skeleton`
does that once; every writer then uses its result.

The skeleton (`RigidMotion.offsets`, the rest pose): every bone has the skeleton's target length
(`Skeleton.target_bone_lengths`). Bones from joints with one child point along
`T2M_REST_DIRECTIONS` (a T-pose, Y up, facing +Z, left on +X). The children of the pelvis (hips,
spine1) and of spine3 (neck, collars) are rigid with their parent, at directions that differ
from subject to subject, so their rest directions are the motion's own typical (median)
directions in the frame those children span (`_body_frame_directions`).

Rotations: joint j's rotation `local_rotations[:, j]` (relative to its parent's frame) turns the
offsets of all its children; globally G_j = G_parent(j) L_j and p_c = p_j + G_j offsets[c]
(BVH and glTF semantics; leaves carry the identity).

The fit minimises, per frame t,

    E_t = sum_j w_j(t) |p_j(t) - x_j(t)|^2

over the root translation and the rotations of the 17 joints with children, where x are the
target joints: the given joints, with planted feet pinned (below). Weights: end effectors
(wrists, ankles, toes) 10, the head 3, every other joint 1, planted foot joints 200: with bones
that cannot all match, the hands and feet land on target and the error is spread over the
joints between them.

Solver: an analytic initialisation followed by a few Levenberg-Marquardt steps on all frames at
once.
- Initialisation (exact for rigid joints, so real motions come back to rounding error): the
  pelvis and spine3 take the rotation that best aligns their children's offsets with the
  observed bones (Kabsch); a joint with one child takes the smallest rotation from where its
  parent's rotation puts the bone to the observed bone (no twist relative to the parent).
- Levenberg-Marquardt (Nocedal & Wright, "Numerical Optimization", 2nd ed., Sec. 10.3): the
  Jacobian of p_j with respect to a small rotation a_k (axis-angle, world axes) of the subtree
  of an ancestor k about p_k is -[p_j - p_k]_x, and with respect to the root translation the
  identity (the geometric Jacobian of robotics; Buss, "Introduction to Inverse Kinematics with
  Jacobian Transpose, Pseudoinverse and Damped Least Squares methods", 2004, Sec. 4). The
  (T, 66, 54) Jacobian and the T normal equations (54 x 54) are built and solved as batched
  array operations, no loop over frames. Each frame accepts a step only when it lowers E_t and
  adapts its own damping (x0.3 after a success, x10 after a failure). The damping keeps the
  steps small where a direction does not change positions (the twist of a bone about itself),
  so twist stays where the initialisation put it.
Why this and not gradient descent (Adam) on all frames: the problem is a small nonlinear least
squares per frame, which Gauss-Newton solves in a handful of steps to machine precision, where
first-order methods need hundreds of steps and a learning rate; each step here costs a few
milliseconds for 200 frames.

Planted feet: with contact channels c (T, 4) (left ankle, left toe, right ankle, right toe, as
in the features' `foot_contact` group), each run of frames where a joint is planted (c > 0.5,
and the joint moves less than HumanML3D's own contact threshold) pins that joint's target to
the run's mean position and weights it 200, so the foot stands still; around the run the pin's
correction fades out linearly over `blend` frames, so the foot does not jump when it lifts
(`foot_targets`); a toe pinned while its ankle is pinned sits at the skeleton's foot-bone length
from the ankle's pin (a generated foot's own length differs by centimetres, and a rigid foot
could not reach both means). This is the usual foot-lock of animation pipelines, driven by the
model's own contact labels (Guo et al. 2022, "Generating Diverse and Natural 3D Human Motions
from Text", Sec. 3 for the labels). A run whose foot strays more than `max_spread` (3 cm) from
its mean is not pinned: there the labels disagree with the joints (a body that glides with all
four contacts on), pinning would pull the body far from the generated motion, and the fix that
belongs there is moving the root (`dcmotion.motion.contact.remove_foot_sliding`, the
pipeline's foot clean-up), not bending the legs.

Smoothness in time: the initialisation is a continuous function of the joints and every step is
a damped, continuous correction, so a smooth input gives a smooth fit; the foot pins fade in and
out over `blend` frames instead of switching.

Shapes: joints (T, J, 3) in metres; rotations (T, J, 3, 3); numpy in, numpy out (float64).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from dcmotion.motion.features import MotionShapeError, features_to_joints
from dcmotion.motion.layout import feature_layout
from dcmotion.motion.rotation import best_fit_rotation, matrix_to_quat, qbetween, quat_to_matrix
from dcmotion.motion.skeleton import T2M, Skeleton, get_skeleton

__all__ = [
    "RigidMotion",
    "LOCK_TOLERANCE",
    "T2M_REST_DIRECTIONS",
    "as_joints_and_contacts",
    "fit_skeleton",
    "foot_targets",
]

#: Rest-pose direction of each t2m bone (unit vectors, Y up, facing +Z, left +X): a T-pose. The
#: bones from the pelvis (hips, spine1) and from spine3 (neck, collars) take their directions
#: from the motion instead (see the module docstring), so those rows are NaN.
T2M_REST_DIRECTIONS = np.array(
    [
        [0, 0, 0],
        [np.nan] * 3,
        [np.nan] * 3,
        [np.nan] * 3,
        [0, -1, 0],
        [0, -1, 0],
        [0, 1, 0],
        [0, -1, 0],
        [0, -1, 0],
        [0, 1, 0],
        [0, 0, 1],
        [0, 0, 1],
        [np.nan] * 3,
        [np.nan] * 3,
        [np.nan] * 3,
        [0, 1, 0],
        [1, 0, 0],
        [-1, 0, 0],
        [1, 0, 0],
        [-1, 0, 0],
        [1, 0, 0],
        [-1, 0, 0],
    ],
    dtype=np.float64,
)
T2M_REST_DIRECTIONS.setflags(write=False)

# Joints with several children: (left child, right child, up child) span a body frame.
_T2M_FRAME_CHILDREN = {
    "pelvis": ("left_hip", "right_hip", "spine1"),
    "spine3": ("left_collar", "right_collar", "neck"),
}
_END_EFFECTORS = (
    "left_wrist",
    "right_wrist",
    "left_ankle",
    "right_ankle",
    "left_foot",
    "right_foot",
)
_END_WEIGHT, _HEAD_WEIGHT, _PLANTED_WEIGHT = 10.0, 3.0, 200.0
#: The most a foot joint labelled planted in `RigidMotion.planted` moves between frames, metres.
LOCK_TOLERANCE = 0.01


@dataclass(frozen=True, eq=False)
class RigidMotion:
    """A motion of a rigid skeleton: rest offsets, rotations per joint and a root path.

    Attributes:
        joints: (T, J, 3) joint positions (forward kinematics of the rest), metres.
        local_rotations: (T, J, 3, 3) rotation of each joint in its parent's frame (the root's
            in the world); it turns the offsets of the joint's children. Leaves: identity.
        root_translation: (T, 3) position of the root joint.
        offsets: (J, 3) rest offset of each joint from its parent (root: zeros), metres.
        fps: frames per second.
        skeleton: joint names, parents and chains.
        contacts: (T, 4) the contact channels used for the feet, or None.
        planted: (T, 4) in {0, 1}, or None without contacts: the contact labels of this motion
            in HumanML3D's convention (row t: the step t -> t+1; the last row 0). 1 where the
            channel calls the foot joint planted (> 0.5) and the fitted joint moves less than
            `LOCK_TOLERANCE` to the next frame; 0 where a generated foot glides under a
            "planted" label. The writers store these, so every foot a written motion calls
            planted stands still.
    """

    joints: np.ndarray
    local_rotations: np.ndarray
    root_translation: np.ndarray
    offsets: np.ndarray
    fps: float
    skeleton: Skeleton = T2M
    contacts: np.ndarray | None = None
    planted: np.ndarray | None = None

    @property
    def num_frames(self) -> int:
        return self.joints.shape[0]

    @property
    def joint_names(self) -> tuple[str, ...]:
        return self.skeleton.joint_names

    @property
    def parents(self) -> tuple[int, ...]:
        return self.skeleton.parents

    @cached_property
    def global_rotations(self) -> np.ndarray:
        """(T, J, 3, 3) rotation of each joint in the world."""
        return _forward(
            self.skeleton.parents, self.offsets, self.local_rotations, self.root_translation
        )[1]

    @property
    def local_quaternions(self) -> np.ndarray:
        """(T, J, 4) unit quaternions (w, x, y, z) of `local_rotations`, w >= 0."""
        q = matrix_to_quat(self.local_rotations)
        return np.where(q[..., :1] < 0, -q, q)

    @property
    def rest_positions(self) -> np.ndarray:
        """(J, 3) joint positions of the rest pose with the root at the origin."""
        eye = np.broadcast_to(np.eye(3), (1, len(self.offsets), 3, 3))
        return _forward(self.skeleton.parents, self.offsets, eye, np.zeros((1, 3)))[0][0]

    def bone_lengths(self) -> np.ndarray:
        """(T, J) distance of every joint from its parent in `joints` (root: 0)."""
        parents = np.array([max(p, 0) for p in self.skeleton.parents])
        return np.linalg.norm(self.joints - self.joints[:, parents], axis=-1)


# --- helpers -------------------------------------------------------------------------------------
#: Bounds of the per-frame Levenberg-Marquardt damping (m^2) as steps are accepted or refused.
MIN_DAMPING, MAX_DAMPING = 1e-9, 1e6


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)


def _children(parents) -> list[list[int]]:
    return [[c for c, p in enumerate(parents) if p == j] for j in range(len(parents))]


def _forward(parents, offsets, local, root) -> tuple[np.ndarray, np.ndarray]:
    """Positions (T, J, 3) and global rotations (T, J, 3, 3), parents before children."""
    pos = np.empty(local.shape[:-1], dtype=np.float64)
    glob = np.empty(local.shape, dtype=np.float64)
    for j, p in enumerate(parents):
        if p < 0:
            pos[:, j] = root
            glob[:, j] = local[:, j]
        else:
            pos[:, j] = pos[:, p] + glob[:, p] @ offsets[j]
            glob[:, j] = glob[:, p] @ local[:, j]
    return pos, glob


def _rodrigues(a: np.ndarray) -> np.ndarray:
    """(..., 3) axis-angle -> (..., 3, 3) rotation matrices (Rodrigues' formula)."""
    angle = np.linalg.norm(a, axis=-1)[..., None, None]
    k = np.zeros(a.shape + (3,))
    k[..., 0, 1], k[..., 0, 2], k[..., 1, 2] = -a[..., 2], a[..., 1], -a[..., 0]
    k = k - np.swapaxes(k, -1, -2)
    small = angle < 1e-8
    safe = np.where(small, 1.0, angle)
    s = np.where(small, 1.0, np.sin(safe) / safe)
    c = np.where(small, 0.5, (1.0 - np.cos(safe)) / safe**2)
    return np.eye(3) + s * k + c * (k @ k)


def _body_frame_directions(joints: np.ndarray, j: int, left: int, right: int, up: int, kids):
    """Typical directions (unit) of the bones j -> kids in the body frame the children span.

    The frame: x from the right child to the left child, y the up child's direction made
    orthogonal to x, z = x × y (forward). The per-component median over frames, normalised: for
    a rigid body every frame gives the same directions, and for an edit (a real motion with a
    generated part whose girdle has another shape) the majority of frames decides.
    """
    x = _unit(joints[:, left] - joints[:, right])
    u = joints[:, up] - joints[:, j]
    y = _unit(u - (u * x).sum(-1, keepdims=True) * x)
    frame = np.stack((x, y, np.cross(x, y)), axis=-1)  # (T, 3, 3), columns x y z
    local = np.einsum("tba,tkb->tka", frame, _unit(joints[:, kids] - joints[:, j : j + 1]))
    return _unit(np.median(local, axis=0))


def as_joints_and_contacts(motion, skeleton: str | Skeleton = "t2m"):
    """(T, J, 3) float64 joints and the (T, 4) contact channels (or None) of a motion.

    Args:
        motion: joints (T, J, 3) or raw HumanML3D features (T, F) (joints recovered with
            `features_to_joints`, contacts its `foot_contact` group); numpy or torch.
    Raises:
        MotionShapeError: another shape, no frames, or a value that is not finite.
    """
    skel = get_skeleton(skeleton)
    if hasattr(motion, "detach"):
        motion = motion.detach().cpu().numpy()
    arr = np.asarray(motion, dtype=np.float64)
    layout = feature_layout(skel)
    contacts = None
    if arr.ndim == 2 and arr.shape[-1] == layout.dim:
        if not np.isfinite(arr).all():
            raise MotionShapeError(
                f"features of shape {arr.shape}: expected all values finite, "
                f"found {int((~np.isfinite(arr)).sum())} NaN/inf"
            )
        contacts = arr[:, layout["foot_contact"]].copy()
        arr = features_to_joints(arr, skel)
    if arr.ndim != 3 or arr.shape[1:] != (skel.num_joints, 3):
        raise MotionShapeError(
            f"expected {skel.name} joints (T, {skel.num_joints}, 3) or HumanML3D features "
            f"(T, {layout.dim}), got shape {arr.shape}"
        )
    if arr.shape[0] < 1:
        raise MotionShapeError(f"motion of shape {arr.shape}: expected at least 1 frame")
    if not np.isfinite(arr).all():
        raise MotionShapeError(
            f"motion of shape {arr.shape}: expected all values finite, found "
            f"{int((~np.isfinite(arr)).sum())} NaN/inf"
        )
    return arr, contacts


def foot_targets(
    joints: np.ndarray,
    contacts: np.ndarray,
    feet,
    *,
    threshold: float = 0.5,
    step_limit: float = 0.002,
    max_spread: float = 0.03,
    blend: int = 4,
    foot_lengths=None,
) -> tuple[np.ndarray, np.ndarray]:
    """Targets with planted feet pinned, and which foot joints are pinned.

    A foot joint is planted in row t (the step from frame t to t+1, HumanML3D's convention)
    when its contact channel is above `threshold` and its squared displacement t -> t+1 is
    below `step_limit` (HumanML3D's own definition of a contact, `Skeleton.contact_threshold`,
    which generated labels do not always respect). A run of planted rows start .. stop-1 pins
    the joint's target at frames start .. stop-1 to the mean position over those frames, so the
    foot stands exactly still while the labels call it planted, unless the joint strays
    more than `max_spread` from that mean (a sliding foot the labels call planted): such a run
    is left as the model made it rather than dragging the body metres away from the generated
    motion. Around a pinned run the correction fades out linearly over `blend` frames, so the
    foot does not jump when it lifts.

    Generated feet are not rigid: the ankle-to-toe distance of the joints differs from the
    skeleton's foot bone (by 2-4 cm on generated motions), so an ankle and a toe pinned at their
    own means cannot both be reached by a rigid foot, and the fit would split the difference,
    moving both. With `foot_lengths`, a toe run that overlaps a pinned run of its ankle is pinned
    at the foot bone's length from the ankle's pin instead, along the direction between the two
    means: both stay still and the foot keeps its generated direction.

    Args:
        joints: (T, J, 3) metres.
        contacts: (T, 4) contact channels of the joints `feet` (4 indices: left ankle, left
            toe, right ankle, right toe).
        threshold: contact channel value above which a joint counts as planted.
        step_limit: squared metres per frame.
        max_spread: metres.
        blend: frames.
        foot_lengths: None, or the (2,) ankle-to-toe bone lengths (metres) of the left and
            right foot of the skeleton that will be fitted.
    Returns:
        targets (T, J, 3) (a copy of `joints` with the pinned foot joints moved) and pinned
        (T, 4) in {0, 1}: the planted rows whose run is pinned (the last row is never planted:
        it labels no step).
    """
    contacts = np.asarray(contacts, dtype=np.float64)
    if contacts.shape != (joints.shape[0], len(feet)):
        raise MotionShapeError(
            f"contacts of shape {contacts.shape}: expected ({joints.shape[0]}, {len(feet)})"
        )
    frames = np.arange(joints.shape[0])
    step = np.zeros((joints.shape[0], len(feet)))
    step[:-1] = (np.diff(joints[:, feet], axis=0) ** 2).sum(-1)
    step[-1] = step[-2] if len(step) > 1 else 0.0
    planted = (contacts > threshold) & (step < step_limit)
    planted[-1] = False
    pinned = np.zeros_like(planted)
    targets = joints.copy()
    if foot_lengths is not None:
        foot_lengths = np.asarray(foot_lengths, dtype=np.float64)
        if foot_lengths.shape != (2,) or not (np.isfinite(foot_lengths).all()):
            raise ValueError(f"foot_lengths: expected (2,) finite metres, got {foot_lengths}")
    anchors = np.full((joints.shape[0], len(feet), 3), np.nan)  # each pinned row's pin
    for k in (0, 2, 1, 3):  # the ankles' pins first: a toe's pin may follow its ankle's
        j = feet[k]
        flags = np.concatenate(([False], planted[:, k], [False]))
        edges = np.flatnonzero(flags[1:] != flags[:-1])
        offset = np.zeros((joints.shape[0], 3))
        strength = np.zeros(joints.shape[0])
        for start, stop in zip(edges[::2], edges[1::2]):  # run = rows start .. stop-1
            end = stop  # frame `stop` ends the run's last step; it is the lift-off's to move
            anchor = joints[start:end, j].mean(axis=0)
            if np.linalg.norm(joints[start:end, j] - anchor, axis=-1).max() > max_spread:
                continue
            if foot_lengths is not None and k in (1, 3):
                heel = anchors[start:stop, k - 1]
                heel = heel[np.isfinite(heel[:, 0])]
                if len(heel):  # the ankle's pin this run overlaps longest
                    pins, counts = np.unique(heel, axis=0, return_counts=True)
                    heel = pins[counts.argmax()]
                    along = anchor - heel
                    norm = np.linalg.norm(along)
                    if norm > 1e-9:
                        anchor = heel + along * (foot_lengths[k // 2] / norm)
            pinned[start:stop, k] = True
            anchors[start:stop, k] = anchor
            # fade: 1 inside the run, falling linearly to 0 `blend` frames outside it; outside,
            # the correction is the one at the nearest frame of the run
            near = np.clip(frames, start, end - 1)
            fade = np.clip(1.0 - np.abs(frames - near) / (blend + 1), 0.0, 1.0)
            take = fade > strength
            offset[take] = fade[take, None] * (anchor - joints[near[take], j])
            strength[take] = fade[take]
        targets[:, j] = joints[:, j] + offset
    return targets, pinned.astype(np.float64)


# --- the fit -------------------------------------------------------------------------------------
def _rest_offsets(joints: np.ndarray, skel: Skeleton, lengths: np.ndarray) -> np.ndarray:
    directions = T2M_REST_DIRECTIONS.copy()
    children = _children(skel.parents)
    for name, (left, right, up) in _T2M_FRAME_CHILDREN.items():
        j = skel.index(name)
        directions[children[j]] = _body_frame_directions(
            joints, j, skel.index(left), skel.index(right), skel.index(up), children[j]
        )
    offsets = directions * lengths[:, None]
    offsets[skel.root] = 0.0
    return offsets


def _initial_rotations(targets: np.ndarray, parents, offsets: np.ndarray) -> np.ndarray:
    """(T, J, 3, 3) local rotations: Kabsch for several children, smallest swing for one."""
    frames, num = targets.shape[:2]
    children = _children(parents)
    glob = np.empty((frames, num, 3, 3))
    eye = np.broadcast_to(np.eye(3), (frames, 3, 3))
    for j in range(num):  # parents come before children in the t2m order
        kids, p = children[j], parents[j]
        parent_rot = glob[:, p] if p >= 0 else eye
        if len(kids) >= 2:
            observed = targets[:, kids] - targets[:, j : j + 1]
            glob[:, j] = best_fit_rotation(offsets[kids], observed)
        elif len(kids) == 1:
            c = kids[0]
            predicted = np.einsum("tab,b->ta", parent_rot, offsets[c])
            swing = quat_to_matrix(qbetween(predicted, targets[:, c] - targets[:, j]))
            glob[:, j] = swing @ parent_rot
        else:
            glob[:, j] = parent_rot
    local = glob.copy()
    for j, p in enumerate(parents):
        if p >= 0:
            local[:, j] = np.swapaxes(glob[:, p], -1, -2) @ glob[:, j]
    return local


def fit_skeleton(
    motion,
    contacts=None,
    *,
    skeleton: str | Skeleton = "t2m",
    fps: float | None = None,
    bone_lengths="target",
    iterations: int = 6,
    damping: float = 1e-4,
    max_spread: float = 0.03,
    blend: int = 4,
) -> RigidMotion:
    """Fit the rigid skeleton's rotations and root path to joints (see the module docstring).

    Args:
        motion: joints (T, J, 3) in metres or raw HumanML3D features (T, F); numpy or torch.
        contacts: (T, 4) foot contact channels (left ankle, left toe, right ankle, right toe);
            default the features' `foot_contact` group when `motion` is features, else none.
            Pass False to ignore the features' contacts.
        skeleton: "t2m" (the only skeleton with a rest pose here).
        fps: frames per second stored in the result (default the skeleton's).
        bone_lengths: "target" (the skeleton's), "mean" (the motion's own mean lengths) or a
            (J,) array, metres.
        iterations: Levenberg-Marquardt steps after the initialisation.
        damping: Levenberg-Marquardt damping (added to the normal matrix, m^2).
        max_spread, blend: the farthest a planted foot may stray from its pin and still be
            pinned (metres), and over how many frames a pin fades in and out (`foot_targets`).
    Returns:
        A `RigidMotion`; its `joints` have exactly the rest offsets' bone lengths.
    Raises:
        MotionShapeError: a motion of another shape, without frames or with NaN/inf.
    """
    skel = get_skeleton(skeleton)
    if skel.name != "t2m":
        raise ValueError(f"fit_skeleton: only the t2m skeleton has a rest pose, got {skel.name!r}")
    joints, feature_contacts = as_joints_and_contacts(motion, skel)
    if contacts is None:
        contacts = feature_contacts
    elif contacts is False:
        contacts = None
    fps = float(skel.fps if fps is None else fps)
    if not (np.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be a positive number, got {fps}")
    if isinstance(bone_lengths, str):
        if bone_lengths == "target":
            lengths = np.asarray(skel.target_bone_lengths, dtype=np.float64)
        elif bone_lengths == "mean":
            parents_idx = [max(p, 0) for p in skel.parents]
            lengths = np.linalg.norm(joints - joints[:, parents_idx], axis=-1).mean(axis=0)
        else:
            raise ValueError(
                f"bone_lengths must be 'target', 'mean' or an array, got {bone_lengths!r}"
            )
    else:
        lengths = np.asarray(bone_lengths, dtype=np.float64)
        if lengths.shape != (skel.num_joints,) or not np.isfinite(lengths).all():
            raise ValueError(
                f"bone_lengths: expected ({skel.num_joints},) finite metres, got "
                f"shape {lengths.shape}"
            )

    frames, num = joints.shape[:2]
    parents = skel.parents
    weights = np.ones((frames, num))
    for name in _END_EFFECTORS:
        weights[:, skel.index(name)] = _END_WEIGHT
    weights[:, skel.index("head")] = _HEAD_WEIGHT
    targets = joints
    if contacts is not None:
        contacts = np.asarray(contacts, dtype=np.float64)
        if not np.isfinite(contacts).all():
            raise MotionShapeError("contacts: expected all values finite")
        feet = list(skel.foot_joints)
        targets, planted = foot_targets(
            joints,
            contacts,
            feet,
            step_limit=skel.contact_threshold,
            max_spread=max_spread,
            blend=blend,
            foot_lengths=lengths[[feet[1], feet[3]]],
        )
        weights[:, feet] = np.where(planted > 0, _PLANTED_WEIGHT, weights[:, feet])

    offsets = _rest_offsets(joints, skel, lengths)
    local = _initial_rotations(targets, parents, offsets)
    root = targets[:, skel.root].copy()

    children = _children(parents)
    rotating = [k for k in range(num) if children[k]]  # joints whose rotation moves a joint
    ancestor = np.zeros((num, len(rotating)))
    for j in range(num):
        p = parents[j]
        while p >= 0:
            ancestor[j, rotating.index(p)] = 1.0
            p = parents[p]
    parent_of = [max(parents[k], 0) for k in rotating]
    has_parent = np.array([parents[k] >= 0 for k in rotating])
    w_rows = np.repeat(weights, 3, axis=1)  # (T, 3J)
    n_par = 3 * (1 + len(rotating))
    eye_par = np.eye(n_par)
    # Jacobian layout [frame, joint, row, block, column]: block 0 the root translation (the
    # identity for every joint), block 1 + i the rotation of joint rotating[i]
    jac = np.zeros((frames, num, 3, 1 + len(rotating), 3))
    jac[:, :, [0, 1, 2], 0, [0, 1, 2]] = 1.0

    def cost(pos):
        return (weights * ((targets - pos) ** 2).sum(-1)).sum(-1)  # (T,)

    pos, glob = _forward(parents, offsets, local, root)
    current = cost(pos)
    mu = np.full(frames, damping)
    for _ in range(iterations):
        resid = (targets - pos).reshape(frames, 3 * num)
        # d/da_k p_j = a_k x (p_j - p_k) = -[p_j - p_k]_x for every ancestor k of j
        lever = (pos[:, :, None, :] - pos[:, None, rotating, :]) * ancestor[None, :, :, None]
        jac[:, :, 0, 1:, 1], jac[:, :, 0, 1:, 2] = lever[..., 2], -lever[..., 1]
        jac[:, :, 1, 1:, 0], jac[:, :, 1, 1:, 2] = -lever[..., 2], lever[..., 0]
        jac[:, :, 2, 1:, 0], jac[:, :, 2, 1:, 1] = lever[..., 1], -lever[..., 0]
        jac_flat = jac.reshape(frames, 3 * num, n_par)
        jw = jac_flat * w_rows[..., None]
        normal = np.swapaxes(jw, 1, 2) @ jac_flat
        normal = normal + mu[:, None, None] * (
            eye_par * normal.diagonal(0, 1, 2)[:, None, :] + eye_par * 1e-3
        )
        step = np.linalg.solve(normal, (np.swapaxes(jw, 1, 2) @ resid[..., None]))[..., 0]
        new_root = root + step[:, :3]
        axes = step[:, 3:].reshape(frames, len(rotating), 3)  # world axes
        # a world axis w of joint k is the axis R_p^T w in its parent's frame (the root's parent
        # frame is the world)
        local_axes = np.where(
            has_parent[None, :, None],
            np.einsum("tiba,tib->tia", glob[:, parent_of], axes),
            axes,
        )
        new_local = local.copy()
        new_local[:, rotating] = _rodrigues(local_axes) @ local[:, rotating]
        new_pos, new_glob = _forward(parents, offsets, new_local, new_root)
        new_cost = cost(new_pos)
        better = new_cost < current  # per frame: accept and trust the model more, or reject
        local = np.where(better[:, None, None, None], new_local, local)
        root = np.where(better[:, None], new_root, root)
        pos = np.where(better[:, None, None], new_pos, pos)
        glob = np.where(better[:, None, None, None], new_glob, glob)
        current = np.where(better, new_cost, current)
        # bounded below: a bone along its joint's rotation axis gives the normal matrix a null
        # direction (its twist), which only the damping keeps solvable
        mu = np.clip(np.where(better, mu * 0.3, mu * 10.0), MIN_DAMPING, MAX_DAMPING)
    # re-orthonormalise (products of many small rotations drift by ~1e-15 per step)
    u, _, vt = np.linalg.svd(local)
    local = u @ vt
    local[:, [j for j in range(num) if not children[j]]] = np.eye(3)  # leaves: no rotation
    pos, _ = _forward(parents, offsets, local, root)
    standing = None
    if contacts is not None:
        standing = np.zeros_like(planted)
        steps = np.linalg.norm(np.diff(pos[:, feet], axis=0), axis=-1)  # (T-1, 4) metres
        standing[:-1] = (contacts[:-1] > 0.5) & (steps < LOCK_TOLERANCE)
    return RigidMotion(
        joints=pos,
        local_rotations=local,
        root_translation=root,
        offsets=offsets,
        fps=fps,
        skeleton=skel,
        contacts=contacts,
        planted=standing,
    )
