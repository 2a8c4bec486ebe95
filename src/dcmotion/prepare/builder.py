"""Build a HumanML3D-format dataset folder from motion-capture clips.

The builder is shared by every source (`bandai_namco`, `bvh_folder`): a source lists
`ClipJob`s (a clip name, a BVH file, captions), and the builder converts them in parallel with a
progress bar, writes each clip atomically, skips clips that are already complete (unless
`force`), and returns a `BuildReport` of converted, skipped, failed (with reasons) and missing
clips. Statistics (`Mean.npy`, `Std.npy`) and split files are written last, from the clips that
exist in the folder.

Per clip: BVH -> t2m joints (retargeted, metres, Y up, 20 fps) -> `joints_to_features` with the
heading-wrap fix (docs/representation.md, Q5) -> `new_joints` = `features_to_joints(features)`,
exactly as HumanML3D's `new_joints` are the recovery of its features.

Long clips: the T2M loaders drop every clip of 200 rows (10 s) or more, with all its captions
(T2M's `Text2MotionDataset`: `len(motion) >= 200: continue`), so a source clip of
`MAX_CLIP_FRAMES` rows or more is written as pieces `<name>_00`, `<name>_01`, ... of
`MAX_SEGMENT_SECONDS` each, evenly spaced from its start to its end (`segment_windows`), every
piece a clip of its own with the whole clip's captions (timed captions go to the piece that
holds them). The features of a piece are the rows of the whole clip's features (they are
relative to the root's own frame, so a piece is valid as it is, as a loader crop is), and its
joints are their recovery.
"""

from __future__ import annotations

import math
import multiprocessing as mp
import os
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dcmotion.data.captions import Caption
from dcmotion.data.folder import (
    JOINTS_DIR,
    MOTION_DIR,
    TEXT_DIR,
    write_clip,
    write_split,
    write_statistics,
)
from dcmotion.motion import T2M, compute_statistics, features_to_joints, joints_to_features

__all__ = [
    "ClipJob",
    "ClipResult",
    "BuildReport",
    "BvhToT2MJoints",
    "segment_windows",
    "convert_clip",
    "build_dataset",
    "MAX_SEGMENT_SECONDS",
    "MAX_CLIP_FRAMES",
]

#: Source clips of this many rows or more are written as pieces (the T2M loaders drop them).
MAX_CLIP_FRAMES = 200
#: The length of those pieces (whole seconds keep `int(t * 20)` exact in the loaders).
MAX_SEGMENT_SECONDS = 9.0
#: Shortest clip converted, in seconds (shorter clips are reported as failed).
MIN_SECONDS = 0.5


@dataclass(frozen=True)
class ClipJob:
    """One clip to convert.

    Attributes:
        name: output file stem.
        source: the BVH file.
        captions: (caption text, "word/POS" tokens, start s, end s); start = end = 0 describes
            the whole clip (each piece of a long clip then gets it, module docstring).
        labels: free-form labels recorded in the dataset card (e.g. content, style).
    """

    name: str
    source: Path
    captions: tuple[tuple[str, tuple[str, ...], float, float], ...]
    labels: tuple[tuple[str, str], ...] = ()


@dataclass(frozen=True)
class ClipResult:
    name: str
    status: str  # "converted", "skipped" (already complete) or "failed"
    reason: str = ""
    frames: int = 0  # feature rows of the source clip (20 fps)
    clips: tuple[str, ...] = ()  # the clips written: (name,), or the pieces of a long clip


@dataclass
class BuildReport:
    out: Path
    results: list[ClipResult] = field(default_factory=list)
    missing: list[tuple[str, str]] = field(default_factory=list)  # (what, why) not attempted

    def of(self, status: str) -> list[ClipResult]:
        return [r for r in self.results if r.status == status]

    @property
    def ok(self) -> bool:
        return not self.of("failed")

    def summary(self) -> str:
        lines = [
            f"dataset folder: {self.out}",
            f"converted {len(self.of('converted'))}, skipped (already complete) "
            f"{len(self.of('skipped'))}, failed {len(self.of('failed'))}, "
            f"missing {len(self.missing)}",
        ]
        for r in self.of("failed"):
            lines.append(f"  failed  {r.name}: {r.reason}")
        for what, why in self.missing:
            lines.append(f"  missing {what}: {why}")
        return "\n".join(lines)


