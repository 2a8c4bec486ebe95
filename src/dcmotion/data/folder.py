"""The HumanML3D / KIT-ML folder format: read any folder laid out like them, and write one.

    <root>/
      new_joint_vecs/<name>.npy   (T, F) float32 features, F = 263 (t2m) or 251 (kit); see
                                  `dcmotion.motion.layout` for what each column is
      new_joints/<name>.npy       (T, J, 3) float32 joint positions (metres for t2m), the same T
                                  frames; optional
      texts/<name>.txt            captions, `caption#word/POS ...#start#end` (see `captions`)
      Mean.npy, Std.npy           (F,) float32 dataset statistics (HumanML3D's group-averaged std)
      train.txt, val.txt, test.txt, train_val.txt, all.txt, <any>.txt
                                  split files: one clip name per line, no extension

`HumanML3DFolder` reads such a folder: split names, one clip, a whole split, the statistics.
Every problem raises a `MotionFileError` (a `ValueError`) whose message names the file, what was
found and what was expected. `HumanML3DFolder.load(split, on_error="skip")` instead reports bad
clips as `(name, reason)` pairs and loads the rest; the reference loaders wrap the same reads in
a bare `try/except: pass` and skip them silently.

`write_clip`, `write_split` and `write_statistics` write the same layout, each file atomically
(`dcmotion.io.files`), so an interrupted preparation run never leaves a half-written file.
"""

from __future__ import annotations

import json
import os
import warnings
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, NamedTuple

import numpy as np

from dcmotion.data.captions import Caption, read_captions, write_captions
from dcmotion.io.files import MotionFileError, atomic_write_text, load_npy, save_npy
from dcmotion.motion.layout import FeatureLayout, feature_layout
from dcmotion.motion.normalizer import Normalizer
from dcmotion.motion.skeleton import SKELETONS, Skeleton, get_skeleton

__all__ = [
    "HumanML3DFolder",
    "Clip",
    "LoadedSplit",
    "BadClip",
    "DataFolderError",
    "SplitNotFoundError",
    "skeleton_for_dim",
    "write_clip",
    "write_split",
    "write_statistics",
    "check_split_name",
    "MOTION_DIR",
    "JOINTS_DIR",
    "TEXT_DIR",
    "MEAN_FILE",
    "STD_FILE",
]

MOTION_DIR = "new_joint_vecs"
JOINTS_DIR = "new_joints"
TEXT_DIR = "texts"
MEAN_FILE = "Mean.npy"
STD_FILE = "Std.npy"
SPLIT_SUFFIX = ".txt"
CARD_FILE = "dataset.json"
#: Optional per-clip labels (`clip label` lines), read by `HumanML3DFolder.labels`.
LABELS_FILE = "labels.txt"

OnError = Literal["raise", "skip"]


class DataFolderError(MotionFileError):
    """A HumanML3D-format folder, or one of its files, that cannot be used."""


class SplitNotFoundError(DataFolderError, FileNotFoundError):
    """The split file does not exist; the message lists the splits that do."""


class BadClip(NamedTuple):
    """A clip that `load(..., on_error="skip")` left out, and why (the message names the file)."""

    name: str
    reason: str


@dataclass(frozen=True)
class Clip:
    """One clip of a folder.

    Attributes:
        name: the clip name (file stem), e.g. `"000000"` or `"M000000"` (a mirrored copy).
        features: (T, F) float32 features.
        captions: its captions (empty when loaded with `captions=False`).
        joints: (T, J, 3) float32 joint positions, or None when not loaded / not present.
    """

    name: str
    features: np.ndarray
    captions: tuple[Caption, ...] = ()
    joints: np.ndarray | None = None

    @property
    def num_frames(self) -> int:
        return int(self.features.shape[0])


@dataclass
class LoadedSplit:
    """The clips of one split that loaded, in split-file order, and those that did not."""

    split: str
    clips: list[Clip]
    errors: list[BadClip] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.clips)


