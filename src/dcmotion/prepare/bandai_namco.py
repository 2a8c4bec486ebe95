"""The Bandai-Namco Research Motion dataset as a HumanML3D-format text-motion dataset.

Source: BandaiNamcoResearchInc/Bandai-Namco-Research-Motiondataset (Bandai Namco Research Inc.,
2022), CC BY-NC 4.0. Two parts, each `data/*.bvh` with a JSON `{"content": i, "style": j}`
beside every clip and the label names in `cfg/content_label.txt`, `cfg/style_label.txt`
(written `dataset-N_<label>`). `SRC` may be the folder holding the two `.tar.xz` archives (they
are unpacked once into a cache outside the project), the folder holding the unpacked
`Bandai-Namco-Research-Motiondataset-N/` folders, or one of those folders.

Each clip gets three captions built from its labels (`dcmotion.prepare.captions`), the splits
are stratified by content and style with a few whole content-style combinations held out as
`test_unseen` (`dcmotion.prepare.splits`), a dataset card (`README.md` + `dataset.json`) records
what was built, and `labels.txt` gives each clip's content label (for repeat-factor sampling).
"""

from __future__ import annotations

import json
import os
import tarfile
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

from dcmotion.io.files import atomic_write_text
from dcmotion.prepare.builder import BuildReport, BvhToT2MJoints, ClipJob, build_dataset
from dcmotion.prepare.captions import make_captions, tag_captions
from dcmotion.prepare.splits import LabelledClip, make_splits

__all__ = ["find_parts", "list_clips", "prepare_bandai_namco", "BandaiClip", "DEFAULT_MAP"]

ARCHIVE_GLOB = "Bandai-Namco-Research-Motiondataset-*.tar.xz"
PART_GLOB = "Bandai-Namco-Research-Motiondataset-*"
DEFAULT_MAP = Path(__file__).resolve().parents[1] / "io" / "maps" / "bandai_namco.yaml"
CAPTIONS_PER_CLIP = 3
#: Loader minimum (feature rows) stated in the dataset card: KIT-ML's value.
MIN_MOTION_LEN = 24
LICENSE = "CC BY-NC 4.0"
ATTRIBUTION = (
    "Bandai-Namco-Research-Motiondataset, Bandai Namco Research Inc. (2022), "
    "https://github.com/BandaiNamcoResearchInc/Bandai-Namco-Research-Motiondataset"
)


@dataclass(frozen=True)
class BandaiClip:
    name: str
    bvh: Path
    part: str
    content: str
    style: str


def _default_cache() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "dcmotion" / "bandai-namco"


def _is_part(folder: Path) -> bool:
    return (folder / "data").is_dir() and (folder / "cfg").is_dir()


def find_parts(src: str | os.PathLike, cache: str | os.PathLike | None = None) -> list[Path]:
    """The unpacked dataset parts under `src`, unpacking archives into `cache` when needed."""
    src = Path(src)
    if not src.exists():
        raise FileNotFoundError(f"{src}: no such folder (expected the Bandai-Namco data)")
    if _is_part(src):
        return [src]
    parts = sorted(p for p in src.glob(PART_GLOB) if p.is_dir() and _is_part(p))
    if parts:
        return parts
    archives = sorted(src.glob(ARCHIVE_GLOB))
    if not archives:
        raise FileNotFoundError(
            f"{src}: found neither {ARCHIVE_GLOB} archives nor unpacked {PART_GLOB} folders "
            "(each with data/ and cfg/)"
        )
    cache = Path(cache) if cache else _default_cache()
    cache.mkdir(parents=True, exist_ok=True)
    for archive in archives:
        stem = archive.name[: -len(".tar.xz")]
        done = cache / f".{stem}.unpacked"
        if done.is_file() and _is_part(cache / stem):
            continue
        with tarfile.open(archive, "r:xz") as tar:
            tar.extractall(cache, filter="data")
        done.write_text(f"{archive}\n")
    return sorted(p for p in cache.glob(PART_GLOB) if p.is_dir() and _is_part(p))


