"""The tokenizer backbone: MLD's skip transformer, the motion encoder E and decoder D.

Tiny sizes throughout (D = 32, 2 heads, 3 layers); the paper's sizes are only measured.
"""

from __future__ import annotations

import math
from fractions import Fraction

import pytest
import torch

from dcmotion.tokenizer.backbone import (
    MotionDecoder,
    MotionEncoder,
    SkipTransformerDecoder,
    SkipTransformerEncoder,
    relative_time_embedding,
    smooth_in_time,
    temporal_attention_allowed,
    temporal_memory_allowed,
    temporal_windows,
)

F = 263
SIZES = dict(
    num_tokens=4, d_model=32, num_layers=3, num_heads=2, ff_size=64, dropout=0.1, max_len=24
)
MODES = ("global", "temporal")


def make(cls, mode: str = "global", seed: int = 0, **overrides):
    torch.manual_seed(seed)
    return cls(F, **{**SIZES, "token_mode": mode, **overrides})


def clips(lengths: list[int], width: int | None = None, seed: int = 1) -> torch.Tensor:
    """(B, width, F) random features; frames past each length hold large garbage."""
    gen = torch.Generator().manual_seed(seed)
    width = width or max(lengths)
    x = torch.randn(len(lengths), width, F, generator=gen)
    for b, n in enumerate(lengths):
        x[b, n:] = 1e3
    return x


def prefix_mask(lengths: list[int], width: int) -> torch.Tensor:
    return torch.arange(width)[None, :] < torch.tensor(lengths)[:, None]


# --- shapes and padding ----------------------------------------------------------------------


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("skip", [True, False])
def test_shapes(mode: str, skip: bool) -> None:
    enc, dec = make(MotionEncoder, mode, skip=skip), make(MotionDecoder, mode, skip=skip)
    x = clips([10, 3, 7])
    z = enc(x, torch.tensor([10, 3, 7]))
    assert z.shape == (3, 4, 32)
    assert dec(z, [10, 3, 7]).shape == (3, 10, F)  # T = max(lengths)
    assert dec(z, mask=prefix_mask([10, 3, 7], 15)).shape == (3, 15, F)  # T = mask width
    assert enc(x[:1]).shape == (1, 4, 32)  # neither lengths nor mask: every frame valid


@pytest.mark.parametrize("mode", MODES)
def test_lengths_and_mask_mean_the_same(mode: str) -> None:
    enc, dec = make(MotionEncoder, mode).eval(), make(MotionDecoder, mode).eval()
    x, lengths = clips([9, 4]), [9, 4]
    z = enc(x, lengths)
    torch.testing.assert_close(enc(x, mask=prefix_mask(lengths, 9)), z, rtol=0, atol=0)
    torch.testing.assert_close(
        dec(z, mask=prefix_mask(lengths, 9)), dec(z, lengths), rtol=0, atol=0
    )


@pytest.mark.parametrize("mode", MODES)
def test_decoder_padded_frames_are_exactly_zero(mode: str) -> None:
    dec = make(MotionDecoder, mode).train()  # dropout on: zeros must not depend on it
    y = dec(torch.randn(3, 4, 32), mask=prefix_mask([8, 1, 5], 12))
    assert (y[0, 8:] == 0).all() and (y[1, 1:] == 0).all() and (y[2, 5:] == 0).all()
    assert (y[0, :8] != 0).any(dim=-1).all()


def test_encoder_ignores_whatever_padding_holds() -> None:
    enc = make(MotionEncoder, "temporal").eval()
    x = clips([6, 9])
    garbage = x.clone()
    garbage[0, 6:] = float("nan")
    torch.testing.assert_close(enc(garbage, [6, 9]), enc(x, [6, 9]), rtol=0, atol=0)


