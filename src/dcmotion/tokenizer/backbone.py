"""The DC-VAE tokenizer's motion encoder E and decoder D: MLD's skip-connected transformer.

The paper builds E and D on "the identical transformer backbone with the MLD tokenizer": nine
post-norm transformer layers with four heads and U-Net-style long skips, latent z of N x D =
16 x 256 (dc-motion.tex, "Implementation Details"). The facts taken from MLD
(ChenFengYe/motion-latent-diffusion @ 081ce31: mld/models/operator/cross_attention.py,
mld/models/architectures/mld_vae.py) are credited where they are used; the code is our own.

What differs from MLD:
- N latent tokens instead of MLD's 1 (plus a second one for the variance: DC-VAE has no KL term,
  so there is no distribution and the encoder returns z itself).
- The decoder's memory gets a learned token-position embedding: with N > 1 tokens the decoder
  must know their order, and MLD's single token needed none.
- `token_mode="temporal"` (our addition; the paper calls N the "downsampled sequence
  length", which suggests tokens with a time span: docs/tokenizer.md): token i reads only the
  frames of its own span of the clip, and the decoder is told where each frame and each token lie
  in normalised time, so the N tokens form a temporal layout that can be edited by time range.

Tensors are batch-first. Frame masks follow the project's convention, `mask` (B, T) bool with
True on valid frames, and valid frames come first (what `dcmotion.data.collate` produces). The
two `SkipTransformer*` stacks are thin wrappers over torch's layers and keep torch's mask
convention instead (key padding True = padded, boolean attention mask True = blocked).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Literal

import torch
from torch import Tensor, nn

__all__ = [
    "TOKEN_MODES",
    "MotionDecoder",
    "MotionEncoder",
    "SkipTransformerDecoder",
    "SkipTransformerEncoder",
    "TokenMode",
    "relative_time_embedding",
    "smooth_in_time",
    "temporal_attention_allowed",
    "temporal_memory_allowed",
    "temporal_windows",
]

TokenMode = Literal["global", "temporal"]
TOKEN_MODES: tuple[str, ...] = ("global", "temporal")

Activation = str | Callable[[Tensor], Tensor]


# --------------------------------------------------------------------------------------------
# The skip-connected stacks
# --------------------------------------------------------------------------------------------


def _check_transformer_sizes(
    d_model: int,
    num_layers: int,
    num_heads: int,
    ff_size: int,
    dropout: float,
    skip: bool,
    activation: Activation,
) -> None:
    for name, value in (
        ("d_model", d_model),
        ("num_layers", num_layers),
        ("num_heads", num_heads),
        ("ff_size", ff_size),
    ):
        if not isinstance(value, int) or isinstance(value, bool) or value < 1:
            raise ValueError(f"{name} must be a positive integer, got {value!r}")
    if d_model % num_heads:
        raise ValueError(f"d_model ({d_model}) must be divisible by num_heads ({num_heads})")
    if skip and num_layers % 2 == 0:
        raise ValueError(
            f"num_layers must be odd with skip=True (input blocks, a middle block and as many "
            f"output blocks), got {num_layers}"
        )
    if not 0.0 <= dropout < 1.0:
        raise ValueError(f"dropout must be in [0, 1), got {dropout}")
    if isinstance(activation, str) and activation not in ("gelu", "relu"):
        raise ValueError(f"activation must be 'gelu', 'relu' or a callable, got {activation!r}")


def _additive_mask(mask: Tensor | None, dtype: torch.dtype, name: str) -> Tensor | None:
    """A boolean mask (True = blocked) as 0 / -inf, so every layer gets one mask type."""
    if mask is None:
        return None
    if mask.dtype == torch.bool:
        return torch.zeros(mask.shape, dtype=dtype, device=mask.device).masked_fill(
            mask, float("-inf")
        )
    if mask.is_floating_point():
        return mask.to(dtype)
    raise ValueError(f"{name} must be boolean or floating point, got {mask.dtype}")


def _per_head_mask(
    mask: Tensor | None, batch: int, num_heads: int, queries: int, keys: int, name: str
) -> Tensor | None:
    """Accept (Q, K), (B, Q, K) or (B * heads, Q, K); return what nn.MultiheadAttention takes."""
    if mask is None:
        return None
    if mask.dim() == 2 and mask.shape == (queries, keys):
        return mask
    if mask.dim() == 3 and mask.shape[1:] == (queries, keys):
        if mask.shape[0] == batch * num_heads:
            return mask
        if mask.shape[0] == batch:  # torch's layout is batch-major: row b * heads + h
            return mask.repeat_interleave(num_heads, dim=0)
    raise ValueError(
        f"{name} must have shape ({queries}, {keys}), ({batch}, {queries}, {keys}) or "
        f"({batch * num_heads}, {queries}, {keys}), got {tuple(mask.shape)}"
    )


def _check_padding_mask(mask: Tensor | None, batch: int, length: int, name: str) -> None:
    if mask is not None and (mask.dtype != torch.bool or mask.shape != (batch, length)):
        raise ValueError(
            f"{name} must be a ({batch}, {length}) bool tensor (True = padded), got "
            f"{mask.dtype} {tuple(mask.shape)}"
        )


class _SkipStack(nn.Module):
    """num_layers blocks, with MLD's long skips when `skip`; shared by encoder and decoder.

    With skip, h = (num_layers - 1) / 2: layers[:h] are the input blocks, layers[h] the middle
    block, layers[h + 1:] the output blocks. Output block k first concatenates the running
    activation with the output of input block h - 1 - k (last in, first out) and merges the
    2d features back to d with merges[k], as in MLD's SkipTransformerEncoder/Decoder
    (mld/models/operator/cross_attention.py). Without skip the same layers run one after the
    other and `merges` is empty, so the two variants differ by exactly the merge layers.
    """

    layer_type: type[nn.Module]  # nn.TransformerEncoderLayer or nn.TransformerDecoderLayer

    def __init__(
        self,
        d_model: int,
        num_layers: int,
        num_heads: int,
        ff_size: int,
        dropout: float,
        activation: Activation = "gelu",
        skip: bool = True,
    ) -> None:
        _check_transformer_sizes(d_model, num_layers, num_heads, ff_size, dropout, skip, activation)
        super().__init__()
        self.num_heads = num_heads
        self.skip = skip
        self.layers = nn.ModuleList(
            self.layer_type(
                d_model, num_heads, ff_size, dropout, activation, batch_first=True, norm_first=False
            )
            for _ in range(num_layers)
        )
        half = (num_layers - 1) // 2 if skip else 0
        self.merges = nn.ModuleList(nn.Linear(2 * d_model, d_model) for _ in range(half))
        self.norm = nn.LayerNorm(d_model)
        # MLD re-initialises every >1-d parameter of its skip transformer with Xavier-uniform
        # (biases and LayerNorms keep torch's defaults).
        for p in self.parameters():
            if p.dim() > 1:
                nn.init.xavier_uniform_(p)

    def _run(self, x: Tensor, block: Callable[[nn.Module, Tensor], Tensor]) -> Tensor:
        half = len(self.merges)
        skips: list[Tensor] = []
        for i, layer in enumerate(self.layers):
            if self.skip and i > half:
                x = self.merges[i - half - 1](torch.cat([x, skips.pop()], dim=-1))
            x = block(layer, x)
            if self.skip and i < half:
                skips.append(x)
        return self.norm(x)


class SkipTransformerEncoder(_SkipStack):
    """MLD's skip-connected stack of post-norm (DETR-style) self-attention layers.

    Each layer is torch's `nn.TransformerEncoderLayer` with `norm_first=False`, which is
    exactly the DETR layer MLD uses: self-attention with dropout, residual dropout, LayerNorm;
    FFN d -> ff_size -> d with the activation and dropout, residual dropout, LayerNorm. A final
    LayerNorm follows the stack. `skip=False` is the paper's "w/o Skip" ablation: the same
    layers and final norm, no long skips.

    Args:
        d_model: width d. num_layers: odd when `skip` (9 in MLD and the paper).
        num_heads: must divide d_model. ff_size: FFN hidden width (1024 in MLD).
        dropout: attention, FFN and residual dropout (0.1 in MLD).
    """

    layer_type = nn.TransformerEncoderLayer

    def forward(
        self,
        src: Tensor,
        src_key_padding_mask: Tensor | None = None,
        mask: Tensor | None = None,
    ) -> Tensor:
        """(B, S, d) -> (B, S, d).

        Args:
            src: (B, S, d).
            src_key_padding_mask: (B, S) bool, True on padded positions (never attended to).
            mask: attention mask, (S, S), (B, S, S) or (B * heads, S, S); boolean with True
                where a query may NOT attend a key, or float added to the attention logits.
                Every query row must keep at least one attendable key.
        """
        if src.dim() != 3:
            raise ValueError(f"src must be (B, S, d), got {tuple(src.shape)}")
        batch, length, _ = src.shape
        _check_padding_mask(src_key_padding_mask, batch, length, "src_key_padding_mask")
        mask = _per_head_mask(mask, batch, self.num_heads, length, length, "mask")
        padding = _additive_mask(src_key_padding_mask, src.dtype, "src_key_padding_mask")
        mask = _additive_mask(mask, src.dtype, "mask")
        return self._run(
            src, lambda layer, x: layer(x, src_mask=mask, src_key_padding_mask=padding)
        )


class SkipTransformerDecoder(_SkipStack):
    """MLD's skip-connected stack of post-norm decoder layers, with a final LayerNorm.

    Each layer is torch's `nn.TransformerDecoderLayer` with `norm_first=False` (DETR's
    post-norm decoder layer, as in MLD): self-attention over the queries, cross-attention to
    the memory, FFN, each followed by residual dropout and a LayerNorm. Arguments as
    `SkipTransformerEncoder`.
    """

    layer_type = nn.TransformerDecoderLayer

    def forward(
        self,
        tgt: Tensor,
        memory: Tensor,
        tgt_key_padding_mask: Tensor | None = None,
        memory_key_padding_mask: Tensor | None = None,
        tgt_mask: Tensor | None = None,
        memory_mask: Tensor | None = None,
    ) -> Tensor:
        """tgt (B, T, d), memory (B, M, d) -> (B, T, d).

        Key padding masks are (B, T) / (B, M) bool, True on padded positions. `tgt_mask`
        ((T, T), (B, T, T) or (B * heads, T, T)) and `memory_mask` (the same with M keys) are
        boolean (True = blocked) or float (added to the logits).
        """
        if tgt.dim() != 3 or memory.dim() != 3 or memory.shape[0] != tgt.shape[0]:
            raise ValueError(
                f"tgt and memory must be (B, T, d) and (B, M, d), got {tuple(tgt.shape)} and "
                f"{tuple(memory.shape)}"
            )
        batch, length, _ = tgt.shape
        keys = memory.shape[1]
        _check_padding_mask(tgt_key_padding_mask, batch, length, "tgt_key_padding_mask")
        _check_padding_mask(memory_key_padding_mask, batch, keys, "memory_key_padding_mask")
        tgt_mask = _per_head_mask(tgt_mask, batch, self.num_heads, length, length, "tgt_mask")
        memory_mask = _per_head_mask(
            memory_mask, batch, self.num_heads, length, keys, "memory_mask"
        )
        given = {
            "tgt_mask": tgt_mask,
            "memory_mask": memory_mask,
            "tgt_key_padding_mask": tgt_key_padding_mask,
            "memory_key_padding_mask": memory_key_padding_mask,
        }
        masks = {name: _additive_mask(m, tgt.dtype, name) for name, m in given.items()}
        return self._run(tgt, lambda layer, x: layer(x, memory, **masks))


# --------------------------------------------------------------------------------------------
# Temporal tokens: windows, the encoder's attention pattern, the decoder's time signal
# --------------------------------------------------------------------------------------------


def temporal_windows(lengths: Tensor, num_tokens: int) -> tuple[Tensor, Tensor]:
    """The frames token i summarises: [start[b, i], end[b, i]) of sample b's L valid frames.

    Frame t sits at normalised time t / L in [0, 1) and token i covers the span
    [i / N, (i + 1) / N), so token i's frames are those with i / N <= t / L < (i + 1) / N:
    start = ceil(i L / N), end = ceil((i + 1) L / N). For L >= N the windows partition
    0..L-1 and none is empty. For L < N a span may fall between two frames; such a token takes
    the frame on show during its span (floor(i L / N), the last one before it), so every
    window holds at least one frame and windows may share frames. This is the time axis the
    decoder's `relative_time_embedding` uses, so decoder query t is nearest to its own token.

    Args:
        lengths: (B,) integer valid lengths L >= 1.
        num_tokens: N >= 1.

    Returns:
        (start, end), each (B, N) int64.
    """
    if num_tokens < 1:
        raise ValueError(f"num_tokens must be >= 1, got {num_tokens}")
    lengths = lengths.to(torch.int64)
    if lengths.dim() != 1 or (lengths < 1).any():
        raise ValueError(f"lengths must be a 1-d tensor of values >= 1, got {lengths.tolist()}")
    i = torch.arange(num_tokens, device=lengths.device)
    scaled = i[None, :] * lengths[:, None]  # i L, exact in integers
    first = torch.div(scaled + num_tokens - 1, num_tokens, rounding_mode="floor")
    end = torch.div(scaled + lengths[:, None] + num_tokens - 1, num_tokens, rounding_mode="floor")
    start = torch.minimum(first, end - 1)  # an empty span takes the frame before it
    return start, end


def temporal_attention_allowed(lengths: Tensor, num_tokens: int, num_frames: int) -> Tensor:
    """The encoder's temporal-mode attention pattern over [N tokens, T frames].

    Token i attends to itself and to the frames of its window (`temporal_windows`), never to
    another token. Frames attend to every valid frame and to no token: the frames form an
    ordinary transformer over the clip, and the tokens read it window by window in every layer.
    (Were frames to read tokens, each token's summary could reach the other tokens through the
    frames, blurring the layout.) Padded frames are never attended to; their own
    rows attend to the valid frames so that no row is empty.

    Returns:
        (B, N + T, N + T) bool, True where query q may attend key k (note: the opposite of
        torch's boolean attn_mask).
    """
    start, end = temporal_windows(lengths, num_tokens)
    batch, device = lengths.shape[0], lengths.device
    if (lengths > num_frames).any():
        raise ValueError(f"lengths {lengths.tolist()} exceed num_frames {num_frames}")
    frames = torch.arange(num_frames, device=device)
    valid = frames[None, :] < lengths[:, None]  # (B, T)
    size = num_tokens + num_frames
    allowed = torch.zeros(batch, size, size, dtype=torch.bool, device=device)
    allowed[:, :num_tokens, :num_tokens] = torch.eye(num_tokens, dtype=torch.bool, device=device)
    allowed[:, :num_tokens, num_tokens:] = (frames >= start[..., None]) & (frames < end[..., None])
    allowed[:, num_tokens:, num_tokens:] = valid[:, None, :]
    return allowed


def temporal_memory_allowed(
    lengths: Tensor, num_tokens: int, num_frames: int, reach: int
) -> Tensor:
    """The decoder's local read in temporal mode: which tokens output frame t may attend to.

    Frame t of a clip with L valid frames reads token i when t lies in the windows of tokens
    i - reach .. i + reach (`temporal_windows`): with reach 0 only the token(s) whose window
    holds t, with reach 1 also their neighbours. Every valid frame reads at least one token
    (the windows cover 0..L-1). Padded frames read every token, so no attention row is empty
    (their outputs are set to 0 anyway).

    Why: with every token visible, the decoder's cross-attention stays spread over the whole
    clip early in training (each token moves every output frame about equally), so frames
    average the tokens and get the clip's mean pose, and the legs do not step (docs/tokenizer.md,
    "Do the feet step?"). A local read makes frame t depend on the tokens of its own time.

    Args:
        lengths: (B,) valid lengths L >= 1, each <= num_frames.
        num_tokens: N.
        num_frames: T, the padded length of the decoder's queries.
        reach: neighbouring windows on each side, >= 0.

    Returns:
        (B, T, N) bool, True where frame t may read token i.
    """
    if reach < 0:
        raise ValueError(f"reach must be >= 0, got {reach}")
    if (lengths > num_frames).any():
        raise ValueError(f"lengths {lengths.tolist()} exceed num_frames {num_frames}")
    start, end = temporal_windows(lengths, num_tokens)  # (B, N)
    i = torch.arange(num_tokens, device=lengths.device)
    lo = start[:, (i - reach).clamp_min(0)]  # first frame of token i - reach's window
    hi = end[:, (i + reach).clamp_max(num_tokens - 1)]  # one past token i + reach's window
    frames = torch.arange(num_frames, device=lengths.device)[None, :, None]  # (1, T, 1)
    allowed = (frames >= lo[:, None, :]) & (frames < hi[:, None, :])  # (B, T, N)
    padded = frames[..., 0] >= lengths[:, None]  # (B, T)
    return allowed | padded[..., None]


def smooth_in_time(x: Tensor, mask: Tensor, sigma: float) -> Tensor:
    """A Gaussian low-pass filter along time over each clip's valid frames.

    y[t] = sum_k g(k) m[t+k] x[t+k] / sum_k g(k) m[t+k], g(k) = exp(-k^2 / (2 sigma^2)) for
    |k| <= ceil(3 sigma): padded frames neither contribute nor change (they stay 0), and a
    clip's first and last frames average only the frames that exist, so a constant clip stays
    constant. sigma 0 returns x unchanged.

    Args:
        x: (B, T, F) features.
        mask: (B, T) bool, True on valid frames.
        sigma: the filter's standard deviation in frames, >= 0.
    """
    if sigma < 0:
        raise ValueError(f"sigma must be >= 0, got {sigma}")
    if sigma == 0:
        return x
    radius = int(math.ceil(3 * sigma))
    k = torch.arange(-radius, radius + 1, device=x.device, dtype=x.dtype)
    kernel = torch.exp(-0.5 * (k / sigma) ** 2)  # (K,)
    m = mask.to(x.dtype)[:, None, :]  # (B, 1, T)
    channels = x.shape[-1]
    xm = (x * mask[..., None].to(x.dtype)).transpose(1, 2)  # (B, F, T)
    num = nn.functional.conv1d(xm, kernel.expand(channels, 1, -1), padding=radius, groups=channels)
    den = nn.functional.conv1d(m, kernel.view(1, 1, -1), padding=radius)
    out = (num / den.clamp_min(torch.finfo(x.dtype).tiny)).transpose(1, 2)
    return torch.where(mask[..., None], out, 0.0)


def frame_sinusoids(frames: int, dim: int) -> Tensor:
    """The fixed sinusoidal position encoding of frame indices 0..frames-1, (frames, dim):
    PE(t, 2i) = sin(t / 10000^(2i/dim)), PE(t, 2i+1) = cos(...) (Vaswani et al. 2017), so
    neighbouring frames have similar codes and periodic motion (a gait cycle) is easy to
    express; an odd dim gets a zero last column."""
    t = torch.arange(frames, dtype=torch.float32)[:, None]
    i = torch.arange(0, dim - dim % 2, 2, dtype=torch.float32)
    angles = t / torch.pow(10000.0, i / max(dim, 1))
    out = torch.zeros(frames, dim)
    out[:, 0 : dim - dim % 2 : 2] = angles.sin()
    out[:, 1 : dim - dim % 2 : 2] = angles.cos()
    return out


def relative_time_embedding(u: Tensor, dim: int, num_tokens: int) -> Tensor:
    """Sinusoidal features of normalised time u in [0, 1], shape (...,) -> (..., dim).

    dim // 2 frequencies, geometric from pi / 2 (a quarter turn over the clip, so no two
    times in [0, 1] share an embedding) to pi * N (a half period per token span, so
    neighbouring tokens are told apart); sines then cosines; an odd dim gets a zero column.
    Because sin/cos pairs satisfy <e(u), e(v)> = sum_k cos(w_k (u - v)), the plain dot product
    between a query at u and a token at v depends only on u - v and, for these frequencies, is
    largest at the nearest token centre (tests/test_backbone.py checks every L up to 400), so
    attention can align frame t with token i from the start of training and for any length.
    """
    half = dim // 2
    if half == 0:
        return torch.zeros(*u.shape, dim, dtype=u.dtype, device=u.device)
    dtype = u.dtype if u.is_floating_point() else torch.get_default_dtype()
    freqs = torch.exp(
        torch.linspace(
            math.log(math.pi / 2),
            math.log(math.pi * max(num_tokens, 1)),
            half,
            dtype=dtype,
            device=u.device,
        )
    )
    angles = u.to(dtype)[..., None] * freqs
    parts = [angles.sin(), angles.cos()]
    if dim % 2:
        parts.append(torch.zeros_like(angles[..., :1]))
    return torch.cat(parts, dim=-1)


# --------------------------------------------------------------------------------------------
# Motion encoder and decoder
# --------------------------------------------------------------------------------------------


PositionMode = Literal["learned", "sine"]


def _check_position(position: str) -> None:
    if position not in ("learned", "sine"):
        raise ValueError(f"position must be 'learned' or 'sine', got {position!r}")


def _check_motion_sizes(num_features: int, num_tokens: int, max_len: int, token_mode: str) -> None:
    for name, value in (
        ("num_features", num_features),
        ("num_tokens", num_tokens),
        ("max_len", max_len),
    ):
        if not isinstance(value, int) or isinstance(value, bool) or value < 1:
            raise ValueError(f"{name} must be a positive integer, got {value!r}")
    if token_mode not in TOKEN_MODES:
        raise ValueError(f"token_mode must be one of {TOKEN_MODES}, got {token_mode!r}")


def _lengths_and_mask(
    lengths: Tensor | Sequence[int] | None,
    mask: Tensor | None,
    batch: int,
    max_len: int,
    num_frames: int | None = None,
) -> tuple[Tensor, Tensor]:
    """Validate exactly one of lengths / mask; return both, (B,) int64 and (B, T) bool.

    T is `num_frames` when given (the encoder's input width), else the mask's width, else
    max(lengths). Masks must be prefix masks (valid frames first).
    """
    if (lengths is None) == (mask is None):
        raise ValueError("give exactly one of lengths (B,) or mask (B, T)")
    if mask is not None:
        if mask.dtype != torch.bool or mask.dim() != 2 or mask.shape[0] != batch:
            raise ValueError(
                f"mask must be a ({batch}, T) bool tensor, got {mask.dtype} {tuple(mask.shape)}"
            )
        if num_frames is not None and mask.shape[1] != num_frames:
            raise ValueError(f"mask has {mask.shape[1]} frames, the input has {num_frames}")
        lengths = mask.sum(dim=1)
        width = mask.shape[1]
        prefix = torch.arange(width, device=mask.device)[None, :] < lengths[:, None]
        if not torch.equal(prefix, mask):
            raise ValueError("mask must be True on the first `length` frames and False after")
    else:
        lengths = torch.as_tensor(lengths)
        if lengths.dim() != 1 or lengths.shape[0] != batch:
            raise ValueError(f"lengths must have shape ({batch},), got {tuple(lengths.shape)}")
        if lengths.is_floating_point() or lengths.dtype == torch.bool:
            raise ValueError(f"lengths must be integers, got {lengths.dtype}")
        lengths = lengths.to(torch.int64)
        width = num_frames if num_frames is not None else int(lengths.max())
    if (lengths < 1).any():
        raise ValueError(f"every sample needs at least one valid frame, got {lengths.tolist()}")
    if int(lengths.max()) > width:
        raise ValueError(f"lengths {lengths.tolist()} exceed the {width} frames given")
    if width > max_len:
        raise ValueError(f"{width} frames exceed max_len = {max_len}")
    if mask is None:
        mask = torch.arange(width, device=lengths.device)[None, :] < lengths[:, None]
    return lengths, mask


class MotionEncoder(nn.Module):
    """E: motion features (B, T, F) -> latent tokens z (B, N, D).

    As MLD's encoder (MldVae.encode): a per-frame Linear(F -> D); N learned latent query
    tokens prepended; one learned position embedding added to the whole sequence, tokens
    first and frames after; the skip encoder with the padded frames masked out; the first N
    outputs are z. MLD uses two such tokens (mean and log-variance) and samples; DC-VAE has no
    KL term, so z is the output itself.

    token_mode "global" is MLD's pattern (tokens and frames attend to every valid position).
    "temporal" restricts token i to its own window of frames (`temporal_attention_allowed`).

    Args:
        num_features: F (263 for HumanML3D, 251 for KIT-ML).
        num_tokens: N (16 in the paper). d_model: D (256).
        num_layers, num_heads, ff_size, dropout, activation, skip: as SkipTransformerEncoder.
        token_mode: "global" or "temporal".
        max_len: the most frames a clip may have (the position table holds N + max_len rows).
    """

    def __init__(
        self,
        num_features: int,
        num_tokens: int,
        d_model: int,
        num_layers: int = 9,
        num_heads: int = 4,
        ff_size: int = 1024,
        dropout: float = 0.1,
        skip: bool = True,
        token_mode: TokenMode = "global",
        max_len: int = 512,
        activation: Activation = "gelu",
        position: PositionMode = "learned",
    ) -> None:
        super().__init__()
        _check_motion_sizes(num_features, num_tokens, max_len, token_mode)
        _check_position(position)
        self.num_features, self.num_tokens, self.d_model = num_features, num_tokens, d_model
        self.token_mode, self.max_len, self.position_mode = token_mode, max_len, position
        self.transformer = SkipTransformerEncoder(
            d_model, num_layers, num_heads, ff_size, dropout, activation, skip
        )
        self.frame_embedding = nn.Linear(num_features, d_model)  # MLD's skel_embedding
        # MLD's global_motion_token is randn-initialised; its learned position table is
        # uniform in [0, 1) (PositionEmbeddingLearned1D).
        self.latent_tokens = nn.Parameter(torch.randn(num_tokens, d_model))
        # "sine": frames get the fixed sinusoids plus a learned table that starts at zero
        table = torch.rand(num_tokens + max_len, d_model)
        if position == "sine":
            table[num_tokens:] = 0.0
        self.position = nn.Parameter(table)
        self.register_buffer(
            "frame_sine",
            frame_sinusoids(max_len, d_model) if position == "sine" else torch.zeros(0),
            persistent=False,
        )

    def forward(
        self,
        features: Tensor,
        lengths: Tensor | Sequence[int] | None = None,
        mask: Tensor | None = None,
    ) -> Tensor:
        """features (B, T, F), with lengths (B,) or mask (B, T) (neither: all frames valid).

        Returns z, (B, N, D). What lies in padded frames never matters (it is zeroed first).
        """
        if features.dim() != 3 or features.shape[-1] != self.num_features:
            raise ValueError(
                f"features must be (B, T, {self.num_features}), got {tuple(features.shape)}"
            )
        batch, frames, _ = features.shape
        if lengths is None and mask is None:
            lengths = torch.full((batch,), frames, dtype=torch.int64, device=features.device)
        lengths, mask = _lengths_and_mask(lengths, mask, batch, self.max_len, frames)
        lengths, mask = lengths.to(features.device), mask.to(features.device)
        n = self.num_tokens
        # Zeroing padding keeps NaN/inf there from reaching valid outputs (0 * NaN = NaN).
        x = self.frame_embedding(torch.where(mask[..., None], features, 0.0))
        x = torch.cat([self.latent_tokens.expand(batch, n, -1), x], dim=1)
        x = x + self.position[: n + frames]
        if self.position_mode == "sine":
            x = torch.cat([x[:, :n], x[:, n:] + self.frame_sine[:frames].to(x.dtype)], dim=1)
        valid = torch.cat([mask.new_ones(batch, n), mask], dim=1)
        attn_mask = None
        if self.token_mode == "temporal":
            attn_mask = ~temporal_attention_allowed(lengths, n, frames)
        out = self.transformer(x, src_key_padding_mask=~valid, mask=attn_mask)
        return out[:, :n]


class MotionDecoder(nn.Module):
    """D: latent tokens (B, N, D) and lengths -> motion features (B, T, F), T = max length.

    As MLD's decoder (MldVae.decode): one query per output frame, zeros plus a learned
    position embedding; the skip decoder over the queries (padded ones masked) with the latent
    tokens as memory; a final Linear(D -> F); padded frames set to exactly 0. Our additions:
    the memory gets a learned token-position embedding (MLD's single token needed none), and in
    "temporal" mode queries get `relative_time_embedding(t / L)` and token i gets
    `relative_time_embedding((i + 0.5) / N)`, so frame t of any clip length can find the token
    whose span holds it (the encoder's windows use the same axis). The absolute position
    embedding stays: it carries frame indices that L-relative time does not.

    Arguments as MotionEncoder; max_len bounds T.
    """

    def __init__(
        self,
        num_features: int,
        num_tokens: int,
        d_model: int,
        num_layers: int = 9,
        num_heads: int = 4,
        ff_size: int = 1024,
        dropout: float = 0.1,
        skip: bool = True,
        token_mode: TokenMode = "global",
        max_len: int = 512,
        activation: Activation = "gelu",
        position: PositionMode = "learned",
        reach: int | None = None,
        smoothing: float = 0.0,
    ) -> None:
        super().__init__()
        _check_motion_sizes(num_features, num_tokens, max_len, token_mode)
        _check_position(position)
        if reach is not None and (token_mode != "temporal" or reach < 0):
            raise ValueError(
                f"reach (the decoder's local read) needs token_mode 'temporal' and "
                f"reach >= 0, got reach={reach} with token_mode {token_mode!r}"
            )
        self.reach = reach
        if smoothing < 0:
            raise ValueError(f"smoothing (sigma in frames) must be >= 0, got {smoothing}")
        self.smoothing = smoothing
        self.num_features, self.num_tokens, self.d_model = num_features, num_tokens, d_model
        self.token_mode, self.max_len, self.position_mode = token_mode, max_len, position
        self.transformer = SkipTransformerDecoder(
            d_model, num_layers, num_heads, ff_size, dropout, activation, skip
        )
        # "learned": as MLD, U[0, 1); "sine": fixed sinusoids plus a learned table from zero
        self.frame_position = nn.Parameter(
            torch.rand(max_len, d_model) if position == "learned" else torch.zeros(max_len, d_model)
        )
        self.register_buffer(
            "frame_sine",
            frame_sinusoids(max_len, d_model) if position == "sine" else torch.zeros(0),
            persistent=False,
        )
        self.token_position = nn.Parameter(torch.rand(num_tokens, d_model))
        self.final_layer = nn.Linear(d_model, num_features)
        centres = (torch.arange(num_tokens, dtype=torch.float32) + 0.5) / num_tokens
        # A fixed function of N: a buffer, so it follows .to(device) but is not saved.
        self.register_buffer(
            "token_time", relative_time_embedding(centres, d_model, num_tokens), persistent=False
        )

    def forward(
        self,
        latent: Tensor,
        lengths: Tensor | Sequence[int] | None = None,
        mask: Tensor | None = None,
    ) -> Tensor:
        """latent (B, N, D) with lengths (B,) or mask (B, T) -> features (B, T, F).

        With lengths, T = max(lengths); a mask sets T to its width (outputs on valid frames do
        not depend on T). Frames at or after a sample's length are exactly 0.
        """
        if latent.dim() != 3 or latent.shape[1:] != (self.num_tokens, self.d_model):
            raise ValueError(
                f"latent must be (B, {self.num_tokens}, {self.d_model}), got {tuple(latent.shape)}"
            )
        batch = latent.shape[0]
        lengths, mask = _lengths_and_mask(lengths, mask, batch, self.max_len)
        lengths, mask = lengths.to(latent.device), mask.to(latent.device)
        frames = mask.shape[1]
        queries = self.frame_position[:frames].expand(batch, -1, -1)  # zeros + position
        if self.position_mode == "sine":
            queries = queries + self.frame_sine[:frames].to(latent.dtype)
        memory = latent + self.token_position
        if self.token_mode == "temporal":
            t = torch.arange(frames, device=latent.device, dtype=latent.dtype)
            u = t[None, :] / lengths[:, None].to(latent.dtype)  # (B, T)
            queries = queries + relative_time_embedding(u, self.d_model, self.num_tokens)
            memory = memory + self.token_time.to(latent.dtype)
        blocked = None
        if self.reach is not None:
            blocked = ~temporal_memory_allowed(lengths, self.num_tokens, frames, self.reach)
        out = self.final_layer(
            self.transformer(queries, memory, tgt_key_padding_mask=~mask, memory_mask=blocked)
        )
        if self.smoothing:  # the local read's token-boundary steps, filtered (docs/tokenizer.md)
            return smooth_in_time(out, mask, self.smoothing)
        return torch.where(mask[..., None], out, 0.0)
