"""The T2M protocol runner on a tiny folder with a small random evaluator."""

import numpy as np
import pytest
import torch

from dcmotion.data import HumanML3DFolder, write_clip, write_split, write_statistics
from dcmotion.data.captions import Caption
from dcmotion.evaluation.models import Evaluator, EvaluatorConfig
from dcmotion.evaluation.t2m import ProtocolConfig, evaluate_model, format_table
from dcmotion.evaluation.words import WordVectorizer
from dcmotion.motion import compute_statistics, joints_to_features
from dcmotion.motion.normalizer import Normalizer
from tests.conftest import synthetic_motion

WORDS = [
    "a",
    "person",
    "walk",
    "turn",
    "wave",
    "run",
    "jump",
    "sit",
    "kick",
    "left",
    "right",
    "hand",
    "forward",
    "back",
    "fast",
    "slow",
    "sos",
    "eos",
    "unk",
]


class HashVectorizer(WordVectorizer):
    """Fixed random 8-d vectors for a small vocabulary."""

    dim = 8

    def __init__(self):
        rng = np.random.default_rng(0)
        self.table = {w: rng.standard_normal(8).astype(np.float32) for w in WORDS}

    def vector(self, word):
        return self.table.get(word)


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    root = tmp_path_factory.mktemp("eval_hml")
    clips = []
    verbs = WORDS[2:9]
    for i in range(72):
        joints = synthetic_motion("t2m", frames=48 + (i % 5) * 8, seed=i, turn_degrees=15 * (i % 7))
        feats = joints_to_features(joints, fix_heading_wrap=True).astype(np.float32)
        clips.append(feats)
        verb, side = verbs[i % len(verbs)], ("left", "right")[i % 2]
        text = f"a person {verb} {side} {i}"
        tokens = ("a/DET", "person/NOUN", f"{verb}/VERB", f"{side}/ADV")
        write_clip(root, f"c{i:03d}", feats, [Caption(text, tokens)])
    write_statistics(root, *compute_statistics(clips))
    write_split(root, "test", [f"c{i:03d}" for i in range(72)])
    return root


@pytest.fixture(scope="module")
def evaluator(folder):
    torch.manual_seed(0)
    config = EvaluatorConfig(
        dim_word=8,
        dim_text_hidden=16,
        dim_coemb_hidden=16,
        dim_motion_hidden=16,
        dim_movement_enc_hidden=16,
        dim_movement_dec_hidden=16,
        dim_movement_latent=16,
    )
    norm = HumanML3DFolder(folder).normalizer()
    return Evaluator(config, Normalizer(mean=norm.mean, std=norm.std, skeleton="t2m")).eval()


def _clip_generator(folder, noise=0.0):
    """Returns each caption's own clip (cropped to the length), optionally with noise."""
    from dcmotion.motion import features_to_joints

    f = HumanML3DFolder(folder)
    by_index = {int(name[1:]): name for name in f.read_split("test")}

    def generate(captions, lengths, seed):
        rng = np.random.default_rng(seed)
        feats, joints = [], []
        for cap, n in zip(captions, lengths):
            clip = f.read_motion(by_index[int(cap.split()[-1])])[:n].astype(np.float32)
            if noise:
                clip = clip + noise * rng.standard_normal(clip.shape).astype(np.float32)
            feats.append(clip)
            joints.append(features_to_joints(clip, "t2m"))
        return feats, joints

    return generate


SMALL = dict(
    replications=2, batch_size=8, diversity_pairs=20, mm_prompts=3, mm_repeats=4, mm_pairs=2
)


def test_real_clips_score_like_real_and_noise_scores_worse(folder, evaluator):
    vec = HashVectorizer()
    good = evaluate_model(
        _clip_generator(folder), evaluator, vec, folder, "test", ProtocolConfig(**SMALL)
    )
    bad = evaluate_model(
        _clip_generator(folder, noise=2.0), evaluator, vec, folder, "test", ProtocolConfig(**SMALL)
    )
    g, b = good["summary"], bad["summary"]
    assert set(g) == {"Real", "Model"}
    assert b["Model"]["fid"]["mean"] > 5 * g["Model"]["fid"]["mean"]
    # the Real row is the same data in both runs (same seeds)
    assert g["Real"]["fid"]["mean"] == pytest.approx(b["Real"]["fid"]["mean"])
    assert len(good["replications"]["Model"]) == 2
    assert "multimodality" in g["Model"] and g["Model"]["multimodality"]["mean"] >= 0
    assert good["protocol"]["replications"] == 2 and good["protocol"]["split"] == "test"
    table = format_table({"Real": g["Real"], "Model": g["Model"]})
    assert table.splitlines()[0].startswith("| Method | R@1")
    assert "±" in table.splitlines()[2]
    assert 0 <= g["Model"]["skate_ratio"]["mean"] <= 1


