"""Deterministic train/val/test splits stratified by content and style, plus unseen combinations.

Two questions are measured on a labelled mocap dataset:
1. how well a model does on new takes of what it was trained on (`test.txt`), and
2. how it generalises to content-style combinations it never saw together (`test_unseen.txt`):
   a few whole (content, style) combinations are held out of every other split, chosen so that
   their content and their style are each still seen in training with other partners.

Stratification: clips are grouped by (content, style); inside a group the order is a seeded
shuffle of the sorted names. The first clip of every group goes to training (so every seen
combination is trained on); the others are dealt so that each content's running totals follow
the requested fractions (largest deficit first), which gives about 80/5/15 per content and
overall even when most groups have one or two takes.
"""

from __future__ import annotations

import hashlib
import random
from collections import defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

__all__ = ["LabelledClip", "make_splits", "choose_unseen_combinations"]

SPLITS = ("train", "val", "test")


@dataclass(frozen=True)
class LabelledClip:
    name: str
    content: str
    style: str


def _rng(seed: int, key: str) -> random.Random:
    digest = hashlib.sha256(f"{seed}:{key}".encode()).digest()
    return random.Random(int.from_bytes(digest[:8], "big"))


def choose_unseen_combinations(
    clips: Sequence[LabelledClip],
    count: int,
    seed: int = 0,
    min_clips: int = 2,
    min_partners: int = 3,
) -> list[tuple[str, str]]:
    """Pick `count` (content, style) pairs to hold out, deterministically.

    Eligible pairs have at least `min_clips` clips, and their content and style each occur with
    at least `min_partners` other partners. Chosen pairs share no content and no style, so every
    held-out pair's parts stay well represented in training.
    """
    groups: dict[tuple[str, str], int] = defaultdict(int)
    for clip in clips:
        groups[(clip.content, clip.style)] += 1
    styles_of: dict[str, set[str]] = defaultdict(set)
    contents_of: dict[str, set[str]] = defaultdict(set)
    for content, style in groups:
        styles_of[content].add(style)
        contents_of[style].add(content)
    eligible = sorted(
        pair
        for pair, n in groups.items()
        if n >= min_clips
        and len(styles_of[pair[0]]) - 1 >= min_partners
        and len(contents_of[pair[1]]) - 1 >= min_partners
        and pair[1] != "normal"  # the neutral style is the anchor of every content
    )
    _rng(seed, "unseen").shuffle(eligible)
    chosen: list[tuple[str, str]] = []
    used_content: set[str] = set()
    used_style: set[str] = set()
    for content, style in eligible:
        if len(chosen) == count:
            break
        if content in used_content or style in used_style:
            continue
        chosen.append((content, style))
        used_content.add(content)
        used_style.add(style)
    if len(chosen) < count:
        raise ValueError(
            f"only {len(chosen)} content-style combinations can be held out (asked for {count}): "
            f"need at least {min_clips} clips each and {min_partners} partners per label"
        )
    return sorted(chosen)


def make_splits(
    clips: Iterable[LabelledClip],
    fractions: tuple[float, float, float] = (0.80, 0.05, 0.15),
    unseen: int | Sequence[tuple[str, str]] = 4,
    seed: int = 0,
) -> dict[str, list[str]]:
    """Split clips into train/val/test/test_unseen (and all), deterministically.

    Args:
        clips: labelled clips; names must be unique.
        fractions: train, val, test shares of the clips outside `test_unseen`.
        unseen: how many (content, style) combinations to hold out, or the pairs themselves.
        seed: changes the shuffle and the held-out choice; the same seed gives the same splits.
    Returns:
        {"train", "val", "test", "test_unseen", "all"} -> sorted names.
    """
    clips = list(clips)
    names = [c.name for c in clips]
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})[:5]
        raise ValueError(f"clip names must be unique; repeated: {dup}")
    if abs(sum(fractions) - 1.0) > 1e-9 or min(fractions) < 0:
        raise ValueError(f"fractions must be non-negative and sum to 1, got {fractions}")
    held = (
        choose_unseen_combinations(clips, unseen, seed)
        if isinstance(unseen, int)
        else sorted(tuple(p) for p in unseen)
    )
    held_set = set(held)
    out: dict[str, list[str]] = {s: [] for s in (*SPLITS, "test_unseen")}
    groups: dict[tuple[str, str], list[str]] = defaultdict(list)
    for clip in clips:
        if (clip.content, clip.style) in held_set:
            out["test_unseen"].append(clip.name)
        else:
            groups[(clip.content, clip.style)].append(clip.name)
    # deal per content, so that rare contents (one or two takes per style) reach val/test too
    counts: dict[str, dict[str, int]] = defaultdict(lambda: dict.fromkeys(SPLITS, 0))
    dealt: dict[str, int] = defaultdict(int)
    for key in sorted(groups):
        content = key[0]
        members = sorted(groups[key])
        _rng(seed, "/".join(key)).shuffle(members)
        for i, name in enumerate(members):
            dealt[content] += 1
            mine = counts[content]
            if i == 0:
                split = "train"
            else:
                # the split furthest below its target share of this content's clips so far
                n = dealt[content]
                split = max(SPLITS, key=lambda s: fractions[SPLITS.index(s)] * n - mine[s])
            mine[split] += 1
            out[split].append(name)
    result = {k: sorted(v) for k, v in out.items()}
    result["all"] = sorted(names)
    return result
