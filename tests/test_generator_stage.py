"""Training the text-conditioned stages on a frozen tokenizer (tiny sizes, real MiniLM)."""

import json

import pytest
import torch

from dcmotion.app.cli import main
from dcmotion.generators.stage import load_generator
from dcmotion.text import load_text_encoder
from dcmotion.tokenizer.stage import load_tokenizer
from dcmotion.training import CheckpointError, load_checkpoint
from tests.test_ablation import TINY as TINY_TOKENIZER
from tests.test_tokenizer import tiny_folder  # noqa: F401  (module-scoped fixture)

SMALL = [
    "model.d_model=32",
    "model.num_layers=2",
    "model.num_heads=2",
    "model.ff_size=64",
    "data.max_motion_length=64",
    "data.min_motion_len=24",
    "train.batch_size=4",
    "train.max_steps=3",
    "train.val_every=3",
    "train.save_every=3",
    "train.progress=false",
    "train.warmup_steps=0",
]


def _tokenizer(folder, out, seed=0):
    args = [
        "train",
        "tokenizer",
        "--data",
        str(folder),
        "--out",
        str(out),
        *TINY_TOKENIZER,
        "train.max_steps=2",
        f"train.seed={seed}",
    ]
    assert main(args) == 0
    return out


@pytest.fixture(scope="module")
def tokenizer_run(tiny_folder, tmp_path_factory):  # noqa: F811
    return _tokenizer(tiny_folder, tmp_path_factory.mktemp("tok") / "run")


@pytest.mark.parametrize("stage", ["generator", "ar", "length"])
def test_stages_train_and_record_their_parents(stage, tiny_folder, tokenizer_run, tmp_path):  # noqa: F811
    overrides = SMALL if stage != "length" else [o for o in SMALL if not o.startswith("model.")]
    out = tmp_path / stage
    args = [
        "train",
        stage,
        "--tokenizer",
        str(tokenizer_run),
        "--data",
        str(tiny_folder),
        "--out",
        str(out),
        f"text.cache_dir={tmp_path / 'cache'}",
        *overrides,
    ]
    assert main(args) == 0
    ckpt = load_checkpoint(out / "last", stage=stage)
    # the stage loads the run the way load_checkpoint resolves it (best/, else last/)
    assert ckpt.meta["parents"]["tokenizer"]["sha256"] == load_checkpoint(tokenizer_run).sha256
    assert ckpt.meta["parents"]["text_encoder"]["name"] == "minilm"
    metrics = ckpt.meta["metrics"]
    assert "val/ce" in metrics and ("val/acc" in metrics)
    tok = load_tokenizer(tokenizer_run)
    model = load_generator(out, tokenizer=tok, text_encoder=load_text_encoder("minilm"))
    if stage == "generator":
        cond = torch.zeros(2, 384)
        tokens = model.generate(
            cond, torch.tensor([40, 60]), steps=4, generator=torch.Generator().manual_seed(0)
        )
        assert tokens.shape == (2, tok.config.num_tokens)
        assert int(tokens.max()) < tok.config.num_codes
        decoded = tok.decode_tokens(tokens, torch.tensor([40, 60]))
        assert decoded.shape == (2, 60, 263)


