"""The structural token generators and the length estimator: what they promise.

Schedule counts with known values; masked generation (nothing masked after S steps, kept tokens
stay, guidance 1 is the conditional model, seeds, editing); the training loss sees only masked
positions; condition dropout gives the null condition; the autoregressive baseline is causal;
length classes and the +-8-frame accuracy; tiny models memorise tiny datasets; bad input.
All models are tiny so that the file runs in a few seconds on a CPU.
"""

from __future__ import annotations

import math

import pytest
import torch

from dcmotion.generators import (
    FREE,
    AutoregressiveGenerator,
    AutoregressiveGeneratorConfig,
    LengthEstimator,
    LengthEstimatorConfig,
    MaskedGeneratorConfig,
    MaskedStructuralGenerator,
    class_to_frames,
    drop_condition,
    frames_to_class,
    length_accuracy,
    masked_counts,
    masking_ratio,
    momask_remask_counts,
    sample_logits,
    top_k_filter,
)

pytestmark = pytest.mark.usefixtures("one_thread")

K, N, C = 16, 16, 8  # codes, tokens, text vector size of the tiny models
SIZES = dict(
    num_codes=K,
    num_tokens=N,
    cond_dim=C,
    d_model=32,
    num_layers=2,
    num_heads=2,
    ff_size=64,
    dropout=0.0,
)


def seeded(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def masked_model(**overrides) -> MaskedStructuralGenerator:
    torch.manual_seed(0)
    return MaskedStructuralGenerator(MaskedGeneratorConfig(**{**SIZES, **overrides}))


def ar_model(**overrides) -> AutoregressiveGenerator:
    torch.manual_seed(0)
    return AutoregressiveGenerator(AutoregressiveGeneratorConfig(**{**SIZES, **overrides}))


def batch(size: int = 4, seed: int = 0):
    """A fixed tiny dataset: tokens (B, N), text vectors (B, C), lengths (B,) frames."""
    g = seeded(seed)
    tokens = torch.randint(0, K, (size, N), generator=g)
    cond = torch.randn(size, C, generator=g)
    lengths = torch.tensor([20, 64, 120, 196, 40, 100, 160, 88][:size])
    return tokens, cond, lengths


def count_passes(model) -> list[int]:
    """Record the batch size of every network pass of `model` (a forward pre-hook)."""
    sizes: list[int] = []
    model.transformer.register_forward_pre_hook(lambda mod, args: sizes.append(args[0].shape[0]))
    return sizes


# --------------------------------------------------------------------------------------------
# The schedule
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("n", "schedule", "expected"),
    [
        (16, "cos2", [16, 14, 13, 10, 8, 6, 3, 2, 0, 0]),
        (49, "cos2", [48, 44, 39, 32, 25, 17, 10, 5, 1, 0]),
        (16, "cos", [16, 15, 14, 13, 11, 9, 7, 5, 3, 0]),
        (49, "cos", [48, 47, 44, 40, 35, 29, 22, 15, 8, 0]),
    ],
)
def test_masked_counts_after_each_of_ten_steps(n, schedule, expected):
    # round(n * gamma((t + 1) / 10)) for t = 0..9: e.g. cos2 at t = 4 is n / 2 (gamma(1/2) = 1/2)
    assert masked_counts(n, 10, schedule) == expected


def test_momask_counts_are_ours_for_one_step_fewer_plus_a_last_single_token():
    # MoMask re-masks round(cos(pi t / 2) L) BEFORE predicting, at t = linspace(0, 1, S), min 1
    momask = momask_remask_counts(49, 10)
    assert momask == [49, 48, 46, 42, 38, 31, 25, 17, 9, 1]
    assert momask == [49] + masked_counts(49, 9, "cos")[:-1] + [1]


def test_masking_ratio_runs_from_one_to_zero_and_agrees_on_tensors():
    x = torch.linspace(0, 1, 11, dtype=torch.float64)
    for schedule in ("cos2", "cos"):
        values = masking_ratio(x, schedule)
        assert values[0] == 1.0 and abs(float(values[-1])) < 1e-12
        assert bool((values[1:] <= values[:-1]).all())
        assert math.isclose(float(values[3]), masking_ratio(0.3, schedule), rel_tol=1e-12)
    assert masking_ratio(0.5, "cos2") == pytest.approx(0.5)
    with pytest.raises(ValueError, match="schedule"):
        masking_ratio(0.5, "linear")


