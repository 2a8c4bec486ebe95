"""Training the text-motion evaluator: both phases, checkpoints, resume, what it refuses, and that
it learns (a toy whose captions name the motion: matched captions retrieve, shuffled ones don't)."""

import pickle
import shutil

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from dcmotion.data import Caption, write_clip, write_split, write_statistics
from dcmotion.evaluation.stage import (
    EvaluatorStage,
    EvaluatorStageConfig,
    embed_pairs,
    load_evaluator,
    load_evaluator_vectorizer,
    margin_loss,
    matching_metrics,
    train_evaluator,
    vectorizer_identity,
)
from dcmotion.evaluation.words import GloveVectorizer
from dcmotion.motion import compute_statistics, joints_to_features
from dcmotion.training import CheckpointError, ConfigError, fit, from_dict, load_checkpoint
from dcmotion.training.config import available_presets, load_config
from tests.conftest import synthetic_motion

pytestmark = pytest.mark.usefixtures("one_thread")

# 8 classes, each a walking speed and a turn; the caption names both
SPEEDS = {"slowly": 0.4, "quickly": 2.4}
TURNS = {
    ("left", "sharply"): 270.0,
    ("left", "gently"): 60.0,
    ("right", "gently"): -60.0,
    ("right", "sharply"): -270.0,
}
CLASSES = [(s, side, amount) for s in SPEEDS for side, amount in TURNS]
WORDS = [
    "sos",
    "eos",
    "unk",
    "a",
    "person",
    "walk",
    "and",
    "turn",
    "slowly",
    "quickly",
    "left",
    "right",
    "sharply",
    "gently",
]
TINY = dict(
    dim_text_hidden=32,
    dim_coemb_hidden=32,
    dim_motion_hidden=32,
    dim_movement_enc_hidden=32,
    dim_movement_dec_hidden=32,
    dim_movement_latent=32,
)


def caption(speed: str, side: str, amount: str) -> Caption:
    tokens = (
        "a/DET",
        "person/NOUN",
        "walk/VERB",
        f"{speed}/ADV",
        "and/CCONJ",
        "turn/VERB",
        f"{side}/ADV",
        f"{amount}/ADV",
    )
    return Caption(f"a person walks {speed} and turns {side} {amount}.", tokens)


@pytest.fixture(scope="module")
def glove(tmp_path_factory):
    """A tiny vocabulary in T2M's GloVe format (random 16-d vectors)."""
    folder = tmp_path_factory.mktemp("glove")
    vectors = np.random.default_rng(0).normal(size=(len(WORDS), 16)).astype(np.float32)
    np.save(folder / "our_vab_data.npy", vectors)
    (folder / "our_vab_words.pkl").write_bytes(pickle.dumps(WORDS))
    (folder / "our_vab_idx.pkl").write_bytes(pickle.dumps({w: i for i, w in enumerate(WORDS)}))
    return folder


@pytest.fixture(scope="module")
def toy_folder(tmp_path_factory):
    """8 train and 5 val clips of each class, 40-68 frames."""
    root = tmp_path_factory.mktemp("toy_hml")
    clips, splits = [], {"train": [], "val": []}
    for c, (speed, side, amount) in enumerate(CLASSES):
        for k in range(13):
            joints = synthetic_motion(
                "t2m",
                frames=40 + 2 * k,
                seed=100 * c + k,
                turn_degrees=TURNS[side, amount],
                speed=SPEEDS[speed],
                amplitude=0.3,
            )
            feats = joints_to_features(joints, fix_heading_wrap=True).astype(np.float32)
            name = f"c{c}_{k:02d}"
            write_clip(root, name, feats, [caption(speed, side, amount)])
            clips.append(feats)
            splits["train" if k < 8 else "val"].append(name)
    write_statistics(root, *compute_statistics(clips))
    for split, names in splits.items():
        write_split(root, split, names)
    return root


def two_phase_config(folder, glove, **matching_train) -> EvaluatorStageConfig:
    train = dict(
        batch_size=16, lr=2e-3, log_every=10, progress=False, device="cpu", bucket_by_length=False
    )
    return from_dict(
        EvaluatorStageConfig,
        {
            "model": TINY,
            "data": {"dir": str(folder), "min_motion_len": 24, "max_motion_length": 64},
            "words": {"vectorizer": "glove", "path": str(glove)},
            "autoencoder": {
                "window_size": 24,
                "train": {**train, "max_steps": 30, "val_every": 15, "save_every": 15},
            },
            "matching": {"margin": 10.0, "val_replications": 3},
            "train": {
                **train,
                "max_steps": 150,
                "val_every": 50,
                "save_every": 50,
                **matching_train,
            },
        },
    )


