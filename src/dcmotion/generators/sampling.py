"""Drawing token ids from logits: classifier-free guidance, top-k, temperature, Gumbel-max.

Pure tensor functions shared by both generators. Sampling is Gumbel-max (argmax of logits / T
plus Gumbel noise), which draws exactly from softmax(logits / T) and takes its randomness from a
`torch.Generator` (or one per row of a batch: `dcmotion.seeding`), so a seeded generator gives
the same ids on every run. MoMask's evaluation samples the same way (its `gsample`).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from dcmotion.seeding import Generators, rand

__all__ = ["guide", "top_k_filter", "gumbel_max", "draw_ids", "sample_logits"]


def guide(cond_logits: Tensor, uncond_logits: Tensor, scale: float) -> Tensor:
    """Classifier-free guidance: uncond + s (cond - uncond). s = 1 is the conditional model,
    s = 0 the unconditional one, s > 1 sharpens towards the text."""
    return uncond_logits + scale * (cond_logits - uncond_logits)


def top_k_filter(logits: Tensor, k: int | None) -> Tensor:
    """Keep the k largest logits of the last axis, set the others to -inf (None or k >= K: all).

    MoMask's `topk_filter_thres = 0.9` keeps ceil(0.1 K) logits (52 of 512).
    """
    if k is None or k >= logits.shape[-1]:
        return logits
    if k < 1:
        raise ValueError(f"topk must be at least 1 (or None for no filter), got {k}")
    kth = logits.topk(k, dim=-1).values[..., -1:]
    return logits.masked_fill(logits < kth, float("-inf"))


def gumbel_max(logits: Tensor, temperature: float, u: Tensor) -> Tensor:
    """argmax(logits / T + g) over the last axis, g = -log(-log u) Gumbel noise made from
    uniform u (same shape): one draw from softmax(logits / T) per row (T > 0)."""
    gumbel = -torch.log(-torch.log(u.clamp(min=torch.finfo(u.dtype).tiny)))
    return (logits / temperature + gumbel).argmax(dim=-1)


def draw_ids(
    logits: Tensor,
    temperature: float = 1.0,
    topk: int | None = None,
    generator: Generators = None,
) -> Tensor:
    """Draw one id per row of `logits` (..., K) -> ids (...) int64: Gumbel-max over the top-k
    logits / temperature; temperature 0 takes the argmax of the filtered logits (no randomness
    used). generator: one for the whole tensor, or one per entry of the first axis (B
    generators for logits (B, ..., K): sample b's noise then comes from generator b alone)."""
    if not (math.isfinite(temperature) and temperature >= 0):
        raise ValueError(f"temperature must be a finite number >= 0, got {temperature}")
    filtered = top_k_filter(logits, topk)
    if temperature == 0:
        return filtered.argmax(dim=-1)
    u = rand(logits.shape, generator, device=logits.device, dtype=logits.dtype)
    return gumbel_max(filtered, temperature, u)


def sample_logits(
    logits: Tensor,
    temperature: float = 1.0,
    topk: int | None = None,
    generator: Generators = None,
) -> tuple[Tensor, Tensor]:
    """`draw_ids` and the drawn ids' confidence: (ids (...) int64, confidence (...)).

    The confidence is the probability of the drawn id under softmax(logits), i.e. before
    temperature and top-k (MoMask's rule), so the sampling settings change what is drawn but
    not how sure the model was of it.
    """
    ids = draw_ids(logits, temperature, topk, generator)
    confidence = logits.softmax(dim=-1).gather(-1, ids.unsqueeze(-1)).squeeze(-1)
    return ids, confidence