def test_nan_motion_is_refused(folder, evaluator):
    base = _clip_generator(folder)

    def nan_generate(captions, lengths, seed):
        feats, joints = base(captions, lengths, seed)
        feats[0][0, 0] = np.nan
        return feats, joints

    with pytest.raises(ValueError, match="NaN"):
        evaluate_model(
            nan_generate, evaluator, HashVectorizer(), folder, "test", ProtocolConfig(**SMALL)
        )


def test_too_few_samples_and_missing_split_are_refused(folder, evaluator):
    with pytest.raises(ValueError, match="diversity pairs"):
        evaluate_model(
            None,
            evaluator,
            HashVectorizer(),
            folder,
            "test",
            ProtocolConfig(**{**SMALL, "diversity_pairs": 300}),
        )
    with pytest.raises(ValueError, match="no split 'val'"):
        evaluate_model(None, evaluator, HashVectorizer(), folder, "val", ProtocolConfig(**SMALL))


def test_evaluator_of_another_feature_size_is_refused(folder):
    kit = Evaluator(
        EvaluatorConfig(
            dataset="kit",
            dim_word=8,
            dim_text_hidden=8,
            dim_coemb_hidden=8,
            dim_motion_hidden=8,
            dim_movement_enc_hidden=8,
            dim_movement_dec_hidden=8,
            dim_movement_latent=8,
        )
    )
    with pytest.raises(ValueError, match="251-d"):
        evaluate_model(None, kit, HashVectorizer(), folder, "test", ProtocolConfig(**SMALL))


def test_table_six_subsets_pick_long_entries_and_complex_captions():
    from dcmotion.data import Caption
    from dcmotion.data.dataset import Entry
    from dcmotion.evaluation.t2m import subset_entries

    feats = np.zeros((200, 263), np.float32)
    simple = Caption("a person walks.", ("a/DET", "person/NOUN", "walk/VERB"))
    two = Caption(
        "a person walks and waves.", ("a/DET", "person/NOUN", "walk/VERB", "and/CCONJ", "wave/VERB")
    )
    short = Entry("s", "s", (0, 100), feats[:100], (simple, two))
    long = Entry("l", "l", (0, 120), feats[:120], (simple,))
    assert [e.name for e in subset_entries([short, long], "long", 20.0)] == ["l"]
    picked = subset_entries([short, long], "complex", 20.0)
    assert [e.name for e in picked] == ["s"] and list(picked[0].captions) == [two]
    with pytest.raises(ValueError, match="unknown subset"):
        subset_entries([short], "hard", 20.0)


def test_source_conditioned_rows_receive_the_crops_the_real_row_scores(folder, evaluator):
    from dcmotion.motion import features_to_joints

    seen = []

    def copy_source(captions, lengths, seed, sources):
        assert [len(s) for s in sources] == list(lengths)
        seen.extend(sources)
        return sources, [features_to_joints(s, "t2m") for s in sources]

    config = ProtocolConfig(**{**SMALL, "mm_prompts": 0})
    out = evaluate_model(
        copy_source, evaluator, HashVectorizer(), folder, "test", config, source_conditioned=True
    )
    # handing back the very crops gives the reference embeddings: FID 0
    assert out["summary"]["Model"]["fid"]["mean"] == pytest.approx(0.0, abs=1e-6)
    assert len(seen) == 2 * (72 // 8) * 8
    # noise on those crops is scored worse
    rng = np.random.default_rng(0)

    def noisy(captions, lengths, seed, sources):
        feats = [s + 2.0 * rng.standard_normal(s.shape).astype(np.float32) for s in sources]
        return feats, [features_to_joints(f, "t2m") for f in feats]

    worse = evaluate_model(
        noisy, evaluator, HashVectorizer(), folder, "test", config, source_conditioned=True
    )
    assert worse["summary"]["Model"]["fid"]["mean"] > 1e-3
    with pytest.raises(ValueError, match="ground-truth lengths"):
        evaluate_model(
            copy_source,
            evaluator,
            HashVectorizer(),
            folder,
            "test",
            ProtocolConfig(**{**SMALL, "mm_prompts": 0, "lengths": "predicted"}),
            source_conditioned=True,
        )
    with pytest.raises(ValueError, match="MultiModality"):
        evaluate_model(
            copy_source,
            evaluator,
            HashVectorizer(),
            folder,
            "test",
            ProtocolConfig(**SMALL),
            source_conditioned=True,
        )