def segment_windows(num_frames: int, fps: float, max_seconds: float = MAX_SEGMENT_SECONDS):
    """Windows (start, end) in whole seconds covering a long clip, or [(0, 0)] (the whole clip).

    Clips up to `max_seconds` stay whole (0#0, HumanML3D's convention). Longer clips get
    ceil(duration / max_seconds) windows of `max_seconds`, evenly spaced from start to end
    (overlapping where needed): the pieces a long clip is written as.
    """
    duration = num_frames / fps
    if duration <= max_seconds:
        return [(0.0, 0.0)]
    width = int(max_seconds)
    count = math.ceil(duration / width)
    last_start = int(duration) - width
    starts = sorted({round(i * last_start / (count - 1)) for i in range(count)})
    return [(float(s), float(s + width)) for s in starts]


def _clip_files(out: Path, name: str) -> list[Path]:
    return [
        out / d / f"{name}{ext}"
        for d, ext in ((MOTION_DIR, ".npy"), (JOINTS_DIR, ".npy"), (TEXT_DIR, ".txt"))
    ]


def _complete(out: Path, name: str) -> tuple[str, ...]:
    """The clips already written for source clip `name` ((name,) or its pieces), or () when it
    must be converted: a file is missing, or a whole clip too long for the loaders (written
    before long clips were cut) is there instead of its pieces."""
    whole = _clip_files(out, name)
    if all(p.is_file() for p in whole):
        rows = np.load(whole[0], mmap_mode="r").shape[0]
        return (name,) if rows < MAX_CLIP_FRAMES else ()
    pieces = sorted(p.stem for p in (out / MOTION_DIR).glob(f"{name}_[0-9][0-9].npy"))
    if pieces and all(f.is_file() for n in pieces for f in _clip_files(out, n)):
        return tuple(pieces)
    return ()


def _pieces(job: ClipJob, features: np.ndarray, fps: float):
    """[(name, features rows, captions)]: the clip itself, or its pieces (module docstring)."""
    windows = segment_windows(features.shape[0], fps)
    if features.shape[0] < MAX_CLIP_FRAMES or windows == [(0.0, 0.0)]:
        captions = [Caption(text, tuple(tokens), a, b) for text, tokens, a, b in job.captions]
        return [(job.name, features, captions)]
    out, placed = [], set()
    for k, (start, end) in enumerate(windows):
        a, b = int(round(start * fps)), min(int(round(end * fps)), features.shape[0])
        captions = []
        for i, (text, tokens, c0, c1) in enumerate(job.captions):
            if c0 == c1 == 0:
                captions.append(Caption(text, tuple(tokens), 0.0, 0.0))
            elif start <= c0 and c1 <= end and i not in placed:
                placed.add(i)
                captions.append(Caption(text, tuple(tokens), c0 - start, c1 - start))
        out.append((f"{job.name}_{k:02d}", features[a:b], captions))
    timed = {i for i, (_, _, c0, c1) in enumerate(job.captions) if not c0 == c1 == 0}
    if timed - placed:
        i = min(timed - placed)
        _, _, c0, c1 = job.captions[i]
        raise ValueError(
            f"caption {job.captions[i][0]!r} spans {c0:g}-{c1:g} s, which no "
            f"{MAX_SEGMENT_SECONDS:g}-second piece of this "
            f"{features.shape[0] / fps:.1f}-second clip holds (pieces start at "
            f"{', '.join(f'{w[0]:g}' for w in windows)} s)"
        )
    return out


def convert_clip(
    job: ClipJob,
    out: Path,
    load_joints: Callable[[Path], np.ndarray],
    force: bool = False,
    min_seconds: float = MIN_SECONDS,
) -> ClipResult:
    """Convert one clip and write it; never raises for a bad clip (the reason is returned)."""
    written = () if force else _complete(out, job.name)
    if written:
        return ClipResult(job.name, "skipped", clips=written)
    try:
        joints = load_joints(job.source)  # (T, 22, 3) metres at T2M.fps
        if joints.shape[0] < max(2, round(min_seconds * T2M.fps)):
            seconds = joints.shape[0] / T2M.fps
            raise ValueError(
                f"too short: {joints.shape[0]} frames at {T2M.fps:g} fps ({seconds:.2f} s), "
                f"at least {min_seconds} s expected"
            )
        features = joints_to_features(joints.astype(np.float64), "t2m", fix_heading_wrap=True)
        pieces = _pieces(job, features, T2M.fps)
        for name, rows, captions in pieces:
            write_clip(
                out,
                name,
                rows.astype(np.float32),
                captions,
                features_to_joints(rows, "t2m").astype(np.float32),
                skeleton="t2m",
            )
        if len(pieces) > 1:  # a whole clip written before long clips were cut
            for stale in _clip_files(out, job.name):
                stale.unlink(missing_ok=True)
        return ClipResult(
            job.name,
            "converted",
            frames=int(features.shape[0]),
            clips=tuple(name for name, _, _ in pieces),
        )
    except KeyboardInterrupt:
        raise
    except Exception as exc:  # a bad clip is reported, the others proceed
        reason = str(exc) or type(exc).__name__
        if not isinstance(exc, ValueError | OSError):
            reason = f"{type(exc).__name__}: {reason} ({traceback.format_exc(limit=-1).strip()})"
        return ClipResult(job.name, "failed", reason=f"{job.source}: {reason}")


