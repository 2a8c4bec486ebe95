"""Retargeting a BVH skeleton to the t2m joints: declarative joint maps and resampling.

A joint map says where each of the 22 t2m joints sits on the source skeleton: one source joint
(or End Site, named "<parent>_end"), or a weighted blend of several, e.g. spine2 halfway between
two source spine joints. It also gives the source's units (metres per unit), its axes (a 3x3
matrix or a named convention taking source coordinates to Y up) and whether to mirror left and
right. Maps are YAML files; `bandai_namco` ships with dcmotion (`dcmotion/io/maps/`):

    skeleton: t2m            # target skeleton (default t2m)
    scale: cm                # metres per source unit: a number, or m / cm / mm / inch
    axes: y_up               # y_up (identity), z_up, or a 3x3 matrix [[...], [...], [...]]
    mirror: false            # negate x and swap left_* / right_* after mapping
    joints:
      pelvis: Hips                         # one source joint
      spine3: {Chest: 0.8, Neck: 0.2}      # a blend: weights summing to 1
      ...

The result keeps the source's bone lengths and proportions; `joints_to_features` then sets the
t2m target lengths, puts the motion on the floor and turns it to face +Z.

Resampling to the target frame rate interpolates the source's local joint rotations with slerp
and its local translations (the root's trajectory) linearly, then runs forward kinematics. This
is exact for constant angular and linear velocities and keeps every bone its length. Measured on
205 Bandai-Namco clips by dropping every other 30 fps frame and interpolating it back (errors on
the restored frames, t2m joints; 30 -> 20 fps interpolates over half that step, so expect about
a quarter of these): joints 2.11 mm mean / 16.5 mm p99 for slerp against 2.15 / 18.1 for linear
interpolation of positions; feet in contact 0.46 against 0.24 mm mean (a point at rest stays at
rest under position interpolation, and moves by a second-order amount under FK); bone lengths
exact against 0.4 mm mean and 78 mm worst (the chord of a fast turn), which shows as bones
pumping at the output rate. Both keep the feet far below HumanML3D's contact threshold (4.5 cm
per frame); slerp is chosen for the bones.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np
import yaml

from dcmotion.io.bvh import BvhMotion, end_site_positions, read_bvh, tree_forward_kinematics
from dcmotion.io.files import MotionFileError
from dcmotion.motion.rotation import qslerp, quat_to_matrix
from dcmotion.motion.skeleton import Skeleton, get_skeleton

__all__ = [
    "AXES",
    "UNITS",
    "JointMap",
    "JointMapError",
    "apply_joint_map",
    "bvh_to_t2m_joints",
    "load_joint_map",
    "resample_local_motion",
    "resample_positions",
    "resample_times",
    "shipped_joint_maps",
]

#: Named unit scales (metres per unit).
UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001, "inch": 0.0254}

#: Named axis conventions: v_yup = M @ v_source. Facing does not matter (joints_to_features
#: turns every clip to face +Z); the up axis and the handedness do.
AXES = {
    "y_up": np.eye(3),
    # Z up, right-handed (Blender, 3ds Max, AMASS): (x, y, z) -> (x, z, -y)
    "z_up": np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]]),
}

_MAP_KEYS = ("name", "description", "skeleton", "scale", "axes", "mirror", "joints")


class JointMapError(MotionFileError):
    """A joint map that cannot be used: names the map, the joint and what was expected."""


@dataclass(frozen=True, eq=False)
class JointMap:
    """Where each target joint is on a source skeleton.

    Attributes:
        joints: target joint name -> {source joint name: weight}, weights summing to 1.
        scale: metres per source unit.
        axes: (3, 3) orthogonal matrix taking source coordinates to Y up: v = axes @ v_source.
        mirror: negate x and swap left/right joints after mapping.
        skeleton: the target skeleton's name (`t2m`).
        source: the file the map came from, for messages.
    """

    joints: dict[str, dict[str, float]]
    scale: float = 1.0
    axes: np.ndarray = field(default_factory=lambda: np.eye(3))
    mirror: bool = False
    skeleton: str = "t2m"
    source: str = "<joint map>"

    @classmethod
    def identity(cls, skeleton: str | Skeleton = "t2m", *, scale: float = 1.0) -> JointMap:
        """Each target joint from the source joint of the same name (e.g. dcmotion's BVH)."""
        skel = get_skeleton(skeleton)
        return cls(
            joints={n: {n: 1.0} for n in skel.joint_names},
            scale=scale,
            skeleton=skel.name,
            source=f"<identity map for {skel.name}>",
        )

    @classmethod
    def from_dict(cls, data, source: str = "<joint map>") -> JointMap:
        """Build and validate a map from parsed YAML (see the module docstring)."""

        def fail(msg: str) -> JointMapError:
            return JointMapError(f"{source}: {msg}")

        if not isinstance(data, dict):
            raise fail(f"expected a mapping with keys {list(_MAP_KEYS)}, got {type(data).__name__}")
        unknown = sorted(set(data) - set(_MAP_KEYS))
        if unknown:
            raise fail(f"unknown key(s) {unknown}; expected keys among {list(_MAP_KEYS)}")
        try:
            skel = get_skeleton(data.get("skeleton", "t2m"))
        except ValueError as exc:
            raise fail(str(exc)) from None

        scale = data.get("scale", 1.0)
        if isinstance(scale, str):
            if scale not in UNITS:
                raise fail(f"scale {scale!r}: expected a number or one of {list(UNITS)}")
            scale = UNITS[scale]
        if isinstance(scale, bool) or not isinstance(scale, (int, float)) or not scale > 0:
            raise fail(f"scale {scale!r}: expected a positive number (metres per source unit)")

        axes = data.get("axes", "y_up")
        if isinstance(axes, str):
            if axes not in AXES:
                raise fail(f"axes {axes!r}: expected a 3x3 matrix or one of {list(AXES)}")
            axes = AXES[axes]
        try:
            axes = np.asarray(axes, dtype=np.float64)
        except (TypeError, ValueError):
            axes = np.zeros(0)
        if axes.shape != (3, 3) or not np.allclose(axes @ axes.T, np.eye(3), atol=1e-6):
            raise fail(
                f"axes {data.get('axes')!r}: expected an orthogonal 3x3 matrix (rows: the "
                "Y-up x, y and z as combinations of the source axes)"
            )

        mirror = data.get("mirror", False)
        if not isinstance(mirror, bool):
            raise fail(f"mirror {mirror!r}: expected true or false")

        entries = data.get("joints")
        if not isinstance(entries, dict):
            raise fail(
                f"'joints': expected a mapping from the {skel.name} joint names to source joints"
            )
        unknown = [k for k in entries if k not in skel.joint_names]
        if unknown:
            raise fail(
                f"joints: {unknown[0]!r} is not a {skel.name} joint; {skel.name} joints: "
                f"{list(skel.joint_names)}"
            )
        missing = [n for n in skel.joint_names if n not in entries]
        if missing:
            raise fail(f"joints: no entry for {missing}; every {skel.name} joint needs one")
        joints = {}
        for name in skel.joint_names:
            entry = entries[name]
            if isinstance(entry, str):
                entry = {entry: 1.0}
            if not isinstance(entry, dict) or not entry:
                raise fail(
                    f"joints.{name}: expected a source joint name or a mapping "
                    f"{{source joint: weight}}, got {entry!r}"
                )
            weights = {}
            for src, w in entry.items():
                if isinstance(w, bool) or not isinstance(w, (int, float)) or not np.isfinite(w):
                    raise fail(f"joints.{name}: weight of {src!r} is {w!r}, expected a number")
                weights[str(src)] = float(w)
            total = sum(weights.values())
            if abs(total - 1.0) > 1e-6:
                raise fail(f"joints.{name}: weights {weights} sum to {total:g}, expected 1")
            joints[name] = weights
        return cls(
            joints=joints,
            scale=float(scale),
            axes=axes,
            mirror=mirror,
            skeleton=skel.name,
            source=source,
        )

    @property
    def source_joints(self) -> list[str]:
        """Every source joint the map uses, in first-use order."""
        return list(dict.fromkeys(s for w in self.joints.values() for s in w))

    def weight_matrix(self, source_names) -> np.ndarray:
        """(J_target, J_source) blend weights over `source_names` (JointMapError if one is
        missing from them)."""
        source_names = list(source_names)
        lookup = {n: i for i, n in enumerate(source_names)}
        skel = get_skeleton(self.skeleton)
        out = np.zeros((skel.num_joints, len(source_names)))
        for t, name in enumerate(skel.joint_names):
            for src, w in self.joints[name].items():
                if src not in lookup:
                    raise JointMapError(
                        f"{self.source}: joint {name!r} uses source joint {src!r}, which the "
                        f"source skeleton does not have; its joints: {source_names}"
                    )
                out[t, lookup[src]] += w
        return out


def shipped_joint_maps() -> list[str]:
    """Names of the joint maps that come with dcmotion."""
    folder = resources.files("dcmotion") / "io" / "maps"
    return sorted(p.name[: -len(".yaml")] for p in folder.iterdir() if p.name.endswith(".yaml"))


def load_joint_map(path_or_name: str | os.PathLike) -> JointMap:
    """Load a joint map from a YAML file, or a shipped map by name (e.g. "bandai_namco")."""
    text, source = None, str(path_or_name)
    path = Path(path_or_name)
    if path.is_file():
        text = path.read_text(encoding="utf-8")
    elif isinstance(path_or_name, str) and path_or_name in shipped_joint_maps():
        shipped = resources.files("dcmotion") / "io" / "maps" / f"{path_or_name}.yaml"
        text, source = shipped.read_text(encoding="utf-8"), f"{path_or_name} (shipped map)"
    else:
        raise JointMapError(
            f"{source}: no such joint map file; shipped maps: {shipped_joint_maps()}"
        )
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise JointMapError(f"{source}: not valid YAML ({exc})") from None
    return JointMap.from_dict(data, source=source)


def _mirror_pairs(skel: Skeleton) -> list[int]:
    """Permutation swapping left_* / right_* joints (and KIT's L* / R*)."""
    names = list(skel.joint_names)
    perm = list(range(len(names)))
    for i, n in enumerate(names):
        for a, b in (("left_", "right_"), ("right_", "left_")):
            if n.startswith(a) and b + n[len(a) :] in names:
                perm[i] = names.index(b + n[len(a) :])
        if skel.name == "kit" and n[:1] in "LR" and len(n) > 1:
            other = ("R" if n[0] == "L" else "L") + n[1:]
            if other in names:
                perm[i] = names.index(other)
    return perm


def apply_joint_map(joint_map: JointMap, positions: np.ndarray, source_names) -> np.ndarray:
    """Target joints from source positions.

    Args:
        positions: (T, J_source, 3) global source positions, in source units and axes.
        source_names: (J_source,) their names.
    Returns:
        (T, J_target, 3) in metres, Y up (mirrored if the map says so).
    """
    weights = joint_map.weight_matrix(source_names)
    out = np.einsum("kj,tjd->tkd", weights, positions)
    out = out @ (joint_map.axes.T * joint_map.scale)
    if joint_map.mirror:
        out[..., 0] = -out[..., 0]
        out = out[:, _mirror_pairs(get_skeleton(joint_map.skeleton))]
    return out


def resample_times(num_frames: int, source_fps: float, target_fps: float) -> np.ndarray:
    """Times of the target frames in source frames: k * source_fps / target_fps for every k that
    falls inside the clip ((K,) floats; K = floor((T - 1) * target / source) + 1)."""
    if not (source_fps > 0 and target_fps > 0):
        raise ValueError(f"frame rates must be > 0, got {source_fps} and {target_fps}")
    if num_frames < 1:
        return np.zeros(0)
    ratio = source_fps / target_fps
    count = int(np.floor((num_frames - 1) / ratio + 1e-9)) + 1
    return np.minimum(np.arange(count) * ratio, num_frames - 1)


def resample_local_motion(
    translations: np.ndarray, quaternions: np.ndarray, source_fps: float, target_fps: float
) -> tuple[np.ndarray, np.ndarray]:
    """Resample local joint motion: translations linearly, rotations by slerp.

    Args:
        translations: (T, J, 3) local translations.
        quaternions: (T, J, 4) local rotations (w, x, y, z).
    Returns:
        (K, J, 3) translations and (K, J, 4) rotations at the target rate (see `resample_times`).
    """
    times = resample_times(translations.shape[0], source_fps, target_fps)
    if translations.shape[0] == 1:
        return translations.copy(), quaternions.copy()
    lo = np.minimum(np.floor(times).astype(int), translations.shape[0] - 2)
    frac = times - lo  # (K,) in [0, 1]
    trans = translations[lo] + frac[:, None, None] * (translations[lo + 1] - translations[lo])
    t = np.repeat(frac[:, None], quaternions.shape[1], axis=1)  # (K, J)
    return trans, qslerp(quaternions[lo], quaternions[lo + 1], t)


def resample_positions(bvh: BvhMotion, target_fps: float) -> tuple[np.ndarray, np.ndarray]:
    """Global joint and End Site positions of `bvh` at `target_fps`.

    Returns:
        (K, J, 3) joint positions and (K, E, 3) End Site positions, in the BVH's units.
    """
    if bvh.num_frames == 0:
        raise MotionFileError(f"{bvh.source}: the motion has no frames")
    if float(target_fps) == bvh.fps:
        return bvh.positions, bvh.end_positions
    trans, quats = resample_local_motion(
        bvh.local_translations, bvh.local_quaternions, bvh.fps, target_fps
    )
    positions, rotations = tree_forward_kinematics(bvh.parents, trans, quat_to_matrix(quats))
    ends = end_site_positions(positions, rotations, bvh.end_site_parents, bvh.end_site_offsets)
    return positions, ends


def bvh_to_t2m_joints(
    path: str | os.PathLike | BvhMotion,
    joint_map: JointMap | str | os.PathLike,
    target_fps: float = 20.0,
) -> np.ndarray:
    """A BVH clip as t2m joint positions: read, resample, map.

    Args:
        path: a BVH file (or an already read `BvhMotion`).
        joint_map: a `JointMap`, a YAML file, or a shipped map's name ("bandai_namco").
        target_fps: output frame rate (HumanML3D: 20).
    Returns:
        (T', 22, 3) joint positions in metres, Y up, in the source's placement and proportions;
        pass them to `dcmotion.motion.joints_to_features`.
    """
    if not isinstance(joint_map, JointMap):
        joint_map = load_joint_map(joint_map)
    if joint_map.skeleton != "t2m":
        raise JointMapError(f"{joint_map.source}: a map to {joint_map.skeleton!r}, expected t2m")
    bvh = path if isinstance(path, BvhMotion) else read_bvh(path)
    names = bvh.joint_names + bvh.end_site_names
    joint_map.weight_matrix(names)  # check the names before any work
    positions, ends = resample_positions(bvh, target_fps)
    return apply_joint_map(joint_map, np.concatenate((positions, ends), axis=1), names)
