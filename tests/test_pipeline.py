"""The DC-Motion pipeline end to end on tiny trained stages, and `dcmotion generate`."""

import json
import os

import numpy as np
import pytest
import torch

from dcmotion.app.cli import main
from dcmotion.diffusion.stage import load_diffusion
from dcmotion.motion import features_to_joints
from dcmotion.pipelines import PIPELINE_FILE, PipelineError, TextToMotion, resolve_stages
from dcmotion.tokenizer.stage import load_tokenizer
from dcmotion.training import CheckpointError, load_checkpoint
from tests.conftest import assert_written_features
from tests.test_generator_stage import SMALL, _tokenizer
from tests.test_tokenizer import tiny_folder  # noqa: F401  (module-scoped fixture)

DIFFUSION = [
    "model.d_model=16",
    "model.num_layers=3",
    "model.num_heads=2",
    "model.ff_size=32",
    "model.dropout=0.0",
    "model.time_dim=16",
    "data.max_motion_length=64",
    "data.min_motion_len=24",
    "train.batch_size=4",
    "train.max_steps=3",
    "train.val_every=3",
    "train.save_every=3",
    "train.progress=false",
    "val_sampling_steps=2",
]


@pytest.fixture(scope="module")
def runs(tiny_folder, tmp_path_factory):  # noqa: F811
    root = tmp_path_factory.mktemp("pipeline")
    cache = f"text.cache_dir={root / 'cache'}"
    tok = _tokenizer(tiny_folder, root / "tok")
    common = ["--tokenizer", str(tok), "--data", str(tiny_folder), cache]
    assert main(["train", "generator", "--out", str(root / "gen"), *common, *SMALL]) == 0
    length_overrides = [o for o in SMALL if not o.startswith("model.")]
    assert main(["train", "length", "--out", str(root / "len"), *common, *length_overrides]) == 0
    assert (
        main(
            [
                "train",
                "diffusion",
                "--out",
                str(root / "diff"),
                "--generator",
                str(root / "gen"),
                "--length",
                str(root / "len"),
                *common,
                *DIFFUSION,
            ]
        )
        == 0
    )
    return {
        "tokenizer": tok,
        "generator": root / "gen",
        "length": root / "len",
        "diffusion": root / "diff",
        "root": root,
    }


def test_diffusion_run_records_the_whole_pipeline(runs):
    ckpt = load_checkpoint(runs["diffusion"], stage="diffusion")
    parents = ckpt.meta["parents"]
    assert parents["generator"]["sha256"] == load_checkpoint(runs["generator"]).sha256
    assert parents["length"]["sha256"] == load_checkpoint(runs["length"]).sha256
    assert parents["tokenizer"]["sha256"] == load_checkpoint(runs["tokenizer"]).sha256
    assert ckpt.config["model"]["noise"]["beta_schedule"] == "linear"
    metrics = ckpt.meta["metrics"]
    assert {"val/loss", "val/mpjpe_mm_sampled", "val/mpjpe_mm_prototype"} <= set(metrics)
    assert set(resolve_stages(runs["diffusion"])) == {
        "tokenizer",
        "generator",
        "diffusion",
        "length",
    }