@pytest.fixture(scope="module")
def trained(toy_folder, glove, tmp_path_factory):
    """Both phases on the toy, as `dcmotion train evaluator` runs them."""
    run = tmp_path_factory.mktemp("evaluator") / "run"
    config = two_phase_config(toy_folder, glove)
    results = train_evaluator(config, run)
    return run, config, results


def val_loader(config, run):
    """The loader `fit` validates the matching phase on."""
    stage = EvaluatorStage(config.for_phase("matching", movement=run / "movement"))
    return stage, DataLoader(
        stage.val_dataset(), batch_size=16, shuffle=False, collate_fn=stage.collate
    )


# -- the margin loss and the retrieval metrics, on known inputs --------------------------------


def test_margin_loss_pulls_matched_pairs_and_pushes_mismatched_ones_to_the_margin():
    text = torch.zeros(2, 3)
    motion = torch.tensor([[3.0, 0.0, 0.0], [0.0, 12.0, 0.0]])  # distances 3 and 12
    assert margin_loss(text, motion, negative=False, margin=10.0) == pytest.approx((9 + 144) / 2)
    # a mismatched pair closer than the margin costs (margin - d)^2; beyond it, nothing
    assert margin_loss(text, motion, negative=True, margin=10.0) == pytest.approx(49 / 2)
    assert margin_loss(text, motion, negative=True, margin=2.0) == pytest.approx(0.0)


def test_matching_metrics_of_identical_and_unrelated_embeddings():
    emb = torch.randn(96, 8, generator=torch.Generator().manual_seed(0))
    same = matching_metrics(emb, emb, margin=10.0)
    assert same["r_precision_top1"] == 1.0 and same["mm_dist"] == pytest.approx(0.0)
    assert same["loss_pos"] == pytest.approx(0.0)
    other = matching_metrics(emb, torch.randn(96, 8, generator=torch.Generator().manual_seed(1)))
    assert other["r_precision_top3"] < 0.3  # chance is 3/32


# -- both phases -------------------------------------------------------------------------------


def test_both_phases_train_into_one_run_folder(trained):
    run, config, results = trained
    assert results["movement"].step == 30 and results["matching"].step == 150
    movement = load_checkpoint(run / "movement" / "best")
    matching = load_checkpoint(run / "matching" / "best")
    assert movement.stage == matching.stage == "evaluator"
    assert (movement.meta["kind"], matching.meta["kind"]) == ("movement", "matching")
    for key in ("val/rec_l1", "val/sparsity", "val/smooth", "val/loss"):
        assert np.isfinite(movement.meta["metrics"][key]), key
    for key in (
        "val/r_precision_top1",
        "val/r_precision_top2",
        "val/r_precision_top3",
        "val/mm_dist",
        "val/loss",
        "val/loss_pos",
        "val/loss_neg",
    ):
        assert np.isfinite(matching.meta["metrics"][key]), key
    # each phase's config.yaml has its own schedule under train:, as every stage
    assert movement.config["phase"] == "movement" and movement.config["train"]["max_steps"] == 30
    assert matching.config["train"]["max_steps"] == 150
    assert movement.config["autoencoder"]["train"] is None
    assert matching.meta["parents"]["movement"]["sha256"] in {
        load_checkpoint(run / "movement" / sub).sha256 for sub in ("best", "last")
    }


def test_the_matching_phase_keeps_the_movement_encoder_frozen(trained):
    run, _, _ = trained
    movement = load_checkpoint(run / "movement").state_dict  # best/, what the matching read
    evaluator = load_evaluator(run / "matching" / "last")
    for key, value in evaluator.movement_encoder.state_dict().items():
        assert torch.equal(value, movement[f"movement_encoder.{key}"]), key