# --- padding invariance: a sample's result does not depend on how its batch was padded ---------


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("grad", [True, False], ids=["grad", "no_grad"])
def test_encoder_padding_invariance(mode: str, grad: bool) -> None:
    # no_grad in eval takes torch's fused encoder-layer path, grad the Python one: both hold.
    enc = make(MotionEncoder, mode).eval()
    lengths = [11, 2, 7, 5]  # 2 < N = 4: temporal windows share frames
    long = clips(lengths, width=20)
    with torch.set_grad_enabled(grad):
        tight = enc(long[:, :11], lengths)
        padded = enc(long, mask=prefix_mask(lengths, 20))
        torch.testing.assert_close(padded, tight, rtol=0, atol=1e-5)
        for b, n in enumerate(lengths):
            alone = enc(long[b : b + 1, :n])
            torch.testing.assert_close(alone[0], tight[b], rtol=0, atol=1e-5)


DECODER_VARIANTS = [
    ("global", {}),
    ("temporal", {}),
    ("temporal", {"reach": 1}),
    ("temporal", {"reach": 1, "smoothing": 1.0}),
]


@pytest.mark.parametrize(
    "mode, extra", DECODER_VARIANTS, ids=["global", "temporal", "local-read", "local-read-smoothed"]
)
@pytest.mark.parametrize("grad", [True, False], ids=["grad", "no_grad"])
def test_decoder_padding_invariance(mode: str, extra: dict, grad: bool) -> None:
    dec = make(MotionDecoder, mode, **extra).eval()
    lengths = [11, 2, 7, 5]
    z = torch.randn(4, 4, 32, generator=torch.Generator().manual_seed(3))
    with torch.set_grad_enabled(grad):
        tight = dec(z, lengths)
        padded = dec(z, mask=prefix_mask(lengths, 20))
        torch.testing.assert_close(padded[:, :11], tight, rtol=0, atol=1e-5)
        for b, n in enumerate(lengths):
            alone = dec(z[b : b + 1], [n])
            torch.testing.assert_close(alone[0], tight[b, :n], rtol=0, atol=1e-5)


# --- temporal tokens -------------------------------------------------------------------------


