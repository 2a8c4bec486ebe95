"""Writing the files of a generated motion, all or nothing.

`StagedOutputs` collects every file a command writes in a hidden staging folder inside the
output folder and moves them into place only when the command has finished: an error or Ctrl-C
in the middle of a batch leaves the output folder exactly as it was (earlier outputs intact, no
half-written sample). The final moves are renames within one file system.

`write_motion` writes one sample: features `.npy` (T, F), joints `.npy` (T, J, 3), an animation
(`.gif` or `.mp4`, or none), a `.bvh` and a `.glb` (t2m skeleton only; metres, Y up) and a
`.json` record. For t2m, the joints, the animation, the BVH and the GLB all show one motion: the
rigid skeleton fitted to the model's joints (`dcmotion.motion.fit.fit_skeleton`, planted feet
from the features' contact channels); the features `.npy` stays what the model produced
(evaluation reads features, as HumanML3D does) except for its four `foot_contact` channels,
which say where the written feet stand (`RigidMotion.planted`: a foot they call planted moves
less than 1 cm to the next frame; where a generated foot glides under a "planted" label, the
label is dropped). The record counts both ("foot_contacts").

Files off the hot path: with `StagedOutputs(..., workers=N)` the BVH and the GLB are written by
N background threads while the caller goes on with the next motion; with `processes=M` the
animation (the slowest file: a 196-frame GIF takes about 0.2 s of drawing and encoding, most of
it Python that holds the interpreter lock) is drawn by M worker processes, started by `start()`
(they import the renderer, not torch, while the caller loads its model). `commit` waits for every
job, and an error in any of them fails the whole batch like an error in the caller (nothing is
moved into the folder). Worker processes ignore Ctrl-C: the caller's handler stops them.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import re
import shutil
import signal
import tempfile
from concurrent.futures import Executor, Future, ProcessPoolExecutor, ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from dcmotion.io.files import MotionFileError, OutputExistsError

__all__ = ["StagedOutputs", "write_motion", "motion_stem", "motion_files", "VIDEO_FORMATS"]

#: `--format` choices: the animation's suffix, or "none" for no animation.
VIDEO_FORMATS = ("gif", "mp4", "none")


def motion_stem(index: int, text: str, sample: int | None = None, width: int = 40) -> str:
    """File stem of prompt `index` (and sample number): '003_a_person_waves' / '003_..._s1'."""
    slug = re.sub(r"[^a-z0-9]+", "_", text.lower()).strip("_")[:width].rstrip("_") or "motion"
    stem = f"{index:03d}_{slug}"
    return stem if sample is None else f"{stem}_s{sample}"


def motion_files(stem: str, video: str | None = "gif", bvh: bool = True) -> dict[str, str]:
    """kind -> file name of one sample's outputs (no "animation" for video None or "none";
    `bvh`: also the BVH and the GLB, t2m only)."""
    if video not in (*VIDEO_FORMATS, None):
        raise ValueError(f"video format {video!r}: expected one of {VIDEO_FORMATS}")
    files = {"features": f"{stem}.npy", "joints": f"{stem}_joints.npy"}
    if video not in (None, "none"):
        files["animation"] = f"{stem}.{video}"
    files["record"] = f"{stem}.json"
    if bvh:
        files["bvh"] = f"{stem}.bvh"
        files["glb"] = f"{stem}.glb"
    return files


def _ignore_interrupt() -> None:
    """Worker-process initialiser: Ctrl-C reaches the whole process group; the caller handles
    it (stops the pool, removes the staging folder), so a worker does not die mid-file."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _import_renderer() -> None:
    """A worker process's first job: import what drawing an animation needs (not torch)."""
    import dcmotion.io.render  # noqa: F401