def test_loaded_evaluator_reproduces_its_validation_and_carries_its_statistics(
    trained, toy_folder, glove
):
    run, config, _ = trained
    evaluator = load_evaluator(run / "matching" / "last", skeleton="t2m")
    again = load_evaluator(run / "matching" / "last")
    whole_run = load_evaluator(run)  # the two-phase run folder: its matching/ (best/)
    assert whole_run.source["checkpoint"] == str(run / "matching" / "best")
    assert not evaluator.training and not any(p.requires_grad for p in evaluator.parameters())
    # the statistics: the folder's Mean / Std with T2M's feat_bias 25 on root and contacts
    mean = np.load(toy_folder / "Mean.npy")
    assert evaluator.normalizer.feat_bias == 25.0
    np.testing.assert_array_equal(evaluator.normalizer.mean, mean)
    # the word vectors it was trained with, recognised again
    vectorizer = load_evaluator_vectorizer(evaluator)
    assert vectorizer_identity(vectorizer) == evaluator.source["words"]
    assert evaluator.source["words"]["vectorizer"] == "glove"
    # the same embeddings as during training: its validation, recomputed, gives the same numbers
    stage, loader = val_loader(config, run)
    text, motion = embed_pairs(evaluator, loader)
    text2, motion2 = embed_pairs(again, loader)
    assert torch.equal(text, text2) and torch.equal(motion, motion2)
    recorded = load_checkpoint(run / "matching" / "last").meta["metrics"]
    recomputed = stage.validate(evaluator, loader)
    for key in ("val/r_precision_top3", "val/mm_dist", "val/loss"):
        assert recomputed[key] == pytest.approx(recorded[key], rel=1e-6), key


def test_matched_captions_retrieve_their_motions_and_shuffled_ones_do_not(trained):
    run, config, _ = trained
    evaluator = load_evaluator(run / "matching")
    _, loader = val_loader(config, run)
    text, motion = embed_pairs(evaluator, loader)  # 3 passes over 40 validation clips
    n = len(text) // 3
    passes = [slice(r * n, (r + 1) * n) for r in range(3)]
    matched = [matching_metrics(text[p], motion[p], seed=r) for r, p in enumerate(passes)]
    perm = torch.from_numpy(np.random.default_rng(0).permutation(n))
    shuffled = [matching_metrics(text[p][perm], motion[p], seed=r) for r, p in enumerate(passes)]
    top3 = np.mean([m["r_precision_top3"] for m in matched])
    chance = np.mean([m["r_precision_top3"] for m in shuffled])
    # 8 classes of 5 clips: a model that knows the class ranks ~4 candidates first (top-3 ~0.75)
    assert top3 > 0.45 and chance < 0.25, (top3, chance)
    assert np.mean([m["mm_dist"] for m in matched]) < np.mean([m["mm_dist"] for m in shuffled])


def test_a_validation_split_smaller_than_a_gallery_still_gives_the_loss(trained, toy_folder):
    run, config, _ = trained
    write_split(toy_folder, "few", [f"c{c}_12" for c in range(8)])  # 8 pairs: no gallery of 32
    phase = config.for_phase("matching", movement=run / "movement")
    phase.data.val_split = "few"
    stage = EvaluatorStage(phase)
    loader = DataLoader(stage.val_dataset(), batch_size=16, collate_fn=stage.collate)
    metrics = stage.validate(load_evaluator(run / "matching"), loader)
    assert "val/r_precision_top1" not in metrics and metrics["val/pairs"] == 8
    assert np.isfinite(metrics["val/loss"]) and metrics["val/mm_dist"] > 0


# -- resume ------------------------------------------------------------------------------------


def test_a_killed_matching_phase_resumes_to_the_unbroken_result(trained, tmp_path):
    run, config, _ = trained
    other = tmp_path / "run"
    shutil.copytree(run / "movement", other / "movement")  # phase 1 done, as in `run`
    phase = config.for_phase("matching", movement=other / "movement")
    fit(EvaluatorStage(phase), phase, other / "matching", stop_after=60)  # killed after step 60
    results = train_evaluator(config, other, resume=True)  # skips phase 1, continues phase 2
    assert results["matching"].step == 150
    a = load_checkpoint(run / "matching" / "last").state_dict
    b = load_checkpoint(other / "matching" / "last").state_dict
    assert all(torch.equal(a[k], b[k]) for k in a)
    again = train_evaluator(config, other, resume=True)  # both finished: nothing to do
    assert again["matching"].step == 150
    with pytest.raises(CheckpointError, match="already holds a run"):
        train_evaluator(config, other)


# -- what it refuses ---------------------------------------------------------------------------


@pytest.fixture
def kit_folder(tmp_path):
    """Random 251-d (KIT-ML) features: enough for the stage to read the feature size."""
    rng = np.random.default_rng(0)
    clips = [rng.normal(size=(48, 251)).astype(np.float32) for _ in range(4)]
    for i, feats in enumerate(clips):
        write_clip(tmp_path, f"k{i}", feats, [caption(*CLASSES[0])])
    write_statistics(tmp_path, *compute_statistics(clips, "kit"))
    write_split(tmp_path, "train", ["k0", "k1", "k2", "k3"])
    return tmp_path