def _labels(part: Path, kind: str) -> list[str]:
    path = part / "cfg" / f"{kind}_label.txt"
    prefix = part.name.replace("Bandai-Namco-Research-Motiondataset-", "dataset-") + "_"
    labels = [line.strip() for line in path.read_text().splitlines() if line.strip()]
    return [label[len(prefix) :] if label.startswith(prefix) else label for label in labels]


def list_clips(parts: list[Path]) -> tuple[list[BandaiClip], list[tuple[str, str]]]:
    """Every labelled clip, and (file, reason) for annotations whose BVH is missing or bad."""
    clips: list[BandaiClip] = []
    missing: list[tuple[str, str]] = []
    for part in parts:
        contents, styles = _labels(part, "content"), _labels(part, "style")
        for meta in sorted((part / "data").glob("*.json")):
            bvh = meta.with_suffix(".bvh")
            if not bvh.is_file():
                missing.append((str(meta), "annotation without a BVH file beside it"))
                continue
            try:
                label = json.loads(meta.read_text())
                content, style = contents[int(label["content"])], styles[int(label["style"])]
            except (ValueError, KeyError, IndexError, TypeError) as exc:
                missing.append((str(meta), f"unreadable labels ({exc})"))
                continue
            clips.append(BandaiClip(bvh.stem, bvh, part.name, content, style))
        for bvh in sorted((part / "data").glob("*.bvh")):
            if not bvh.with_suffix(".json").is_file():
                missing.append((str(bvh), "BVH without its JSON labels"))
    return clips, missing


def _write_card(
    out: Path, clips: list[BandaiClip], report: BuildReport, splits, unseen, map_path: Path
) -> None:
    converted = {r.name: r for r in report.results if r.status != "failed"}
    kept = [c for c in clips if c.name in converted]
    import numpy as np

    written = {c.name: converted[c.name].clips or (c.name,) for c in kept}
    # rows in the folder (the pieces of a long clip overlap a little: builder module docstring)
    total = sum(
        int(np.load(out / "new_joint_vecs" / f"{n}.npy", mmap_mode="r").shape[0])
        for names in written.values()
        for n in names
    )
    card = {
        "name": "bandai-namco (HumanML3D format)",
        "source": ATTRIBUTION,
        "license": LICENSE,
        "license_note": "Non-commercial use with attribution; models trained on it carry the "
        "same terms.",
        "skeleton": "t2m",
        "fps": 20,
        "clips": len(kept),
        "files": sum(len(names) for names in written.values()),
        "frames": total,
        "hours": round(total / 20 / 3600, 3),
        "per_part": dict(Counter(c.part for c in kept)),
        "per_content": dict(sorted(Counter(c.content for c in kept).items())),
        "per_style": dict(sorted(Counter(c.style for c in kept).items())),
        "splits": {k: sum(len(written.get(n, ())) for n in v) for k, v in splits.items()},
        "test_unseen_combinations": [list(p) for p in unseen],
        "captions_per_clip": CAPTIONS_PER_CLIP,
        # Many raise-hand clips last 1.2-2 s; HumanML3D's 40-frame minimum would drop 15% of
        # the clips, KIT-ML's 24 drops 23.
        "protocol": {"min_motion_len": MIN_MOTION_LEN, "max_motion_len": 200, "unit_length": 4},
        "conversion": {
            "joint_map": map_path.name,
            "features": "HumanML3D process_file with fix_heading_wrap=True (see "
            "docs/representation.md, quirk Q5)",
            "long_clips": "clips of 10 s or more written as 9-second pieces NAME_00, NAME_01, ... "
            "(the T2M loaders drop clips of 200 rows or more)",
        },
        "failed": [[r.name, r.reason] for r in report.of("failed")],
        "missing": [list(m) for m in report.missing],
    }
    atomic_write_text(out / "dataset.json", json.dumps(card, indent=2) + "\n")
    # the content label of every clip, for repeat-factor sampling (`data.repeat_threshold`)
    atomic_write_text(
        out / "labels.txt", "".join(f"{n} {c.content}\n" for c in kept for n in written[c.name])
    )
    lines = [
        "# Bandai-Namco motion dataset, HumanML3D format",
        "",
        f"Built by `dcmotion prepare bandai-namco` from the {ATTRIBUTION}.",
        "",
        f"**License: {LICENSE}.** {card['license_note']}",
        "",
        f"- clips: {card['clips']} ({', '.join(f'{k}: {v}' for k, v in card['per_part'].items())})",
        f"- frames: {total} at 20 fps ({card['hours']} h)",
        f"- splits: {', '.join(f'{k} {v}' for k, v in card['splits'].items())}",
        "- held-out content-style combinations (`test_unseen.txt`): "
        + ", ".join(f"{c} + {s}" for c, s in unseen),
        f"- captions: {CAPTIONS_PER_CLIP} per clip, generated from the content and style labels",
        f"- loader protocol: clips of {MIN_MOTION_LEN} to 199 rows (the T2M loaders' 40-row "
        "minimum would drop most raise-hand clips)",
        f"- failed: {len(card['failed'])}, missing: {len(card['missing'])}",
        "",
        "| content | clips |",
        "| --- | --- |",
        *[f"| {k} | {v} |" for k, v in card["per_content"].items()],
        "",
        "| style | clips |",
        "| --- | --- |",
        *[f"| {k} | {v} |" for k, v in card["per_style"].items()],
        "",
    ]
    atomic_write_text(out / "README.md", "\n".join(lines))


