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
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from dcmotion.generators.length import (
    MAX_LENGTH_UNITS,
    MIN_LENGTH_UNITS,
    UNIT_LENGTH,
    check_lengths,
)

__all__ = [
    "GeneratorConfig",
    "ConditionalTransformer",
    "check_condition",
    "check_training_batch",
    "drop_condition",
    "null_condition",
    "check_tokens",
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
        if not 1 <= self.min_length_units <= self.max_length_units:
            raise ValueError(
                f"need 1 <= min_length_units ({self.min_length_units}) <= "
                f"max_length_units ({self.max_length_units})"
            )

    @property
    def words_dim(self) -> int:
        return self.cond_dim if self.word_dim is None else self.word_dim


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


def guided_logits(
    logits_fn,
    inputs: Tensor,
    cond: Tensor,
    units: Tensor,
    words: Tensor | None,
    word_mask: Tensor | None,
    guidance: float,
) -> Tensor:
    """Classifier-free guidance around `logits_fn(inputs, cond, units, words, word_mask)`.

    Scale 1 is the conditional model itself (no unconditional pass); otherwise one doubled
    batch gives uncond + s (cond - uncond) with the null condition (`null_condition`).
    """
    from dcmotion.generators.sampling import guide

    if guidance == 1.0:
        return logits_fn(inputs, cond, units, words, word_mask)
    null_cond, null_mask = null_condition(cond, word_mask)
    both = logits_fn(
        torch.cat([inputs, inputs]),
        torch.cat([cond, null_cond]),
        torch.cat([units, units]),
        None if words is None else torch.cat([words, words]),
        None if word_mask is None else torch.cat([word_mask, null_mask]),
    )
    cond_logits, uncond_logits = both.chunk(2)
    return guide(cond_logits, uncond_logits, guidance)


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


def _attention(
    attn: nn.MultiheadAttention,
    query: Tensor,
    memory: Tensor | None = None,
    keep: Tensor | None = None,
    causal: bool = False,
) -> Tensor:
    """`nn.MultiheadAttention` (batch first, no dropout) computed on batch-first tensors.

    query (B, Q, d); memory (B, K, d) or None for self-attention; keep (B, K) bool, True on
    keys to attend to; causal blocks later positions. Returns (B, Q, d). torch's module
    transposes to (Q, B, d) first, and under bfloat16 autocast its projections of that
    non-contiguous layout go through a batched matmul that copies the weight once per
    position; here every projection is one matrix product.
    """
    batch, size, dim = query.shape
    heads = attn.num_heads
    weight, bias = attn.in_proj_weight, attn.in_proj_bias
    if memory is None:
        q, k, v = F.linear(query, weight, bias).chunk(3, dim=-1)
    else:
        q = F.linear(query, weight[:dim], bias[:dim])
        k, v = F.linear(memory, weight[dim:], bias[dim:]).chunk(2, dim=-1)

    def split(t: Tensor) -> Tensor:  # (B, L, d) -> (B, heads, L, d / heads)
        return t.view(batch, t.shape[1], heads, dim // heads).transpose(1, 2)

    mask = None if keep is None else keep[:, None, None, :]
    out = F.scaled_dot_product_attention(
        split(q), split(k), split(v), attn_mask=mask, is_causal=causal and mask is None
    )
    return attn.out_proj(out.transpose(1, 2).reshape(batch, size, dim))


def _decoder_layer(
    layer: nn.TransformerDecoderLayer, x: Tensor, memory: Tensor, keep: Tensor, causal: bool
) -> Tensor:
    """A pre-norm `nn.TransformerDecoderLayer` in eval mode (dropout off) by `_attention`: the
    same parameters and the same result, without torch's (Q, B, d) transposes."""
    x = x + _attention(layer.self_attn, layer.norm1(x), causal=causal)
    x = x + _attention(layer.multihead_attn, layer.norm2(x), memory, keep)
    return x + layer.linear2(layer.activation(layer.linear1(layer.norm3(x))))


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
    ) -> Tensor:
        """token_embeddings (B, n, d) with n <= N, cond (B, C), units (B,) -> (B, 2 + n, d).

        Learned positions 0..n-1 are added to the tokens; the two prefix tokens have none (they
        are told apart by their own projections). `causal` blocks attention to later positions.
        """
        batch, n = token_embeddings.shape[:2]
        prefix = torch.stack([self.text_proj(cond), self.length_embedding(units)], dim=1)
        x = torch.cat([prefix, token_embeddings + self.position[:n]], dim=1)
        mask = None
        if causal:
            size = x.shape[1]
            mask = torch.full((size, size), float("-inf"), device=x.device).triu(1)
        if self.config.cross_attention:
            memory = self.null_word.expand(batch, 1, -1)
            keep = torch.ones(batch, 1, dtype=torch.bool, device=x.device)
            if words is not None:
                memory = torch.cat([memory, self.word_proj(words)], dim=1)
                keep = torch.cat([keep, word_mask], dim=1)
            for layer in self.layers:
                if self.training:  # torch's layer, with its dropout
                    x = layer(
                        x,
                        memory,
                        tgt_mask=mask,
                        tgt_is_causal=causal,
                        memory_key_padding_mask=~keep,
                    )
                else:
                    x = _decoder_layer(layer, x, memory, keep, causal)
        else:
            for layer in self.layers:
                x = layer(x, src_mask=mask, is_causal=causal)
        return self.norm(x)