@pytest.mark.parametrize("num_tokens", [1, 4, 16])
def test_temporal_windows_hold_the_frames_whose_time_falls_in_the_token_span(
    num_tokens: int,
) -> None:
    lengths = torch.arange(1, 61)
    start, end = temporal_windows(lengths, num_tokens)
    for length, s, e in zip(lengths.tolist(), start.tolist(), end.tolist()):
        assert all(0 <= a < b <= length for a, b in zip(s, e)), "every window non-empty"
        if length >= num_tokens:  # the windows partition the clip, in order
            assert s[0] == 0 and e[-1] == length
            assert all(e[i] == s[i + 1] for i in range(num_tokens - 1))
        for i in range(num_tokens):  # frame t belongs to token i iff i/N <= t/L < (i+1)/N
            lo, hi = Fraction(i, num_tokens), Fraction(i + 1, num_tokens)
            span = [t for t in range(length) if lo <= Fraction(t, length) < hi]
            if span:
                assert (s[i], e[i]) == (span[0], span[-1] + 1)
            else:  # the span falls between two frames: it takes the frame shown at its start
                assert (s[i], e[i]) == (i * length // num_tokens, i * length // num_tokens + 1)


def test_temporal_attention_pattern() -> None:
    n, frames, lengths = 4, 10, torch.tensor([10, 6, 2])
    allowed = temporal_attention_allowed(lengths, n, frames)
    start, end = temporal_windows(lengths, n)
    assert allowed.shape == (3, n + frames, n + frames) and allowed.dtype == torch.bool
    for b, length in enumerate(lengths.tolist()):
        for i in range(n):  # token i: itself and its own window, no other token
            expect = torch.zeros(n + frames, dtype=torch.bool)
            expect[i] = True
            expect[n + start[b, i] : n + end[b, i]] = True
            assert torch.equal(allowed[b, i], expect)
        valid_frames = torch.zeros(n + frames, dtype=torch.bool)
        valid_frames[n : n + length] = True
        for t in range(frames):  # every frame row, padded or not: all valid frames, no token
            assert torch.equal(allowed[b, n + t], valid_frames)


@pytest.mark.parametrize("mode", MODES)
def test_one_layer_token_reads_only_its_window_in_temporal_mode(mode: str) -> None:
    # With several layers frames mix before tokens read them; one layer isolates the pattern.
    enc = make(MotionEncoder, mode, num_layers=1).eval()
    x, lengths = clips([12]), [12]
    z = enc(x, lengths)
    start, end = temporal_windows(torch.tensor(lengths), 4)
    token, (s, e) = 1, (int(start[0, 1]), int(end[0, 1]))  # frames 3..5
    outside, inside = x.clone(), x.clone()
    outside[0, :s] += 1.0
    outside[0, e:] += 1.0
    inside[0, s] += 1.0
    if mode == "temporal":
        torch.testing.assert_close(enc(outside, lengths)[0, token], z[0, token], rtol=0, atol=1e-6)
    else:
        assert not torch.allclose(enc(outside, lengths)[0, token], z[0, token], atol=1e-4)
    assert not torch.allclose(enc(inside, lengths)[0, token], z[0, token], atol=1e-4)


@pytest.mark.parametrize("reach", [0, 1, 2])
def test_decoder_local_read_pattern(reach: int) -> None:
    n, frames, lengths = 5, 14, torch.tensor([14, 9, 3])
    allowed = temporal_memory_allowed(lengths, n, frames, reach)
    start, end = temporal_windows(lengths, n)
    assert allowed.shape == (3, frames, n) and allowed.dtype == torch.bool
    for b, length in enumerate(lengths.tolist()):
        for t in range(frames):
            if t >= length:  # padded rows read everything (never an empty softmax row)
                assert allowed[b, t].all()
                continue
            own = [i for i in range(n) if start[b, i] <= t < end[b, i]]
            assert own, "every valid frame lies in some token's window"
            expect = [i for i in range(n) if any(abs(i - j) <= reach for j in own)]
            assert allowed[b, t].nonzero().flatten().tolist() == expect


def test_one_layer_decoder_frame_reads_only_nearby_tokens() -> None:
    # one layer: self-attention among the queries, then the (local) read of the tokens
    dec = make(MotionDecoder, "temporal", num_layers=1, reach=0).eval()
    z, lengths = torch.randn(1, 4, 32, generator=torch.Generator().manual_seed(5)), [12]
    out = dec(z, lengths)
    moved = z.clone()
    moved[0, 3] += 1.0  # token 3's window is frames 9..11
    diff = (dec(moved, lengths) - out).abs().amax(-1)[0].detach()
    assert float(diff[:9].max()) < 1e-6 and float(diff[9:].min()) > 1e-4
    wide = make(MotionDecoder, "temporal", num_layers=1).eval()  # no reach: every frame reads all
    assert (
        float((wide(moved, lengths) - wide(z, lengths)).abs().amax(-1)[0, :9].min().detach()) > 1e-4
    )


@pytest.mark.parametrize("mode, reach", [("global", 1), ("temporal", -1)])
def test_local_read_needs_temporal_tokens(mode: str, reach: int) -> None:
    with pytest.raises(ValueError, match="reach"):
        make(MotionDecoder, mode, reach=reach)


def test_smoothing_keeps_constants_and_padding_and_damps_jitter() -> None:
    lengths = torch.tensor([12, 7])
    mask = prefix_mask(lengths.tolist(), 12)
    const = torch.full((2, 12, 3), 2.5)
    torch.testing.assert_close(smooth_in_time(const, mask, 1.0)[1, :7], const[1, :7])
    assert (smooth_in_time(const, mask, 1.0)[1, 7:] == 0).all()  # padded frames stay 0
    x = torch.randn(2, 12, 3, generator=torch.Generator().manual_seed(0))
    x[1, 7:] = 1e3  # garbage in padding changes nothing
    y = smooth_in_time(x, mask, 1.0)
    torch.testing.assert_close(y[1, :7], smooth_in_time(x[1:, :7], mask[1:, :7], 1.0)[0])
    torch.testing.assert_close(smooth_in_time(x, mask, 0.0), x)  # sigma 0: unchanged
    # an alternating +-1 signal (period 2 frames) loses almost all of its amplitude; a slow
    # ramp is kept away from the ends
    t = torch.arange(12, dtype=torch.float32)
    jitter = ((-1.0) ** t)[None, :, None]
    ramp = (t / 11)[None, :, None]
    full = torch.ones(1, 12, dtype=torch.bool)
    assert float(smooth_in_time(jitter, full, 1.0)[0, 3:-3].abs().max()) < 0.05
    torch.testing.assert_close(smooth_in_time(ramp, full, 1.0)[0, 3:-3], ramp[0, 3:-3])
    with pytest.raises(ValueError, match="sigma"):
        smooth_in_time(x, mask, -1.0)


@pytest.mark.parametrize("dim", [32, 256])
def test_relative_time_dot_product_peaks_at_the_nearest_token(dim: int) -> None:
    # The decoder's query at t / L and token i at (i + 0.5) / N: before any training, the plain
    # dot product already picks the token whose centre is nearest, for every clip length.
    n = 16
    centres = (torch.arange(n, dtype=torch.float64) + 0.5) / n
    u = torch.cat([torch.arange(length, dtype=torch.float64) / length for length in range(1, 401)])
    scores = relative_time_embedding(u, dim, n) @ relative_time_embedding(centres, dim, n).T
    distance = (u[:, None] - centres[None, :]).abs()
    chosen = distance.gather(1, scores.argmax(dim=1, keepdim=True))[:, 0]
    assert torch.allclose(chosen, distance.min(dim=1).values, rtol=0, atol=1e-12)


def test_relative_time_embedding_shape_and_range() -> None:
    u = torch.linspace(0, 1, 7)
    assert relative_time_embedding(u, 33, 16).shape == (7, 33)
    assert (relative_time_embedding(u, 33, 16)[:, -1] == 0).all()  # odd dim: a zero column
    e = relative_time_embedding(u, 32, 16)
    assert e.abs().max() <= 1 and torch.allclose(e[:, :16] ** 2 + e[:, 16:] ** 2, torch.ones(7, 16))


# --- the skip structure ----------------------------------------------------------------------


@pytest.mark.parametrize("cls", [MotionEncoder, MotionDecoder])
def test_skip_adds_exactly_the_merge_layers(cls) -> None:
    count = lambda m: sum(p.numel() for p in m.parameters())  # noqa: E731
    d, layers = 32, 5
    merges = (layers - 1) // 2 * (2 * d * d + d)  # Linear(2d -> d) per output block
    assert (
        count(make(cls, num_layers=layers)) - count(make(cls, num_layers=layers, skip=False))
        == merges
    )
    assert count(make(cls, num_layers=1)) == count(make(cls, num_layers=1, skip=False))


def test_output_blocks_merge_input_blocks_last_in_first_out() -> None:
    stack = SkipTransformerEncoder(16, 5, 2, 32, 0.0).eval()
    outputs, merged = {}, {}
    for i, layer in enumerate(stack.layers):
        layer.register_forward_hook(lambda m, a, out, i=i: outputs.__setitem__(i, out))
    for k, merge in enumerate(stack.merges):
        merge.register_forward_pre_hook(lambda m, a, k=k: merged.__setitem__(k, a[0]))
    stack(torch.randn(2, 6, 16))
    assert len(stack.merges) == 2
    for k, paired_input in enumerate([1, 0]):  # output block k meets input block h - 1 - k
        running, skipped = merged[k].split(16, dim=-1)
        torch.testing.assert_close(skipped, outputs[paired_input], rtol=0, atol=0)
        torch.testing.assert_close(running, outputs[2 + k], rtol=0, atol=0)  # previous block


def test_without_skip_the_layers_simply_run_in_order() -> None:
    stack = SkipTransformerEncoder(16, 4, 2, 32, 0.0, skip=False).eval()
    x = torch.randn(2, 6, 16)
    expect = x
    for layer in stack.layers:
        expect = layer(expect)
    torch.testing.assert_close(stack(x), stack.norm(expect), rtol=0, atol=1e-6)


def test_skip_decoder_padded_memory_is_as_if_absent() -> None:
    stack = SkipTransformerDecoder(16, 3, 2, 32, 0.0).eval()
    tgt, memory = torch.randn(1, 5, 16), torch.randn(1, 4, 16)
    padded = torch.cat([memory, torch.randn(1, 3, 16)], dim=1)
    padding = torch.tensor([[False] * 4 + [True] * 3])
    torch.testing.assert_close(
        stack(tgt, padded, memory_key_padding_mask=padding), stack(tgt, memory), rtol=0, atol=1e-5
    )


def test_weight_matrices_are_xavier_uniform() -> None:
    stack = SkipTransformerDecoder(32, 3, 2, 64, 0.1)
    for name, p in stack.named_parameters():
        if p.dim() > 1:
            bound = math.sqrt(6.0 / (p.shape[0] + p.shape[1]))
            assert p.abs().max() <= bound, name


def test_skip_encoder_accepts_every_attention_mask_form() -> None:
    stack = SkipTransformerEncoder(16, 3, 2, 32, 0.0).eval()
    x = torch.randn(2, 5, 16)
    padding = torch.tensor([[False] * 5, [False] * 3 + [True] * 2])
    causal = torch.ones(5, 5, dtype=torch.bool).triu(1)  # True = blocked (torch's convention)
    ref = stack(x, padding, causal)
    forms = [
        causal[None].expand(2, 5, 5),
        causal[None].expand(4, 5, 5),
        torch.zeros(5, 5).masked_fill(causal, float("-inf")),
    ]
    for form in forms:
        torch.testing.assert_close(stack(x, padding, form), ref, rtol=0, atol=1e-6)
    with pytest.raises(ValueError, match="mask must have shape"):
        stack(x, padding, causal[None].expand(3, 5, 5))


# --- training behaviour ----------------------------------------------------------------------


@pytest.mark.parametrize("mode", MODES)
def test_gradient_reaches_every_parameter(mode: str) -> None:
    # T = max_len so that every row of the position tables is used.
    enc = make(MotionEncoder, mode, max_len=10)
    dec = make(MotionDecoder, mode, max_len=10)
    lengths = [10, 3]
    dec(enc(clips(lengths), lengths), lengths).square().mean().backward()
    for name, p in [*enc.named_parameters(), *dec.named_parameters()]:
        assert p.grad is not None and p.grad.abs().sum() > 0, name


@pytest.mark.parametrize("mode", MODES)
def test_deterministic_in_eval_and_dropout_in_train(mode: str) -> None:
    enc, dec = make(MotionEncoder, mode), make(MotionDecoder, mode)
    x, lengths = clips([8, 5]), [8, 5]
    assert not torch.equal(dec(enc(x, lengths), lengths), dec(enc(x, lengths), lengths))
    enc.eval(), dec.eval()
    assert torch.equal(dec(enc(x, lengths), lengths), dec(enc(x, lengths), lengths))


def test_saved_state_holds_only_learned_tensors() -> None:
    dec = make(MotionDecoder, "temporal")
    assert set(dec.state_dict()) == {name for name, _ in dec.named_parameters()}


# --- argument checks -------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("build", "match"),
    [
        (lambda: SkipTransformerEncoder(32, 4, 2, 64, 0.1), "num_layers must be odd"),
        (lambda: SkipTransformerDecoder(30, 3, 4, 64, 0.1), "divisible by num_heads"),
        (lambda: SkipTransformerEncoder(32, 0, 2, 64, 0.1, skip=False), "num_layers"),
        (lambda: SkipTransformerEncoder(32, 3, 2, 64, 1.0), "dropout"),
        (lambda: SkipTransformerEncoder(32, 3, 2, 64, 0.1, "swish"), "activation"),
        (lambda: make(MotionEncoder, num_tokens=0), "num_tokens"),
        (lambda: make(MotionDecoder, num_tokens=0), "num_tokens"),
        (lambda: make(MotionEncoder, token_mode="local"), "token_mode"),
        (lambda: make(MotionDecoder, max_len=0), "max_len"),
    ],
)
def test_bad_sizes(build, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        build()


def test_plain_stack_may_have_an_even_depth() -> None:
    assert len(SkipTransformerEncoder(32, 4, 2, 64, 0.1, skip=False).layers) == 4


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda e, d: e(clips([25]), [25]), "exceed max_len"),
        (lambda e, d: e(torch.randn(1, 5, 10)), r"features must be \(B, T, 263\)"),
        (lambda e, d: e(clips([5, 4]), [5, 6]), "exceed the 5 frames"),
        (lambda e, d: e(clips([5, 4]), [5, 0]), "at least one valid frame"),
        (lambda e, d: e(clips([5, 4]), [5.0, 4.0]), "integers"),
        (lambda e, d: e(clips([5, 4]), [5]), r"shape \(2,\)"),
        (lambda e, d: e(clips([5]), [5], prefix_mask([5], 5)), "exactly one"),
        (lambda e, d: e(clips([5]), mask=prefix_mask([5], 4)), "mask has 4 frames"),
        (
            lambda e, d: e(clips([5]), mask=torch.tensor([[True, False, True, True, True]])),
            "True on the first",
        ),
        (lambda e, d: d(torch.randn(1, 4, 32), [30]), "exceed max_len"),
        (lambda e, d: d(torch.randn(1, 4, 32)), "exactly one"),
        (lambda e, d: d(torch.randn(1, 3, 32), [5]), r"latent must be \(B, 4, 32\)"),
        (lambda e, d: d(torch.randn(1, 4, 32), mask=torch.ones(1, 5)), "bool"),
    ],
)
def test_bad_inputs(call, match: str) -> None:
    enc, dec = make(MotionEncoder, "temporal"), make(MotionDecoder, "temporal")
    with pytest.raises(ValueError, match=match):
        call(enc, dec)