@pytest.mark.parametrize("stage", ["generator", "ar"])
def test_cross_attention_to_word_features_trains_and_generates(
    stage, tiny_folder, tokenizer_run, tmp_path
):  # noqa: F811
    """model.cross_attention=true: the stage caches per-word features, the model reads them in
    training, and the pipeline passes them at generation (the words change the tokens)."""
    from dcmotion.pipelines import TextToMotion

    out = tmp_path / stage
    args = [
        "train",
        stage,
        "--tokenizer",
        str(tokenizer_run),
        "--data",
        str(tiny_folder),
        "--out",
        str(out),
        f"text.cache_dir={tmp_path / 'cache'}",
        *SMALL,
        "model.cross_attention=true",
    ]
    assert main(args) == 0
    ckpt = load_checkpoint(out / "last", stage=stage)
    assert ckpt.config["model"]["cross_attention"] is True
    assert ckpt.config["model"]["word_dim"] == load_text_encoder("minilm").token_dim
    assert any("cross" in k or "word" in k for k in ckpt.state_dict), sorted(ckpt.state_dict)[:8]
    pipe = TextToMotion.from_pretrained(out)
    res = pipe(["a person walks forward", "a person walks forward"], [40, 40], seed=0, steps=3)
    assert res.tokens.shape == (2, load_tokenizer(tokenizer_run).config.num_tokens)
    # the same pooled vector with other words must be able to change the logits
    model = pipe.generator
    tokens = torch.as_tensor(res.tokens)
    text = pipe.text_encoder.encode(["a person walks forward", "someone jumps high"])
    cond = text.pooled[:1].expand(2, -1)
    lengths = torch.tensor([40, 40])
    with torch.no_grad():
        if stage == "generator":
            inputs = torch.full_like(tokens, model.config.num_codes)  # all masked
            logits = model._logits(inputs, cond, lengths // 4, text.tokens, text.mask)
        else:
            logits = model._logits(tokens, cond, lengths // 4, text.tokens, text.mask)
    assert not torch.allclose(logits[0], logits[1])


def test_generator_refuses_another_tokenizer(tiny_folder, tokenizer_run, tmp_path):  # noqa: F811
    out = tmp_path / "gen"
    assert (
        main(
            [
                "train",
                "generator",
                "--tokenizer",
                str(tokenizer_run),
                "--data",
                str(tiny_folder),
                "--out",
                str(out),
                f"text.cache_dir={tmp_path / 'cache'}",
                *SMALL,
            ]
        )
        == 0
    )
    other = load_tokenizer(_tokenizer(tiny_folder, tmp_path / "other_tok", seed=5))
    with pytest.raises(CheckpointError, match="trained with tokenizer"):
        load_generator(out, tokenizer=other)


def test_generator_needs_a_tokenizer(tiny_folder, tmp_path):  # noqa: F811
    assert (
        main(
            ["train", "generator", "--data", str(tiny_folder), "--out", str(tmp_path / "g"), *SMALL]
        )
        == 2
    )


@pytest.mark.parametrize("share", [0.0, 0.5, 1.0])
def test_corrupted_structure_still_completes_to_the_clean_latent(tokenizer_run, share):
    """C[y'] + r' / s = z whatever share of the tokens is redrawn; share 0 is teacher forcing
    and share 1 redraws (almost) every token."""
    from dcmotion.diffusion.stage import corrupt_structure

    tok = load_tokenizer(tokenizer_run)
    torch.manual_seed(0)
    x = torch.randn(3, 32, int(tok.normalizer.mean.shape[0]))
    lengths = torch.tensor([32, 28, 24])
    enc = tok.encode(x, lengths)
    s = float(tok.residual_scale)
    std = 0.7  # an arbitrary target_std: x0 = r / std, one latent unit = s / std
    x0 = tok.residual(enc) / std
    structure, x0_new = corrupt_structure(
        tok, enc, x0, s / std, share, torch.Generator().manual_seed(1)
    )
    torch.testing.assert_close(structure + x0_new * std / s, enc.latent, atol=1e-4, rtol=1e-4)
    changed = (structure - tok.structure(enc)).abs().amax(-1) > 0
    if share == 0.0:
        assert not changed.any()
    else:
        assert 0.2 * share < changed.float().mean() <= share + 0.2


def test_structure_noise_out_of_range_is_refused(tiny_folder, tokenizer_run, tmp_path, capsys):  # noqa: F811
    args = ["train", "diffusion", "--tokenizer", str(tokenizer_run), "--data", str(tiny_folder)]
    args += ["--out", str(tmp_path / "d"), *SMALL, "structure_noise=1.5"]
    assert main(args) != 0
    assert "structure_noise must be in [0, 1], got 1.5" in capsys.readouterr().err
    assert not (tmp_path / "d").exists()


@pytest.fixture(scope="module")
def generator_run(tiny_folder, tokenizer_run, tmp_path_factory):  # noqa: F811
    out = tmp_path_factory.mktemp("gen") / "run"
    args = ["train", "generator", "--tokenizer", str(tokenizer_run), "--data", str(tiny_folder)]
    assert main([*args, "--out", str(out), *SMALL]) == 0
    return out


def test_generated_structure_redraws_masked_tokens_and_completes_to_the_clean_latent(
    tokenizer_run, generator_run
):
    """The generator's tokens replace the true ones only where it masked them, and the
    restructured target still decodes to z: C[y'] + r' / s = z."""
    from dcmotion.diffusion.stage import generated_tokens, restructure

    tok = load_tokenizer(tokenizer_run)
    gen = load_generator(generator_run, tokenizer=tok, text_encoder=load_text_encoder("minilm"))
    torch.manual_seed(0)
    x = torch.randn(6, 32, int(tok.normalizer.mean.shape[0]))
    lengths = torch.tensor([32, 28, 24, 32, 28, 24])
    enc = tok.encode(x, lengths)
    tokens = enc.tokens
    cond = torch.randn(6, 384)
    g = torch.Generator().manual_seed(3)
    redrawn = generated_tokens(gen, tokens, cond, lengths, g)
    inputs, masked = gen.mask_tokens(tokens, torch.Generator().manual_seed(3))
    assert redrawn.shape == tokens.shape and redrawn.dtype == tokens.dtype
    assert torch.equal(redrawn[~masked], tokens[~masked])  # unmasked positions are kept
    assert (redrawn[masked] != tokens[masked]).any()  # a tiny generator gets some wrong
    assert int(redrawn.max()) < tok.config.num_codes  # never [MASK]
    s, std = float(tok.residual_scale), 0.7
    structure, x0 = restructure(tok, enc, tok.residual(enc) / std, s / std, redrawn)
    torch.testing.assert_close(structure + x0 * std / s, enc.latent, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(structure, tok.prototype(redrawn))


def _train_on_generated_structure(folder, tokenizer_run, generator_run, share, tmp_path, extra=()):
    """A tiny diffusion trained with generated_structure=share (and the overrides extra);
    returns its last checkpoint."""
    out = tmp_path / "d"
    args = ["train", "diffusion", "--tokenizer", str(tokenizer_run), "--data", str(folder)]
    small = [o if o != "model.num_layers=2" else "model.num_layers=3" for o in SMALL]
    args += ["--generator", str(generator_run), "--out", str(out), *small]
    args += [f"text.cache_dir={tmp_path / 'cache'}", f"generated_structure={share}", *extra]
    assert main(args) == 0
    return load_checkpoint(out / "last", stage="diffusion")


def test_diffusion_trains_on_generated_structure(
    tiny_folder, tokenizer_run, generator_run, tmp_path
):  # noqa: F811
    ckpt = _train_on_generated_structure(tiny_folder, tokenizer_run, generator_run, 0.5, tmp_path)
    assert ckpt.config["generated_structure"] == 0.5
    assert ckpt.meta["parents"]["generator"]["sha256"] == load_checkpoint(generator_run).sha256
    assert torch.isfinite(torch.tensor(ckpt.meta["metrics"]["val/loss"]))


@pytest.fixture(scope="module")
def cross_generator_run(tiny_folder, tokenizer_run, tmp_path_factory):  # noqa: F811
    out = tmp_path_factory.mktemp("xgen") / "run"
    args = ["train", "generator", "--tokenizer", str(tokenizer_run), "--data", str(tiny_folder)]
    assert main([*args, "--out", str(out), *SMALL, "model.cross_attention=true"]) == 0
    return out


def test_generated_tokens_of_a_cross_attention_generator_read_the_words(
    tokenizer_run, cross_generator_run
):
    """The per-word features reach the generator's logits (other words with the same pooled
    sentence give another distribution), and unmasked positions keep their true token."""
    from dcmotion.diffusion.stage import generated_tokens

    tok = load_tokenizer(tokenizer_run)
    encoder = load_text_encoder("minilm")
    gen = load_generator(cross_generator_run, tokenizer=tok, text_encoder=encoder)
    torch.manual_seed(0)
    x = torch.randn(2, 32, int(tok.normalizer.mean.shape[0]))
    lengths = torch.tensor([32, 32])
    tokens = tok.encode(x, lengths).tokens
    text = encoder.encode(["a person walks forward", "someone jumps high and spins around"])
    cond = text.pooled[:1].expand(2, -1)
    seen = []
    logits = gen.logits

    def spy(*args, **kwargs):
        out = logits(*args, **kwargs)
        seen.append((kwargs.get("words"), out))
        return out

    gen.logits = spy
    for first in (0, 1):  # each sentence's words for both rows
        words, mask = text.tokens[first : first + 1], text.mask[first : first + 1]
        drawn = generated_tokens(
            gen,
            tokens,
            cond,
            lengths,
            torch.Generator().manual_seed(3),
            words.expand(2, -1, -1),
            mask.expand(2, -1),
        )
        _, masked = gen.mask_tokens(tokens, torch.Generator().manual_seed(3))
        assert torch.equal(drawn[~masked], tokens[~masked])
    assert all(words is not None for words, _ in seen)
    assert not torch.allclose(seen[0][1], seen[1][1])  # same masks, other words


def test_diffusion_trains_on_a_cross_attention_generators_structure(
    tiny_folder, tokenizer_run, cross_generator_run, tmp_path
):  # noqa: F811
    """The stage caches per-word features for the generator (the denoiser reads the pooled
    sentence only) and trains on the tokens its sampler fills in."""
    ckpt = _train_on_generated_structure(
        tiny_folder,
        tokenizer_run,
        cross_generator_run,
        1.0,
        tmp_path,
        ["generated_structure_steps=2", "generated_structure_guidance=2"],
    )
    assert ckpt.config["generated_structure"] == 1.0
    assert ckpt.config["generated_structure_steps"] == 2
    assert torch.isfinite(torch.tensor(ckpt.meta["metrics"]["val/loss"]))
    indexes = sorted((tmp_path / "cache").rglob("index.json"))
    assert indexes, sorted((tmp_path / "cache").rglob("*"))
    shards = json.loads(indexes[0].read_text())["shards"]
    assert shards and all(info["tokens"] for info in shards.values())  # words were cached


def test_generated_tokens_by_the_sampler_keep_the_unmasked_tokens(
    tokenizer_run, cross_generator_run
):
    """With steps >= 1 the generator's own sampler fills exactly the positions its training
    masking picked, the rest stay the clip's tokens; the same seed gives the same tokens, and
    the sampler's choice differs from one pass's draws."""
    from dcmotion.diffusion.stage import generated_tokens

    tok = load_tokenizer(tokenizer_run)
    encoder = load_text_encoder("minilm")
    gen = load_generator(cross_generator_run, tokenizer=tok, text_encoder=encoder)
    torch.manual_seed(1)
    x = torch.randn(4, 32, int(tok.normalizer.mean.shape[0]))
    lengths = torch.tensor([32, 28, 24, 32])
    tokens = tok.encode(x, lengths).tokens
    text = encoder.encode(["a person walks forward"] * 4)

    def draw(steps, seed=5):
        g = torch.Generator().manual_seed(seed)
        return generated_tokens(
            gen, tokens, text.pooled, lengths, g, text.tokens, text.mask, steps=steps
        )

    sampled = draw(3)
    _, masked = gen.mask_tokens(tokens, torch.Generator().manual_seed(5))
    assert torch.equal(sampled[~masked], tokens[~masked])
    assert sampled.dtype == tokens.dtype and 0 <= int(sampled.min())
    assert int(sampled.max()) < tok.config.num_codes  # never [MASK] or FREE
    assert torch.equal(sampled, draw(3))
    assert not torch.equal(sampled, draw(0))


@pytest.mark.parametrize(
    "extra, message",
    [
        (["generated_structure=0.5"], "needs the generator that re-predicts the tokens"),
        (
            ["generated_structure_steps=-1"],
            "generated_structure_steps must be 0 to 100, got -1",
        ),
        (
            ["generated_structure_guidance=nan"],
            "generated_structure_guidance must be in [0, 100], got nan",
        ),
        (["generated_structure=-0.1"], "generated_structure must be in [0, 1], got -0.1"),
        (
            ["generated_structure=0.5", "structure_noise=0.2", "--generator", "G"],
            "set one of them",
        ),
    ],
)
def test_generated_structure_bad_settings_are_refused(
    tiny_folder,
    tokenizer_run,
    tmp_path,
    capsys,
    extra,
    message,  # noqa: F811
):
    args = ["train", "diffusion", "--tokenizer", str(tokenizer_run), "--data", str(tiny_folder)]
    args += ["--out", str(tmp_path / "d"), *SMALL, *extra]
    assert main(args) != 0
    assert message in capsys.readouterr().err
    assert not (tmp_path / "d").exists()


@pytest.fixture(scope="module")
def ar_run(tiny_folder, tokenizer_run, tmp_path_factory):  # noqa: F811
    out = tmp_path_factory.mktemp("ar") / "run"
    args = ["train", "ar", "--tokenizer", str(tokenizer_run), "--data", str(tiny_folder)]
    assert main([*args, "--out", str(out), *SMALL]) == 0
    return out


def test_autoregressive_tokens_come_from_one_guided_teacher_forced_pass(tokenizer_run, ar_run):
    """The AR generator reads the clip's true prefix (tokens[:, :-1]) under the given guidance,
    once; a head rigged to one code gives that code at every position, and a head that copies
    nothing but its bias gives the code the bias picks per call."""
    from dcmotion.diffusion.stage import autoregressive_tokens

    tok = load_tokenizer(tokenizer_run)
    gen = load_generator(ar_run, tokenizer=tok, text_encoder=load_text_encoder("minilm"))
    torch.manual_seed(0)
    x = torch.randn(3, 32, int(tok.normalizer.mean.shape[0]))
    lengths = torch.tensor([32, 28, 24])
    tokens = tok.encode(x, lengths).tokens
    cond = torch.randn(3, 384)
    calls = []
    logits = gen.logits

    def spy(prefix, *args, **kwargs):
        calls.append((prefix.clone(), kwargs.get("guidance")))
        return logits(prefix, *args, **kwargs)

    gen.logits = spy
    drawn = autoregressive_tokens(gen, tokens, cond, lengths, torch.Generator().manual_seed(0))
    assert len(calls) == 1 and torch.equal(calls[0][0], tokens[:, :-1]) and calls[0][1] == 4.0
    assert drawn.shape == tokens.shape and drawn.dtype == torch.long
    assert int(drawn.min()) >= 0 and int(drawn.max()) < tok.config.num_codes
    with torch.no_grad():
        gen.head.weight.zero_()
        gen.head.bias.fill_(-1e4)
        gen.head.bias[5] = 1e4
    rigged = autoregressive_tokens(gen, tokens, cond, lengths, guidance=2.0)
    assert (rigged == 5).all()


def test_diffusion_trains_on_an_autoregressive_generators_structure(
    tiny_folder, tokenizer_run, ar_run, tmp_path, capsys
):  # noqa: F811
    ckpt = _train_on_generated_structure(tiny_folder, tokenizer_run, ar_run, 1.0, tmp_path)
    assert ckpt.meta["parents"]["generator"]["sha256"] == load_checkpoint(ar_run).sha256
    assert torch.isfinite(torch.tensor(ckpt.meta["metrics"]["val/loss"]))
    args = ["train", "diffusion", "--tokenizer", str(tokenizer_run), "--data", str(tiny_folder)]
    small = [o if o != "model.num_layers=2" else "model.num_layers=3" for o in SMALL]
    args += ["--generator", str(ar_run), "--out", str(tmp_path / "s"), *small]
    args += ["generated_structure=1", "generated_structure_steps=2"]
    assert main(args) != 0
    assert not (tmp_path / "s").exists()
    err = capsys.readouterr().err
    assert "generated_structure_steps=2 needs a masked generator" in err
    assert "AutoregressiveGenerator" in err


def test_refit_decoder_keeps_the_codes_and_the_stages_trained_on_them(
    tiny_folder,
    tokenizer_run,
    tmp_path,
    capsys,  # noqa: F811
):
    from dcmotion.pipelines import TextToMotion

    refit = tmp_path / "refit"
    args = ["train", "tokenizer", "--data", str(tiny_folder), "--out", str(refit)]
    common = [*TINY_TOKENIZER, "train.max_steps=3", f"refit_decoder={tokenizer_run}"]
    assert main([*args, *common, "model.bone_weight=1", "train.lr=1e-2"]) == 0
    parent, child = load_tokenizer(tokenizer_run), load_tokenizer(refit)
    before, after = parent.state_dict(), child.state_dict()
    for key in before:
        same = torch.equal(before[key], after[key])
        if key.startswith(("encoder.", "quantizer.", "residual_scale", "norm_")):
            assert same, key  # the codes and what they mean are the parent's
    assert any(not torch.equal(before[k], after[k]) for k in before if k.startswith("decoder."))
    assert load_checkpoint(refit).extra["codes_sha256"] == [parent.checkpoint.sha256]

    # a generator trained on the parent's tokens loads with the refit decoder, also once bundled
    gen = tmp_path / "gen"
    train_gen = ["train", "ar", "--tokenizer", str(tokenizer_run), "--data", str(tiny_folder)]
    assert main([*train_gen, "--out", str(gen), f"text.cache_dir={tmp_path / 'c'}", *SMALL]) == 0
    pipe = TextToMotion.from_checkpoints(refit, generator=gen)
    folder = pipe.save_pretrained(tmp_path / "bundle")
    again = TextToMotion.from_pretrained(folder)
    bundled = again.tokenizer.state_dict()
    assert all(torch.equal(bundled[k], after[k]) for k in after)
    card = (folder / "README.md").read_text()
    assert "trained its decoder alone" in card and parent.checkpoint.sha256[:16] in card

    # a refit of the refit, bundled in float16 with the stages of that float16 bundle, loads
    # (the bundle recorded the hash its generator was trained with)
    def tokenizer(out, *overrides):
        train = ["train", "tokenizer", "--data", str(tiny_folder), "--out", str(out)]
        assert main([*train, *TINY_TOKENIZER, *overrides]) == 0

    def bundle(model, tok, out):
        return main(["bundle", "--model", str(model), "--tokenizer", str(tok), "--out", str(out)])

    refit2, half1 = tmp_path / "refit2", tmp_path / "half1"
    tokenizer(refit2, "train.max_steps=2", f"refit_decoder={refit}")
    assert main(["bundle", "--model", str(folder), "--out", str(half1), "--half"]) == 0
    assert bundle(half1, refit2, tmp_path / "half2") == 0
    TextToMotion.from_pretrained(tmp_path / "half2")(["a person walks"], [24], seed=0)
    # a tokenizer the generator's codes did not come from is refused before anything is written
    other = tmp_path / "other"
    tokenizer(other, "train.max_steps=1", "train.seed=7")
    capsys.readouterr()
    assert bundle(half1, other, tmp_path / "b3") != 0
    err = capsys.readouterr().err
    assert "was trained with tokenizer" in err and str(other) in err
    assert not (tmp_path / "b3").exists()

    # another architecture is refused, naming the field, and writes no run
    bad = tmp_path / "bad"
    bad_args = ["train", "tokenizer", "--data", str(tiny_folder), "--out", str(bad)]
    assert main([*bad_args, *common, "model.ff_size=64"]) != 0
    assert "model.ff_size is 32" in capsys.readouterr().err
    assert not (bad / "last").exists()