def test_decoding_the_true_residual_reproduces_the_reconstruction(runs, tiny_folder):  # noqa: F811
    """z_q + r / s with r from the data is z: the tokenizer's own reconstruction."""
    from dcmotion.data import Text2MotionDataset, collate

    tok = load_tokenizer(runs["tokenizer"]).eval()
    ds = Text2MotionDataset(
        tiny_folder, "val", tok.normalizer, min_motion_len=24, max_motion_length=64
    )
    ds.set_epoch(0)
    batch = collate([ds[i] for i in range(len(ds))], trim=True)
    with torch.no_grad():
        enc = tok.encode(batch.motion, batch.lengths)
        recon = tok.decode(enc.latent, batch.lengths)
        via_residual = tok.decode_tokens(enc.tokens, batch.lengths, enc.residual)
    torch.testing.assert_close(via_residual, recon, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("prediction", ["sample", "v_prediction"])
def test_a_denoiser_predicting_x0_or_v_trains_and_samples(runs, tiny_folder, prediction):  # noqa: F811
    out = runs["root"] / f"diff_{prediction}"
    common = [
        "--tokenizer",
        str(runs["tokenizer"]),
        "--data",
        str(tiny_folder),
        f"text.cache_dir={runs['root'] / 'cache'}",
    ]
    assert (
        main(
            [
                "train",
                "diffusion",
                "--out",
                str(out),
                "--generator",
                str(runs["generator"]),
                *common,
                *DIFFUSION,
                f"model.noise.prediction={prediction}",
            ]
        )
        == 0
    )
    model = load_diffusion(out)
    assert model.config.noise.prediction == prediction
    pipe = TextToMotion.from_checkpoints(runs["tokenizer"], runs["generator"], out)
    a = pipe("a person walks", 32, seed=2, steps=2, diffusion_steps=3)
    b = pipe("a person walks", 32, seed=2, steps=2, diffusion_steps=3)
    assert a.features[0].shape == (32, 263) and np.isfinite(a.features[0]).all()
    np.testing.assert_array_equal(a.features[0], b.features[0])


def test_a_distilled_student_learns_the_teachers_sample_in_few_steps(runs, tiny_folder):  # noqa: F811
    """`distill_from`: the student starts as the teacher, is configured for 2 trailing steps
    without guidance, names its teacher, and after training its 2-step samples are closer to
    the teacher's 6-step samples than they were at the start (the same batch, noise and draws)."""
    from dcmotion.diffusion.stage import DiffusionStage, DiffusionStageConfig
    from dcmotion.training.config import load_config

    out = runs["root"] / "student"
    common = [
        "--tokenizer",
        str(runs["tokenizer"]),
        "--data",
        str(tiny_folder),
        f"text.cache_dir={runs['root'] / 'cache'}",
        f"distill_from={runs['diffusion']}",
        "distill_steps=2",
        "distill_teacher_steps=6",
        "distill_guidance=2",
    ]
    training = [o for o in DIFFUSION if not o.startswith(("model.", "train.max_steps"))]
    overrides = [*training, "train.max_steps=40", "train.lr=3e-3", "train.warmup_steps=0"]
    assert main(["train", "diffusion", "--out", str(out), *common, *overrides]) == 0
    teacher = load_checkpoint(runs["diffusion"])
    student = load_checkpoint(out, stage="diffusion")
    noise = student.config["model"]["noise"]
    assert (noise["sampling_steps"], noise["timestep_spacing"], noise["sampling_guidance"]) == (
        2,
        "trailing",
        1.0,
    )
    assert student.config["model"]["cond_drop_prob"] == 0.0
    assert student.config["model"]["d_model"] == teacher.config["model"]["d_model"]
    assert student.meta["parents"]["teacher"]["sha256"] == teacher.sha256

    config = load_config(
        DiffusionStageConfig,
        "diffusion",
        "cpu",
        [
            f"tokenizer={runs['tokenizer']}",
            f"data.dir={tiny_folder}",
            *common[4:],
            *overrides,
        ],
    )
    stage = DiffusionStage(config)
    model = stage.build_model().eval()
    for name, value in teacher.state_dict.items():  # the student starts as the teacher
        torch.testing.assert_close(model.state_dict()[name], value)
    val = stage.val_dataset()
    batch = stage.collate([val[i] for i in range(min(4, len(val)))])

    def loss(m):
        with torch.no_grad():
            return float(stage._distill_loss(m, batch, torch.Generator().manual_seed(5), False))

    before = loss(model)
    model.load_state_dict(student.state_dict)
    after = loss(model)
    assert after < 0.7 * before
    pipe = TextToMotion.from_checkpoints(runs["tokenizer"], runs["generator"], out)
    a = pipe("a person walks", 32, seed=2, steps=2)
    assert a.settings["diffusion_steps"] == 2 and np.isfinite(a.features[0]).all()


def _foot_stage(runs, folder, *overrides):
    """A DiffusionStage on the tiny stages with MDM's foot term, and a validation batch."""
    from dcmotion.diffusion.stage import DiffusionStage, DiffusionStageConfig
    from dcmotion.training.config import load_config

    settings = [
        f"tokenizer={runs['tokenizer']}",
        f"data.dir={folder}",
        f"text.cache_dir={runs['root'] / 'cache'}",
        *DIFFUSION,
        *overrides,
    ]
    stage = DiffusionStage(load_config(DiffusionStageConfig, "diffusion", "cpu", settings))
    val = stage.val_dataset()
    val.set_epoch(0)
    return stage, stage.collate([val[i] for i in range(min(4, len(val)))])


@pytest.mark.parametrize("prediction", ["sample", "epsilon"])
def test_foot_term_is_the_contact_loss_of_the_decoded_x0_estimate(runs, tiny_folder, prediction):  # noqa: F811
    stage, batch = _foot_stage(
        runs, tiny_folder, "foot_weight=2", f"model.noise.prediction={prediction}"
    )
    model = stage.build_model()
    model.target_std.fill_(2.5)  # not 1, so a missing rescale shows
    tok = stage.tokenizer
    x, lengths, enc, _, _, _, _, _, mask = stage._inputs(model, batch, "cpu", drop=False)
    # the exact x_0 (the true residual over target_std) decodes to z: the tokenizer's own
    # reconstruction, so the term is the contact loss of that reconstruction
    exact = tok.residual(enc) / model.target_std
    term = stage._foot_term(model, exact, tok.structure(enc), x, lengths, mask)
    with torch.no_grad():
        recon = tok.joints(tok.decode(enc.latent, lengths))
    expected = tok.foot_contact_loss(recon, x[:, : recon.shape[1]], mask[:, : recon.shape[1]])
    torch.testing.assert_close(term, expected, rtol=1e-4, atol=1e-6)
    assert float(expected) > 0  # the tiny decoder's feet slide on contact frames

    def loss(weight):
        stage.config.foot_weight = weight
        t = torch.tensor([3, 50, 400, 900])[: len(batch)]
        return stage._loss(model, batch, t, torch.Generator().manual_seed(1), drop=False)

    with_term = loss(2.0)
    foot = stage._last_foot
    without = loss(0.0)
    torch.testing.assert_close(with_term, without + 2.0 * foot)
    model.zero_grad()
    foot.backward()  # the term trains the denoiser; the frozen tokenizer gets no gradient
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    assert grads and sum(float(g.abs().sum()) for g in grads) > 0
    assert all(p.grad is None for p in tok.parameters())


def test_foot_term_trains_logs_and_applies_to_distillation(runs, tiny_folder, tmp_path):  # noqa: F811
    out = tmp_path / "foot"
    common = ["--tokenizer", str(runs["tokenizer"]), "--data", str(tiny_folder)]
    cache = f"text.cache_dir={runs['root'] / 'cache'}"
    args = ["train", "diffusion", "--out", str(out), *common, cache, *DIFFUSION]
    assert main([*args, "foot_weight=1", "train.log_every=1"]) == 0
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    feet = [r["train/foot"] for r in rows if "train/foot" in r]
    assert len(feet) == 3 and all(np.isfinite(feet)) and min(feet) > 0
    # validation keeps the diffusion loss alone in val/loss (comparable with runs without the
    # term, and what best/ is chosen by) and reports the term beside it
    stage, batch = _foot_stage(runs, tiny_folder, "foot_weight=1")
    model = stage.build_model()
    loader = [batch]
    with_term = stage.validate(model, loader)
    stage.config.foot_weight = 0.0
    without = stage.validate(model, loader)
    assert with_term["val/loss"] == pytest.approx(without["val/loss"], rel=1e-5)
    assert with_term["val/foot"] > 0 and "val/foot" not in without
    stage, batch = _foot_stage(
        runs, tiny_folder, f"distill_from={runs['diffusion']}", "distill_steps=2", "foot_weight=3"
    )
    model = stage.build_model()

    def loss(weight):
        stage.config.foot_weight = weight
        return stage._distill_loss(model, batch, torch.Generator().manual_seed(2), drop=False)

    with_term = loss(3.0)
    foot = stage._last_foot
    torch.testing.assert_close(with_term, loss(0.0) + 3.0 * foot)


@pytest.mark.parametrize(
    "override, message",
    [
        (["foot_weight=-1"], "foot_weight must be in"),
        (["foot_weight=1", "model.target=latent"], "foot_weight=1.0 decodes the residual"),
    ],
)
def test_bad_foot_weight_is_refused(runs, tiny_folder, tmp_path, capsys, override, message):  # noqa: F811
    out = tmp_path / "bad"
    common = ["--tokenizer", str(runs["tokenizer"]), "--data", str(tiny_folder)]
    assert main(["train", "diffusion", "--out", str(out), *common, *DIFFUSION, *override]) != 0
    assert message in capsys.readouterr().err
    assert not (out / "last").exists()


def _distill_args(runs, folder, tmp_path, teacher, *overrides) -> list[str]:
    """`dcmotion train diffusion` arguments distilling `teacher` into tmp_path/s."""
    args = [
        "train",
        "diffusion",
        "--out",
        str(tmp_path / "s"),
        "--tokenizer",
        str(runs["tokenizer"]),
    ]
    return [*args, "--data", str(folder), f"distill_from={teacher}", *overrides]


@pytest.mark.parametrize(
    "override, message",
    [
        ("distill_steps=0", "distill_steps must be 1 to 100"),
        ("distill_precision=float16", "distill_precision must be"),
        ("distill_guidance=nan", "distill_guidance must be in"),
    ],
)
def test_distillation_settings_are_checked(runs, tiny_folder, tmp_path, capsys, override, message):  # noqa: F811
    assert main(_distill_args(runs, tiny_folder, tmp_path, runs["diffusion"], override)) != 0
    assert message in capsys.readouterr().err
    assert not (tmp_path / "s" / "last").exists()


def test_a_teacher_that_is_not_a_diffusion_run_is_refused(runs, tiny_folder, tmp_path, capsys):  # noqa: F811
    assert main(_distill_args(runs, tiny_folder, tmp_path, runs["generator"])) != 0
    err = capsys.readouterr().err
    assert "a 'generator' checkpoint, expected a 'diffusion' one" in err and "gen" in err


def test_pipeline_same_seed_same_motion_and_shapes(runs):
    pipe = TextToMotion.from_pretrained(runs["diffusion"])
    kw = dict(seed=3, steps=3, diffusion_steps=4)
    a = pipe(["a person walks", "a person jumps"], [40, 24], **kw)
    b = pipe(["a person walks", "a person jumps"], [40, 24], **kw)
    c = pipe(["a person walks", "a person jumps"], [40, 24], **{**kw, "seed": 4})
    assert a.lengths == [40, 24]
    assert [f.shape for f in a.features] == [(40, 263), (24, 263)]
    assert [j.shape for j in a.joints] == [(40, 22, 3), (24, 22, 3)]
    for x, y in zip(a.joints, b.joints):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(a.joints[0], c.joints[0])
    assert a.tokens.shape == (2, 4)
    assert {"text", "tokens", "residual", "decode"} <= set(a.timings)
    # the residual changes the motion relative to the prototype alone
    proto = TextToMotion(pipe.tokenizer, pipe.text_encoder, pipe.generator)(
        ["a person walks", "a person jumps"], [40, 24], seed=3, steps=3
    )
    np.testing.assert_array_equal(proto.tokens, a.tokens)  # same draws for the tokens
    assert not np.allclose(proto.features[0], a.features[0])


def test_foot_cleanup_changes_only_the_root_trajectory(runs):
    """foot_cleanup=True is remove_foot_sliding applied to the sample the pipeline would
    otherwise return: same pose, same tokens, the setting recorded."""
    from dcmotion.motion.contact import remove_foot_sliding

    pipe = TextToMotion.from_pretrained(runs["diffusion"])
    kw = dict(seed=3, steps=3, diffusion_steps=4)
    raw = pipe(["a person walks", "a person jumps"], [40, 24], **kw)
    clean = pipe(["a person walks", "a person jumps"], [40, 24], foot_cleanup=True, **kw)
    assert raw.settings["foot_cleanup"] is False and clean.settings["foot_cleanup"] is True
    np.testing.assert_array_equal(raw.tokens, clean.tokens)
    for f_raw, f_clean, j_clean in zip(raw.features, clean.features, clean.joints):
        np.testing.assert_allclose(f_clean, remove_foot_sliding(f_raw), atol=1e-5)
        assert j_clean.shape == (len(f_raw), 22, 3)
    assert "feet" in clean.timings and "feet" not in raw.timings


def test_bfloat16_precision_generates_and_is_recorded(runs):
    pipe = TextToMotion.from_pretrained(runs["diffusion"])
    kw = dict(seed=3, steps=3, diffusion_steps=4)
    full = pipe(["a person walks", "a person jumps"], [40, 24], **kw)
    half = pipe(["a person walks", "a person jumps"], [40, 24], precision="bfloat16", **kw)
    assert full.settings["precision"] == "float32" and half.settings["precision"] == "bfloat16"
    for f, j, g in zip(half.features, half.joints, full.features):
        assert f.dtype == np.float32 and f.shape == g.shape and np.isfinite(f).all()
        assert j.shape == (len(f), 22, 3) and np.isfinite(j).all()
    # the same networks: outputs of the same scale (not garbage), though not the same samples
    assert 0.5 < np.abs(half.features[0]).mean() / np.abs(full.features[0]).mean() < 2.0
    # the decoder and the joints stay float32: the joints are the features' own, not rounded to
    # bfloat16 (its 8-bit mantissa made millimetre frame-to-frame noise: jerk doubled)
    for f, j in zip(half.features, half.joints):
        np.testing.assert_allclose(j, features_to_joints(f), atol=1e-5, rtol=0)
    with pytest.raises(PipelineError, match="precision 'float16'"):
        pipe(["a person walks"], [40], precision="float16")


def test_lengths_are_estimated_when_absent(runs):
    pipe = TextToMotion.from_pretrained(runs["diffusion"])
    out = pipe(["a person walks"], seed=0, steps=2, diffusion_steps=2)
    lo, hi = pipe.length_range
    assert lo <= out.lengths[0] <= hi and out.lengths[0] % 4 == 0
    assert out.features[0].shape[0] == out.lengths[0]


def test_pipeline_bad_input(runs):
    pipe = TextToMotion.from_pretrained(runs["diffusion"])
    with pytest.raises(ValueError, match="empty"):
        pipe(["   "], [40])
    with pytest.raises(PipelineError, match="outside the model's range"):
        pipe(["a person walks"], [8])
    with pytest.raises(PipelineError, match="2 texts"):
        pipe(["a", "b"], [40, 40, 40])
    with pytest.raises(PipelineError, match="no such model folder"):
        TextToMotion.from_pretrained(runs["root"] / "missing")
    with pytest.raises(PipelineError, match="'tokenizer' checkpoint"):
        TextToMotion.from_pretrained(runs["tokenizer"])
    # compiled token steps exist for the left-to-right generator only (this one is masked)
    masked = "left-to-right token generator; this model's is masked"
    with pytest.raises(PipelineError, match=masked):
        pipe(["a person walks"], [40], compiled=True)
    with pytest.raises(PipelineError, match="float32 or int8, not bfloat16"):
        pipe(["a person walks"], [40], compiled=True, precision="bfloat16")


def test_mismatched_stages_are_refused(runs, tiny_folder, tmp_path):  # noqa: F811
    other = _tokenizer(tiny_folder, tmp_path / "other", seed=9)
    with pytest.raises(CheckpointError, match="trained with tokenizer"):
        TextToMotion.from_checkpoints(other, generator=runs["generator"])
    with pytest.raises(CheckpointError, match="trained with tokenizer"):
        load_diffusion(runs["diffusion"], tokenizer=load_tokenizer(other))
    with pytest.raises(CheckpointError, match="expected a 'diffusion'"):
        load_diffusion(runs["generator"])


# --- dcmotion generate ----------------------------------------------------------------------------
def _generate(runs, out, *extra):
    return main(
        [
            "generate",
            "--model",
            str(runs["diffusion"]),
            "-o",
            str(out),
            "--steps",
            "2",
            "--diffusion-steps",
            "2",
            *extra,
        ]
    )


def test_generate_writes_every_file_and_a_record(runs, tmp_path):
    out = tmp_path / "out"
    assert (
        _generate(
            runs,
            out,
            "a person walks forward",
            "--seconds",
            "2",
            "--num-samples",
            "2",
            "--seed",
            "5",
        )
        == 0
    )
    names = sorted(p.name for p in out.iterdir())
    for k in (0, 1):
        stem = f"000_a_person_walks_forward_s{k}"
        assert {
            f"{stem}.npy",
            f"{stem}_joints.npy",
            f"{stem}.gif",
            f"{stem}.bvh",
            f"{stem}.json",
        } <= set(names)
    assert not [n for n in names if n.startswith(".")]  # no staging left behind
    record = json.loads((out / "000_a_person_walks_forward_s1.json").read_text())
    assert record["frames"] == 40 and record["settings"]["seed"] == 5
    assert record["settings"]["sample"] == 1 and record["batch_size"] == 2
    assert set(record["hashes"]) == {"tokenizer", "generator", "diffusion", "length"}
    assert "residual" in record["timings_s"]
    feats = np.load(out / "000_a_person_walks_forward_s0.npy")
    joints = np.load(out / "000_a_person_walks_forward_s0_joints.npy")
    assert feats.shape == (40, 263) and joints.shape == (40, 22, 3)
    from dcmotion.io.bvh import read_bvh

    assert read_bvh(out / "000_a_person_walks_forward_s0.bvh").num_frames == 40
    # the same prompt, length, seed and sample number give the same motion in a later run,
    # with another prompt in the batch too (tokens equal; features to float32 rounding)
    again = tmp_path / "again"
    assert (
        _generate(
            runs,
            again,
            "a person jumps",
            "a person walks forward",
            "--frames",
            "40",
            "--seed",
            "5",
            "--num-samples",
            "2",
        )
        == 0
    )
    np.testing.assert_allclose(
        np.load(again / "001_a_person_walks_forward_s1.npy"),
        np.load(out / "000_a_person_walks_forward_s1.npy"),
        atol=1e-4,
    )
    assert (
        json.loads((again / "001_a_person_walks_forward_s1.json").read_text())["tokens"]
        == record["tokens"]
    )


def test_generate_foot_cleanup_flag_is_applied_and_recorded(runs, tmp_path):
    out = tmp_path / "out"
    assert _generate(runs, out, "a person walks forward", "--seconds", "2", "--foot-cleanup") == 0
    record = json.loads((out / "000_a_person_walks_forward.json").read_text())
    assert record["settings"]["foot_cleanup"] is True and "feet" in record["timings_s"]
    pipe = TextToMotion.from_pretrained(runs["diffusion"])
    want = pipe("a person walks forward", 40, seed=0, steps=2, diffusion_steps=2, foot_cleanup=True)
    # the written features are the pipeline's, but for the contact channels (where the written
    # feet stand: never planted where the pipeline's were not)
    written = np.load(out / "000_a_person_walks_forward.npy")
    assert_written_features(written, want.features[0], atol=1e-5)


def test_generate_never_overwrites_without_force(runs, tmp_path, capsys):
    out = tmp_path / "out"
    assert _generate(runs, out, "a person waves", "--frames", "24") == 0
    before = (out / "000_a_person_waves.npy").read_bytes()
    assert _generate(runs, out, "a person waves", "--frames", "24", "--seed", "1") == 2
    assert "already exists" in capsys.readouterr().err
    assert (out / "000_a_person_waves.npy").read_bytes() == before
    assert _generate(runs, out, "a person waves", "--frames", "24", "--seed", "1", "--force") == 0
    assert (out / "000_a_person_waves.npy").read_bytes() != before


def test_generate_prompts_file(runs, tmp_path):
    prompts = tmp_path / "prompts.txt"
    prompts.write_text("# a comment\na person walks\n\na person turns left\n")
    out = tmp_path / "out"
    assert _generate(runs, out, "--prompts", str(prompts), "--frames", "24") == 0
    assert (out / "000_a_person_walks.bvh").is_file() and (
        out / "001_a_person_turns_left.bvh"
    ).is_file()


@pytest.mark.parametrize(
    "args, message",
    [
        ([], "give a prompt"),
        (["  "], "prompt 1 is empty"),
        (["walk", "--seconds", "100"], "outside the model's range"),
        (["walk", "--frames", "4"], "outside the model's range"),
        (["walk", "--seconds", "2", "--frames", "40"], "not both"),
        (["walk", "--num-samples", "0"], "at least 1"),
    ],
)
def test_generate_bad_input(runs, tmp_path, capsys, args, message):
    out = tmp_path / "out"
    assert _generate(runs, out, *args) == 2
    assert message in capsys.readouterr().err
    assert not out.exists() or not any(out.iterdir())


def test_generate_bad_files(runs, tmp_path, capsys):
    empty = tmp_path / "empty.txt"
    empty.write_text("\n# nothing\n")
    assert _generate(runs, tmp_path / "o", "--prompts", str(empty)) == 2
    assert "no prompts" in capsys.readouterr().err
    assert _generate(runs, tmp_path / "o", "--prompts", str(tmp_path / "nope.txt")) == 2
    assert "no such prompts file" in capsys.readouterr().err
    a_file = tmp_path / "file"
    a_file.write_text("x")
    assert _generate(runs, a_file, "walk", "--frames", "24") == 1
    assert "is a file" in capsys.readouterr().err
    assert main(["generate", "walk", "--model", str(tmp_path / "nothing")]) == 1
    assert "no such model folder" in capsys.readouterr().err


def test_generate_detects_a_damaged_checkpoint(runs, tmp_path, capsys):
    import shutil

    copy = tmp_path / "diff"
    shutil.copytree(runs["diffusion"], copy)
    weights = copy / "best" / "model.safetensors"
    if not weights.exists():
        weights = copy / "last" / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:-100])
    assert main(["generate", "walk", "--model", str(copy), "-o", str(tmp_path / "o")]) == 1
    err = capsys.readouterr().err
    assert "damaged checkpoint" in err and "restore" in err