def skeleton_for_dim(dim: int, where: str = "features") -> str:
    """The registered skeleton whose feature vector has `dim` entries (263 -> t2m, 251 -> kit)."""
    by_dim = {feature_layout(name).dim: name for name in SKELETONS}
    if dim not in by_dim:
        expected = " or ".join(f"{d} ({n})" for d, n in sorted(by_dim.items(), reverse=True))
        raise DataFolderError(f"{where}: {dim} features per frame, expected {expected}")
    return by_dim[dim]


def _skeleton_name(skeleton: str | Skeleton) -> str:
    return get_skeleton(skeleton).name


def _check_name(name: str, what: str = "clip name") -> str:
    """Names become file stems: no path separators, nothing that points outside the folder."""
    if (
        not isinstance(name, str)
        or not name.strip()
        or name != name.strip()
        or name in (".", "..")
        or any(sep in name for sep in ("/", "\\", "\0"))
    ):
        raise DataFolderError(
            f"{what} {name!r} is not usable as a file name; expected a non-empty name without "
            "path separators or surrounding whitespace"
        )
    return name


def check_split_name(name: str) -> str:
    """`name` if it can name the split file <name>.txt (no path separators, not '..'), else
    DataFolderError naming it: checked before a dataset is built, not after."""
    return _check_name(name, "split name")


def _check_features(features: np.ndarray, layout: FeatureLayout, where: str) -> np.ndarray:
    """(T, F) finite features with F = layout.dim and T >= 1, as float32."""
    if features.ndim != 2 or features.shape[1] != layout.dim:
        raise DataFolderError(
            f"{where}: shape {features.shape}, expected (T, {layout.dim}) features for skeleton "
            f"{layout.skeleton!r}"
        )
    if features.shape[0] == 0:
        raise DataFolderError(f"{where}: 0 frames, expected at least 1")
    _check_finite(features, where)
    return features.astype(np.float32, copy=False)


def _check_finite(array: np.ndarray, where: str) -> None:
    finite = np.isfinite(array)
    if not finite.all():
        first = tuple(int(i) for i in np.argwhere(~finite)[0])
        raise DataFolderError(
            f"{where}: contains {int((~finite).sum())} NaN/Inf value(s) (first at index {first}), "
            "expected finite numbers"
        )