# --------------------------------------------------------------------------------------------
# Sampling
# --------------------------------------------------------------------------------------------


def test_sampling_top_k_temperature_zero_and_confidence():
    logits = torch.tensor([[0.0, 3.0, 1.0, 2.0]])
    assert torch.isinf(top_k_filter(logits, 2)).tolist() == [[True, False, True, False]]
    ids, confidence = sample_logits(logits, temperature=0)
    assert ids.tolist() == [1]
    # confidence is the probability under the unfiltered softmax
    assert float(confidence) == pytest.approx(float(logits.softmax(-1)[0, 1]))
    drawn = sample_logits(logits.expand(4000, 4), 1.0, topk=2, generator=seeded(0))[0]
    assert set(drawn.tolist()) == {1, 3}  # never a filtered id
    share = float((drawn == 1).float().mean())  # softmax([3, 2])[0] = 0.731
    assert share == pytest.approx(1 / (1 + math.exp(-1)), abs=0.03)


# --------------------------------------------------------------------------------------------
# Masked generation
# --------------------------------------------------------------------------------------------


def test_generation_follows_the_schedule_and_fixed_tokens_stay_fixed():
    model = masked_model()
    _, cond, lengths = batch()
    tokens, history = model.generate(
        cond, lengths, steps=10, schedule="cos2", generator=seeded(0), return_history=True
    )
    assert tokens.shape == (4, N) and history.shape == (4, 10, N)
    assert bool(((tokens >= 0) & (tokens < K)).all())  # nothing masked after S steps
    still_masked = (history == FREE).sum(dim=2)  # (B, S)
    assert still_masked.tolist() == [masked_counts(N, 10, "cos2")] * 4
    for t in range(10):  # once fixed, a token keeps its value until the end
        known = history[:, t] != FREE
        assert torch.equal(history[:, t][known], tokens[known])


def test_guidance_one_is_the_conditional_model_without_an_unconditional_pass():
    model = masked_model()
    _, cond, lengths = batch()
    inputs = torch.full((4, N), model.mask_id)
    sizes = count_passes(model)
    conditional = model.logits(inputs, cond, lengths)
    assert torch.equal(model.logits(inputs, cond, lengths, guidance=1.0), conditional)
    unconditional = model.logits(inputs, torch.zeros_like(cond), lengths)
    guided = model.logits(inputs, cond, lengths, guidance=3.0)
    assert torch.allclose(guided, unconditional + 3.0 * (conditional - unconditional), atol=1e-5)
    assert sizes == [4, 4, 4, 8]  # only the guided call ran the doubled batch
    sizes.clear()
    model.generate(cond, lengths, steps=10, guidance=1.0, generator=seeded(0))
    # one pass per step that fixes a token: cos2 with N = 16, S = 10 fixes none at steps 0 and 9
    assert sizes == [4] * 8


def test_same_seed_same_tokens_other_seed_other_tokens():
    model = masked_model()
    _, cond, lengths = batch()
    first = model.generate(cond, lengths, guidance=2.0, generator=seeded(1))
    again = model.generate(cond, lengths, guidance=2.0, generator=seeded(1))
    other = model.generate(cond, lengths, guidance=2.0, generator=seeded(2))
    assert torch.equal(first, again)
    assert not torch.equal(first, other)


def test_fixed_tokens_are_kept_and_the_schedule_runs_over_the_free_positions():
    model = masked_model()
    _, cond, lengths = batch(2)
    fixed = torch.full((2, N), FREE)
    fixed[0, :4] = torch.tensor([1, 2, 3, 4])  # edit: keep the first 4 tokens of sample 0
    fixed[1] = 7  # sample 1 is fully given
    tokens, history = model.generate(
        cond, lengths, steps=10, fixed_tokens=fixed, generator=seeded(0), return_history=True
    )
    assert tokens[0, :4].tolist() == [1, 2, 3, 4] and tokens[1].tolist() == [7] * N
    assert (history[0] == FREE).sum(-1).tolist() == masked_counts(N - 4, 10, "cos2")
    assert (history[1] == FREE).sum().item() == 0


def test_generate_restores_training_mode():
    model = masked_model()
    model.train()
    _, cond, lengths = batch(1)
    model.generate(cond, lengths, steps=2, generator=seeded(0))
    assert model.training


# --------------------------------------------------------------------------------------------
# Masked training
# --------------------------------------------------------------------------------------------


