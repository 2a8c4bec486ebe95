"""Contact guidance of the sampled residual (`dcmotion.diffusion.guidance`): what it lowers,
what it keeps, and the settings it refuses."""

import json

import numpy as np
import pytest
import torch

from dcmotion.app.cli import main
from dcmotion.diffusion.guidance import (
    MAX_STEPS,
    ContactGuidance,
    bone_error,
    guide_residual,
    parse_guidance,
    planted_pairs,
    planted_speed,
)
from dcmotion.diffusion.schedule import NoiseScheduleConfig
from dcmotion.motion import feature_layout, get_skeleton, joints_to_features
from dcmotion.pipelines import PipelineError, TextToMotion
from tests.conftest import synthetic_motion

pytestmark = pytest.mark.usefixtures("one_thread")

SKEL = get_skeleton("t2m")
CONTACT = feature_layout(SKEL)["foot_contact"]
FEET = list(SKEL.foot_joints)
TEXTS = ["a person walks forward.", "a person runs forward.", "a person jumps."]


def _planted_speed_np(joints: np.ndarray, planted: np.ndarray, fps: float) -> float:
    """Mean over the planted (pair, foot) entries and the 3 axes of SmoothL1(speed, 0)."""
    speed = np.diff(joints[:, FEET], axis=0) * fps  # (T-1, 4, 3) m/s
    a = np.abs(speed)
    loss = np.where(a < 1.0, 0.5 * a**2, a - 0.5)
    return float(loss[planted].sum() / (3 * planted.sum()))


def _residual(pipe, texts, frames, seed=0):
    """Tokens (B, N), lengths (B,) and a sampled residual (B, N, D) from the pipeline's stages."""
    from dcmotion.diffusion.schedule import ddim_sample

    cond = pipe.text_encoder.encode(texts).pooled
    lengths = torch.full((len(texts),), frames)
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        tokens = pipe.generator.generate(cond, lengths, generator=g)
        d = pipe.diffusion
        structure = pipe.tokenizer.prototype(tokens)
        units = lengths // d.config.unit_length

        def eps_fn(x_t, t):
            return d.guided_eps(x_t, t, cond, structure, units, None, 1.0)

        shape = (len(texts), d.config.num_tokens, d.config.in_dim)
        r = ddim_sample(eps_fn, shape, d.config.noise, steps=1, generator=g) * d.target_std
    return tokens, lengths, r


def test_planted_speed_is_smooth_l1_of_the_feet_speed_on_the_planted_pairs(bundled_pipeline):
    tok = bundled_pipeline.tokenizer
    clips = [synthetic_motion(frames=48, seed=1, speed=1.5), synthetic_motion(frames=36, seed=2)]
    width = max(len(c) for c in clips)
    x = torch.zeros(len(clips), width, feature_layout(SKEL).dim)
    rng = np.random.default_rng(0)
    labels = []
    for i, joints in enumerate(clips):
        feats = joints_to_features(joints)  # (T - 1, F)
        contact = (rng.random((len(feats), 4)) > 0.5).astype(np.float32)
        feats[:, CONTACT] = contact
        labels.append(contact)
        x[i, : len(feats)] = tok.normalizer.normalize(torch.from_numpy(feats).float())
    lengths = torch.tensor([len(c) - 1 for c in clips])
    # padding rows must not count: give them contact labels and values that would
    x[1, lengths[1] :] = 5.0
    planted = planted_pairs(tok, x, lengths)
    got = planted_speed(tok, x, planted)
    for i in range(len(clips)):
        n = int(lengths[i])
        assert planted[i, : n - 1].numpy().tolist() == (labels[i][:-1] > 0.5).tolist()
        assert not planted[i, n - 1 :].any()
        joints = tok.joints(x[i : i + 1, :n])[0].double().numpy()
        want = _planted_speed_np(joints, labels[i][:-1] > 0.5, SKEL.fps)
        assert got[i].item() == pytest.approx(want, rel=1e-4)


