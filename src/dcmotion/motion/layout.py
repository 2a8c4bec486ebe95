"""The named layout of HumanML3D's redundant motion features (263-d for t2m, 251-d for kit).

Per frame t the feature row is the concatenation, in this order (HumanML3D `process_file`):

| group                  | size      | content                                                      |
| ---------------------- | --------- | ------------------------------------------------------------ |
| `root_rot_velocity`    | 1         | half the yaw increment from t to t+1 (rad/frame), see below   |
| `root_linear_velocity` | 2         | root (x, z) displacement t -> t+1 in the facing frame of t+1  |
| `root_height`          | 1         | root y above the floor (units of the skeleton, m for t2m)    |
| `ric`                  | 3 (J - 1) | joints 1..J-1: x, z relative to the root, y absolute, rotated |
|                        |           | into the facing frame of t                                    |
| `rotations`            | 6 (J - 1) | continuous 6-D local rotations of joints 1..J-1              |
| `local_velocity`       | 3 J       | displacement t -> t+1 of all joints in the facing frame of t  |
| `foot_contact`         | 4         | left ankle, left toe, right ankle, right toe in {0, 1}        |

Code elsewhere asks for slices by name (`layout["ric"]`) instead of writing `4:67`.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache

from dcmotion.motion.skeleton import Skeleton, get_skeleton

__all__ = ["FeatureLayout", "feature_layout", "GROUPS", "ROOT_GROUPS"]

#: The seven feature groups in storage order.
GROUPS = (
    "root_rot_velocity",
    "root_linear_velocity",
    "root_height",
    "ric",
    "rotations",
    "local_velocity",
    "foot_contact",
)

#: Groups that make up the 4-d root block.
ROOT_GROUPS = ("root_rot_velocity", "root_linear_velocity", "root_height")


@dataclass(frozen=True)
class FeatureLayout:
    """Where each feature group lives in a row of `dim` features for a skeleton of J joints."""

    skeleton: str
    num_joints: int

    def sizes(self) -> dict[str, int]:
        j = self.num_joints
        return {
            "root_rot_velocity": 1,
            "root_linear_velocity": 2,
            "root_height": 1,
            "ric": 3 * (j - 1),
            "rotations": 6 * (j - 1),
            "local_velocity": 3 * j,
            "foot_contact": 4,
        }

    def slices(self) -> dict[str, slice]:
        out, start = {}, 0
        for name, size in self.sizes().items():
            out[name] = slice(start, start + size)
            start += size
        out["root"] = slice(0, out["root_height"].stop)
        # Everything the T2M evaluator's movement encoder reads: all but the foot contacts.
        out["no_contact"] = slice(0, out["foot_contact"].start)
        return out

    def __getitem__(self, name: str) -> slice:
        slices = self.slices()
        if name not in slices:
            raise KeyError(f"no feature group {name!r}; groups: {list(slices)}")
        return slices[name]

    @property
    def dim(self) -> int:
        return sum(self.sizes().values())

    def group_slices(self) -> list[tuple[str, slice]]:
        """The seven storage groups in order (no composite slices)."""
        slices = self.slices()
        return [(g, slices[g]) for g in GROUPS]


@cache
def _layout_for(name: str, num_joints: int) -> FeatureLayout:
    return FeatureLayout(skeleton=name, num_joints=num_joints)


def feature_layout(skeleton: str | Skeleton = "t2m") -> FeatureLayout:
    """The feature layout of a skeleton: 263-d for `t2m`, 251-d for `kit`."""
    skel = get_skeleton(skeleton)
    return _layout_for(skel.name, skel.num_joints)