def test_loss_counts_only_masked_positions():
    model = masked_model(cond_drop_prob=0.0)
    tokens, cond, lengths = batch()
    seen = []
    mask_tokens = model.mask_tokens
    model.mask_tokens = lambda *a: seen.append(mask_tokens(*a)) or seen[-1]
    loss, metrics = model.loss(tokens, cond, lengths, generator=seeded(3))
    masked = seen[-1][1]
    assert 0 < int(masked.sum()) < masked.numel()

    # the same draw, with the logits at unmasked positions replaced by garbage
    logits = model._logits
    model._logits = lambda *a: logits(*a).masked_fill(~masked[..., None], 1e4)
    garbled, _ = model.loss(tokens, cond, lengths, generator=seeded(3))
    assert torch.equal(seen[-1][1], masked)
    assert float(garbled.detach()) == pytest.approx(float(loss.detach()), rel=1e-6)
    assert metrics["ce"] == pytest.approx(float(loss.detach()))


def test_masking_corrupts_like_bert_and_leaves_the_rest_alone():
    model = masked_model()
    tokens = torch.randint(0, K, (4000, N), generator=seeded(0))
    inputs, masked = model.mask_tokens(tokens, seeded(1))
    assert torch.equal(inputs[~masked], tokens[~masked])
    assert int(masked.sum(dim=1).min()) >= 1  # at least one masked position per sample
    # mean masked fraction under cos2: E[cos^2(pi u / 2)] = 1/2
    assert float(masked.float().mean()) == pytest.approx(0.5, abs=0.02)
    at = inputs[masked]
    mask_share = float((at == model.mask_id).float().mean())
    kept_share = float((at == tokens[masked]).float().mean())
    assert mask_share == pytest.approx(0.9 * 0.88, abs=0.01)
    # kept: 10.8% unchanged plus random ids that hit the true one (10% / K)
    assert kept_share == pytest.approx(0.9 * 0.12 + 0.1 / K, abs=0.01)


def test_condition_dropout_gives_the_null_condition():
    cond = torch.randn(6, C)
    word_mask = torch.ones(6, 3, dtype=torch.bool)
    dropped_cond, dropped_mask, dropped = drop_condition(cond, word_mask, 1.0)
    assert dropped.all() and not dropped_cond.any() and not dropped_mask.any()
    kept_cond, kept_mask, kept = drop_condition(cond, word_mask, 0.0)
    assert not kept.any() and torch.equal(kept_cond, cond) and kept_mask.all()
    some_cond, _, some = drop_condition(cond, None, 0.5, seeded(0))
    assert torch.equal(some_cond[some], torch.zeros_like(cond[some]))
    assert torch.equal(some_cond[~some], cond[~some])

    # a model trained with p = 1 sees the zero vector whatever the text
    model = masked_model(cond_drop_prob=1.0)
    tokens, cond, lengths = batch()
    loss, _ = model.loss(tokens, cond, lengths, generator=seeded(0))
    null, _ = model.loss(tokens, torch.zeros_like(cond), lengths, generator=seeded(0))
    assert float(loss.detach()) == float(null.detach())


def test_cross_attention_reads_words_and_no_words_is_the_null_memory():
    model = masked_model(cross_attention=True, word_dim=5)
    _, cond, lengths = batch(2)
    words = torch.randn(2, 3, 5, generator=seeded(0))
    inputs = torch.full((2, N), model.mask_id)
    with_words = model.logits(inputs, cond, lengths, words=words)
    without = model.logits(inputs, cond, lengths)
    all_masked = model.logits(
        inputs, cond, lengths, words=words, word_mask=torch.zeros(2, 3, dtype=torch.bool)
    )
    assert not torch.allclose(with_words, without)
    assert torch.allclose(all_masked, without, atol=1e-6)


@pytest.mark.parametrize("causal", [False, True])
def test_cross_attention_layers_in_eval_mode_compute_torchs_decoder_layer(causal):
    """Eval mode runs each decoder layer by batch-first matrix products (the generators'
    `_decoder_layer`); with dropout 0 training mode is torch's own layer: the two agree, with
    padded words, causal or not, in float32 and under bfloat16 autocast."""
    model = masked_model(cross_attention=True, word_dim=5, dropout=0.0)
    stack = model.transformer
    g = seeded(1)
    x = torch.randn(3, 7, SIZES["d_model"], generator=g)
    cond = torch.randn(3, C, generator=g)
    units = torch.tensor([10, 20, 30])
    words = torch.randn(3, 4, 5, generator=g)
    word_mask = torch.tensor([[1, 1, 1, 1], [1, 1, 0, 0], [0, 0, 0, 0]], dtype=torch.bool)
    kwargs = dict(causal=causal, words=words, word_mask=word_mask)
    stack.train()
    expected = stack(x, cond, units, **kwargs)
    stack.eval()
    torch.testing.assert_close(stack(x, cond, units, **kwargs), expected, atol=1e-5, rtol=1e-5)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        fast = stack(x, cond, units, **kwargs)
        stack.train()
        slow = stack(x, cond, units, **kwargs)
    torch.testing.assert_close(fast.float(), slow.float(), atol=0.1, rtol=0.05)
    assert (fast.float() - expected).abs().max() < 0.1


