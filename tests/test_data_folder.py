"""The HumanML3D / KIT-ML folder format: what the writer writes, the reader reads back, and every
bad input is reported with the file it comes from."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from dcmotion.data import (
    BadClip,
    Caption,
    DataFolderError,
    HumanML3DFolder,
    SplitNotFoundError,
    skeleton_for_dim,
    write_clip,
    write_split,
    write_statistics,
)
from dcmotion.io.files import MotionFileError
from dcmotion.motion import compute_statistics, feature_layout, get_skeleton

REFERENCE = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "humanml3d-reference"
T2M_DIM = feature_layout("t2m").dim
KIT_DIM = feature_layout("kit").dim
T2M_JOINTS = get_skeleton("t2m").num_joints


def features(num_frames: int, dim: int = T2M_DIM, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).normal(size=(num_frames, dim)).astype(np.float32)


def caption(text: str, start: float = 0.0, end: float = 0.0) -> Caption:
    return Caption(text, tuple(f"{w}/NOUN" for w in text.split()), start, end)


def build_folder(root: Path, names=("a", "b", "c"), frames=(50, 60, 70)) -> Path:
    """A small t2m folder written by the writer: clips, joints, captions, train split, stats."""
    clips = []
    for i, (name, n) in enumerate(zip(names, frames)):
        feats = features(n, seed=i)
        joints = np.random.default_rng(i).normal(size=(n, T2M_JOINTS, 3)).astype(np.float32)
        write_clip(
            root, name, feats, [caption(f"clip {name} moves"), caption("sub", 0.5, 2.0)], joints
        )
        clips.append(feats)
    write_split(root, "train", names)
    write_statistics(root, *compute_statistics(clips, "t2m"))
    return root


def no_temporaries(root: Path) -> bool:
    return not [p for p in root.rglob(".*")]


# -- writer and reader agree --------------------------------------------------------------------
def test_written_folder_reads_back_exactly(tmp_path):
    root = build_folder(tmp_path / "ds")
    folder = HumanML3DFolder(root)
    assert folder.skeleton == "t2m"
    loaded = folder.load("train", joints=True)
    assert [c.name for c in loaded.clips] == ["a", "b", "c"] and loaded.errors == []
    a = loaded.clips[0]
    np.testing.assert_array_equal(a.features, features(50, seed=0))
    assert a.features.dtype == np.float32 and a.joints.shape == (50, T2M_JOINTS, 3)
    assert a.captions == (caption("clip a moves"), caption("sub", 0.5, 2.0))
    mean, std = folder.statistics()
    assert mean.shape == std.shape == (T2M_DIM,)
    norm = folder.normalizer(feat_bias=5.0)
    assert norm.skeleton == "t2m" and norm.feat_bias == 5.0
    np.testing.assert_array_equal(norm.mean, mean)
    assert no_temporaries(root)


def test_layout_on_disk_is_the_humanml3d_one(tmp_path):
    root = build_folder(tmp_path / "ds", names=("000001",), frames=(45,))
    assert sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file()) == [
        "Mean.npy",
        "Std.npy",
        "new_joint_vecs/000001.npy",
        "new_joints/000001.npy",
        "texts/000001.txt",
        "train.txt",
    ]
    assert (root / "train.txt").read_text() == "000001\n"
    assert np.load(root / "new_joint_vecs" / "000001.npy").shape == (45, T2M_DIM)


def test_captions_and_joints_are_optional(tmp_path):
    write_clip(tmp_path, "x", features(30))
    write_split(tmp_path, "all", ["x"])
    folder = HumanML3DFolder(tmp_path)
    clip = folder.load("all", captions=False, joints=True).clips[0]
    assert clip.captions == () and clip.joints is None


def test_kit_is_inferred_from_251_features(tmp_path):
    n_kit = get_skeleton("kit").num_joints
    write_clip(
        tmp_path, "k", features(30, KIT_DIM), [caption("kit clip")], np.zeros((30, n_kit, 3))
    )
    write_split(tmp_path, "test", ["k"])
    folder = HumanML3DFolder(tmp_path)  # no Mean.npy: inferred from the motion file
    assert folder.skeleton == "kit"
    assert folder.load("test", joints=True).clips[0].joints.shape == (30, n_kit, 3)
    assert skeleton_for_dim(263) == "t2m" and skeleton_for_dim(251) == "kit"
    with pytest.raises(DataFolderError, match="262 features per frame, expected 263 .t2m. or 251"):
        skeleton_for_dim(262)


def test_any_split_file_is_a_split(tmp_path):
    root = build_folder(tmp_path)
    for split in ("val", "test", "test_unseen", "train_val", "all"):
        write_split(root, split, ["b", "a"])
    folder = HumanML3DFolder(root)
    assert folder.splits() == ["all", "test", "test_unseen", "train", "train_val", "val"]
    assert [c.name for c in folder.load("test_unseen").clips] == ["b", "a"]


def test_split_file_blank_lines_and_duplicates(tmp_path):
    root = build_folder(tmp_path)
    (root / "val.txt").write_text("a\n\n  b  \na\n")
    assert HumanML3DFolder(root).read_split("val") == ["a", "b"]


def test_missing_split_names_the_path_and_lists_existing_splits(tmp_path):
    root = build_folder(tmp_path)
    write_split(root, "test_unseen", ["a"])
    with pytest.raises(SplitNotFoundError) as err:
        HumanML3DFolder(root).load("val")
    msg = str(err.value)
    assert str(root / "val.txt") in msg and "test_unseen, train" in msg
    assert isinstance(err.value, FileNotFoundError) and isinstance(err.value, ValueError)


def test_given_skeleton_is_checked_against_mean_std(tmp_path):
    root = build_folder(tmp_path)
    with pytest.raises(DataFolderError, match=r"Mean.npy: shape \(263,\), expected \(251,\)"):
        HumanML3DFolder(root, skeleton="kit").statistics()


@pytest.mark.parametrize(
    "filename, array, why",
    [
        ("Mean.npy", np.zeros((T2M_DIM, 1)), "expected (F,)"),  # inference reads Mean first
        ("Std.npy", np.zeros(KIT_DIM), "expected (263,)"),
        ("Std.npy", np.full(T2M_DIM, np.nan), "NaN/Inf"),
        ("Std.npy", -np.ones(T2M_DIM), "negative"),
    ],
)
def test_bad_statistics_name_the_file(tmp_path, filename, array, why):
    root = build_folder(tmp_path)
    np.save(root / filename, array)
    with pytest.raises(MotionFileError) as err:
        HumanML3DFolder(root).statistics()
    assert str(root / filename) in str(err.value) and why in str(err.value)


def test_not_a_folder(tmp_path):
    with pytest.raises(DataFolderError, match="missing: no such directory"):
        HumanML3DFolder(tmp_path / "missing")


# -- bad clips: raise by default, naming the file; report and go on with on_error="skip" ---------
def _truncate(root: Path) -> Path:
    path = root / "new_joint_vecs" / "b.npy"
    path.write_bytes(path.read_bytes()[:200])
    return path


def _wrong_size(root: Path) -> Path:
    path = root / "new_joint_vecs" / "b.npy"
    np.save(path, features(60, T2M_DIM - 1))
    return path


def _nan(root: Path) -> Path:
    path = root / "new_joint_vecs" / "b.npy"
    bad = features(60)
    bad[7, 3] = np.nan
    np.save(path, bad)
    return path


def _missing_motion(root: Path) -> Path:
    path = root / "new_joint_vecs" / "b.npy"
    path.unlink()
    return path


def _bad_caption(root: Path) -> Path:
    path = root / "texts" / "b.txt"
    path.write_text("fine#fine/ADJ#0.0#0.0\nnot a caption line\n")
    return path


def _missing_caption(root: Path) -> Path:
    path = root / "texts" / "b.txt"
    path.unlink()
    return path


def _empty_caption(root: Path) -> Path:
    path = root / "texts" / "b.txt"
    path.write_text("\n\n")
    return path


def _bad_joints(root: Path) -> Path:
    path = root / "new_joints" / "b.npy"
    np.save(path, np.zeros((59, T2M_JOINTS, 3), np.float32))  # one frame short
    return path


def _bad_name(root: Path) -> Path:
    (root / "train.txt").write_text("a\n../b\nc\n")
    return root / "train.txt"


BAD_CASES = {
    "truncated npy": (_truncate, "not a readable .npy"),
    "wrong feature size": (_wrong_size, "expected (T, 263)"),
    "nan": (_nan, "NaN/Inf value(s) (first at index (7, 3))"),
    "missing motion": (_missing_motion, "no such file; clip 'b' is listed in"),
    "bad caption line": (_bad_caption, ":2: found 1 '#'-separated field(s)"),
    "missing caption file": (_missing_caption, "no such caption file"),
    "empty caption file": (_empty_caption, "no caption lines"),
    "joints frame count": (_bad_joints, "expected (60, 22, 3)"),
    "unsafe clip name": (_bad_name, "'../b' is not usable as a file name"),
}


@pytest.mark.parametrize("case", list(BAD_CASES))
def test_bad_clip_raises_naming_the_file(tmp_path, case):
    break_it, why = BAD_CASES[case]
    root = build_folder(tmp_path)
    bad_file = break_it(root)
    with pytest.raises(MotionFileError) as err:
        HumanML3DFolder(root).load("train", joints=True)
    assert str(bad_file) in str(err.value)
    assert why in str(err.value)


@pytest.mark.parametrize("case", list(BAD_CASES))
def test_skip_mode_reports_bad_clips_and_loads_the_rest(tmp_path, case):
    break_it, why = BAD_CASES[case]
    root = build_folder(tmp_path)
    bad_file = break_it(root)
    with pytest.warns(UserWarning, match="skipped 1 of 3 clip"):
        loaded = HumanML3DFolder(root).load("train", joints=True, on_error="skip")
    assert [c.name for c in loaded.clips] == ["a", "c"]
    [bad] = loaded.errors
    assert isinstance(bad, BadClip) and bad.name in ("b", "../b")
    assert str(bad_file) in bad.reason and why in bad.reason
    name, reason = bad  # a plain (name, reason) pair
    assert reason == bad.reason


def test_on_error_must_be_raise_or_skip(tmp_path):
    with pytest.raises(ValueError, match="on_error"):
        HumanML3DFolder(build_folder(tmp_path)).load("train", on_error="ignore")


# -- writer checks its inputs before writing anything --------------------------------------------
@pytest.mark.parametrize(
    "kwargs, why",
    [
        (dict(name="../evil"), "not usable as a file name"),
        (dict(features=np.zeros((10, 100))), "100 features per frame"),
        (dict(features=np.full((10, T2M_DIM), np.inf)), "NaN/Inf"),
        (dict(features=np.zeros((0, T2M_DIM))), "0 frames"),
        (dict(joints=np.zeros((9, T2M_JOINTS, 3))), "expected (10, 22, 3)"),
        (dict(captions=[]), "non-empty list of Caption"),
        (dict(captions=["a string"]), "non-empty list of Caption"),
        (dict(features=np.zeros((10, T2M_DIM)), skeleton="kit"), "expected (T, 251)"),
    ],
)
def test_writer_rejects_bad_clips_and_writes_nothing(tmp_path, kwargs, why):
    args = dict(name="x", features=np.zeros((10, T2M_DIM)), captions=None, joints=None)
    args.update(kwargs)
    with pytest.raises(DataFolderError) as err:
        write_clip(tmp_path / "out", **args)
    assert why in str(err.value)
    assert not (tmp_path / "out").exists()


def test_write_statistics_checks_shapes(tmp_path):
    with pytest.raises(DataFolderError, match="expected two .F,. arrays"):
        write_statistics(tmp_path, np.zeros(T2M_DIM), np.ones(KIT_DIM))
    with pytest.raises(DataFolderError, match="expected 263"):
        write_statistics(tmp_path, np.zeros(10), np.ones(10))
    assert not os.listdir(tmp_path)


def test_rewriting_a_clip_replaces_it_atomically(tmp_path):
    write_clip(tmp_path, "x", features(10, seed=1), [caption("first")])
    write_clip(tmp_path, "x", features(12, seed=2), [caption("second")])
    write_split(tmp_path, "train", ["x"])
    clip = HumanML3DFolder(tmp_path).read_clip("x")
    assert clip.num_frames == 12 and clip.captions[0].caption == "second"
    assert no_temporaries(tmp_path)


# -- the real reference folder --------------------------------------------------------------------
def test_real_reference_folder_loads_with_its_statistics(tmp_path):
    if not REFERENCE.is_dir():
        pytest.skip(f"reference data not present: {REFERENCE}")
    for entry in ("new_joint_vecs", "new_joints", "texts", "Mean.npy", "Std.npy"):
        (tmp_path / entry).symlink_to(REFERENCE / entry)
    write_split(tmp_path, "train", ["000000"])
    folder = HumanML3DFolder(tmp_path)
    assert folder.skeleton == "t2m"
    [clip] = folder.load("train", joints=True).clips
    assert clip.features.shape == (116, T2M_DIM) and clip.joints.shape == (116, T2M_JOINTS, 3)
    assert len(clip.captions) == 4 and all(c.whole_clip for c in clip.captions)
    mean, std = folder.statistics()
    np.testing.assert_array_equal(mean, np.load(REFERENCE / "Mean.npy"))
    np.testing.assert_array_equal(std, np.load(REFERENCE / "Std.npy"))
    # HumanML3D's std is group-averaged: one value per feature group.
    for _, sl in feature_layout("t2m").group_slices():
        assert np.unique(std[sl]).size == 1