class HumanML3DFolder:
    """A folder in the HumanML3D / KIT-ML layout (see the module docstring).

    Args:
        root: the folder.
        skeleton: `"t2m"` or `"kit"`. If None it is inferred from the feature size, read from
            `Mean.npy` when present, otherwise from the first readable `new_joint_vecs/*.npy`
            (263 -> t2m, 251 -> kit).
    """

    def __init__(self, root: str | os.PathLike, skeleton: str | Skeleton | None = None) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise DataFolderError(
                f"{self.root}: no such directory, expected a HumanML3D-format folder"
            )
        self._skeleton = None if skeleton is None else _skeleton_name(skeleton)

    def __repr__(self) -> str:
        return f"HumanML3DFolder({str(self.root)!r}, skeleton={self._skeleton!r})"

    @property
    def protocol(self) -> dict:
        """Loader settings the folder's dataset card states (`dataset.json` -> "protocol"),
        e.g. {"min_motion_len": 24}; empty for HumanML3D and KIT-ML themselves."""
        card = self.root / CARD_FILE
        if not card.is_file():
            return {}
        try:
            data = json.loads(card.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError) as exc:
            raise DataFolderError(f"{card}: unreadable dataset card ({exc})") from None
        protocol = data.get("protocol", {}) if isinstance(data, dict) else {}
        if not isinstance(protocol, dict):
            raise DataFolderError(f"{card}: 'protocol' is {protocol!r}, expected an object")
        return protocol

    def labels(self) -> dict[str, str] | None:
        """{clip: label} from the optional `labels.txt` (one `clip label` pair per line, e.g.
        the action a clip shows), used for repeat-factor sampling; None when the folder has
        none. Raises DataFolderError naming the file and line for a malformed line."""
        path = self.root / LABELS_FILE
        if not path.is_file():
            return None
        out: dict[str, str] = {}
        for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
            if not line.strip():
                continue
            parts = line.split()
            if len(parts) != 2:
                raise DataFolderError(f"{path}:{number}: {line!r}, expected 'clip label'")
            out[_check_name(parts[0])] = parts[1]
        return out

    # -- paths --------------------------------------------------------------------------------
    def motion_path(self, name: str) -> Path:
        return self.root / MOTION_DIR / f"{_check_name(name)}.npy"

    def joints_path(self, name: str) -> Path:
        return self.root / JOINTS_DIR / f"{_check_name(name)}.npy"

    def text_path(self, name: str) -> Path:
        return self.root / TEXT_DIR / f"{_check_name(name)}.txt"

    def split_path(self, split: str) -> Path:
        return self.root / f"{_check_name(split, 'split name')}{SPLIT_SUFFIX}"

    # -- skeleton -----------------------------------------------------------------------------
    @property
    def skeleton(self) -> str:
        """The skeleton name, given or inferred from the feature size (cached)."""
        if self._skeleton is None:
            self._skeleton = self._infer_skeleton()
        return self._skeleton

    @property
    def layout(self) -> FeatureLayout:
        return feature_layout(self.skeleton)

    def _infer_skeleton(self) -> str:
        mean = self.root / MEAN_FILE
        if mean.is_file():
            array = load_npy(mean)
            if array.ndim != 1:
                raise DataFolderError(f"{mean}: shape {array.shape}, expected (F,)")
            return skeleton_for_dim(array.shape[0], str(mean))
        motion_dir = self.root / MOTION_DIR
        candidates = sorted(motion_dir.glob("*.npy")) if motion_dir.is_dir() else []
        for path in candidates:
            try:  # the header is enough; a bad file is reported when its clip is read
                array = np.load(path, mmap_mode="r", allow_pickle=False)
            except Exception:
                continue
            if array.ndim == 2:
                return skeleton_for_dim(array.shape[1], str(path))
        raise DataFolderError(
            f"{self.root}: cannot infer the skeleton: no {MEAN_FILE} and no readable "
            f"{MOTION_DIR}/*.npy; pass skeleton='t2m' or 'kit'"
        )

    # -- splits -------------------------------------------------------------------------------
    def splits(self) -> list[str]:
        """Names of the split files present (`train`, `test`, `test_unseen`, ...), sorted."""
        return sorted(p.stem for p in self.root.glob(f"*{SPLIT_SUFFIX}") if p.is_file())

    def read_split(self, split: str) -> list[str]:
        """The clip names of a split, in file order (blank lines ignored, duplicates dropped).

        Raises:
            SplitNotFoundError: the split file does not exist (lists the splits that do).
        """
        path = self.split_path(split)
        if not path.is_file():
            existing = self.splits()
            raise SplitNotFoundError(
                f"{path}: no such split file; splits in {self.root}: "
                f"{', '.join(existing) if existing else 'none'}"
            )
        try:
            lines = path.read_text(encoding="utf-8").splitlines()
        except UnicodeDecodeError as exc:
            raise DataFolderError(f"{path}: not UTF-8 text ({exc}), expected clip names") from None
        names = [line.strip() for line in lines if line.strip()]
        return list(dict.fromkeys(names))

    # -- one clip -----------------------------------------------------------------------------
    def read_motion(self, name: str) -> np.ndarray:
        """(T, F) float32 features of one clip, checked for shape and finiteness."""
        path = self.motion_path(name)
        return _check_features(load_npy(path), self.layout, str(path))

    def read_joints(self, name: str, num_frames: int | None = None) -> np.ndarray | None:
        """(T, J, 3) float32 joints of one clip, or None if the clip has no joints file.

        Args:
            num_frames: if given, the number of frames expected (that of the features).
        """
        path = self.joints_path(name)
        if not path.exists():
            return None
        joints = load_npy(path)
        num_joints = get_skeleton(self.skeleton).num_joints
        frames = "T" if num_frames is None else str(num_frames)
        if (
            joints.ndim != 3
            or joints.shape[1:] != (num_joints, 3)
            or (num_frames is not None and joints.shape[0] != num_frames)
        ):
            raise DataFolderError(
                f"{path}: shape {joints.shape}, expected ({frames}, {num_joints}, 3) joint "
                f"positions for skeleton {self.skeleton!r}"
            )
        _check_finite(joints, str(path))
        return joints.astype(np.float32, copy=False)

    def read_captions(self, name: str) -> list[Caption]:
        """The captions of one clip; a missing or empty file is an error."""
        path = self.text_path(name)
        captions = read_captions(path)
        if not captions:
            raise DataFolderError(f"{path}: no caption lines, expected at least one")
        return captions

    def read_clip(self, name: str, *, captions: bool = True, joints: bool = False) -> Clip:
        """Read one clip: features, and captions / joints when asked for."""
        features = self.read_motion(name)
        return Clip(
            name=name,
            features=features,
            captions=tuple(self.read_captions(name)) if captions else (),
            joints=self.read_joints(name, features.shape[0]) if joints else None,
        )

    # -- a whole split ------------------------------------------------------------------------
    def load(
        self,
        split: str,
        *,
        captions: bool = True,
        joints: bool = False,
        on_error: OnError = "raise",
    ) -> LoadedSplit:
        """Read every clip named in `<split>.txt` into memory (as the reference loaders do).

        Args:
            split: split name, e.g. `"train"` or `"test_unseen"`.
            captions: also read `texts/<name>.txt` (the window / tokenizer loader does not).
            joints: also read `new_joints/<name>.npy` where present.
            on_error: `"raise"` stops at the first bad clip with its error; `"skip"` leaves
                bad clips out, lists them in `LoadedSplit.errors` and warns once.
        """
        if on_error not in ("raise", "skip"):
            raise ValueError(f"on_error must be 'raise' or 'skip', got {on_error!r}")
        split_file = self.split_path(split)
        names = self.read_split(split)
        _ = self.skeleton  # a folder-level problem is raised even in skip mode
        result = LoadedSplit(split=split, clips=[])
        for name in names:
            try:
                try:
                    _check_name(name)
                except DataFolderError as exc:
                    raise DataFolderError(f"{split_file}: {exc}") from None
                if not self.motion_path(name).is_file():
                    raise DataFolderError(
                        f"{self.motion_path(name)}: no such file; clip {name!r} is listed in "
                        f"{split_file}"
                    )
                result.clips.append(self.read_clip(name, captions=captions, joints=joints))
            except MotionFileError as exc:
                if on_error == "raise":
                    raise
                result.errors.append(BadClip(name, str(exc)))
        if result.errors:
            warnings.warn(
                f"{split_file}: skipped {len(result.errors)} of {len(names)} clip(s); first: "
                f"{result.errors[0].reason}",
                stacklevel=2,
            )
        return result

    # -- statistics ---------------------------------------------------------------------------
    def statistics(self) -> tuple[np.ndarray, np.ndarray]:
        """(mean, std) from `Mean.npy` / `Std.npy`, each (F,) float32, checked against F."""
        out = []
        for filename in (MEAN_FILE, STD_FILE):
            path = self.root / filename
            array = load_npy(path)
            if array.shape != (self.layout.dim,):
                raise DataFolderError(
                    f"{path}: shape {array.shape}, expected ({self.layout.dim},) for skeleton "
                    f"{self.skeleton!r}"
                )
            _check_finite(array, str(path))
            out.append(array.astype(np.float32))
        if (out[1] < 0).any():
            raise DataFolderError(f"{self.root / STD_FILE}: negative values, expected std >= 0")
        return out[0], out[1]

    def normalizer(self, feat_bias: float = 1.0) -> Normalizer:
        """A `Normalizer` from this folder's `Mean.npy` / `Std.npy`."""
        mean, std = self.statistics()
        return Normalizer(mean=mean, std=std, skeleton=self.skeleton, feat_bias=feat_bias)