def test_sine_positions_are_smooth_in_time_and_train():
    """position="sine": frame codes of neighbouring frames are close (cosine similarity
    falls with the frame distance), the learned tables start at zero, and gradients reach
    them."""
    from dcmotion.tokenizer.backbone import MotionDecoder, MotionEncoder, frame_sinusoids

    pe = frame_sinusoids(60, 32)
    assert pe.shape == (60, 32) and torch.allclose(pe[0, 1::2], torch.ones(16))
    sim = torch.nn.functional.cosine_similarity(pe[10:11], pe, dim=-1)
    assert sim[11] > sim[14] > sim[20] and float(sim[10]) == pytest.approx(1.0)
    enc = MotionEncoder(
        263, 4, 32, num_layers=3, num_heads=2, ff_size=32, max_len=64, position="sine"
    )
    dec = MotionDecoder(
        263, 4, 32, num_layers=3, num_heads=2, ff_size=32, max_len=64, position="sine"
    )
    assert float(dec.frame_position.detach().abs().max()) == 0.0
    assert float(enc.position.detach()[4:].abs().max()) == 0.0
    assert float(enc.position.detach()[:4].abs().max()) > 0
    x = torch.randn(2, 40, 263)
    out = dec(enc(x, torch.tensor([40, 30])), torch.tensor([40, 30]))
    out.pow(2).mean().backward()
    assert dec.frame_position.grad.abs().sum() > 0 and enc.position.grad.abs().sum() > 0
    assert "frame_sine" not in dec.state_dict()  # a fixed function of the sizes, not saved
    with pytest.raises(ValueError, match="position must be 'learned' or 'sine'"):
        MotionDecoder(263, 4, 32, position="rope")