@pytest.mark.parametrize("causal", [False, True])
@pytest.mark.parametrize("guidance", [1.0, 3.0])
def test_the_precomputed_word_memory_gives_the_logits_of_the_words(causal, guidance):
    """A sampling loop computes the words' cross-attention keys and values once and adds one
    constant for the rows without words (the null half of guidance); the logits are those of
    the words read at every step, with padded and empty word masks, and without words."""
    from dcmotion.generators.transformer import guided_logits, prepare_condition

    model = masked_model(cross_attention=True, word_dim=5).eval()
    _, cond, lengths = batch(3)
    units = torch.as_tensor(lengths) // 4
    words = torch.randn(3, 4, 5, generator=seeded(2))
    word_mask = torch.tensor([[1, 1, 1, 1], [1, 1, 0, 0], [0, 0, 0, 0]], dtype=torch.bool)
    inputs = torch.randint(0, K + 1, (3, N), generator=seeded(3))

    def direct(x, c, u, w, m, memory):
        assert memory is None
        out = model.transformer(model.token_embedding(x), c, u, causal=causal, words=w, word_mask=m)
        return out

    def cached(x, c, u, w, m, memory):
        assert memory is not None and memory.attending == (3 if w is not None else 0)
        return model.transformer(model.token_embedding(x), c, u, causal=causal, memory=memory)

    for w, m in ((words, word_mask), (None, None)):
        step = prepare_condition(model.transformer, cond, units, w, m, guidance)
        model.train()  # training mode: no memory, the words are read
        slow_step = prepare_condition(model.transformer, cond, units, w, m, guidance)
        model.eval()
        expected = guided_logits(direct, inputs, slow_step)
        torch.testing.assert_close(guided_logits(cached, inputs, step), expected)
    with pytest.raises(ValueError, match="eval mode"):
        model.train()
        model.transformer(model.token_embedding(inputs), cond, units, memory=step.memory)


def test_plain_attention_is_scaled_dot_product_attention():
    """The bfloat16 path's attention (three ops, softmax in float32) computes torch's fused
    one: checked in float32 with a key mask, causal, and both."""
    from dcmotion.generators.transformer import _plain_attention

    g = seeded(4)
    q, k, v = (torch.randn(2, 3, 6, 8, generator=g) for _ in range(3))
    keep = torch.tensor([[1, 1, 1, 0, 1, 0], [1] * 6], dtype=torch.bool)[:, None, None, :]
    F = torch.nn.functional
    for mask, causal in ((None, False), (keep, False), (None, True)):
        expected = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, is_causal=causal)
        torch.testing.assert_close(_plain_attention(q, k, v, mask, causal), expected)
    both = keep & torch.ones(6, 6, dtype=torch.bool).tril()
    expected = F.scaled_dot_product_attention(q, k, v, attn_mask=both)
    torch.testing.assert_close(_plain_attention(q, k, v, keep, True), expected)


def train(model, tokens, cond, lengths, steps: int, lr: float = 3e-3) -> None:
    optimizer = torch.optim.AdamW(model.parameters(), lr=lr)
    for _ in range(steps):
        loss, _ = model.loss(tokens, cond, lengths)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()


def test_a_tiny_masked_generator_memorises_a_tiny_dataset():
    torch.manual_seed(0)
    model = masked_model(cond_drop_prob=0.0)
    tokens, cond, lengths = batch(8)
    train(model, tokens, cond, lengths, steps=200)
    model.eval()
    _, metrics = model.loss(tokens, cond, lengths, generator=seeded(0))
    assert metrics["acc"] > 0.95
    generated = model.generate(cond, lengths, steps=10, guidance=1.0, temperature=0)
    assert float((generated == tokens).float().mean()) > 0.95