# -- writing ----------------------------------------------------------------------------------
def write_clip(
    root: str | os.PathLike,
    name: str,
    features: np.ndarray,
    captions: Sequence[Caption] | None = None,
    joints: np.ndarray | None = None,
    *,
    skeleton: str | Skeleton | None = None,
) -> None:
    """Write one clip: `new_joint_vecs/<name>.npy`, and `texts/<name>.txt`, `new_joints/<name>.npy`
    when given. Each file is written atomically; inputs are checked before anything is written.

    Args:
        root: the dataset folder (created if needed).
        name: clip name (file stem).
        features: (T, F) features; F decides the skeleton unless `skeleton` is given.
        captions: at least one `Caption`, or None to write no caption file.
        joints: (T, J, 3) joint positions with the same T, or None.
    """
    root = Path(root)
    _check_name(name)
    features = np.asarray(features)
    if features.ndim != 2:
        raise DataFolderError(f"features of clip {name!r}: shape {features.shape}, expected (T, F)")
    if skeleton is None:
        skel = skeleton_for_dim(features.shape[1], f"features of clip {name!r}")
    else:
        skel = _skeleton_name(skeleton)
    features = _check_features(features, feature_layout(skel), f"features of clip {name!r}")
    if joints is not None:
        joints = np.asarray(joints)
        num_joints = get_skeleton(skel).num_joints
        if joints.shape != (features.shape[0], num_joints, 3):
            raise DataFolderError(
                f"joints of clip {name!r}: shape {joints.shape}, expected "
                f"({features.shape[0]}, {num_joints}, 3) for skeleton {skel!r}"
            )
        _check_finite(joints, f"joints of clip {name!r}")
    if captions is not None:
        captions = list(captions)
        if not captions or not all(isinstance(c, Caption) for c in captions):
            raise DataFolderError(
                f"captions of clip {name!r}: expected a non-empty list of Caption, or None"
            )
    save_npy(root / MOTION_DIR / f"{name}.npy", features.astype(np.float32))
    if joints is not None:
        save_npy(root / JOINTS_DIR / f"{name}.npy", joints.astype(np.float32))
    if captions is not None:
        write_captions(root / TEXT_DIR / f"{name}.txt", captions)