def test_interrupt_mid_batch_leaves_the_folder_as_it_was(runs, tmp_path, monkeypatch):
    out = tmp_path / "out"
    assert _generate(runs, out, "a person waves", "--frames", "24") == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    from dcmotion.io import outputs as outputs_module

    real = outputs_module.write_motion
    calls = []

    def interrupted(*a, **k):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(*a, **k)

    monkeypatch.setattr(outputs_module, "write_motion", interrupted)
    code = _generate(
        runs, out, "a person walks", "a person runs", "a person sits", "--frames", "24", "--force"
    )
    assert code == 130
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before  # nothing new, nothing lost


def test_generate_unwritable_folder(runs, tmp_path, capsys, monkeypatch):
    """A folder the user may not write to (simulated: this suite may run as root, which
    permissions do not stop) gives a clear error and no files."""
    import tempfile

    def refuse(*args, **kwargs):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(tempfile, "mkdtemp", refuse)
    out = tmp_path / "locked"
    assert _generate(runs, out, "walk", "--frames", "24") == 1
    assert "cannot write here" in capsys.readouterr().err
    assert not out.exists() or not any(out.iterdir())


def test_pipeline_folder_checks_hashes(runs, tmp_path):
    import shutil

    folder = tmp_path / "bundle"
    folder.mkdir()
    stages = {}
    for name in ("tokenizer", "generator", "diffusion", "length"):
        src = load_checkpoint(runs[name], verify=False).path
        shutil.copytree(src, folder / name)
        stages[name] = {"path": name, "sha256": load_checkpoint(src).sha256}
    (folder / PIPELINE_FILE).write_text(
        json.dumps({"format": "dcmotion-pipeline", "stages": stages})
    )
    pipe = TextToMotion.from_pretrained(folder)
    assert pipe(["walk"], [24], steps=2, diffusion_steps=2).features[0].shape == (24, 263)
    stages["generator"]["sha256"] = "0" * 64
    (folder / PIPELINE_FILE).write_text(
        json.dumps({"format": "dcmotion-pipeline", "stages": stages})
    )
    with pytest.raises(PipelineError, match="recorded in"):
        TextToMotion.from_pretrained(folder)


