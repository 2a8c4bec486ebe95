"""Any folder of BVH clips plus a captions file, as a HumanML3D-format dataset.

The captions file is CSV (with a header) or JSON (a list of objects), one row per caption:

    file,caption,start,end,split
    walk_001.bvh,a person walks forward slowly,,,
    mix_003.bvh,a person waves with the right hand,2.0,6.5,test

`file` is relative to SRC (with or without `.bvh`); `start`/`end` (seconds, optional) caption a
part of the clip, HumanML3D's sub-clip convention; `split` (optional) puts the clip in that split,
otherwise clips are dealt deterministically into train/val/test (80/5/15). Captions are tagged
`word/POS` with spaCy like HumanML3D's. A joint map (YAML, see `dcmotion.io.retarget`) tells how
the source skeleton becomes the 22 t2m joints.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import re
from collections import defaultdict
from pathlib import Path
from typing import NamedTuple

from dcmotion.io.files import MotionFileError
from dcmotion.prepare.builder import (
    BuildReport,
    BvhToT2MJoints,
    ClipJob,
    ClipResult,
    build_dataset,
)
from dcmotion.prepare.captions import tag_captions
from dcmotion.prepare.splits import LabelledClip, make_splits

__all__ = ["CaptionRow", "read_captions_table", "prepare_bvh_folder"]

_COLUMNS = ("file", "caption", "start", "end", "split")
#: What a split name may be: it names the file <split>.txt in the dataset folder.
_SPLIT_NAME = re.compile(r"[A-Za-z0-9_-]+")


class CaptionRow(NamedTuple):
    """One caption; start = end = 0 describes the whole clip (seconds otherwise)."""

    file: str
    caption: str
    start: float
    end: float
    split: str | None


def _seconds(value, where: str, column: str) -> float:
    if value is None or (isinstance(value, str) and not value.strip()):
        return 0.0
    try:
        seconds = float(value)
    except (TypeError, ValueError):
        raise MotionFileError(f"{where}: {column} = {value!r} is not a number of seconds") from None
    if not math.isfinite(seconds) or seconds < 0:
        raise MotionFileError(f"{where}: {column} = {value!r}, expected seconds >= 0")
    return seconds


def read_captions_table(path: str | os.PathLike) -> list[CaptionRow]:
    """Read a CSV or JSON captions file; raises MotionFileError naming the file and row."""
    path = Path(path)
    if not path.is_file():
        raise MotionFileError(f"{path}: captions file not found")
    text = path.read_text(encoding="utf-8")
    if path.suffix.lower() == ".json":
        try:
            rows = json.loads(text)
        except json.JSONDecodeError as exc:
            raise MotionFileError(f"{path}: not valid JSON ({exc})") from None
        if not isinstance(rows, list) or not all(isinstance(r, dict) for r in rows):
            raise MotionFileError(f"{path}: expected a JSON list of objects with {_COLUMNS}")
        numbered = [(i + 1, r) for i, r in enumerate(rows)]
    else:
        # the csv module, not a split by lines: a quoted caption may hold a line break
        reader = csv.DictReader(io.StringIO(text, newline=""))
        if reader.fieldnames is None or not {"file", "caption"} <= set(reader.fieldnames):
            raise MotionFileError(
                f"{path}: expected a CSV header with at least 'file,caption' (optional start, "
                f"end, split), got {reader.fieldnames}"
            )
        try:
            numbered = [(reader.line_num, r) for r in reader]
        except csv.Error as exc:
            raise MotionFileError(
                f"{path}, line {reader.line_num}: not valid CSV ({exc})"
            ) from None
    out = []
    for number, row in numbered:
        where = f"{path}, row {number}"
        if not all(isinstance(row.get(k, ""), str | int | float | type(None)) for k in _COLUMNS):
            raise MotionFileError(f"{where}: expected text or numbers in {_COLUMNS}, got {row}")
        file = str(row.get("file") or "").strip()
        # a caption is one line of texts/<clip>.txt: line breaks inside it become spaces
        caption = " ".join(str(row.get("caption") or "").split())
        if not file or not caption:
            raise MotionFileError(f"{where}: 'file' and 'caption' must not be empty, got {row}")
        if Path(file).is_absolute() or ".." in Path(file).parts:
            raise MotionFileError(
                f"{where}: file {file!r} points outside the BVH folder; expected "
                "a path relative to it"
            )
        start = _seconds(row.get("start"), where, "start")
        end = _seconds(row.get("end"), where, "end")
        if end < start or (end == start and start != 0):
            raise MotionFileError(f"{where}: end {end} must be after start {start}")
        split = str(row.get("split") or "").strip() or None
        if split is not None and not _SPLIT_NAME.fullmatch(split):
            raise MotionFileError(
                f"{where}: split {split!r} is not a split name; expected letters, "
                "digits, '_' or '-' (it names the file <split>.txt)"
            )
        out.append(CaptionRow(file, caption.lower(), start, end, split))
    if not out:
        raise MotionFileError(f"{path}: no captions")
    return out


def prepare_bvh_folder(
    src: str | os.PathLike,
    captions: str | os.PathLike,
    joint_map: str | os.PathLike,
    out: str | os.PathLike,
    *,
    workers: int | None = None,
    force: bool = False,
    seed: int = 0,
    progress: bool = True,
) -> BuildReport:
    """Build the HumanML3D-format folder `out` from the BVH clips in `src` named by `captions`."""
    src = Path(src)
    if not src.is_dir():
        raise MotionFileError(f"{src}: no such folder of BVH clips")
    rows = read_captions_table(captions)
    loader = BvhToT2MJoints(joint_map)  # validates the map first
    by_clip: dict[str, list[CaptionRow]] = defaultdict(list)
    for row in rows:
        name = row.file[:-4] if row.file.lower().endswith(".bvh") else row.file
        by_clip[name].append(row)
    tagged = {id(r): tuple(t) for r, t in zip(rows, tag_captions([r.caption for r in rows]))}
    jobs, missing, failed, fixed = [], [], [], defaultdict(list)
    for name, group in sorted(by_clip.items()):
        bvh = src / f"{name}.bvh"
        if not bvh.is_file():
            failed.append(ClipResult(name, "failed", f"{bvh}: named in {captions}, no such file"))
            continue
        stem = name.replace("/", "__").replace(os.sep, "__")
        jobs.append(
            ClipJob(stem, bvh, tuple((r.caption, tagged[id(r)], r.start, r.end) for r in group))
        )
        chosen = {r.split for r in group if r.split}
        if len(chosen) > 1:
            missing.append((str(bvh), f"rows give several splits {sorted(chosen)}; using none"))
        elif chosen:
            fixed[chosen.pop()].append(stem)
    assigned = {n for names in fixed.values() for n in names}
    free = [LabelledClip(j.name, "all", "all") for j in jobs if j.name not in assigned]
    splits = make_splits(free, unseen=0, seed=seed) if free else {"all": []}
    for split, names in fixed.items():
        splits[split] = sorted(set(splits.get(split, [])) | set(names))
    splits["all"] = sorted(j.name for j in jobs)
    splits["train_val"] = sorted(set(splits.get("train", [])) | set(splits.get("val", [])))
    splits = {k: v for k, v in splits.items() if v or k in ("train", "val", "test", "all")}
    report = build_dataset(
        jobs, out, loader, splits=splits, workers=workers, force=force, progress=progress
    )
    report.missing.extend(missing)
    report.results = sorted(report.results + failed, key=lambda r: r.name)
    return report
