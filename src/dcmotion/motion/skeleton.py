"""Skeletons as data: the HumanML3D (`t2m`) and KIT-ML (`kit`) kinematic specifications.

Every number here comes from HumanML3D's `paramUtil.py` and `motion_process.py`
(EricGuo5513/HumanML3D, EricGuoICT/HumanML3D); see `docs/representation.md` for the list of
facts and quirks. Nothing else in the package hard-codes joint indices: it asks a `Skeleton`.

Conventions: positions in metres for `t2m` (KIT-ML uses millimetre-scale units), Y up, the body
faces +Z at frame 0 after canonicalisation and its left side is +X.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["Skeleton", "T2M", "KIT", "get_skeleton", "SKELETONS"]


@dataclass(frozen=True)
class Skeleton:
    """A kinematic tree plus the constants HumanML3D's feature extraction needs.

    Attributes:
        name: registry name (`"t2m"`, `"kit"`).
        joint_names: one name per joint, in index order.
        kinematic_chains: chains of joint indices, each starting at its attachment joint. The
            order matters: it is the order in which inverse/forward kinematics walk the tree.
        raw_offsets: (J, 3) unit rest directions of each joint from its parent. These define the
            zero pose of the 6-D rotation features, so they are copied exactly (the head points
            forward and the arms point down in the t2m rest pose).
        target_bone_lengths: (J,) length of the bone ending at each joint in the target skeleton
            (index 0, the root, is 0). Every processed clip is retargeted to these.
        fps: frame rate of the processed data (frames per second).
        foot_joints_left / foot_joints_right: (ankle, toe) indices used for foot contacts.
        face_joints: (r_hip, l_hip, r_shoulder, l_shoulder) used to find the facing direction.
        leg_joints: two joints whose bone lengths set the retargeting scale (HumanML3D's
            `l_idx1, l_idx2`; for t2m the right knee and ankle, i.e. thigh + shin).
        contact_threshold: squared per-frame displacement (units²) below which a foot joint is
            in contact (0.002 m² for t2m; 0.05 for KIT in its own units).
        unit_scale: metres per unit of this skeleton's positions (1.0 for t2m).
    """

    name: str
    joint_names: tuple[str, ...]
    kinematic_chains: tuple[tuple[int, ...], ...]
    raw_offsets: np.ndarray
    target_bone_lengths: np.ndarray
    fps: float
    foot_joints_left: tuple[int, int]
    foot_joints_right: tuple[int, int]
    face_joints: tuple[int, int, int, int]
    leg_joints: tuple[int, int]
    contact_threshold: float
    unit_scale: float = 1.0
    parents: tuple[int, ...] = field(init=False)

    def __post_init__(self) -> None:
        num = len(self.joint_names)
        parents = [-2] * num
        parents[self.kinematic_chains[0][0]] = -1
        for chain in self.kinematic_chains:
            for parent, child in zip(chain[:-1], chain[1:]):
                parents[child] = parent
        if -2 in parents:
            missing = [self.joint_names[i] for i, p in enumerate(parents) if p == -2]
            raise ValueError(f"skeleton {self.name!r}: joints not in any chain: {missing}")
        object.__setattr__(self, "parents", tuple(parents))
        raw = np.asarray(self.raw_offsets, dtype=np.float64)
        lengths = np.asarray(self.target_bone_lengths, dtype=np.float64)
        if raw.shape != (num, 3) or lengths.shape != (num,):
            raise ValueError(
                f"skeleton {self.name!r}: raw_offsets {raw.shape} / target_bone_lengths "
                f"{lengths.shape} do not match {num} joints"
            )
        raw.setflags(write=False)
        lengths.setflags(write=False)
        object.__setattr__(self, "raw_offsets", raw)
        object.__setattr__(self, "target_bone_lengths", lengths)

    @property
    def num_joints(self) -> int:
        return len(self.joint_names)

    @property
    def root(self) -> int:
        return self.kinematic_chains[0][0]

    @property
    def foot_joints(self) -> tuple[int, int, int, int]:
        """Contact order of the features: left (ankle, toe), then right (ankle, toe)."""
        return (*self.foot_joints_left, *self.foot_joints_right)

    @property
    def target_offsets(self) -> np.ndarray:
        """(J, 3) target offsets: raw rest direction times target bone length."""
        return self.raw_offsets * self.target_bone_lengths[:, None]

    @property
    def bones(self) -> list[tuple[int, int]]:
        """(parent, child) pairs for drawing, in chain order."""
        return [(p, c) for chain in self.kinematic_chains for p, c in zip(chain[:-1], chain[1:])]

    def index(self, joint_name: str) -> int:
        try:
            return self.joint_names.index(joint_name)
        except ValueError:
            raise KeyError(
                f"skeleton {self.name!r} has no joint {joint_name!r}; "
                f"joints: {list(self.joint_names)}"
            ) from None


# --- HumanML3D / t2m: the first 22 SMPL joints --------------------------------------------------
_T2M_NAMES = (
    "pelvis",
    "left_hip",
    "right_hip",
    "spine1",
    "left_knee",
    "right_knee",
    "spine2",
    "left_ankle",
    "right_ankle",
    "spine3",
    "left_foot",
    "right_foot",
    "neck",
    "left_collar",
    "right_collar",
    "head",
    "left_shoulder",
    "right_shoulder",
    "left_elbow",
    "right_elbow",
    "left_wrist",
    "right_wrist",
)

# paramUtil.t2m_raw_offsets
_T2M_RAW = np.array(
    [
        [0, 0, 0],
        [1, 0, 0],
        [-1, 0, 0],
        [0, 1, 0],
        [0, -1, 0],
        [0, -1, 0],
        [0, 1, 0],
        [0, -1, 0],
        [0, -1, 0],
        [0, 1, 0],
        [0, 0, 1],
        [0, 0, 1],
        [0, 1, 0],
        [1, 0, 0],
        [-1, 0, 0],
        [0, 0, 1],
        [0, -1, 0],
        [0, -1, 0],
        [0, -1, 0],
        [0, -1, 0],
        [0, -1, 0],
        [0, -1, 0],
    ],
    dtype=np.float64,
)

# Bone lengths (m) of HumanML3D's target skeleton (clip 000021, frame 0). Every released
# HumanML3D clip has exactly these lengths; measured here as the mean over the frames of the
# official new_joints/000000.npy (per-frame spread below 1.5e-7 m).
_T2M_LENGTHS = np.array(
    [
        0.0,
        0.1030740,
        0.1098834,
        0.1315682,
        0.3936232,
        0.3901882,
        0.1431902,
        0.4324330,
        0.4256434,
        0.0573647,
        0.1433818,
        0.1494191,
        0.2193601,
        0.1374868,
        0.1433828,
        0.1030392,
        0.1316140,
        0.1229844,
        0.2568399,
        0.2630919,
        0.2660118,
        0.2698763,
    ]
)

T2M = Skeleton(
    name="t2m",
    joint_names=_T2M_NAMES,
    kinematic_chains=(
        (0, 2, 5, 8, 11),  # right leg
        (0, 1, 4, 7, 10),  # left leg
        (0, 3, 6, 9, 12, 15),  # spine and head
        (9, 14, 17, 19, 21),  # right arm
        (9, 13, 16, 18, 20),  # left arm
    ),
    raw_offsets=_T2M_RAW,
    target_bone_lengths=_T2M_LENGTHS,
    fps=20.0,
    foot_joints_left=(7, 10),
    foot_joints_right=(8, 11),
    face_joints=(2, 1, 17, 16),
    leg_joints=(5, 8),
    contact_threshold=0.002,
    unit_scale=1.0,
)

# --- KIT-ML: the 21-joint MMM subset -----------------------------------------------------------
# Names follow the MMM model (TEMOS-family code). HumanML3D's own labels for the face joints call
# joint 11 "r_hip" and 5 "sdr_r", which is the mirror of the MMM names; the index constants are
# what defines the features, so they are kept exactly and the names are informative only.
_KIT_NAMES = (
    "root",
    "BP",
    "BT",
    "BLN",
    "BUN",
    "LS",
    "LE",
    "LW",
    "RS",
    "RE",
    "RW",
    "LH",
    "LK",
    "LA",
    "LMrot",
    "LF",
    "RH",
    "RK",
    "RA",
    "RMrot",
    "RF",
)

_KIT_RAW = np.array(
    [
        [0, 0, 0],
        [0, 1, 0],
        [0, 1, 0],
        [0, 1, 0],
        [0, 1, 0],
        [1, 0, 0],
        [0, -1, 0],
        [0, -1, 0],
        [-1, 0, 0],
        [0, -1, 0],
        [0, -1, 0],
        [1, 0, 0],
        [0, -1, 0],
        [0, -1, 0],
        [0, 0, 1],
        [0, 0, 1],
        [-1, 0, 0],
        [0, -1, 0],
        [0, -1, 0],
        [0, 0, 1],
        [0, 0, 1],
    ],
    dtype=np.float64,
)

# KIT-ML's target skeleton is clip 03950, which is not available here. KIT-ML's joints come from
# a fixed-proportion MMM skeleton (Language2Pose's preprocessing, chahuja/language2pose
# src/skeleton/mmm.xml translations with y and z swapped, body height 1000 units), so every clip
# has the same bone lengths; these are those lengths in KIT units. Arms, legs and feet agree with
# the official MMM reference table; the spine and shoulder entries (joints 1, 2, 3, 5, 8) differ
# from that table (40 / 60 / 210 / 112.2) and are the least certain. Only the leg joints'
# lengths (17, 18: 245 + 246) enter the retargeting scale. Check with any KIT-ML new_joints file
# (see docs/representation.md) and pass your own Skeleton if it differs.
_KIT_LENGTHS = np.array(
    [
        0.0,
        80.0,
        120.0,
        44.0,
        30.0,
        110.0,
        188.0,
        145.0,
        110.0,
        188.0,
        145.0,
        52.0,
        245.0,
        246.0,
        30.2736,
        56.2893,
        52.0,
        245.0,
        246.0,
        30.2736,
        56.2873,
    ]
)

KIT = Skeleton(
    name="kit",
    joint_names=_KIT_NAMES,
    kinematic_chains=(
        (0, 11, 12, 13, 14, 15),
        (0, 16, 17, 18, 19, 20),
        (0, 1, 2, 3, 4),
        (3, 5, 6, 7),
        (3, 8, 9, 10),
    ),
    raw_offsets=_KIT_RAW,
    target_bone_lengths=_KIT_LENGTHS,
    fps=12.5,
    foot_joints_left=(19, 20),
    foot_joints_right=(14, 15),
    face_joints=(11, 16, 5, 8),
    leg_joints=(17, 18),
    contact_threshold=0.05,
    unit_scale=0.001,
)

SKELETONS: dict[str, Skeleton] = {"t2m": T2M, "kit": KIT}


def get_skeleton(skeleton: str | Skeleton) -> Skeleton:
    """Look up a skeleton by name (`"t2m"`, `"kit"`); a `Skeleton` is returned unchanged."""
    if isinstance(skeleton, Skeleton):
        return skeleton
    try:
        return SKELETONS[skeleton]
    except (KeyError, TypeError):
        raise ValueError(
            f"unknown skeleton {skeleton!r}; expected one of {sorted(SKELETONS)}"
        ) from None