def bundle_cli(runs, out: str, *args: str) -> int:
    """`dcmotion bundle --model <the tiny diffusion run> --out OUT ARGS...`'s exit code."""
    return main(["bundle", "--model", str(runs["diffusion"]), "--out", out, *args])


@pytest.mark.parametrize("half", [False, True])
def test_bundle_command_makes_a_loadable_pipeline(runs, tmp_path, half):
    out = tmp_path / "bundle"
    assert bundle_cli(runs, str(out), *(["--half"] if half else [])) == 0
    spec = json.loads((out / PIPELINE_FILE).read_text())
    assert set(spec["stages"]) == {"tokenizer", "generator", "diffusion", "length"}
    assert not list(out.rglob("train_state*"))
    original = TextToMotion.from_pretrained(runs["diffusion"])
    bundled = TextToMotion.from_pretrained(out)
    kw = dict(seed=1, steps=2, diffusion_steps=3)
    a, b = original(["a person walks"], [40], **kw), bundled(["a person walks"], [40], **kw)
    if half:  # float16 storage: close, not equal
        assert np.abs(a.joints[0] - b.joints[0]).max() < 0.05
    else:
        np.testing.assert_array_equal(a.joints[0], b.joints[0])
    assert bundle_cli(runs, str(out)) == 2  # exists


