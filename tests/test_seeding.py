"""Per-sample random streams: a sample is the same motion whichever batch it is drawn in."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dcmotion.seeding import (
    check_seed,
    multinomial,
    occurrence_indices,
    rand,
    randn,
    sample_generators,
    sample_seed,
)

#: Largest feature difference (HumanML3D feature units, metres for positions) allowed between
#: a batched sample and the same sample drawn alone. Tokens and lengths must be identical; the
#: features differ only by the float32 rounding of batched matrix products (oneDNN orders the
#: sums by batch shape: the bundled model measured <= 8e-7 over a batch of 4).
BATCH_ROUNDING = 1e-4


def test_sample_seed_is_stable_and_depends_on_every_part():
    # a known answer: the same on every machine and Python (sha256, not the salted hash())
    assert sample_seed(0, "a person walks.", 0) == sample_seed(0, "a person walks.", 0)
    assert sample_seed(0, "a person walks.", 0) == 3692250825276774463
    seeds = {sample_seed(s, t, k) for s in (0, 1) for t in ("a", "b") for k in (0, 1)}
    assert len(seeds) == 8
    assert all(0 <= s < 2**63 for s in seeds)


def test_repeated_texts_are_different_samples():
    assert occurrence_indices(["a", "b", "a", "a"]) == [0, 0, 1, 2]
    g = sample_generators(7, ["a", "a"])
    assert not torch.equal(torch.rand(3, generator=g[0]), torch.rand(3, generator=g[1]))


@pytest.mark.parametrize("draw", [rand, randn])
def test_rows_drawn_per_sample_match_draws_alone(draw):
    batch = draw((3, 4, 5), sample_generators(1, ["x", "y", "z"]))
    for i, text in enumerate(["x", "y", "z"]):
        alone = draw((1, 4, 5), sample_generators(1, [text]))
        assert torch.equal(batch[i], alone[0])


def test_multinomial_per_sample_matches_alone():
    probs = torch.softmax(torch.randn(3, 40, generator=torch.Generator().manual_seed(0)), -1)
    batch = multinomial(probs, sample_generators(2, ["x", "y", "z"]))
    for i, text in enumerate(["x", "y", "z"]):
        assert int(batch[i]) == int(multinomial(probs[i : i + 1], sample_generators(2, [text]))[0])


@pytest.mark.parametrize("seed", [-1, 2**64, 2**70, 1.5, "3", float("nan")])
def test_seeds_outside_64_bits_are_refused_naming_the_range(seed):
    with pytest.raises(ValueError, match=r"2\*\*64 - 1"):
        check_seed(seed)
    assert check_seed(2**64 - 1) == 2**64 - 1


#: a generator small enough for a test: K 16, N 8, width 16, text vectors of 8
TINY_GENERATOR = dict(
    num_codes=16, num_tokens=8, d_model=16, num_heads=2, ff_size=32, cond_dim=8, dropout=0.0
)


def test_masked_generator_batch_equals_one_at_a_time_with_editing_masks():
    """Different free positions per sample (editing) make the batch run steps that one sample
    alone skips; each stream still advances as it would alone, so the tokens are identical."""
    from dcmotion.generators.masked import FREE, MaskedGeneratorConfig, MaskedStructuralGenerator

    torch.manual_seed(0)
    cfg = MaskedGeneratorConfig(**TINY_GENERATOR, num_layers=1)
    gen = MaskedStructuralGenerator(cfg).eval()
    cond = torch.randn(3, 8)
    lengths = [40, 24, 32]
    fixed = torch.full((3, 8), FREE)
    fixed[1, :6] = 3  # sample 1 has two free positions, the others eight
    texts = ["a", "b", "c"]
    kw = dict(steps=5, guidance=2.0, temperature=1.0)
    batch = gen.generate(
        cond, lengths, generator=sample_generators(5, texts), fixed_tokens=fixed, **kw
    )
    for i in range(3):
        alone = gen.generate(
            cond[i : i + 1],
            lengths[i : i + 1],
            generator=sample_generators(5, [texts[i]]),
            fixed_tokens=fixed[i : i + 1],
            **kw,
        )
        assert torch.equal(batch[i], alone[0]), i


@pytest.mark.parametrize("guidance", [1.0, 3.0])
def test_autoregressive_generator_batch_equals_one_at_a_time(guidance):
    """The left-to-right sampler with its key/value cache: each sample's tokens come from its
    own stream (a repeated text is its second sample), so a batch gives what each sample gives
    alone."""
    from dcmotion.generators import AutoregressiveGenerator, AutoregressiveGeneratorConfig

    torch.manual_seed(0)
    cfg = AutoregressiveGeneratorConfig(**TINY_GENERATOR, num_layers=2)
    gen = AutoregressiveGenerator(cfg).eval()
    cond = torch.randn(3, 8)
    lengths = [40, 24, 32]
    texts = ["a", "b", "a"]
    batch = gen.generate(cond, lengths, generator=sample_generators(5, texts), guidance=guidance)
    for i in range(3):
        alone = gen.generate(
            cond[i : i + 1],
            lengths[i : i + 1],
            generator=sample_generators(5, texts)[i : i + 1],
            guidance=guidance,
        )
        assert torch.equal(batch[i], alone[0]), i


def _bundled_pipeline():
    from dcmotion.app.assets import default_model
    from dcmotion.pipelines import TextToMotion

    bundled = default_model()
    if bundled is None:
        pytest.skip("this installation has no bundled model (src/dcmotion/assets/model)")
    return TextToMotion.from_pretrained(bundled)


def test_bundled_model_batch_gives_the_motions_of_one_at_a_time_generation():
    """Lengths drawn by the estimator, tokens and diffusion noise: each sample's from its own
    stream, so a batch of four (a repeated prompt among them) equals four single calls."""
    pipe = _bundled_pipeline()
    texts = [
        "a person walks forward.",
        "a person jumps up and down twice then stops.",
        "a person walks forward.",
        "someone waves with the left hand",
    ]
    kw = dict(seed=3, steps=4, diffusion_steps=4)
    batch = pipe(texts, **kw)
    assert batch.settings["samples"] == [0, 0, 1, 0]
    assert len(set(map(tuple, batch.tokens.tolist()))) == 4  # the repeat is another sample
    for i, (text, k) in enumerate(zip(texts, [0, 0, 1, 0])):
        alone = pipe(text, samples=k, **kw)
        assert alone.lengths[0] == batch.lengths[i]
        np.testing.assert_array_equal(alone.tokens[0], batch.tokens[i])
        np.testing.assert_allclose(
            alone.features[0], batch.features[i], rtol=0, atol=BATCH_ROUNDING
        )
        np.testing.assert_allclose(alone.joints[0], batch.joints[i], rtol=0, atol=BATCH_ROUNDING)
    # and the same call twice is bit-identical
    again = pipe(texts, **kw)
    for x, y in zip(batch.features, again.features):
        np.testing.assert_array_equal(x, y)


@pytest.mark.parametrize(
    "setting, value",
    [
        ("guidance", float("nan")),
        ("guidance", -1e30),
        ("guidance", float("inf")),
        ("temperature", float("nan")),
        ("temperature", -1.0),
        ("temperature", 1e30),
        ("diffusion_guidance", float("nan")),
        ("steps", 0),
        ("seed", 2**70),
    ],
)
def test_bad_sampling_settings_are_refused_naming_the_setting(setting, value):
    from dcmotion.pipelines import PipelineError

    pipe = _bundled_pipeline()
    name = setting.replace("_", " ")
    with pytest.raises((PipelineError, ValueError), match=name.split()[0]):
        pipe("a person walks.", 40, **{setting: value})