def write_split(root: str | os.PathLike, split: str, names: Iterable[str]) -> None:
    """Write `<root>/<split>.txt`, one clip name per line, atomically."""
    names = [_check_name(n) for n in names]
    path = Path(root) / f"{_check_name(split, 'split name')}{SPLIT_SUFFIX}"
    atomic_write_text(path, "".join(f"{n}\n" for n in names))


def write_statistics(
    root: str | os.PathLike,
    mean: np.ndarray,
    std: np.ndarray,
    *,
    skeleton: str | Skeleton | None = None,
) -> None:
    """Write `Mean.npy` and `Std.npy` ((F,) float32 each), atomically.

    Compute them with `dcmotion.motion.compute_statistics` (HumanML3D's group-averaged std).
    """
    mean = np.asarray(mean)
    std = np.asarray(std)
    if mean.ndim != 1 or std.shape != mean.shape:
        raise DataFolderError(
            f"statistics: mean {mean.shape} and std {std.shape}, expected two (F,) arrays"
        )
    if skeleton is None:
        skel = skeleton_for_dim(mean.shape[0], "statistics")
    else:
        skel = _skeleton_name(skeleton)
    dim = feature_layout(skel).dim
    if mean.shape != (dim,):
        raise DataFolderError(f"statistics: shape {mean.shape}, expected ({dim},) for {skel!r}")
    _check_finite(mean, "statistics mean")
    _check_finite(std, "statistics std")
    if (std < 0).any():
        raise DataFolderError("statistics std: negative values, expected std >= 0")
    save_npy(Path(root) / MEAN_FILE, mean.astype(np.float32))
    save_npy(Path(root) / STD_FILE, std.astype(np.float32))
