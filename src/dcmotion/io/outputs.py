"""Writing the files of a generated motion, all or nothing.

`StagedOutputs` collects every file a command writes in a hidden staging folder inside the
output folder and moves them into place only when the command has finished: an error or Ctrl-C
in the middle of a batch leaves the output folder exactly as it was (earlier outputs intact, no
half-written sample). The final moves are renames within one file system.

`write_motion` writes one sample: features `.npy` (T, F), joints `.npy` (T, J, 3), an animation
(`.gif` or `.mp4`), a `.bvh` (t2m skeleton only; metres, Y up) and a `.json` record.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from dcmotion.io.files import MotionFileError, OutputExistsError

__all__ = ["StagedOutputs", "write_motion", "motion_stem", "motion_files"]


def motion_stem(index: int, text: str, sample: int | None = None, width: int = 40) -> str:
    """File stem of prompt `index` (and sample number): '003_a_person_waves' / '003_..._s1'."""
    slug = re.sub(r"[^a-z0-9]+", "_", text.lower()).strip("_")[:width].rstrip("_") or "motion"
    stem = f"{index:03d}_{slug}"
    return stem if sample is None else f"{stem}_s{sample}"


def motion_files(stem: str, video: str = "gif", bvh: bool = True) -> dict[str, str]:
    """kind -> file name of one sample's outputs."""
    files = {"features": f"{stem}.npy", "joints": f"{stem}_joints.npy",
             "animation": f"{stem}.{video}", "record": f"{stem}.json"}  # fmt: skip
    if bvh:
        files["bvh"] = f"{stem}.bvh"
    return files


class StagedOutputs:
    """Stage files for `folder`, move them in on `commit()`; discard them on error.

    Use as a context manager: leaving the block normally commits, an exception (including
    KeyboardInterrupt) removes the staging folder and re-raises.
    """

    def __init__(self, folder: str | os.PathLike, force: bool = False) -> None:
        # "a/missing/../b" is a/b: normalised before mkdir, which would create a/missing too
        self.folder = Path(os.path.normpath(folder))
        self.force = force
        self.names: list[str] = []
        self._staging: Path | None = None
        self._created: list[Path] = []  # folders made by __enter__, removed again on error

    def check(self, names: list[str]) -> None:
        """Refuse (before any work) an output folder that is a file or an existing output."""
        if self.folder.exists() and not self.folder.is_dir():
            raise MotionFileError(f"{self.folder}: output folder is a file, expected a directory")
        if not self.force:
            existing = [n for n in names if (self.folder / n).exists()]
            if existing:
                raise OutputExistsError(
                    f"{self.folder / existing[0]}: already exists"
                    f"{f' (and {len(existing) - 1} more outputs)' if len(existing) > 1 else ''};"
                    " pass --force to overwrite"
                )
        for n in names:
            if (self.folder / n).is_dir():
                raise MotionFileError(f"{self.folder / n}: is a directory, expected a file")

    def __enter__(self) -> StagedOutputs:
        missing = [p for p in (self.folder, *self.folder.parents) if not p.exists()]
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
            self._created = missing  # deepest first
            self._staging = Path(tempfile.mkdtemp(prefix=".dcmotion-staging-", dir=self.folder))
        except OSError as exc:
            raise MotionFileError(f"{self.folder}: cannot write here ({exc.strerror or exc})") from None
        return self

    def path(self, name: str) -> Path:
        """Where to write output `name` now (inside the staging folder)."""
        if self._staging is None:
            raise RuntimeError("StagedOutputs.path outside the `with` block")
        if Path(name).name != name:
            raise ValueError(f"output names are plain file names, got {name!r}")
        self.names.append(name)
        return self._staging / name

    def commit(self) -> list[Path]:
        """Move every staged file into the folder (replacing old ones only with force)."""
        assert self._staging is not None
        moved = []
        for name in self.names:
            dest = self.folder / name
            if dest.exists() and not self.force:
                raise OutputExistsError(f"{dest}: appeared while generating; pass --force")
            os.replace(self._staging / name, dest)
            moved.append(dest)
        shutil.rmtree(self._staging, ignore_errors=True)
        self._staging = None
        return moved

    def __exit__(self, exc_type, exc, tb) -> bool:
        if exc_type is None:
            try:
                self.commit()
            finally:
                if self._staging is not None:
                    shutil.rmtree(self._staging, ignore_errors=True)
            return False
        if self._staging is not None:
            shutil.rmtree(self._staging, ignore_errors=True)
            self._staging = None
        for folder in self._created:  # leave the disk as it was: no new empty folders
            try:
                folder.rmdir()
            except OSError:
                break
        return False


def write_motion(outputs: StagedOutputs, stem: str, features: np.ndarray, joints: np.ndarray,
                 skeleton: str, fps: float, caption: str, record: dict[str, Any],
                 video: str = "gif") -> dict[str, str]:  # fmt: skip
    """Write one sample's files into `outputs`; returns kind -> file name (also in the record).

    features (T, F) de-normalised; joints (T, J, 3) in the skeleton's unit; `record` is written
    as `<stem>.json` together with the file names.
    """
    from dcmotion.io.bvh import write_bvh
    from dcmotion.io.files import save_npy
    from dcmotion.io.render import render_motion

    files = motion_files(stem, video, bvh=skeleton == "t2m")
    save_npy(outputs.path(files["features"]), np.asarray(features, dtype=np.float32))
    save_npy(outputs.path(files["joints"]), np.asarray(joints, dtype=np.float32))
    render_motion(outputs.path(files["animation"]), joints, skeleton, caption=caption, fps=fps)
    if "bvh" in files:
        write_bvh(outputs.path(files["bvh"]), np.asarray(joints, dtype=np.float64), fps=fps)
    data = {**record, "files": files}
    outputs.path(files["record"]).write_text(json.dumps(data, indent=2) + "\n", encoding="utf-8")
    return files
