"""A dataset folder can state its own loader protocol in dataset.json."""

import json

import numpy as np
import pytest

from dcmotion.data import (
    Caption,
    DataFolderError,
    HumanML3DFolder,
    Text2MotionDataset,
    write_clip,
    write_split,
    write_statistics,
)


def _folder(tmp_path, lengths):
    rng = np.random.default_rng(0)
    for i, n in enumerate(lengths):
        write_clip(
            tmp_path,
            f"c{i}",
            rng.normal(size=(n, 263)).astype(np.float32),
            [Caption("a person waves.", ("a/DET", "person/NOUN", "wave/VERB"))],
        )
    write_split(tmp_path, "train", [f"c{i}" for i in range(len(lengths))])
    write_statistics(tmp_path, np.zeros(263), np.ones(263))
    return tmp_path


def test_default_protocol_drops_short_clips(tmp_path):
    folder = _folder(tmp_path, [30, 60])
    assert HumanML3DFolder(folder).protocol == {}
    assert len(Text2MotionDataset(folder, "train", seed=0)) == 1  # 30 < 40


def test_card_protocol_sets_the_minimum(tmp_path):
    folder = _folder(tmp_path, [30, 60])
    (folder / "dataset.json").write_text(json.dumps({"protocol": {"min_motion_len": 24}}))
    assert len(Text2MotionDataset(folder, "train", seed=0)) == 2
    # an explicit argument still wins
    assert len(Text2MotionDataset(folder, "train", min_motion_len=40, seed=0)) == 1


def test_bad_card(tmp_path):
    folder = _folder(tmp_path, [60])
    (folder / "dataset.json").write_text("{not json")
    with pytest.raises(DataFolderError, match="dataset.json"):
        HumanML3DFolder(folder).protocol
