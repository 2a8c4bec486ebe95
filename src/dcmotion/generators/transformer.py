"""What the two token generators share: their config, the text condition, and the transformer stack.

The condition is plain tensors, so the generators do not depend on any text encoder:

    cond       (B, C)      pooled sentence vector (all-MiniLM-L6-v2: C = 384)
    words      (B, L, C')  per-word features, optional (read only with `cross_attention`)
    word_mask  (B, L) bool True on real words (None: all real)

The null condition of classifier-free guidance is cond = 0 and no words (MoMask's zero vector).
With cross-attention the attention memory always holds one learned null slot before the words,
so "no words" is a valid memory and attention never normalises over an empty set.

Sequence layout: [text token, length token, token embeddings + learned positions]. The target
length enters as its own prefix token, an embedding of the length in units of 4 frames, rather
than being added to the text token: the unconditional pass of guidance drops the text but keeps
the length token, so guidance amplifies what the text says and never the length.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from dcmotion.generators.length import (
    MAX_LENGTH_UNITS,
    MIN_LENGTH_UNITS,
    UNIT_LENGTH,
    check_lengths,
)
from dcmotion.int8 import in_projection

__all__ = [
    "GeneratorConfig",
    "ConditionalTransformer",
    "check_condition",
    "check_training_batch",
    "drop_condition",
    "null_condition",
    "check_tokens",
    "StepCondition",
    "WordMemory",
    "prepare_condition",
]


@dataclass
class GeneratorConfig:
    """Sizes shared by the masked and the autoregressive generator.

    The paper gives none for its generator; the defaults are MoMask's masked transformer (d 384,
    8 layers, 6 heads, ff 1024; MoMask options/train_option.py) with the paper's K and N.
    """

    num_codes: int = 2048  # K, the tokenizer's codebook size
    num_tokens: int = 16  # N, structural tokens per motion
    cond_dim: int = 384  # C, pooled text vector
    word_dim: int | None = None  # C', per-word features (None: = cond_dim)
    cross_attention: bool = False  # attend to word features in every layer
    d_model: int = 384
    num_layers: int = 8
    num_heads: int = 6
    ff_size: int = 1024
    dropout: float = 0.2  # MoMask
    cond_drop_prob: float = 0.1  # classifier-free guidance: text replaced by the null condition
    unit_length: int = UNIT_LENGTH  # frames per length unit
    min_length_units: int = MIN_LENGTH_UNITS  # 20 frames
    max_length_units: int = MAX_LENGTH_UNITS  # 196 frames
    # classifier-free guidance that sampling uses when none is given (MoMask samples with 4;
    # `dcmotion bundle --guidance` stores a model's own)
    sampling_guidance: float = 4.0

    def validate(self) -> None:
        for name in (
            "num_codes",
            "num_tokens",
            "cond_dim",
            "d_model",
            "num_layers",
            "num_heads",
            "ff_size",
            "unit_length",
        ):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        if self.word_dim is not None and self.word_dim < 1:
            raise ValueError(f"word_dim must be positive or null, got {self.word_dim}")
        if self.d_model % self.num_heads:
            raise ValueError(
                f"d_model ({self.d_model}) must be divisible by num_heads ({self.num_heads})"
            )
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {self.dropout}")
        if not 0.0 <= self.cond_drop_prob <= 1.0:
            raise ValueError(f"cond_drop_prob must be in [0, 1], got {self.cond_drop_prob}")
        check_sampling_guidance(self.sampling_guidance)
        if not 1 <= self.min_length_units <= self.max_length_units:
            raise ValueError(
                f"need 1 <= min_length_units ({self.min_length_units}) <= "
                f"max_length_units ({self.max_length_units})"
            )

    @property
    def words_dim(self) -> int:
        return self.cond_dim if self.word_dim is None else self.word_dim


#: the largest token guidance sampling accepts (far above any useful scale; the bound keeps
#: the logits finite)
GUIDANCE_MAX = 100.0


def check_sampling_guidance(scale: float) -> None:
    """ValueError unless `scale` is a finite number in [0, GUIDANCE_MAX]."""
    if (
        isinstance(scale, bool)
        or not isinstance(scale, int | float)
        or not 0.0 <= scale <= GUIDANCE_MAX
    ):
        raise ValueError(f"token guidance must be a number in [0, {GUIDANCE_MAX:g}], got {scale!r}")


def check_tokens(
    tokens: Tensor, config: GeneratorConfig, name: str = "tokens", allow: tuple[int, ...] = ()
) -> None:
    """Raise ValueError unless `tokens` is (B, N) integer with ids in [0, K) (or in `allow`)."""
    if tokens.dim() != 2 or tokens.shape[1] != config.num_tokens:
        raise ValueError(f"{name} must be (B, N = {config.num_tokens}), got {tuple(tokens.shape)}")
    if tokens.is_floating_point() or tokens.dtype == torch.bool:
        raise ValueError(f"{name} must be integer ids, got dtype {tokens.dtype}")
    bad = (tokens < 0) | (tokens >= config.num_codes)
    for extra in allow:
        bad &= tokens != extra
    if bad.any():
        raise ValueError(
            f"{name} holds id {int(tokens[bad][0])}, outside [0, K = {config.num_codes})"
        )


def check_condition(
    cond: Tensor,
    words: Tensor | None,
    word_mask: Tensor | None,
    config: GeneratorConfig,
) -> tuple[Tensor, Tensor | None, Tensor | None]:
    """Validate the condition tensors (module docstring); returns (cond, words, word_mask) with
    word_mask filled in (all True) when words are given without one. Words are dropped (None)
    when the model has no cross-attention."""
    if cond.dim() != 2 or cond.shape[1] != config.cond_dim:
        raise ValueError(f"cond must be (B, C = {config.cond_dim}), got {tuple(cond.shape)}")
    if not config.cross_attention or words is None:
        return cond, None, None
    batch = cond.shape[0]
    if words.dim() != 3 or words.shape[0] != batch or words.shape[2] != config.words_dim:
        raise ValueError(
            f"words must be (B = {batch}, L, C' = {config.words_dim}), got {tuple(words.shape)}"
        )
    if word_mask is None:
        word_mask = torch.ones(words.shape[:2], dtype=torch.bool, device=words.device)
    if word_mask.shape != words.shape[:2] or word_mask.dtype != torch.bool:
        raise ValueError(
            f"word_mask must be bool {tuple(words.shape[:2])}, got "
            f"{word_mask.dtype} {tuple(word_mask.shape)}"
        )
    return cond, words, word_mask


def check_training_batch(
    tokens: Tensor,
    cond: Tensor,
    lengths: Tensor | Sequence[int],
    words: Tensor | None,
    word_mask: Tensor | None,
    config: GeneratorConfig,
) -> tuple[Tensor, Tensor | None, Tensor | None, Tensor]:
    """Validate one training batch of either generator's `loss`.

    tokens (B, N) ids, cond (B, C), lengths (B,) in frames, optional words (B, L, C') and
    word_mask (B, L). Returns (cond, words, word_mask) as `check_condition` does and the
    lengths in token units (B,) on cond's device.
    """
    check_tokens(tokens, config)
    cond, words, word_mask = check_condition(cond, words, word_mask, config)
    if tokens.shape[0] != cond.shape[0]:
        raise ValueError(f"tokens has batch {tokens.shape[0]}, cond {cond.shape[0]}")
    units = check_lengths(
        lengths,
        config.min_length_units,
        config.max_length_units,
        config.unit_length,
        batch=cond.shape[0],
    ).to(cond.device)
    return cond, words, word_mask, units


def null_condition(cond: Tensor, word_mask: Tensor | None) -> tuple[Tensor, Tensor | None]:
    """The unconditional input: cond = 0 and every word masked out."""
    return torch.zeros_like(cond), None if word_mask is None else torch.zeros_like(word_mask)


def drop_condition(
    cond: Tensor,
    word_mask: Tensor | None,
    prob: float,
    generator: torch.Generator | None = None,
) -> tuple[Tensor, Tensor | None, Tensor]:
    """Condition dropout: replace each sample's condition by the null one with probability p.

    Returns (cond (B, C), word_mask (B, L) or None, dropped (B,) bool).
    """
    dropped = torch.rand(cond.shape[0], generator=generator, device=cond.device) < prob
    cond = cond.masked_fill(dropped[:, None], 0.0)
    if word_mask is not None:
        word_mask = word_mask & ~dropped[:, None]
    return cond, word_mask, dropped


@dataclass
class WordMemory:
    """The cross-attention of every layer as far as it does not change across sampling steps.

    The first A rows of the batch attend to [null slot, their words]; the other B - A rows
    have no words (the null condition of guidance), and attention over the null slot alone
    returns that slot's value whatever the query, so their cross-attention output is one
    constant vector per layer.

    keys[i], values[i]  (A, heads, 1 + L, d / heads)  layer i's projections of [null, words]
    keep                (A, 1 + L) bool               True on slots to attend to
    null_outputs[i]     (1, 1, d)                     layer i's output for a row without words
    """

    keys: list[Tensor]
    values: list[Tensor]
    keep: Tensor
    null_outputs: list[Tensor]

    @property
    def attending(self) -> int:
        """A, the rows that attend to words."""
        return self.keep.shape[0]


@dataclass
class StepCondition:
    """The condition of every step of a sampling loop, built once by `prepare_condition`.

    Guided (guidance != 1): cond (2B, C), units (2B,), words (2B, L, C') and word_mask (2B, L)
    hold the conditional rows then the null ones (`null_condition`); otherwise (B, ...).
    memory: the words' keys and values of every layer (eval mode with cross-attention), else
    None and the layers read the words.
    """

    cond: Tensor
    units: Tensor
    words: Tensor | None
    word_mask: Tensor | None
    memory: WordMemory | None
    guidance: float


def prepare_condition(
    transformer: ConditionalTransformer,
    cond: Tensor,
    units: Tensor,
    words: Tensor | None,
    word_mask: Tensor | None,
    guidance: float,
) -> StepCondition:
    """What does not change across a sampling loop's steps, computed once: the [conditional,
    null] doubling of classifier-free guidance and the words' cross-attention keys and values
    of every layer (`ConditionalTransformer.word_memory`, in eval mode: dropout would change
    them at every step)."""
    if guidance != 1.0:
        null_cond, null_mask = null_condition(cond, word_mask)
        cond, units = torch.cat([cond, null_cond]), torch.cat([units, units])
        if words is not None:
            words, word_mask = torch.cat([words, words]), torch.cat([word_mask, null_mask])
    memory = None
    if transformer.config.cross_attention and not transformer.training:
        # the rows that attend to words: none without words, else the conditional half of a
        # guided batch (its null half sees no word) or every row
        attending = 0 if words is None else len(cond) // 2 if guidance != 1.0 else len(cond)
        memory = transformer.word_memory(words, word_mask, attending)
    return StepCondition(cond, units, words, word_mask, memory, guidance)


def guided_logits(logits_fn, inputs: Tensor, step: StepCondition) -> Tensor:
    """Classifier-free guidance around `logits_fn(inputs, cond, units, words, word_mask,
    memory)` (B, n, K), the condition from `prepare_condition`.

    Scale 1 is the conditional model itself (no unconditional pass); otherwise one doubled
    batch gives uncond + s (cond - uncond) with the null condition (`null_condition`).
    """
    from dcmotion.generators.sampling import guide

    if step.guidance == 1.0:
        return logits_fn(inputs, step.cond, step.units, step.words, step.word_mask, step.memory)
    both = logits_fn(
        torch.cat([inputs, inputs]), step.cond, step.units, step.words, step.word_mask, step.memory
    )
    cond_logits, uncond_logits = both.chunk(2)
    return guide(cond_logits, uncond_logits, step.guidance)


def init_weights(module: nn.Module) -> None:
    """GPT / MoMask initialisation: N(0, 0.02) weights and zero biases keep the first logits
    near uniform, so training starts at a loss of about log K."""
    if isinstance(module, nn.Linear | nn.Embedding):
        nn.init.normal_(module.weight, std=0.02)
        if isinstance(module, nn.Linear) and module.bias is not None:
            nn.init.zeros_(module.bias)
    elif isinstance(module, nn.LayerNorm):
        nn.init.ones_(module.weight)
        nn.init.zeros_(module.bias)


def _split_heads(t: Tensor, heads: int) -> Tensor:
    """(B, L, d) -> (B, heads, L, d / heads)."""
    batch, size, dim = t.shape
    return t.view(batch, size, heads, dim // heads).transpose(1, 2)


def _attention(
    attn: nn.MultiheadAttention,
    query: Tensor,
    memory: Tensor | tuple[Tensor, Tensor] | None = None,
    keep: Tensor | None = None,
    causal: bool = False,
) -> Tensor:
    """`nn.MultiheadAttention` (batch first, no dropout) computed on batch-first tensors.

    query (B, Q, d); memory (B, K, d), or its projected (keys, values) (B, heads, K, d / heads)
    (`memory_projections`), or None for self-attention; keep (B, K) bool, True on keys to
    attend to; causal blocks later positions. Returns (B, Q, d). torch's module transposes to
    (Q, B, d) first, and under bfloat16 autocast its projections of that non-contiguous layout
    go through a batched matmul that copies the weight once per position; here every
    projection is one matrix product.
    """
    batch, size, dim = query.shape
    heads = attn.num_heads
    if memory is None:
        q, k, v = (_split_heads(t, heads) for t in in_projection(attn, query).chunk(3, dim=-1))
    else:
        q = _split_heads(in_projection(attn, query, "q"), heads)
        k, v = memory if isinstance(memory, tuple) else memory_projections(attn, memory)
    mask = None if keep is None else keep[:, None, None, :]
    out = _attend(q, k, v, mask, causal)
    return attn.out_proj(out.transpose(1, 2).reshape(batch, size, dim))


def _attend(q: Tensor, k: Tensor, v: Tensor, keep: Tensor | None, causal: bool) -> Tensor:
    """Attention over (B, heads, L, d_h) with keep (bool, broadcastable to the scores) or None:
    torch's fused kernel in float32, `_plain_attention` otherwise (bfloat16: the fused CPU
    kernel is slower than three ops at these sizes). `causal` applies only without keep."""
    if q.dtype in (torch.float32, torch.float64):
        return F.scaled_dot_product_attention(
            q, k, v, attn_mask=keep, is_causal=causal and keep is None
        )
    return _plain_attention(q, k, v, keep, causal)


def _plain_attention(q: Tensor, k: Tensor, v: Tensor, keep: Tensor | None, causal: bool) -> Tensor:
    """softmax(q k^T / sqrt(d_h)) v over (B, heads, L, d_h), the softmax in float32; keep bool
    broadcastable to the scores (B, heads, Q, K), e.g. (B, 1, 1, K), or None; causal blocks
    later keys."""
    scores = torch.matmul(q, k.transpose(-1, -2)).float() * q.shape[-1] ** -0.5
    if causal:
        size = scores.shape[-1]
        later = torch.ones(size, size, dtype=torch.bool, device=q.device).triu(1)
        scores = scores.masked_fill(later, float("-inf"))
    if keep is not None:
        scores = scores.masked_fill(~keep, float("-inf"))
    return torch.matmul(scores.softmax(-1).to(v.dtype), v)


def memory_projections(attn: nn.MultiheadAttention, memory: Tensor) -> tuple[Tensor, Tensor]:
    """The keys and values of `attn` for memory (B, K, d): two (B, heads, K, d / heads)."""
    k, v = in_projection(attn, memory, "kv").chunk(2, dim=-1)
    return _split_heads(k, attn.num_heads), _split_heads(v, attn.num_heads)


@dataclass
class KeyValueCache:
    """The self-attention keys and values of the positions a left-to-right decoder has seen.

    buffers[i]  (2, B, heads, capacity, d / heads)  layer i's keys ([0]) and values ([1]);
    positions 0..length-1 (the text and length tokens first) are filled. `_cached_self_attention`
    allocates a layer's buffer on its first call (capacity: the longest sequence the decoder
    will see) and writes each new position in place, so a step copies its own keys and values
    only, not the whole past.
    """

    capacity: int
    buffers: list[Tensor] = field(default_factory=list)
    length: int = 0  # positions filled in every layer; advanced by `advance` after a call

    def check_room(self, size: int) -> None:
        """Raise ValueError unless `size` more positions fit."""
        if self.length + size > self.capacity:
            raise ValueError(
                f"the cache holds {self.length} of {self.capacity} positions; "
                f"{size} more do not fit"
            )

    def advance(self, size: int) -> None:
        """Count `size` more positions as filled (after `check_room(size)` and every layer has
        written them)."""
        self.length += size


def _cached_self_attention(
    attn: nn.MultiheadAttention, query: Tensor, cache: KeyValueCache, index: int
) -> Tensor:
    """Causal self-attention of the next Q positions query (B, Q, d) over the n cached ones and
    themselves -> (B, Q, d), as `_attention(attn, all positions, causal=True)` gives for those
    rows (a position's keys do not depend on later ones). Writes the Q positions' keys and
    values into layer `index`'s buffer of `cache` at n..n+Q-1 (the caller advances it)."""
    batch, size, dim = query.shape
    heads = attn.num_heads
    # (B, Q, 3d) -> (3, B, heads, Q, d / heads): q, k, v with their heads split, in few ops
    qkv = (
        in_projection(attn, query).view(batch, size, 3, heads, dim // heads).permute(2, 0, 3, 1, 4)
    )
    past = cache.length
    if index == len(cache.buffers):
        shape = (2, batch, heads, cache.capacity, dim // heads)
        cache.buffers.append(qkv.new_empty(shape))
    buffer = cache.buffers[index]
    if buffer.shape[1] != batch or buffer.dtype != qkv.dtype:
        raise ValueError(
            f"the cache holds {buffer.shape[1]} rows of {buffer.dtype}, the new positions "
            f"{batch} of {qkv.dtype}"
        )
    buffer[:, :, :, past : past + size] = qkv[1:]
    keys, values = buffer[:, :, :, : past + size].unbind(0)
    keep = None
    if size > 1:  # new position j sees the past and new positions up to j
        keep = torch.ones(size, past + size, dtype=torch.bool, device=query.device).tril(past)
    out = _attend(qkv[0], keys, values, keep, causal=False)
    return attn.out_proj(out.transpose(1, 2).reshape(batch, size, dim))


def _fixed_self_attention(
    attn: nn.MultiheadAttention, query: Tensor, keys: Tensor, values: Tensor, position: Tensor
) -> Tensor:
    """`_cached_self_attention` for one new position in shapes that do not change from step to
    step, for `torch.compile`: query (B, 1, d); keys and values (B, heads, capacity, d / heads),
    written in place at `position` (1,) int64; the step attends over the whole capacity with
    the positions after `position` masked out. Returns (B, 1, d)."""
    batch, size, dim = query.shape
    heads, capacity = attn.num_heads, keys.shape[2]
    qkv = in_projection(attn, query).view(batch, 1, 3, heads, dim // heads)
    q, k, v = qkv.permute(2, 0, 3, 1, 4)
    keys.index_copy_(2, position, k)
    values.index_copy_(2, position, v)
    keep = (torch.arange(capacity, device=query.device) <= position)[None, None, None, :]
    out = _attend(q, keys, values, keep, causal=False)
    return attn.out_proj(out.transpose(1, 2).reshape(batch, 1, dim))


def _decoder_layer(
    layer: nn.TransformerDecoderLayer,
    x: Tensor,
    memory: WordMemory,
    index: int,
    causal: bool,
    cache: KeyValueCache | None = None,
) -> Tensor:
    """A pre-norm `nn.TransformerDecoderLayer` in eval mode (dropout off) by `_attention`: the
    same parameters and the same result, without torch's (Q, B, d) transposes. Layer `index`'s
    cross-attention reads `memory`: the first A rows attend to their keys and values, the
    others add the null output. With `cache` (causal), x is the next positions only and the
    self-attention reads and extends the cache."""
    if cache is None:
        x = x + _attention(layer.self_attn, layer.norm1(x), causal=causal)
    else:
        x = x + _cached_self_attention(layer.self_attn, layer.norm1(x), cache, index)
    attending, (batch, size, dim) = memory.attending, x.shape
    kv = (memory.keys[index], memory.values[index])
    null = memory.null_outputs[index].to(x.dtype).expand(batch - attending, size, dim)
    if attending == 0:
        cross = null
    else:
        cross = _attention(layer.multihead_attn, layer.norm2(x[:attending]), kv, memory.keep)
        if attending < batch:
            cross = torch.cat([cross, null.to(cross.dtype)])
    x = x + cross
    return x + layer.linear2(layer.activation(layer.linear1(layer.norm3(x))))


def _encoder_layer(
    layer: nn.TransformerEncoderLayer,
    x: Tensor,
    index: int,
    causal: bool,
    cache: KeyValueCache | None = None,
) -> Tensor:
    """A pre-norm `nn.TransformerEncoderLayer` in eval mode by `_attention`, as
    `_decoder_layer` without the cross-attention: x (B, L, d), or with `cache` (causal) the next
    positions only, the self-attention reading and extending the cache. The full pass runs an
    int8 copy's layers (`dcmotion.int8.int8_copy`), whose float weights torch's forward reads."""
    if cache is None:
        x = x + _attention(layer.self_attn, layer.norm1(x), causal=causal)
    else:
        x = x + _cached_self_attention(layer.self_attn, layer.norm1(x), cache, index)
    return x + layer.linear2(layer.activation(layer.linear1(layer.norm2(x))))


class ConditionalTransformer(nn.Module):
    """The stack both generators run: [text, length, tokens] (B, 2 + n, d) -> (B, 2 + n, d).

    Pre-norm torch layers (stable at small sizes without warm-up), GELU, a final LayerNorm.
    With `cross_attention` each layer also attends to [null slot, projected words].
    """

    def __init__(self, config: GeneratorConfig) -> None:
        super().__init__()
        c = config
        self.config = config
        self.text_proj = nn.Linear(c.cond_dim, c.d_model)
        # one row per length unit 0..max; rows below min_length_units are never used
        self.length_embedding = nn.Embedding(c.max_length_units + 1, c.d_model)
        self.position = nn.Parameter(torch.zeros(c.num_tokens, c.d_model))
        layer = dict(
            d_model=c.d_model,
            nhead=c.num_heads,
            dim_feedforward=c.ff_size,
            dropout=c.dropout,
            activation="gelu",
            batch_first=True,
            norm_first=True,
        )
        if c.cross_attention:
            self.word_proj = nn.Linear(c.words_dim, c.d_model)
            self.null_word = nn.Parameter(torch.zeros(1, 1, c.d_model))
            self.layers = nn.ModuleList(
                nn.TransformerDecoderLayer(**layer) for _ in range(c.num_layers)
            )
        else:
            self.layers = nn.ModuleList(
                nn.TransformerEncoderLayer(**layer) for _ in range(c.num_layers)
            )
        self.norm = nn.LayerNorm(c.d_model)
        self.apply(init_weights)
        nn.init.normal_(self.position, std=0.02)
        if c.cross_attention:
            nn.init.normal_(self.null_word, std=0.02)

    def forward(
        self,
        token_embeddings: Tensor,
        cond: Tensor,
        units: Tensor,
        *,
        causal: bool = False,
        words: Tensor | None = None,
        word_mask: Tensor | None = None,
        memory: WordMemory | None = None,
    ) -> Tensor:
        """token_embeddings (B, n, d) with n <= N, cond (B, C), units (B,) -> (B, 2 + n, d).

        Learned positions 0..n-1 are added to the tokens; the two prefix tokens have none (they
        are told apart by their own projections). `causal` blocks attention to later positions.
        `memory` (eval mode, cross-attention): the words' keys and values from `word_memory`,
        in place of words and word_mask.
        """
        batch, n = token_embeddings.shape[:2]
        x = torch.cat([self._prefix(cond, units), token_embeddings + self.position[:n]], dim=1)
        mask = None
        if causal:
            size = x.shape[1]
            mask = torch.full((size, size), float("-inf"), device=x.device).triu(1)
        if self.config.cross_attention and self.training:  # torch's layer, with its dropout
            if memory is not None:
                raise ValueError("a precomputed word memory is for eval mode (no dropout)")
            slots, keep = self._memory(words, word_mask, batch)
            for layer in self.layers:
                x = layer(
                    x, slots, tgt_mask=mask, tgt_is_causal=causal, memory_key_padding_mask=~keep
                )
        elif self.config.cross_attention:
            if memory is None:
                memory = self.word_memory(words, word_mask, 0 if words is None else batch)
            for i, layer in enumerate(self.layers):
                x = _decoder_layer(layer, x, memory, i, causal)
        else:
            for layer in self.layers:
                if hasattr(layer.self_attn, "int8_in_proj"):  # `dcmotion.int8.int8_copy`
                    x = _encoder_layer(layer, x, 0, causal)
                else:
                    x = layer(x, src_mask=mask, is_causal=causal)
        return self.norm(x)

    def extend(
        self,
        token_embeddings: Tensor,
        cache: KeyValueCache,
        *,
        cond: Tensor | None = None,
        units: Tensor | None = None,
        memory: WordMemory | None = None,
    ) -> Tensor:
        """Causal decoding with a key/value cache (eval mode): the outputs (B, q, d) of the next
        positions, the same as `forward(..., causal=True)`'s rows for them.

        The first call (an empty cache) takes cond (B, C) and units (B,) and runs the text and
        length tokens before token_embeddings (B, n, d), n >= 0: it returns (B, 2 + n, d). Later
        calls take only the next tokens' embeddings (B, q, d); learned positions continue from
        the cache. `memory`: the words' keys and values (`word_memory`) of a cross-attention
        model. Cost per call: the new positions only, not the prefix again.
        """
        if self.training:
            raise ValueError("decoding with a key/value cache is for eval mode (no dropout)")
        start = cache.length
        if start == 0 and (cond is None or units is None):
            raise ValueError("the first call on an empty cache needs cond and units")
        n = token_embeddings.shape[1]
        first = max(0, start - 2)  # index of the first new token among y_1..y_N
        if first + n > self.config.num_tokens:
            raise ValueError(
                f"the cache holds {first} tokens; {n} more exceed N = {self.config.num_tokens}"
            )
        x = token_embeddings + self.position[first : first + n]
        if start == 0:
            x = torch.cat([self._prefix(cond, units), x], dim=1)
        cache.check_room(x.shape[1])
        if self.config.cross_attention:
            if memory is None:
                raise ValueError("a cross-attention model decodes with its word memory")
            for i, layer in enumerate(self.layers):
                x = _decoder_layer(layer, x, memory, i, causal=True, cache=cache)
        else:
            for i, layer in enumerate(self.layers):
                x = _encoder_layer(layer, x, i, causal=True, cache=cache)
        cache.advance(x.shape[1])
        return self.norm(x)

    def step_fixed(
        self, x: Tensor, position: Tensor, keys: list[Tensor], values: list[Tensor]
    ) -> Tensor:
        """One position of causal decoding in shapes that never change, the step that
        `torch.compile` turns into one graph (`AutoregressiveGenerator.generate(compiled=True)`):
        x (B, 1, d) the position's input (a prefix token, or a token embedding with its learned
        position added), position (1,) int64 its index in the sequence, keys and values one
        (B, heads, capacity, d / heads) buffer per layer, written in place at `position` and
        read up to it. Returns the normed output (B, 1, d): `extend`'s row for that position.
        Eval mode, models without cross-attention."""
        if self.training or self.config.cross_attention:
            raise ValueError("fixed-shape steps are for eval mode, without cross-attention")
        for i, layer in enumerate(self.layers):
            attn = layer.self_attn
            x = x + _fixed_self_attention(attn, layer.norm1(x), keys[i], values[i], position)
            x = x + layer.linear2(layer.activation(layer.linear1(layer.norm2(x))))
        return self.norm(x)

    def _prefix(self, cond: Tensor, units: Tensor) -> Tensor:
        """The text and length tokens (B, 2, d), without positions."""
        return torch.stack([self.text_proj(cond), self.length_embedding(units)], dim=1)

    def _memory(
        self, words: Tensor | None, word_mask: Tensor | None, batch: int
    ) -> tuple[Tensor, Tensor]:
        """The attention memory [null slot, projected words] (B, 1 + L, d) and its keep mask."""
        memory = self.null_word.expand(batch, 1, -1)
        keep = torch.ones(batch, 1, dtype=torch.bool, device=memory.device)
        if words is not None:
            memory = torch.cat([memory, self.word_proj(words)], dim=1)
            keep = torch.cat([keep, word_mask], dim=1)
        return memory, keep

    def word_memory(
        self, words: Tensor | None, word_mask: Tensor | None, attending: int
    ) -> WordMemory:
        """Every layer's cross-attention keys and values of [null slot, words] for the first
        `attending` rows (words (>= A, L, C'), word_mask (>= A, L) as in `forward`; the other
        rows have no words), and the constant output of a row without words, for a sampling
        loop to compute once."""
        if not self.config.cross_attention:
            raise ValueError("word_memory needs a model with cross_attention")
        if words is not None:
            words, word_mask = words[:attending], word_mask[:attending]
        slots, keep = self._memory(words, word_mask, attending)
        keys, values, null_outputs = [], [], []
        for layer in self.layers:
            k, v = memory_projections(layer.multihead_attn, slots)
            keys.append(k)
            values.append(v)
            # softmax over the null slot alone weighs it 1: the output is out_proj(its value)
            _, null_value = memory_projections(layer.multihead_attn, self.null_word)
            null_outputs.append(
                layer.multihead_attn.out_proj(null_value.transpose(1, 2).flatten(2))
            )
        return WordMemory(keys, values, keep, null_outputs)
