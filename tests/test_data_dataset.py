"""The T2M Dataset protocol (sub-clips, length filter, coin crop, normalise-then-pad, one random
caption), the window Dataset, collate, and seeded reproducibility."""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from dcmotion.data import (
    Caption,
    DataFolderError,
    HumanML3DFolder,
    MotionWindowDataset,
    Text2MotionDataset,
    collate,
    write_clip,
    write_split,
    write_statistics,
)
from dcmotion.data.dataset import repeat_factors
from dcmotion.motion import Normalizer, feature_layout

REFERENCE = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "humanml3d-reference"
T2M_DIM = feature_layout("t2m").dim
KIT_DIM = feature_layout("kit").dim


def ramp(num_frames: int, dim: int = T2M_DIM) -> np.ndarray:
    """Features whose every value in row t is t, so a crop tells where it came from."""
    return np.repeat(np.arange(num_frames, dtype=np.float32)[:, None], dim, axis=1)


def cap(text: str, start: float = 0.0, end: float = 0.0) -> Caption:
    return Caption(text, tuple(f"{w}/VERB" for w in text.split()), start, end)


def make_folder(
    root: Path, clips: dict[str, tuple[int, list[Caption] | None]], dim: int = T2M_DIM
) -> Path:
    for name, (frames, captions) in clips.items():
        write_clip(root, name, ramp(frames, dim), captions)
    write_split(root, "train", list(clips))
    write_statistics(root, np.zeros(dim), np.ones(dim))
    return root


# The known-answer folder: frame counts and captions -> the entries the protocol gives.
KNOWN = {
    "a": (
        100,
        [
            cap("a whole"),
            cap("a sub", 1.0, 3.0),  # frames 20..59: 40, kept
            cap("a short", 0.5, 2.45),  # 10..48: 39 < 40, dropped
            cap("a late", 4.0, 9.0),
        ],
    ),  # 80..99 (clamped): 20, dropped
    "b": (150, [cap("b sub", 0.99, 3.0)]),  # int(19.8) = 19 .. 59: 41; no 0/0
    "c": (250, [cap("c whole"), cap("c sub", 0.0, 3.0)]),  # clip >= 200: dropped with its sub
    "d": (39, [cap("d whole")]),  # < 40: dropped
    "e": (199, [cap("e whole"), cap("e again")]),  # < 200: kept
    "f": (200, [cap("f whole")]),  # not < 200: dropped
    "g": (40, [cap("g whole")]),  # = 40: kept
}


@pytest.fixture
def known(tmp_path) -> Path:
    return make_folder(tmp_path / "known", KNOWN)


def test_sub_clips_and_length_filter_known_answer(known):
    ds = Text2MotionDataset(known, "train", seed=0)
    assert [e.name for e in ds.entries] == ["a[20:60]", "g", "b[19:60]", "a", "e"]
    assert ds.lengths.tolist() == [40, 40, 41, 100, 199]  # sorted by length, stable
    assert len(ds) == 5
    by_name = {e.name: e for e in ds.entries}
    assert [c.caption for c in by_name["a[20:60]"].captions] == ["a sub"]
    assert [c.caption for c in by_name["a"].captions] == ["a whole"]
    assert [c.caption for c in by_name["e"].captions] == ["e whole", "e again"]
    assert by_name["b[19:60]"].frames == (19, 60)
    np.testing.assert_array_equal(by_name["b[19:60]"].features[:, 0], np.arange(19, 60))


def test_length_bounds_are_parameters(known):
    ds = Text2MotionDataset(known, "train", min_motion_len=39, max_motion_len=251, seed=0)
    names = {e.name for e in ds.entries}
    assert {"a[10:49]", "c", "c[0:60]", "d", "f"} <= names
    assert "a[80:100]" not in names  # 20 frames is still too short


def test_kit_default_min_length_is_24(tmp_path):
    root = make_folder(tmp_path, {"k24": (24, [cap("x")]), "k23": (23, [cap("y")])}, KIT_DIM)
    ds = Text2MotionDataset(root, "train", seed=0)
    assert ds.skeleton == "kit" and [e.name for e in ds.entries] == ["k24"]
    assert ds[0].motion.shape == (196, KIT_DIM)


def test_identical_sub_clip_times_give_separate_entries(tmp_path):
    root = make_folder(tmp_path, {"x": (120, [cap("one", 1, 3), cap("two", 1, 3)])})
    ds = Text2MotionDataset(root, "train", seed=0)
    assert [e.name for e in ds.entries] == ["x[20:60]", "x[20:60]~2"]
    assert [e.captions[0].caption for e in ds.entries] == ["one", "two"]