def test_another_feature_size_is_refused(trained, kit_folder, glove):
    run, config, _ = trained
    with pytest.raises(CheckpointError, match="263-d 't2m' features, the data has 251-d 'kit'"):
        load_evaluator(run / "matching", skeleton="kit")
    kit = config.for_phase("matching", movement=run / "movement")
    kit.data.dir = str(kit_folder)
    with pytest.raises(CheckpointError, match="trained on 263-d features.*251-d"):
        EvaluatorStage(kit)


def test_phase_and_config_mistakes_are_refused(trained, toy_folder, glove):
    run, config, _ = trained
    with pytest.raises(CheckpointError, match="phase 'movement', expected phase 'matching'"):
        load_evaluator(run / "movement")
    with pytest.raises(ValueError, match="two-phase config"):
        EvaluatorStage(config)  # autoencoder.train set: that is train_evaluator's
    bias = config.for_phase("matching", movement=run / "movement")
    bias.data.feat_bias = 1.0
    with pytest.raises(ValueError, match="feat_bias"):
        EvaluatorStage(bias)
    sizes = config.for_phase("matching", movement=run / "movement")
    sizes.model.dim_movement_latent = 64
    with pytest.raises(ValueError, match="dim_movement_latent: 32 in the movement run, 64"):
        EvaluatorStage(sizes)
    no_glove = config.for_phase("matching", movement=run / "movement")
    no_glove.words.path = None
    with pytest.raises(ValueError, match="words.path"):
        EvaluatorStage(no_glove)
    with pytest.raises(ConfigError, match="multiple of 4"):
        from_dict(EvaluatorStageConfig, {"autoencoder": {"window_size": 30}})
    with pytest.raises(ConfigError, match="autoencoder.train is not set"):
        EvaluatorStageConfig().for_phase("movement")


def test_the_vectorizer_must_be_the_recorded_one(trained, tmp_path):
    run, _, _ = trained
    evaluator = load_evaluator(run / "matching")
    folder = tmp_path / "glove"
    shutil.copytree(evaluator.source["words"]["path"], folder)
    data = np.load(folder / "our_vab_data.npy")
    np.save(folder / "our_vab_data.npy", data + 1.0)  # other vectors under the same names
    assert isinstance(load_evaluator_vectorizer(evaluator), GloveVectorizer)
    with pytest.raises(CheckpointError, match="trained with glove word vectors"):
        load_evaluator_vectorizer(evaluator, path=folder)


# -- presets -----------------------------------------------------------------------------------


@pytest.mark.parametrize("preset", ["cpu", "paper"])
def test_presets_are_two_phase_configs(preset):
    assert set(available_presets("evaluator")) >= {"cpu", "paper"}
    config = load_config(EvaluatorStageConfig, "evaluator", preset)
    movement, matching = config.for_phase("movement"), config.for_phase("matching", "RUN/movement")
    assert movement.train.batch_size >= matching.train.batch_size == 32  # T2M: 128 and 32
    assert matching.matching.margin == 10.0 and matching.data.feat_bias == 25.0
    assert movement.autoencoder.window_size == 24


def test_the_run_config_names_every_evaluator_size_once_with_the_released_defaults():
    """EvaluatorModelConfig + the derived fields are exactly EvaluatorConfig's fields, and a
    default config builds the released evaluator's sizes."""
    from dataclasses import asdict, fields

    from dcmotion.evaluation.models import EvaluatorConfig
    from dcmotion.evaluation.stage import DERIVED_EVALUATOR_FIELDS, EvaluatorModelConfig

    free = [f.name for f in fields(EvaluatorModelConfig)]
    assert sorted(free + list(DERIVED_EVALUATOR_FIELDS)) == sorted(
        f.name for f in fields(EvaluatorConfig)
    )
    released = EvaluatorConfig()
    assert asdict(EvaluatorModelConfig()) == {name: getattr(released, name) for name in free}
    assert pickle.loads(pickle.dumps(EvaluatorModelConfig(dim_text_hidden=8))).dim_text_hidden == 8
    with pytest.raises(ValueError, match="dim_coemb_hidden must be a positive int"):
        EvaluatorModelConfig(dim_coemb_hidden=0).validate()