def prepare_bandai_namco(
    src: str | os.PathLike,
    out: str | os.PathLike,
    *,
    map_path: str | os.PathLike | None = None,
    cache: str | os.PathLike | None = None,
    workers: int | None = None,
    force: bool = False,
    unseen: int = 4,
    seed: int = 0,
    progress: bool = True,
    limit: int | None = None,
) -> BuildReport:
    """Build the HumanML3D-format folder `out` from the Bandai-Namco data in `src`.

    `limit` converts only the first clips of each content-style group (for quick checks).
    """
    parts = find_parts(src, cache)
    clips, missing = list_clips(parts)
    if not clips:
        raise FileNotFoundError(f"{src}: no labelled BVH clips found")
    if limit is not None:
        seen: Counter = Counter()
        kept = []
        for c in clips:
            if seen[(c.content, c.style)] < limit:
                kept.append(c)
                seen[(c.content, c.style)] += 1
        clips = kept
    map_path = Path(map_path) if map_path else DEFAULT_MAP
    loader = BvhToT2MJoints(map_path)  # validates the map before any work
    texts = [make_captions(c.content, c.style, key=c.name, count=CAPTIONS_PER_CLIP) for c in clips]
    flat = [t for group in texts for t in group]
    tokens = iter(tag_captions(flat))
    jobs = [
        ClipJob(
            c.name,
            c.bvh,
            tuple((t, tuple(next(tokens)), 0.0, 0.0) for t in group),
            (("content", c.content), ("style", c.style), ("part", c.part)),
        )
        for c, group in zip(clips, texts)
    ]
    labelled = [LabelledClip(c.name, c.content, c.style) for c in clips]
    try:
        splits = make_splits(labelled, unseen=unseen if limit is None else 0, seed=seed)
    except ValueError as exc:
        if "can be held out" not in str(exc):
            raise
        raise ValueError(
            f"{src}: {exc}; pass a smaller --unseen (the held-out test_unseen "
            "combinations; --unseen 0 holds none out)"
        ) from None
    held = sorted({(c.content, c.style) for c in clips if c.name in set(splits["test_unseen"])})
    splits["train_val"] = sorted(splits["train"] + splits["val"])
    report = build_dataset(
        jobs, out, loader, splits=splits, workers=workers, force=force, progress=progress
    )
    report.missing.extend(missing)
    _write_card(Path(out), clips, report, splits, held, map_path)
    return report