class StagedOutputs:
    """Stage files for `folder`, move them in on `commit()`; discard them on error.

    Use as a context manager: leaving the block normally commits, an exception (including
    KeyboardInterrupt) removes the staging folder and re-raises.

    workers: background threads for `submit` (0: `submit` runs the job at once).
    processes: worker processes for `submit_process` (0: it goes to `submit`); its jobs must
    be picklable (module-level functions, arrays, paths).
    """

    def __init__(
        self,
        folder: str | os.PathLike,
        force: bool = False,
        workers: int = 0,
        processes: int = 0,
    ) -> None:
        # "a/missing/../b" is a/b: normalised before mkdir, which would create a/missing too
        self.folder = Path(os.path.normpath(folder))
        self.force = force
        self.names: list[str] = []
        self._staging: Path | None = None
        self._created: list[Path] = []  # folders made by __enter__, removed again on error
        self.workers = int(workers)
        self.processes = int(processes)
        self._pool: ThreadPoolExecutor | None = None
        self._process_pool: ProcessPoolExecutor | None = None
        self._jobs: list[Future] = []

    def start(self) -> None:
        """Start the worker processes now (spawned: no forked torch state), so that their
        start-up overlaps the caller's own (loading a model); the first job waits otherwise."""
        if self.processes > 0 and self._process_pool is None:
            self._process_pool = ProcessPoolExecutor(
                self.processes,
                mp_context=multiprocessing.get_context("spawn"),
                initializer=_ignore_interrupt,
            )
            for _ in range(self.processes):
                self._process_pool.submit(_import_renderer)

    def submit(self, fn, *args, **kwargs) -> None:
        """Run `fn(*args, **kwargs)` (it writes to `path(...)` names) in a background thread;
        `commit` waits for it and re-raises its error. Without workers, it runs now."""
        if self.workers < 1:
            fn(*args, **kwargs)
            return
        if self._pool is None:
            self._pool = ThreadPoolExecutor(self.workers, thread_name_prefix="dcmotion-files")
        self._queue(self._pool, fn, args, kwargs)

    def submit_process(self, fn, *args, **kwargs) -> None:
        """`submit`, but in a worker process when there are `processes` (fn and its arguments
        picklable)."""
        if self.processes < 1:
            self.submit(fn, *args, **kwargs)
            return
        self.start()
        self._queue(self._process_pool, fn, args, kwargs)

    def _queue(self, pool: Executor, fn, args, kwargs) -> None:
        self._jobs.append(pool.submit(fn, *args, **kwargs))
        # an early failure stops the batch at the next sample, not after all of them
        for job in self._jobs:
            if job.done() and job.exception() is not None:
                self._wait()

    def _wait(self) -> None:
        """Finish every background job; the first error is raised (after the others ended)."""
        error = None
        for job in self._jobs:
            try:
                job.result()
            except BaseException as exc:  # noqa: BLE001 - re-raised below
                error = error or exc
        self._jobs = []
        if error is not None:
            raise error

    def stop(self) -> None:
        """Cancel the jobs not started and wait for the running ones (they write only inside
        the staging folder, which is removed next)."""
        for pool in (self._pool, self._process_pool):
            if pool is not None:
                pool.shutdown(wait=True, cancel_futures=True)
        self._pool = self._process_pool = None
        self._jobs = []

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
            raise MotionFileError(
                f"{self.folder}: cannot write here ({exc.strerror or exc})"
            ) from None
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
        """Wait for the background jobs, then move every staged file into the folder
        (replacing old ones only with force)."""
        assert self._staging is not None
        self._wait()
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
                self.stop()
                if self._staging is not None:
                    shutil.rmtree(self._staging, ignore_errors=True)
            return False
        self.stop()
        if self._staging is not None:
            shutil.rmtree(self._staging, ignore_errors=True)
            self._staging = None
        for folder in self._created:  # leave the disk as it was: no new empty folders
            try:
                folder.rmdir()
            except OSError:
                break
        return False


def write_motion(
    outputs: StagedOutputs,
    stem: str,
    features: np.ndarray,
    joints: np.ndarray,
    skeleton: str,
    fps: float,
    caption: str,
    record: dict[str, Any],
    video: str | None = "gif",
) -> dict[str, str]:
    """Write one sample's files into `outputs`; returns kind -> file name (also in the record).

    features (T, F) de-normalised, as the model produced them; joints (T, J, 3) in the
    skeleton's unit. For t2m the joints are replaced by the fitted rigid skeleton's (module
    docstring) in every other file and the features' contact channels by the fitted motion's;
    the record gets "skeleton_fit" (how far the fitted joints are from the model's, metres)
    and "foot_contacts". `record` is written as `<stem>.json` together with the file names;
    video "gif", "mp4" or None / "none" (no animation). The animation goes
    through `outputs.submit_process` (a worker process when `outputs` has processes) and the BVH
    and the GLB through `outputs.submit` (background threads when it has workers); the arrays
    are copied first, so the caller may reuse its own.
    """
    from dcmotion.io.bvh import write_bvh
    from dcmotion.io.files import save_npy
    from dcmotion.io.gltf import write_glb
    from dcmotion.io.render import render_motion

    files = motion_files(stem, video, bvh=skeleton == "t2m")
    rigid = None
    extra: dict[str, Any] = {}
    if skeleton == "t2m":
        from dcmotion.motion.fit import fit_skeleton
        from dcmotion.motion.layout import feature_layout

        feats = np.asarray(features, dtype=np.float64)
        layout = feature_layout("t2m")
        model_joints = np.asarray(joints, dtype=np.float64)
        contacts = None
        if feats.ndim == 2 and feats.shape[1] == layout.dim:
            contacts = feats[:, layout["foot_contact"]]
            # features of T joints computed from the joints have T - 1 rows (HumanML3D's
            # velocities): the last frame keeps the last label
            if len(contacts) == len(model_joints) - 1:
                contacts = np.concatenate((contacts, contacts[-1:]))
            elif len(contacts) != len(model_joints):
                contacts = None
        rigid = fit_skeleton(model_joints, contacts, fps=fps)
        joints = rigid.joints
        err = np.linalg.norm(rigid.joints - model_joints, axis=-1)
        extra["skeleton_fit"] = {
            "mean_error_m": round(float(err.mean()), 5),
            "max_error_m": round(float(err.max()), 5),
        }
        if rigid.planted is not None and len(contacts) == len(feats):
            # the written contact labels: where the written feet stand still (RigidMotion.planted)
            extra["foot_contacts"] = {
                "model_planted_steps": int((contacts[:-1] > 0.5).sum()),
                "written_planted_steps": int(rigid.planted.sum()),
            }
            feats = feats.copy()
            feats[:, layout["foot_contact"]] = rigid.planted
            features = feats
    features = np.array(features, dtype=np.float32)
    joints = np.array(joints, dtype=np.float32)
    save_npy(outputs.path(files["features"]), features)
    save_npy(outputs.path(files["joints"]), joints)
    if "animation" in files:
        outputs.submit_process(
            render_motion,
            outputs.path(files["animation"]),
            joints,
            skeleton,
            caption=caption,
            fps=fps,
        )
    if rigid is not None:
        outputs.submit(write_bvh, outputs.path(files["bvh"]), rigid, fps=fps)
        outputs.submit(write_glb, outputs.path(files["glb"]), rigid, fps=fps)
    data = {**record, **extra, "files": files}
    outputs.path(files["record"]).write_text(json.dumps(data, indent=2) + "\n", encoding="utf-8")
    return files