def test_crops_are_multiples_of_four_within_the_clip(known):
    ds = Text2MotionDataset(known, "train", seed=1)
    for index, entry in enumerate(ds.entries):
        seen = set()
        for _ in range(60):
            item = ds[index]
            m = item.length
            single = entry.length // 4 * 4
            assert m % 4 == 0 and m in (single, single - 4)
            seen.add(m)
            rows = item.motion[:m, 0].numpy()  # identity normaliser: the source frame indices
            start = int(rows[0]) - entry.frames[0]
            assert 0 <= start and start + m <= entry.length
            np.testing.assert_array_equal(rows, np.arange(m) + rows[0])
        assert seen == {entry.length // 4 * 4, entry.length // 4 * 4 - 4}


def test_double_crop_has_probability_one_third(known):
    ds = Text2MotionDataset(known, "train", seed=2)
    doubles = sum(ds[0].length == 36 for _ in range(600))  # entry of 40 frames
    assert 150 < doubles < 250  # 1/3 of 600 = 200; bounds are > 4 standard deviations


def test_padding_mask_and_max_length(known):
    ds = Text2MotionDataset(known, "train", seed=3)
    for index in range(len(ds)):
        item = ds[index]
        assert item.motion.shape == (196, T2M_DIM) and item.motion.dtype == torch.float32
        assert item.mask.dtype == torch.bool and item.mask.shape == (196,)
        assert item.mask.sum() == item.length and item.mask[: item.length].all()
        assert (item.motion[item.length :] == 0).all()
    assert max(ds[4].length for _ in range(30)) == 196  # 199 frames -> at most 196


def test_crop_never_exceeds_max_motion_length(tmp_path):
    root = make_folder(tmp_path, {"long": (300, [cap("long")])})
    ds = Text2MotionDataset(root, "train", max_motion_len=400, max_motion_length=100, seed=0)
    lengths = {ds[0].length for _ in range(20)}
    assert lengths == {100} and ds[0].motion.shape == (100, T2M_DIM)


def test_normalises_with_the_given_normalizer_then_pads_with_zeros(known):
    rng = np.random.default_rng(0)
    norm = Normalizer(rng.normal(size=T2M_DIM), rng.uniform(0.5, 2, size=T2M_DIM), "t2m", 5.0)
    ds = Text2MotionDataset(known, "train", norm, seed=4)
    assert ds.normalizer is norm
    item = ds[3]  # the whole clip "a", raw rows t are all t
    raw = norm.denormalize(item.motion[: item.length].numpy())
    start = int(round(raw[0, 0]))
    np.testing.assert_allclose(raw, ramp(100)[start : start + item.length], atol=1e-4)
    expected = norm.normalize(ramp(100)[start : start + item.length])
    np.testing.assert_allclose(item.motion[: item.length].numpy(), expected, rtol=1e-6)
    assert (item.motion[item.length :] == 0).all()  # zeros after normalising, not -mean/std


def test_default_normalizer_is_the_folders_mean_std(known):
    np.save(known / "Mean.npy", np.full(T2M_DIM, 10, np.float32))
    np.save(known / "Std.npy", np.full(T2M_DIM, 2, np.float32))
    item = Text2MotionDataset(known, "train", seed=0)[0]
    raw = item.motion[: item.length, 0].numpy() * 2 + 10
    assert raw[0] >= 20 and np.all(np.diff(raw) == 1)


def test_normalizer_of_another_skeleton_is_refused(known):
    kit = Normalizer(np.zeros(KIT_DIM), np.ones(KIT_DIM), "kit")
    with pytest.raises(ValueError, match="skeleton 'kit' .251 features.*263"):
        Text2MotionDataset(known, "train", kit)


def test_one_random_caption_per_item(known):
    ds = Text2MotionDataset(known, "train", seed=5)
    items = [ds[4] for _ in range(40)]  # entry "e" has two captions
    assert {it.caption for it in items} == {"e whole", "e again"}
    for it in items:
        assert it.tokens == [f"{w}/VERB" for w in it.caption.split()]
        assert it.name == "e"


def test_seeded_runs_are_reproducible(known):
    def draw(ds):
        return [
            (it.name, it.length, it.caption, it.motion[:, 0].tolist())
            for it in (ds[i % len(ds)] for i in range(25))
        ]

    first = draw(Text2MotionDataset(known, "train", seed=11))
    assert first == draw(Text2MotionDataset(known, "train", seed=11))
    assert first != draw(Text2MotionDataset(known, "train", seed=12))
    ds = Text2MotionDataset(known, "train", seed=12)
    ds.reseed(11)
    assert draw(ds) == first


def test_seeded_dataloader_with_workers_is_reproducible(known):
    def run():
        ds = Text2MotionDataset(known, "train", seed=3)
        loader = DataLoader(
            ds,
            batch_size=2,
            shuffle=True,
            num_workers=2,
            collate_fn=collate,
            generator=torch.Generator().manual_seed(0),
        )
        return [(b.names, b.lengths.tolist(), b.motion[:, :, 0].tolist()) for b in loader]

    assert run() == run()


def test_collate_stacks_and_optionally_trims(known):
    ds = Text2MotionDataset(known, "train", seed=6)
    items = [ds[0], ds[4], ds[2]]
    batch = collate(items)
    assert batch.motion.shape == (3, 196, T2M_DIM) and len(batch) == 3
    assert batch.lengths.tolist() == [it.length for it in items]
    assert batch.lengths.dtype == torch.int64
    assert torch.equal(batch.mask, torch.arange(196)[None] < batch.lengths[:, None])
    assert batch.captions == [it.caption for it in items]
    assert batch.tokens == [it.tokens for it in items] and batch.names == [it.name for it in items]
    for row, it in zip(batch.motion, items):
        assert torch.equal(row, it.motion)
    trimmed = functools.partial(collate, trim=True)(items)
    longest = max(it.length for it in items)
    assert trimmed.motion.shape == (3, longest, T2M_DIM) and trimmed.mask.shape == (3, longest)
    assert torch.equal(trimmed.motion, batch.motion[:, :longest])
    assert trimmed.to("cpu").motion is not None


def test_skip_mode_reports_bad_clips(known):
    (known / "texts" / "e.txt").write_text("broken line\n")
    with pytest.raises(ValueError, match="e.txt:1"):
        Text2MotionDataset(known, "train")
    with pytest.warns(UserWarning, match="skipped 1 of 7"):
        ds = Text2MotionDataset(known, "train", on_error="skip", seed=0)
    assert [e.name for e in ds.entries] == ["a[20:60]", "g", "b[19:60]", "a"]
    assert [name for name, _ in ds.errors] == ["e"] and "e.txt:1" in ds.errors[0][1]


# -- the window Dataset (tokenizer training) -----------------------------------------------------
def test_window_dataset_takes_random_windows_from_long_enough_clips(tmp_path):
    root = make_folder(tmp_path, {"short": (30, None), "exact": (64, None), "long": (100, None)})
    ds = MotionWindowDataset(root, "train", window_size=64, seed=0)  # needs no captions
    assert len(ds) == 2 and [c.name for c in ds.clips] == ["exact", "long"]
    starts = set()
    for _ in range(40):
        item = ds[1]
        assert item.motion.shape == (64, T2M_DIM) and item.length == 64 and item.mask.all()
        rows = item.motion[:, 0].numpy()
        np.testing.assert_array_equal(rows, np.arange(64) + rows[0])
        assert 0 <= rows[0] <= 36
        starts.add(int(rows[0]))
    assert len(starts) > 5
    assert ds[0].motion[0, 0] == 0  # the 64-frame clip has one window
    assert collate([ds[0], ds[1]]).motion.shape == (2, 64, T2M_DIM)
    again = MotionWindowDataset(root, "train", window_size=64, seed=0)
    assert torch.equal(again[1].motion, MotionWindowDataset(root, "train", seed=0)[1].motion)


# -- real data ------------------------------------------------------------------------------------
def test_real_reference_clip_through_the_dataset(tmp_path):
    if not REFERENCE.is_dir():
        pytest.skip(f"reference data not present: {REFERENCE}")
    for entry in ("new_joint_vecs", "new_joints", "texts", "Mean.npy", "Std.npy"):
        (tmp_path / entry).symlink_to(REFERENCE / entry)
    write_split(tmp_path, "test", ["000000"])
    ds = Text2MotionDataset(HumanML3DFolder(tmp_path), "test", seed=0)
    np.testing.assert_array_equal(ds.normalizer.mean, np.load(REFERENCE / "Mean.npy"))
    assert len(ds) == 1 and ds.entries[0].length == 116 and len(ds.entries[0].captions) == 4
    raw = np.load(REFERENCE / "new_joint_vecs" / "000000.npy")
    mean, std = np.load(REFERENCE / "Mean.npy"), np.load(REFERENCE / "Std.npy")
    for _ in range(10):
        item = ds[0]
        assert item.length in (116, 112) and item.motion.shape == (196, T2M_DIM)
        window = item.motion[: item.length].numpy()
        crops = [(raw[s : s + item.length] - mean) / std for s in range(116 - item.length + 1)]
        matches = [c for c in crops if np.allclose(window, c, atol=1e-5)]
        assert matches, "the item is not a normalised crop of the clip"
        assert item.caption.endswith(("leg.", "stance.", "leg"))


def test_set_epoch_makes_items_a_function_of_seed_epoch_index(known):
    ds = Text2MotionDataset(known, "train", seed=5)
    ds.set_epoch(3)
    a = [(ds[i].caption, ds[i].length, ds[i].motion[:, 0].tolist()) for i in range(len(ds))]
    other = Text2MotionDataset(known, "train", seed=5)
    other.set_epoch(3)
    b = [
        (other[i].caption, other[i].length, other[i].motion[:, 0].tolist())
        for i in reversed(range(len(other)))
    ][::-1]
    assert a == b  # order of access does not matter
    other.set_epoch(4)
    c = [
        (other[i].caption, other[i].length, other[i].motion[:, 0].tolist())
        for i in range(len(other))
    ]
    assert c != a
    windows = MotionWindowDataset(known, "train", window_size=8, seed=1)
    windows.set_epoch(0)
    assert torch.equal(windows[0].motion, windows[0].motion)
    with pytest.raises(ValueError, match="epoch"):
        windows.set_epoch(-1)


def test_repeat_factors_follow_lvis_rule_known_answer():
    # 8 entries: "walk" 6/8 = 0.75, "bow" 1/8 = 0.125, "kick" 1/8; t = 0.5
    labels = ["walk"] * 6 + ["bow", "kick"]
    repeats = repeat_factors(labels, 0.5)
    # walk: sqrt(0.5 / 0.75) < 1 -> 1; bow and kick: sqrt(0.5 / 0.125) = 2
    assert repeats.tolist() == [1] * 6 + [2, 2]
    assert repeat_factors(labels, 0.0).tolist() == [1] * 8
    # the rarest label is repeated most, and never less than once
    many = ["a"] * 90 + ["b"] * 9 + ["c"]
    r = repeat_factors(many, 1.0)
    assert r[-1] == 10 and r[90] == 3 and r[0] == 1
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        repeat_factors(labels, 1.5)


def test_repeat_rare_lists_rare_clips_more_often_and_keeps_length_order(tmp_path):
    clips = {f"walk{i}": (60 + i, [cap("walk")]) for i in range(6)}
    clips["bow0"] = (80, [cap("bow")])
    clips["kick0"] = (45, [cap("kick")])
    root = make_folder(tmp_path / "lab", clips)
    (root / "labels.txt").write_text(
        "".join(f"{n} {'walk' if n.startswith('walk') else n[:-1]}\n" for n in clips)
    )
    ds = Text2MotionDataset(root, "train", seed=0)
    assert len(ds) == 8
    repeats = ds.repeat_rare(0.5)
    assert sorted(repeats.tolist()) == [1] * 6 + [2, 2]
    names = [e.clip for e in ds.entries]
    assert len(ds) == 10 and names.count("bow0") == 2 and names.count("kick0") == 2
    assert np.all(np.diff(ds.lengths) >= 0)


def test_repeat_rare_without_labels_names_the_folder(known):
    ds = Text2MotionDataset(known, "train", seed=0)
    with pytest.raises(ValueError, match="labels.txt"):
        ds.repeat_rare(0.5)
    (known / "labels.txt").write_text("a walk\n")
    with pytest.raises(ValueError, match="no label for"):
        ds.repeat_rare(0.5)
    (known / "labels.txt").write_text("a walk extra\n")
    with pytest.raises(DataFolderError, match="labels.txt:1"):
        ds.repeat_rare(0.5)


def test_the_stages_training_set_repeats_rare_labels_only_when_asked(tmp_path):
    from dcmotion.tokenizer.stage import DataConfig

    clips = {f"walk{i}": (60 + i, [cap("walk")]) for i in range(3)}
    clips["bow0"] = (80, [cap("bow")])
    root = make_folder(tmp_path / "lab", clips)
    (root / "labels.txt").write_text("".join(f"{n} {n[:-1]}\n" for n in clips))
    assert len(DataConfig().training_set(Text2MotionDataset(root, "train", seed=0))) == 4
    assert (
        len(
            DataConfig(repeat_threshold=1.0).training_set(Text2MotionDataset(root, "train", seed=0))
        )
        == 5
    )  # bow: sqrt(1 / 0.25) = 2
    with pytest.raises(ValueError, match="repeat_threshold"):
        DataConfig(repeat_threshold=2.0).validate()