def test_bundle_sets_the_tokenizer_output_smoothing(runs, tmp_path):
    out = tmp_path / "smoothed"
    assert bundle_cli(runs, str(out), "--smoothing", "1.5") == 0
    assert json.loads((out / PIPELINE_FILE).read_text())["output_smoothing"] == 1.5
    smoothed = TextToMotion.from_pretrained(out)
    assert smoothed.tokenizer.decoder.smoothing == 1.5
    plain = TextToMotion.from_pretrained(runs["diffusion"])
    kw = dict(seed=1, steps=2, diffusion_steps=3)
    a, b = plain(["a person walks"], [40], **kw), smoothed(["a person walks"], [40], **kw)
    # the same motion, low-passed: jerk (third differences) shrinks
    jerk = [np.abs(np.diff(m.joints[0], 3, axis=0)).mean() for m in (a, b)]
    assert jerk[1] < jerk[0]
    assert bundle_cli(runs, str(tmp_path / "bad"), "--smoothing", "-1") == 2
    assert not (tmp_path / "bad").exists()


EVALUATION = {  # a `dcmotion evaluate --json` file, as that command writes it (rows shortened)
    "command": [
        "evaluate",
        "--model",
        "/home/me/runs/bundle",
        "--data",
        "/home/me/.cache/dcmotion/datasets/tiny",
        "--split",
        "test",
        "--replications",
        "3",
    ],
    "evaluator": "dcmotion evaluator /home/me/runs/evaluator",
    "protocol": {"split": "test", "replications": 3, "data": "/home/me/.cache/tiny"},
    "rows": {
        "Real": {
            "r_precision_top1": {"mean": 0.7931, "ci95": 0.009},
            "fid": {"mean": 0.0094, "ci95": 0.0004},
        },
        "DC-Motion (GT lengths)": {
            "r_precision_top1": {"mean": 0.6172, "ci95": 0.011},
            "fid": {"mean": 2.0741, "ci95": 0.06},
            "skate_ratio": {"mean": 0.2441, "ci95": 0.001},
        },
    },
}