# --------------------------------------------------------------------------------------------
# Autoregressive baseline
# --------------------------------------------------------------------------------------------


def test_autoregressive_logits_are_causal():
    model = ar_model()
    tokens, cond, lengths = batch(2)
    logits = model.logits(tokens[:, :-1], cond, lengths)
    assert logits.shape == (2, N, K)
    changed = tokens[:, :-1].clone()
    changed[:, 5] = (changed[:, 5] + 1) % K  # y_6
    other = model.logits(changed, cond, lengths)
    # outputs 0..5 predict y_1..y_6 from y_1..y_5 only
    assert torch.allclose(other[:, :6], logits[:, :6], atol=1e-6)
    assert not torch.allclose(other[:, 6:], logits[:, 6:])


def test_autoregressive_generation_is_left_to_right_and_seeded():
    model = ar_model()
    _, cond, lengths = batch(3)
    first = model.generate(cond, lengths, generator=seeded(0))
    assert torch.equal(first, model.generate(cond, lengths, generator=seeded(0)))
    assert not torch.equal(first, model.generate(cond, lengths, generator=seeded(1)))

    # from token 10 on, the head is forced to say 0: the earlier tokens do not change
    calls = []

    def forced(module, args, out):
        calls.append(1)
        return out.index_fill(-1, torch.tensor([0]), 1e4) if len(calls) >= 10 else out

    model.head.register_forward_hook(forced)
    late = model.generate(cond, lengths, generator=seeded(0))
    assert len(calls) == N  # one head pass per token
    assert torch.equal(late[:, :9], first[:, :9])
    assert late[:, 9:].eq(0).all()


def test_autoregressive_guidance_one_runs_no_unconditional_pass():
    model = ar_model()
    _, cond, lengths = batch(2)
    sizes: list[int] = []
    model.head.register_forward_pre_hook(lambda mod, args: sizes.append(args[0].shape[0]))
    model.generate(cond, lengths, guidance=1.0, generator=seeded(0))
    assert sizes == [2] * N
    sizes.clear()
    model.generate(cond, lengths, guidance=2.5, generator=seeded(0))
    assert sizes == [4] * N


@pytest.mark.parametrize("cross_attention", [False, True])
def test_the_key_value_cache_gives_the_causal_forward_pass(cross_attention):
    """Decoding with a key/value cache (`ConditionalTransformer.extend`): the prefix and then
    blocks of 1 and 3 tokens give the rows of one causal pass over the whole sequence, with
    and without cross-attention to padded words, in float32 and under bfloat16 autocast."""
    from dcmotion.generators.transformer import KeyValueCache

    extra = dict(cross_attention=True, word_dim=5) if cross_attention else {}
    model = ar_model(**extra).eval()
    stack = model.transformer
    g = seeded(5)
    x = torch.randn(3, N, SIZES["d_model"], generator=g)
    cond = torch.randn(3, C, generator=g)
    units = torch.tensor([10, 20, 30])
    words, word_mask, memory = None, None, None
    if cross_attention:
        words = torch.randn(3, 4, 5, generator=g)
        word_mask = torch.tensor([[1, 1, 1, 1], [1, 1, 0, 0], [0, 0, 0, 0]], dtype=torch.bool)
        memory = stack.word_memory(words, word_mask, 3)
    blocks = [2, 1, 3, 1, N - 7]  # tokens per call after the first

    def incremental():
        cache = KeyValueCache(capacity=2 + N)
        out = [stack.extend(x[:, :0], cache, cond=cond, units=units, memory=memory)]
        start = 0
        for size in blocks:
            out.append(stack.extend(x[:, start : start + size], cache, memory=memory))
            start += size
        assert cache.length == 2 + N
        return torch.cat(out, dim=1)

    expected = stack(x, cond, units, causal=True, words=words, word_mask=word_mask)
    got = incremental()
    assert got.shape == (3, 2 + N, SIZES["d_model"])
    torch.testing.assert_close(got, expected, atol=1e-5, rtol=1e-5)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        fast = incremental().float()
    assert (fast - expected).abs().max() < 0.1

    cache = KeyValueCache(capacity=2 + N)
    with pytest.raises(ValueError, match="needs cond and units"):
        stack.extend(x[:, :1], cache, memory=memory)
    stack.extend(x, cache, cond=cond, units=units, memory=memory)
    with pytest.raises(ValueError, match="exceed N"):
        stack.extend(x[:, :1], cache, memory=memory)
    small = KeyValueCache(capacity=3)
    with pytest.raises(ValueError, match="0 of 3 positions; 4 more do not fit"):
        stack.extend(x[:, :2], small, cond=cond, units=units, memory=memory)
    assert small.length == 0
    filled = KeyValueCache(capacity=2 + N)
    stack.extend(x[:, :1], filled, cond=cond, units=units, memory=memory)
    with pytest.raises(ValueError, match="holds 3 rows"):
        stack.extend(x[:2, 1:2], filled, memory=memory)
    stack.train()
    with pytest.raises(ValueError, match="eval mode"):
        stack.extend(x[:, :1], KeyValueCache(capacity=2 + N), cond=cond, units=units, memory=memory)