def test_bone_term_is_zero_on_rigid_joints_and_keeps_guided_limbs_rigid(bundled_pipeline):
    tok = bundled_pipeline.tokenizer
    feats = joints_to_features(synthetic_motion(frames=40, seed=3))  # exact target bones
    x = tok.normalizer.normalize(torch.from_numpy(feats).float())[None]
    valid = torch.ones(1, len(feats))
    assert bone_error(tok, x, valid).item() < 5e-4  # metres (float32 normalisation rounding)
    tokens, lengths, r = _residual(bundled_pipeline, TEXTS, 100)
    valid = torch.ones(len(TEXTS), 100)

    def error(res):
        with torch.no_grad():
            return bone_error(tok, tok.decode_tokens(tokens, lengths, res), valid)

    loose = guide_residual(tok, tokens, lengths, r, ContactGuidance(steps=6, bones=0.0))
    rigid = guide_residual(tok, tokens, lengths, r, ContactGuidance(steps=6, bones=10.0))
    assert (error(rigid) < error(loose)).all() and (error(rigid) < error(r)).all()


def test_guidance_holds_planted_feet_and_keeps_tokens_and_root_path(bundled_pipeline):
    pipe = bundled_pipeline
    plain = pipe.generate(TEXTS, 100, seed=3, contact_guidance=0)
    guided = pipe.generate(TEXTS, 100, seed=3, contact_guidance=10)
    assert guided.settings["contact_guidance"] == 10
    assert "contact" in guided.timings and "contact" not in plain.timings
    np.testing.assert_array_equal(plain.tokens, guided.tokens)  # only the residual changes
    before, after = [], []
    for ref, out_p, out_g in zip(plain.features, plain.joints, guided.joints):
        planted = ref[:-1, CONTACT] > 0.5  # the unguided motion's own labels
        assert planted.any()
        before.append(_planted_speed_np(out_p.astype(np.float64), planted, pipe.fps))
        after.append(_planted_speed_np(out_g.astype(np.float64), planted, pipe.fps))

        def path(j):
            return np.linalg.norm(np.diff(j[:, 0, [0, 2]], axis=0), axis=1).sum()

        # the body travels as sampled: within 3% or 3 cm
        assert abs(path(out_g) - path(out_p)) <= max(0.03 * path(out_p), 0.03)
    assert sum(after) < 0.7 * sum(before), (before, after)
    assert all(a <= b for a, b in zip(after, before)), (before, after)


def test_guidance_is_per_sample_whatever_the_batch(bundled_pipeline):
    pipe = bundled_pipeline
    batch = pipe.generate([*TEXTS, TEXTS[0]], [100, 80, 60, 120], seed=5, contact_guidance=6)
    alone = pipe.generate([TEXTS[0]], [120], seed=5, samples=[1], contact_guidance=6)
    np.testing.assert_allclose(alone.joints[0], batch.joints[3], atol=1e-4)
    assert np.abs(batch.joints[3] - batch.joints[0][:1]).max() > 0.01  # a different sample


def test_zero_steps_return_the_sample_and_the_decoder_is_left_as_it_was(bundled_pipeline):
    pipe = bundled_pipeline
    tok = pipe.tokenizer
    tokens, lengths, r = _residual(pipe, TEXTS[:2], 80)
    assert guide_residual(tok, tokens, lengths, r, ContactGuidance(steps=0)) is r
    flags = {k: p.requires_grad for k, p in tok.named_parameters()}
    state = {k: v.clone() for k, v in tok.state_dict().items()}
    refined = guide_residual(tok, tokens, lengths, r, ContactGuidance(steps=3))
    assert not refined.requires_grad and refined.shape == r.shape
    assert (refined - r).abs().max() > 0
    assert {k: p.requires_grad for k, p in tok.named_parameters()} == flags
    assert all(p.grad is None for p in tok.parameters())
    for k, v in tok.state_dict().items():
        assert torch.equal(v, state[k]), k
    # the bundle's default is off: generate() without the argument is the sampled residual
    a = pipe.generate(TEXTS[:1], 80, seed=0)
    b = pipe.generate(TEXTS[:1], 80, seed=0, contact_guidance=0)
    np.testing.assert_array_equal(a.joints[0], b.joints[0])
    assert a.settings["contact_guidance"] == 0


@pytest.mark.parametrize("steps", [-1, MAX_STEPS + 1, 2.5, True, "3"])
def test_bad_steps_are_refused_by_name(bundled_pipeline, steps):
    with pytest.raises(PipelineError, match=f"contact guidance {steps!r}|contact guidance {steps}"):
        bundled_pipeline.generate(TEXTS[:1], 80, contact_guidance=steps)


