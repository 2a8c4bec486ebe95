"""Splits: deterministic, disjoint, stratified, with held-out content-style combinations."""

import itertools
from collections import Counter

import pytest

from dcmotion.prepare.splits import LabelledClip, choose_unseen_combinations, make_splits

CONTENTS = ["walk", "run", "wave", "kick", "bow", "jump"]
STYLES = ["normal", "happy", "sad", "old", "tired"]


def _clips(takes=lambda c, s: 6):
    return [
        LabelledClip(f"{c}_{s}_{t:03d}", c, s)
        for c, s in itertools.product(CONTENTS, STYLES)
        for t in range(takes(c, s))
    ]


def test_splits_partition_all_clips():
    clips = _clips()
    sp = make_splits(clips)
    parts = sp["train"] + sp["val"] + sp["test"] + sp["test_unseen"]
    assert sorted(parts) == sp["all"] == sorted(c.name for c in clips)
    assert len(parts) == len(set(parts))


def test_deterministic_and_seed_dependent():
    clips = _clips()
    assert make_splits(clips, seed=3) == make_splits(list(reversed(clips)), seed=3)
    assert make_splits(clips, seed=3) != make_splits(clips, seed=4)


def test_fractions_per_content():
    sp = make_splits(_clips(lambda c, s: 20), unseen=0)
    label = {n: n.split("_")[0] for n in sp["all"]}
    for content in CONTENTS:
        count = Counter(s for s in ("train", "val", "test") for n in sp[s] if label[n] == content)
        total = sum(count.values())
        assert abs(count["train"] / total - 0.80) < 0.03
        assert abs(count["val"] / total - 0.05) < 0.03
        assert abs(count["test"] / total - 0.15) < 0.03


def test_every_seen_combination_is_in_training():
    clips = _clips(lambda c, s: 1 + (len(c) + len(s)) % 3)
    sp = make_splits(clips)
    train = set(sp["train"])
    held = {(n.split("_")[0], n.split("_")[1]) for n in sp["test_unseen"]}
    for clip in clips:
        if (clip.content, clip.style) not in held:
            assert any(
                c.content == clip.content and c.style == clip.style and c.name in train
                for c in clips
            )


def test_unseen_combinations_are_held_out_whole():
    clips = _clips()
    held = choose_unseen_combinations(clips, 3)
    assert len(held) == 3
    assert len({c for c, _ in held}) == 3 and len({s for _, s in held}) == 3
    assert all(s != "normal" for _, s in held)
    sp = make_splits(clips, unseen=held)
    label = {c.name: (c.content, c.style) for c in clips}
    assert {label[n] for n in sp["test_unseen"]} == set(held)
    seen = {label[n] for s in ("train", "val", "test") for n in sp[s]}
    assert not seen & set(held)
    trained_contents = {label[n][0] for n in sp["train"]}
    trained_styles = {label[n][1] for n in sp["train"]}
    assert all(c in trained_contents and s in trained_styles for c, s in held)


def test_bad_arguments():
    with pytest.raises(ValueError, match="unique"):
        make_splits([LabelledClip("a", "walk", "sad")] * 2)
    with pytest.raises(ValueError, match="sum to 1"):
        make_splits(_clips(), fractions=(0.5, 0.1, 0.1))
    with pytest.raises(ValueError, match="can be held out"):
        choose_unseen_combinations(_clips(), 50)