@pytest.mark.parametrize("guidance", [1.0, 2.5])
@pytest.mark.parametrize("cross_attention", [False, True])
def test_cached_generation_draws_what_the_full_prefix_logits_draw(guidance, cross_attention):
    """`generate` (a key/value cache) draws, with the same per-sample generators, the tokens a
    loop over `logits(prefix)` (the whole prefix recomputed each step) draws: the cache is
    an implementation detail, not a different sampler."""
    extra = dict(cross_attention=True, word_dim=5) if cross_attention else {}
    model = ar_model(**extra).eval()
    _, cond, lengths = batch(3)
    words = torch.randn(3, 4, 5, generator=seeded(6)) if cross_attention else None
    word_mask = torch.tensor([[1, 1, 1, 1], [1, 1, 0, 0], [1, 0, 0, 0]], dtype=torch.bool)
    kwargs = dict(words=words, word_mask=word_mask if cross_attention else None)
    generators = [seeded(10 + b) for b in range(3)]
    got = model.generate(cond, lengths, guidance=guidance, generator=generators, **kwargs)
    generators = [seeded(10 + b) for b in range(3)]
    tokens = torch.empty(3, 0, dtype=torch.long)
    for _ in range(N):
        logits = model.logits(tokens, cond, lengths, guidance=guidance, **kwargs)[:, -1]
        ids, _ = sample_logits(logits, 1.0, None, generators)
        tokens = torch.cat([tokens, ids[:, None]], dim=1)
    assert torch.equal(got, tokens)
    # sampled under inference mode, returned as an ordinary tensor a training step may embed
    assert not got.is_inference()
    model.train()
    model.loss(got, cond, lengths, **kwargs)[0].backward()