def test_bundle_writes_a_model_card_and_names_no_absolute_path(runs, tmp_path):
    from dcmotion.pipelines.card import absolute_paths

    evaluation = tmp_path / "eval.json"
    evaluation.write_text(json.dumps(EVALUATION))
    out = tmp_path / "bundle"
    assert bundle_cli(runs, str(out), "--metrics", str(evaluation)) == 0
    assert absolute_paths(out) == []  # every file, the weights' headers included
    card = (out / "README.md").read_text(encoding="utf-8")
    # metrics: the evaluation's rows, with the command that produced them (paths shortened)
    assert "`dcmotion evaluate --model bundle --data tiny --split test --replications 3`" in card
    assert "| DC-Motion (GT lengths) | 0.617±0.011 | 2.074±0.060 |" in card
    assert "| Real | 0.793±0.009 | 0.009±0.000 |" in card
    assert "| row | skate_ratio |" in card and "| Real | - |" in card  # physical plausibility
    assert "evaluator: dcmotion evaluator evaluator" in card and "Not evaluated" not in card
    # how long each stage trained: its checkpoint's step and epoch, and the configured steps
    for name in ("tokenizer", "generator", "diffusion", "length"):
        meta = json.loads((out / name / "model.json").read_text())
        steps = meta["config"]["train"]["max_steps"]
        assert f"| {name} | {meta['step']} | {meta['epoch']} | {steps} |" in card
        assert "source" not in meta["extra"]
    spec = json.loads((out / PIPELINE_FILE).read_text())
    assert all(set(e) == {"path", "sha256", "source_sha256"} for e in spec["stages"].values())
    # the diffusion's parents are the bundled copies, by folder name and new hash
    parents = json.loads((out / "diffusion" / "model.json").read_text())["parents"]
    assert parents["length"]["path"] == "length"
    assert parents["length"]["sha256"] == spec["stages"]["length"]["sha256"]
    assert TextToMotion.from_pretrained(out)("walk", 24, steps=2, diffusion_steps=2).lengths == [24]


def test_bundle_carries_the_dataset_card_licence_and_a_rebundle_keeps_it(runs, tmp_path):
    from dcmotion.pipelines import bundle_pipeline
    from dcmotion.pipelines.card import absolute_paths

    data = tmp_path / "data"
    data.mkdir()
    (data / "README.md").write_text("# Tiny motions\n\n**License: CC BY-NC 4.0.**\n")
    (data / "dataset.json").write_text(
        json.dumps(
            {
                "name": "tiny (HumanML3D format)",
                "license": "CC BY-NC 4.0",
                "fps": 20,
                "clips": 12,
                "per_content": {"walk": 8, "wave": 4},
                "missing": [["/srv/raw/x.json", "no BVH"]],
            }
        )
    )
    out = bundle_pipeline(tmp_path / "first", resolve_stages(runs["diffusion"]), dataset_card=data)
    card = (out / "README.md").read_text(encoding="utf-8")
    assert "**CC BY-NC 4.0**, the licence of the training data" in card
    assert "**tiny (HumanML3D format)**" in card and "2 actions (walk, wave)" in card
    assert "Not evaluated" in card
    assert absolute_paths(out) == []
    # bundling a bundle again: the dataset card comes from the bundle itself
    again = tmp_path / "second"
    assert main(["bundle", "--model", str(out), "--out", str(again)]) == 0
    assert json.loads((again / "dataset" / "dataset.json").read_text())["license"] == "CC BY-NC 4.0"
    assert "**CC BY-NC 4.0**" in (again / "README.md").read_text(encoding="utf-8")
    assert absolute_paths(again) == []


def test_bundle_refuses_an_evaluation_file_that_is_not_one(runs, tmp_path, capsys):
    bad = tmp_path / "table.json"
    bad.write_text("[1, 2]")
    out = tmp_path / "bundle"
    assert bundle_cli(runs, str(out), "--metrics", str(bad)) == 1
    assert "table.json: not a `dcmotion evaluate --json` file" in capsys.readouterr().err
    assert not out.exists() and not list(tmp_path.glob(".bundle*"))