class BvhToT2MJoints:
    """Picklable BVH -> t2m joints converter for the worker processes: (T, 22, 3) metres, 20 fps.

    The joint map is loaded (and validated) once per process.
    """

    def __init__(self, joint_map: str | os.PathLike) -> None:
        from dcmotion.io.retarget import load_joint_map

        self.joint_map = joint_map
        self._map = load_joint_map(joint_map)

    def __getstate__(self) -> dict:
        return {"joint_map": self.joint_map}

    def __setstate__(self, state: dict) -> None:
        self.__init__(state["joint_map"])

    def __call__(self, path: Path) -> np.ndarray:
        from dcmotion.io.retarget import bvh_to_t2m_joints

        return bvh_to_t2m_joints(path, self._map, target_fps=T2M.fps)


# worker state, set once per process by the pool initialiser
_WORKER: dict = {}


def _init_worker(out: Path, load_joints, force: bool, min_seconds: float) -> None:
    import torch

    torch.set_num_threads(1)  # one process per core; no oversubscription
    _WORKER.update(out=out, load_joints=load_joints, force=force, min_seconds=min_seconds)


def _work(job: ClipJob) -> ClipResult:
    return convert_clip(
        job, _WORKER["out"], _WORKER["load_joints"], _WORKER["force"], _WORKER["min_seconds"]
    )


def build_dataset(
    jobs: Sequence[ClipJob],
    out: str | os.PathLike,
    load_joints: Callable[[Path], np.ndarray],
    *,
    splits: dict[str, Sequence[str]] | None = None,
    workers: int | None = None,
    force: bool = False,
    min_seconds: float = MIN_SECONDS,
    progress: bool = True,
) -> BuildReport:
    """Convert `jobs` into the HumanML3D folder `out`, then write statistics and splits.

    Args:
        jobs: the clips; names must be unique.
        load_joints: picklable function BVH path -> (T, 22, 3) t2m joints in metres at 20 fps.
        splits: split name -> clip names; clips that failed are left out of every split.
        workers: processes (default: all cores); 1 converts in this process.
    Returns:
        the report; `report.ok` is False when any clip failed.
    """
    from tqdm import tqdm

    out = Path(out)
    if out.exists() and not out.is_dir():
        raise NotADirectoryError(f"{out}: output folder is a file, expected a directory")
    out.mkdir(parents=True, exist_ok=True)
    names = [j.name for j in jobs]
    if len(set(names)) != len(names):
        raise ValueError("clip names must be unique")
    from dcmotion.data.folder import check_split_name

    for split in splits or {}:  # before any clip is converted: a split name becomes a file name
        check_split_name(split)
    report = BuildReport(out)
    workers = max(1, min(workers or os.cpu_count() or 1, len(jobs) or 1))
    bar = tqdm(total=len(jobs), desc="converting", unit="clip", disable=not progress)
    if workers == 1:
        _init_worker(out, load_joints, force, min_seconds)
        for job in jobs:
            report.results.append(_work(job))
            bar.update()
    else:
        ctx = mp.get_context("spawn")  # no forked torch state
        with ctx.Pool(workers, _init_worker, (out, load_joints, force, min_seconds)) as pool:
            for result in pool.imap_unordered(_work, jobs, chunksize=4):
                report.results.append(result)
                bar.update()
    bar.close()
    report.results.sort(key=lambda r: r.name)

    written = {r.name: r.clips or (r.name,) for r in report.results if r.status != "failed"}
    done = sorted(n for clips in written.values() for n in clips)
    if done:
        from dcmotion.io.files import load_npy

        stats = compute_statistics((load_npy(out / MOTION_DIR / f"{n}.npy") for n in done), "t2m")
        write_statistics(out, *stats, skeleton="t2m")
    for split, members in (splits or {}).items():  # a long clip's pieces go where it goes
        write_split(out, split, [n for m in members if m in written for n in written[m]])
    return report