def test_fixed_shape_steps_give_the_rows_of_the_causal_pass():
    """`ConditionalTransformer.step_fixed` (the step `compiled=True` compiles), run eagerly one
    position at a time over preallocated keys and values, gives the rows of one causal pass:
    the text and length tokens, then each token embedding with its learned position."""
    model = ar_model().eval()
    stack = model.transformer
    g = seeded(7)
    x = torch.randn(3, N, SIZES["d_model"], generator=g)
    cond, units = torch.randn(3, C, generator=g), torch.tensor([10, 20, 30])
    heads, dim = SIZES["num_heads"], SIZES["d_model"]
    shape = (3, heads, 2 + N, dim // heads)
    # positions not yet written hold garbage that the mask must weigh 0 (zeros in generate)
    keys = [torch.full(shape, 1e6) for _ in stack.layers]
    values = [torch.full(shape, 1e6) for _ in stack.layers]
    inputs = torch.cat([stack._prefix(cond, units), x + stack.position], dim=1)
    with torch.inference_mode():
        rows = [
            stack.step_fixed(inputs[:, p : p + 1], torch.tensor([p]), keys, values)
            for p in range(2 + N)
        ]
        expected = stack(x, cond, units, causal=True)
    torch.testing.assert_close(torch.cat(rows, dim=1), expected, atol=1e-5, rtol=1e-5)
    stack.train()
    with pytest.raises(ValueError, match="eval mode"):
        stack.step_fixed(inputs[:, :1], torch.tensor([0]), keys, values)


def _has_cxx() -> bool:
    import shutil

    return any(shutil.which(c) for c in ("g++", "c++", "clang++"))


@pytest.mark.skipif(
    not _has_cxx(), reason="torch.compile (inductor) needs a C++ compiler: none on PATH"
)
def test_compiled_steps_draw_the_uncompiled_tokens_and_batch_like_single():
    """`generate(compiled=True)`: the token steps as one graph compiled by torch.compile draw
    what the uncompiled key/value-cache steps draw (this tiny model's logits agree to
    rounding), again on a second call, and a batch draws what each prompt draws alone. With
    int8 weights (what compiling is for: `--precision int8` at batch 1) where torch has the
    kernel, else float32; one compilation per batch size, about 20 s each."""
    from dcmotion.int8 import int8_available, int8_copy

    model = ar_model().eval()
    if int8_available():
        model = int8_copy(model)
    _, cond, lengths = batch(2)

    def draw(rows, compiled):
        gens = [seeded(20 + b) for b in rows]
        return model.generate(
            cond[rows], lengths[rows], guidance=2.5, generator=gens, compiled=compiled
        )

    eager = draw([0, 1], False)
    compiled = draw([0, 1], True)
    assert torch.equal(compiled, eager)
    assert torch.equal(draw([0, 1], True), compiled)
    assert torch.equal(torch.cat([draw([0], True), draw([1], True)]), compiled)
    # other guidance and temperature values are inputs of the same graph, not new graphs
    from torch._dynamo.utils import counters

    graphs = counters["stats"]["unique_graphs"]
    gens = [seeded(30)]
    other = model.generate(
        cond[:1], lengths[:1], guidance=4.0, temperature=0.8, generator=gens, compiled=True
    )
    assert counters["stats"]["unique_graphs"] == graphs
    gens = [seeded(30)]
    assert torch.equal(
        other, model.generate(cond[:1], lengths[:1], guidance=4.0, temperature=0.8, generator=gens)
    )


@pytest.mark.skipif(
    not _has_cxx(), reason="torch.compile (inductor) needs a C++ compiler: none on PATH"
)
def test_a_generator_that_sampled_compiled_steps_can_be_freed():
    """The compiled step keeps no generator alive: once the caller drops it, it is freed."""
    import gc
    import weakref

    model = ar_model().eval()
    _, cond, lengths = batch(1)
    model.generate(cond, lengths, guidance=2.0, generator=[seeded(1)], compiled=True)
    ref = weakref.ref(model)
    del model
    gc.collect()
    assert ref() is None


def test_compiled_steps_name_a_failed_compilation_and_refuse_cross_attention(monkeypatch):
    """Where torch.compile cannot build the step (no C++ compiler, ...), generate raises a
    RuntimeError that says so; cross-attention models are refused before compiling."""
    import dcmotion.generators.autoregressive as ar

    def no_compiler(fn, **kwargs):
        def fails(*args):
            raise RuntimeError("InvalidCxxCompiler: No working C++ compiler found")

        return fails

    monkeypatch.setattr(ar.torch, "compile", no_compiler)
    monkeypatch.setattr(ar, "_compiled_draw", None)  # compiled again, by the patched compile
    _, cond, lengths = batch(1)
    failed = "compiling the token steps with torch.compile failed.*C\\+\\+ compiler"
    with pytest.raises(RuntimeError, match=failed):
        ar_model().generate(cond, lengths, compiled=True)

    class FailOnRecompileLimitHit(Exception):  # torch._dynamo's, raised under fullgraph=True
        pass

    def limit(fn, **kwargs):
        def fails(*args):
            raise FailOnRecompileLimitHit("Hard failure due to fullgraph=True")

        return fails

    monkeypatch.setattr(ar.torch, "compile", limit)
    monkeypatch.setattr(ar, "_compiled_draw", None)
    with pytest.raises(RuntimeError, match="limit of 64 graphs of the step is reached"):
        ar_model().generate(cond, lengths, compiled=True)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        with pytest.raises(ValueError, match="not autocast"):
            ar_model().generate(cond, lengths, compiled=True)
    words = torch.randn(1, 4, 5)
    with pytest.raises(ValueError, match="without cross-attention"):
        ar_model(cross_attention=True, word_dim=5).generate(
            cond, lengths, words=words, compiled=True
        )


def test_a_tiny_autoregressive_generator_memorises_a_tiny_dataset():
    model = ar_model(cond_drop_prob=0.0, pkeep=1.0)
    tokens, cond, lengths = batch(8)
    train(model, tokens, cond, lengths, steps=150)
    model.eval()
    _, metrics = model.loss(tokens, cond, lengths)
    assert metrics["acc"] > 0.95
    generated = model.generate(cond, lengths, temperature=0)
    assert float((generated == tokens).float().mean()) > 0.95


# --------------------------------------------------------------------------------------------
# Length estimator
# --------------------------------------------------------------------------------------------


def test_length_classes_and_frames():
    frames = torch.tensor([4, 20, 22, 40, 196])
    assert frames_to_class(frames).tolist() == [0, 4, 4, 9, 48]  # 22 frames floor to 5 units
    assert class_to_frames(torch.tensor([0, 4, 9, 48])).tolist() == [4, 20, 40, 196]
    assert LengthEstimator(LengthEstimatorConfig(cond_dim=C)).num_classes == 49


def test_length_accuracy_within_eight_frames():
    pred = torch.tensor([40, 49, 100, 20])
    true = torch.tensor([48, 40, 100, 36])  # off by 8 (counts), 9, 0, 16
    assert length_accuracy(pred, true) == 0.5
    assert length_accuracy(pred, true, tolerance=9) == 0.75


def test_length_estimator_learns_and_never_proposes_a_too_short_length():
    torch.manual_seed(0)
    model = LengthEstimator(LengthEstimatorConfig(cond_dim=C, hidden=(32, 16), dropout=0.0))
    cond = torch.randn(64, C, generator=seeded(0))
    # probabilities before training: the classes below 20 frames are impossible
    drawn = model.predict(cond, generator=seeded(1))
    assert int(drawn.min()) >= 20 and int(drawn.max()) <= 196 and bool((drawn % 4 == 0).all())
    assert torch.equal(drawn, model.predict(cond, generator=seeded(1)))

    _, _, lengths = batch(4)
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-2)
    for _ in range(150):
        loss, metrics = model.loss(cond[:4], lengths)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    assert metrics["acc"] == 1.0 and metrics["acc_8"] == 1.0
    assert model.predict(cond[:4], mode="argmax").tolist() == lengths.tolist()