def test_bundle_sets_the_diffusion_guidance_default(runs, tmp_path):
    """`--diffusion-guidance G` becomes the bundle's default: generating without the argument
    equals generating with G, and the record names G; an explicit value still wins."""
    out = tmp_path / "guided"
    assert bundle_cli(runs, str(out), "--diffusion-guidance", "1") == 0
    assert json.loads((out / PIPELINE_FILE).read_text())["sampling_guidance"] == 1.0
    bundled, plain = (
        TextToMotion.from_pretrained(out),
        TextToMotion.from_pretrained(runs["diffusion"]),
    )
    assert bundled.diffusion.config.noise.sampling_guidance == 1.0
    assert plain.diffusion.config.noise.sampling_guidance == 2.5  # as trained
    kw = dict(seed=1, steps=2, diffusion_steps=3)
    default = bundled(["a person walks"], [40], **kw)
    assert default.settings["diffusion_guidance"] == 1.0
    np.testing.assert_array_equal(
        default.joints[0], plain(["a person walks"], [40], diffusion_guidance=1.0, **kw).joints[0]
    )
    other = bundled(["a person walks"], [40], diffusion_guidance=2.5, **kw)
    assert other.settings["diffusion_guidance"] == 2.5
    np.testing.assert_array_equal(other.joints[0], plain(["a person walks"], [40], **kw).joints[0])
    assert not np.array_equal(other.joints[0], default.joints[0])
    assert bundle_cli(runs, str(tmp_path / "bad"), "--diffusion-guidance", "-1") == 2
    assert not (tmp_path / "bad").exists()


def test_bundle_sets_the_token_guidance_default(runs, tmp_path, capsys):
    """`--guidance G` becomes the bundled generator's default token guidance: generating without
    the argument equals generating with G and the record names G; an explicit value still wins;
    a value outside [0, 100] is refused before anything is written."""
    out = tmp_path / "guided"
    assert bundle_cli(runs, str(out), "--guidance", "2.5") == 0
    assert json.loads((out / PIPELINE_FILE).read_text())["token_guidance"] == 2.5
    assert "token guidance on the text 2.5" in (out / "README.md").read_text()
    bundled, plain = (
        TextToMotion.from_pretrained(out),
        TextToMotion.from_pretrained(runs["diffusion"]),
    )
    assert bundled.generator.config.sampling_guidance == 2.5
    assert plain.generator.config.sampling_guidance == 4.0  # as trained
    texts = ["a person walks", "a person waves", "a person jumps", "a person bows"] * 2
    kw = dict(seed=3, steps=2, diffusion_steps=2)
    default = bundled(texts, 64, **kw)
    assert default.settings["guidance"] == 2.5
    np.testing.assert_array_equal(default.tokens, plain(texts, 64, guidance=2.5, **kw).tokens)
    other = bundled(texts, 64, guidance=4.0, **kw)
    assert other.settings["guidance"] == 4.0
    np.testing.assert_array_equal(other.tokens, plain(texts, 64, **kw).tokens)
    assert not np.array_equal(other.tokens, default.tokens)  # the two scales draw differently
    for bad in ("-1", "nan", "1e30"):
        target = tmp_path / f"bad{bad}"
        assert bundle_cli(runs, str(target), "--guidance", bad) == 2
        assert f"--guidance {float(bad)}" in capsys.readouterr().err
        assert not target.exists()


def test_diffusion_resumes_where_it_stopped(runs, tiny_folder, tmp_path):  # noqa: F811
    out = tmp_path / "diff"
    args = [
        "train",
        "diffusion",
        "--tokenizer",
        str(runs["tokenizer"]),
        "--data",
        str(tiny_folder),
        "--out",
        str(out),
        f"text.cache_dir={runs['root'] / 'cache'}",
        *DIFFUSION,
    ]
    assert main(args) == 0
    assert main([*args, "--resume", "train.max_steps=5"]) == 0
    assert load_checkpoint(out / "last").step == 5