def test_a_model_without_a_residual_refuses_guidance(bundled_pipeline):
    p = bundled_pipeline
    tokens_only = TextToMotion(p.tokenizer, p.text_encoder, p.generator, None, p.length_estimator)
    assert tokens_only.resolve_contact_guidance(None).steps == 0
    tokens_only.generate(TEXTS[:1], 80, contact_guidance=0)
    with pytest.raises(PipelineError, match="refines a sampled residual.*no diffusion"):
        tokens_only.generate(TEXTS[:1], 80, contact_guidance=3)


@pytest.mark.parametrize(
    "field, value",
    [
        ("step_size", -0.1),
        ("proximity", float("nan")),
        ("root", float("inf")),
        ("bones", -1),
        ("steps", 1.0),
    ],
)
def test_bad_settings_are_refused_by_name(field, value):
    with pytest.raises(ValueError, match=f"contact guidance {field}|contact guidance steps"):
        ContactGuidance(**{field: value}).validate()
    with pytest.raises(ValueError, match="contact guidance steps"):
        NoiseScheduleConfig(sampling_contact_steps=-2).validate()


def test_cli_generate_records_guidance_and_refuses_a_bad_value(bundled_pipeline, tmp_path, capsys):
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as exit_:
        main(["generate", "a person walks.", "-o", str(out), "--contact-guidance", "-1"])
    assert exit_.value.code == 2
    assert "--contact-guidance: expected an integer in [0, 1000], got -1" in capsys.readouterr().err
    assert not out.exists()
    assert (
        main(
            ["generate", "a person walks.", "-o", str(out), "--contact-guidance", "4"]
            + ["--seconds", "3", "--format", "none", "--threads", "1"]
        )
        == 0
    )
    records = [json.loads(p.read_text()) for p in out.glob("*.json")]
    assert records and all(r["settings"]["contact_guidance"] == 4 for r in records)


def test_bundle_sets_the_default_steps(bundled_pipeline, tmp_path, capsys):
    from dcmotion.app.assets import default_model

    out = tmp_path / "b"
    args = ["bundle", "--model", str(default_model()), "--out", str(out)]
    with pytest.raises(SystemExit) as exit_:
        main([*args, "--contact-guidance", "1001"])
    assert exit_.value.code == 2
    assert (
        "--contact-guidance: expected an integer in [0, 1000], got 1001" in capsys.readouterr().err
    )
    assert not out.exists()
    assert main([*args, "--contact-guidance", "7"]) == 0
    pipe = TextToMotion.from_pretrained(out)
    assert pipe.diffusion.config.noise.sampling_contact_steps == 7
    assert pipe.resolve_contact_guidance(None) == ContactGuidance(steps=7)
    assert "contact-guidance steps 7" in (out / "README.md").read_text()
    assert json.loads((out / "pipeline.json").read_text())["contact_guidance"] == 7


def test_own_weights_are_taken_checked_and_recorded(bundled_pipeline):
    pipe = bundled_pipeline
    own = ContactGuidance(steps=3, bones=0.0, root=10.0)
    out = pipe.generate(TEXTS[:1], 80, seed=2, contact_guidance=own)
    assert out.settings["contact_guidance"] == {
        "steps": 3,
        "step_size": 0.1,
        "proximity": 0.01,
        "root": 10.0,
        "bones": 0.0,
    }
    same = pipe.generate(TEXTS[:1], 80, seed=2, contact_guidance=ContactGuidance(steps=3))
    assert same.settings["contact_guidance"] == 3  # the default weights: the steps alone
    assert np.abs(out.joints[0] - same.joints[0]).max() > 0
    with pytest.raises(PipelineError, match="contact guidance step_size must be a number >= 0"):
        pipe.generate(TEXTS[:1], 80, contact_guidance=ContactGuidance(step_size=-1.0))


def test_settings_parse_from_text_and_bad_text_is_named():
    assert parse_guidance("10") == ContactGuidance(steps=10)
    assert parse_guidance("5:bones=0,root=1.5") == ContactGuidance(steps=5, bones=0.0, root=1.5)
    for text, message in [
        ("ten", "steps 'ten' is not an integer"),
        ("5:knees=1", "unknown weight 'knees'"),
        ("5:bones=x", "bones='x' is not a number"),
        ("5:bones=-1", "bones must be a number >= 0"),
        ("-3", "steps must be in"),
    ]:
        with pytest.raises(ValueError, match=message):
            parse_guidance(text)