# --------------------------------------------------------------------------------------------
# Bad input
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("make", [masked_model, ar_model])
def test_bad_lengths_name_the_value(make):
    model = make()
    tokens, cond, _ = batch(2)
    for bad in (16, 200):
        with pytest.raises(ValueError, match=f"length {bad} frames .*\\[20, 196\\]"):
            model.generate(cond, torch.tensor([40, bad]))
        with pytest.raises(ValueError, match=f"length {bad} frames"):
            model.loss(tokens, cond, torch.tensor([bad, 40]))
    with pytest.raises(ValueError, match="integer frames"):
        model.generate(cond, torch.tensor([40.0, 60.0]))
    with pytest.raises(ValueError, match="3 entries for a batch of 2"):
        model.generate(cond, torch.tensor([40, 60, 80]))
    with pytest.raises(ValueError, match="length 8 frames"):
        LengthEstimator(LengthEstimatorConfig(cond_dim=C)).loss(cond, torch.tensor([40, 8]))


@pytest.mark.parametrize("make", [masked_model, ar_model])
def test_bad_tokens_and_condition_are_rejected(make):
    model = make()
    tokens, cond, lengths = batch(2)
    with pytest.raises(ValueError, match=f"id {K}, outside"):
        model.loss(tokens.masked_fill(tokens == tokens[0, 0], K), cond, lengths)
    with pytest.raises(ValueError, match="id -1, outside"):
        model.loss(tokens.masked_fill(tokens == tokens[0, 0], -1), cond, lengths)
    with pytest.raises(ValueError, match=f"N = {N}"):
        model.loss(torch.cat([tokens, tokens[:, :1]], dim=1), cond, lengths)
    with pytest.raises(ValueError, match="cond must be"):
        model.generate(torch.zeros(2, C + 1), lengths)


def test_bad_fixed_tokens_and_steps_are_rejected():
    model = masked_model()
    _, cond, lengths = batch(2)
    with pytest.raises(ValueError, match=f"fixed_tokens holds id {K}"):
        model.generate(cond, lengths, fixed_tokens=torch.full((2, N), K))
    with pytest.raises(ValueError, match="steps"):
        model.generate(cond, lengths, steps=0)
    with pytest.raises(ValueError, match="schedule"):
        model.generate(cond, lengths, schedule="linear")


@pytest.mark.parametrize("config_cls", [MaskedGeneratorConfig, AutoregressiveGeneratorConfig])
@pytest.mark.parametrize("scale", [float("nan"), -0.5, 100.5, float("inf"), True, "4"])
def test_sampling_guidance_outside_its_range_is_refused(config_cls, scale):
    with pytest.raises(ValueError, match=r"token guidance must be a number in \[0, 100\], got"):
        config_cls(**SIZES, sampling_guidance=scale).validate()
    config_cls(**SIZES, sampling_guidance=2.5).validate()  # inside: accepted