def test_torchrun_trains_the_diffusion_stage(runs, tiny_folder, tmp_path):  # noqa: F811
    """`torchrun --nproc_per_node 2 -m dcmotion train diffusion ...` on CPU (gloo)."""
    import subprocess
    import sys
    from pathlib import Path

    torchrun = Path(sys.executable).with_name("torchrun")
    env = dict(os.environ, OMP_NUM_THREADS="1")
    result = subprocess.run(
        [
            str(torchrun),
            "--standalone",
            "--nproc_per_node",
            "2",
            "-m",
            "dcmotion",
            "train",
            "diffusion",
            "--tokenizer",
            str(runs["tokenizer"]),
            "--data",
            str(tiny_folder),
            "--out",
            str(tmp_path / "run"),
            f"text.cache_dir={runs['root'] / 'cache'}",
            *DIFFUSION,
            "train.batch_size=2",
            "train.device=cpu",
        ],
        capture_output=True,
        text=True,
        timeout=300,
        env=env,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    assert load_checkpoint(tmp_path / "run" / "last").step == 3
    assert result.stdout.count("trained diffusion") == 2


# --- the bundled model ----------------------------------------------------------------------------
def test_bundled_model_generates_without_model_argument(tmp_path, capsys):
    from dcmotion.app.assets import default_model

    bundled = default_model()
    if bundled is None:
        pytest.skip("this installation has no bundled model (src/dcmotion/assets/model)")
    out = tmp_path / "out"
    assert (
        main(
            [
                "generate",
                "a person walks forward and turns left.",
                "--frames",
                "80",
                "--diffusion-steps",
                "10",
                "-o",
                str(out),
            ]
        )
        == 0
    )
    joints = np.load(out / "000_a_person_walks_forward_and_turns_left_joints.npy")
    assert joints.shape == (80, 22, 3) and np.isfinite(joints).all()
    record = json.loads((out / "000_a_person_walks_forward_and_turns_left.json").read_text())
    spec = json.loads((bundled / PIPELINE_FILE).read_text())
    assert record["hashes"] == {k: v["sha256"] for k, v in spec["stages"].items()}


def test_damaged_bundled_model_says_how_to_restore_it(tmp_path, monkeypatch, capsys):
    import shutil

    from dcmotion.app import assets as cli

    bundled = cli.default_model()
    if bundled is None:
        pytest.skip("this installation has no bundled model (src/dcmotion/assets/model)")
    copy = tmp_path / "model"
    shutil.copytree(bundled, copy)
    weights = copy / "generator" / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[: weights.stat().st_size // 2])  # truncated
    monkeypatch.setattr(cli, "default_model", lambda: copy)
    assert main(["generate", "walk", "--frames", "40", "-o", str(tmp_path / "o")]) == 1
    err = capsys.readouterr().err
    assert "damaged checkpoint" in err and "git checkout -- src/dcmotion/assets/model" in err
    assert not (tmp_path / "o").exists() or not any((tmp_path / "o").iterdir())


@pytest.mark.parametrize("target", ["latent", "motion"])
def test_full_latent_and_raw_motion_variants_generate(runs, tiny_folder, tmp_path, target):  # noqa: F811
    """Table IV's other targets run through the same pipeline; they need no tokens."""
    out = tmp_path / target
    assert (
        main(
            [
                "train",
                "diffusion",
                "--tokenizer",
                str(runs["tokenizer"]),
                "--generator",
                str(runs["generator"]),
                "--data",
                str(tiny_folder),
                "--out",
                str(out),
                f"text.cache_dir={runs['root'] / 'cache'}",
                *DIFFUSION,
                f"model.target={target}",
                "model.condition=text",
            ]
        )
        == 0
    )
    pipe = TextToMotion.from_pretrained(out)
    res = pipe(["a person walks", "a person sits"], [40, 24], seed=0, diffusion_steps=3)
    assert res.tokens is None and "tokens" not in res.timings
    assert [f.shape for f in res.features] == [(40, 263), (24, 263)]
    assert all(np.isfinite(j).all() for j in res.joints)


def test_rvq_residual_levels_complete_the_base_level(tiny_folder, tmp_path):  # noqa: F811
    """The MoMask-like stand-in: an RVQ tokenizer, the masked generator on its base level, and a
    residual diffusion of the levels above the base (MoMask's residual layers as one continuous
    latent), conditioned on text and the base level's vectors."""
    from tests.test_generator_stage import TINY_TOKENIZER

    cache = f"text.cache_dir={tmp_path / 'cache'}"
    tok = tmp_path / "tok"
    assert (
        main(
            [
                "train",
                "tokenizer",
                "--data",
                str(tiny_folder),
                "--out",
                str(tok),
                *TINY_TOKENIZER,
                "model.kind=rvq",
                "model.num_levels=3",
                "train.max_steps=2",
            ]
        )
        == 0
    )
    common = ["--tokenizer", str(tok), "--data", str(tiny_folder), cache]
    assert main(["train", "generator", "--out", str(tmp_path / "gen"), *common, *SMALL]) == 0
    assert (
        main(
            [
                "train",
                "diffusion",
                "--out",
                str(tmp_path / "diff"),
                "--generator",
                str(tmp_path / "gen"),
                *common,
                *DIFFUSION,
                "model.target=residual",
            ]
        )
        == 0
    )
    tokenizer = load_tokenizer(tok)
    x = torch.randn(2, 40, 263)
    lengths = torch.tensor([40, 32])
    enc = tokenizer.encode(x, lengths)
    assert enc.tokens.shape[-1] == 3
    base = tokenizer.quantizer.level(0).lookup(enc.tokens[..., 0])
    torch.testing.assert_close(tokenizer.structure(enc), base)
    torch.testing.assert_close(tokenizer.prototype(enc.tokens[..., 0]), base)
    upper = tokenizer.quantizer.level(1).lookup(enc.tokens[..., 1]) + tokenizer.quantizer.level(
        2
    ).lookup(enc.tokens[..., 2])
    torch.testing.assert_close(tokenizer.residual(enc), upper)  # levels 1 and 2, s = 1
    assert upper.abs().sum() > 0
    # base tokens + that residual decode exactly as all levels do
    torch.testing.assert_close(
        tokenizer.decode_tokens(enc.tokens[..., 0], lengths, upper),
        tokenizer.decode_tokens(enc.tokens, lengths),
    )
    with pytest.raises(ValueError, match="completes the base level"):
        tokenizer.decode_tokens(enc.tokens, lengths, upper)  # the levels counted twice
    pipe = TextToMotion.from_pretrained(tmp_path / "diff")
    res = pipe(["a person walks"], [40], seed=0, diffusion_steps=2)
    assert res.tokens is not None and res.tokens.shape == (1, tokenizer.config.num_tokens)
    assert res.features[0].shape == (40, 263) and np.isfinite(res.features[0]).all()


#: Toe joints' height range (m) a generated walk must reach on both feet. Real Bandai-Namco walks:
#: 9.5-18.6 cm; the previous bundle (16 global tokens) glided at 1-2 cm (docs/tokenizer.md).
MIN_TOE_LIFT = 0.05
#: Share of sampled walks that must lift both feet: the shipped model glides in about one walk
#: in ten or twenty (2 of 20 and 1 of 20 under two different random streams), so the claim is a
#: rate over 20 samples, not a property of a few chosen seeds.
MIN_LIFTING_SHARE = 0.85


def test_bundled_model_walks_with_steps():
    """The shipped model's walks lift their feet, for prompts in and outside the training
    captions' wording (ten seeds each, at least 85% of them); a gliding model fails."""
    from dcmotion.app.assets import default_model
    from dcmotion.motion.skeleton import get_skeleton

    bundled = default_model()
    if bundled is None:
        pytest.skip("this installation has no bundled model (src/dcmotion/assets/model)")
    pipe = TextToMotion.from_pretrained(bundled)
    skel = get_skeleton("t2m")
    toes = [skel.foot_joints_left[-1], skel.foot_joints_right[-1]]
    prompts = ["a person walks forward.", "someone walks slowly in a straight line."]
    lifts = []
    for seed in range(10):
        out = pipe(prompts, [120, 120], seed=seed)
        for text, joints in zip(prompts, out.joints):
            lift = np.ptp(joints[:, toes, 1], axis=0)  # (2,) metres
            lifts.append((text, seed, float(lift.min())))
    gliding = [x for x in lifts if x[2] < MIN_TOE_LIFT]
    assert len(gliding) <= (1 - MIN_LIFTING_SHARE) * len(lifts), f"gliding walks: {gliding}"
