"""Per-sample random streams: every sample of a batch draws from its own `torch.Generator`.

A generated motion should depend on its prompt, its length, the settings, the seed and which
sample of that prompt it is, never on the other prompts it happened to be batched with. So the
pipeline gives sample b its own generator, seeded from (seed, text, sample index) through
sha256 (stable across processes and Python versions, unlike the salted built-in `hash`), and
every random draw of a batch is made row by row, sample b's rows from generator b:

    lengths  (B,)        one multinomial draw per sample          (`multinomial`)
    tokens   (B, N, K)   Gumbel noise per masked step             (`rand`)
    noise    (B, ...)    the DDIM start noise x_T (and eta noise)  (`randn`)

Drawn this way, a batch of B samples takes the same random numbers as B one-sample calls, so
it gives the same motions (to the rounding of batched matrix products: docs/performance.md).

The functions accept either one generator for the whole batch (the tensor is drawn in one call,
as `torch.rand(shape, generator=g)` would) or a sequence of B generators, one per row; rows are
drawn on the CPU and moved to `device`, so a seed gives the same numbers on every device.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence

import torch
from torch import Tensor

__all__ = [
    "Generators",
    "sample_seed",
    "sample_generators",
    "occurrence_indices",
    "rand",
    "randn",
    "multinomial",
    "check_seed",
    "SEED_MAX",
]

#: One generator for the whole batch, one per sample (a sequence of B), or None (global RNG).
Generators = torch.Generator | Sequence[torch.Generator] | None

#: Seeds are integers in [0, SEED_MAX] (what `torch.Generator.manual_seed` takes: 64 bits).
SEED_MAX = 2**64 - 1


def check_seed(seed: int) -> int:
    """`seed` as an int in [0, SEED_MAX]; ValueError naming the value and the range otherwise."""
    if isinstance(seed, bool) or not isinstance(seed, int):
        try:
            as_int = int(seed)
        except (TypeError, ValueError, OverflowError):
            raise ValueError(f"seed {seed!r}: expected an integer in [0, 2**64 - 1]") from None
        if as_int != seed:
            raise ValueError(f"seed {seed!r}: expected an integer in [0, 2**64 - 1]")
        seed = as_int
    if not 0 <= seed <= SEED_MAX:
        raise ValueError(f"seed {seed}: expected an integer in [0, 2**64 - 1]")
    return seed


def sample_seed(seed: int, text: str, sample: int = 0) -> int:
    """The 63-bit seed of sample `sample` of `text` under the user's `seed`: the first 8 bytes
    of sha256("dcmotion\\0{seed}\\0{sample}\\0{text}") (the same on every machine)."""
    seed = check_seed(seed)
    if sample < 0:
        raise ValueError(f"sample index must be >= 0, got {sample}")
    key = f"dcmotion\0{seed}\0{int(sample)}\0{text}".encode()
    return int.from_bytes(hashlib.sha256(key).digest()[:8], "little") & (2**63 - 1)


def occurrence_indices(texts: Sequence[str]) -> list[int]:
    """For each text, how many times the same text came before it: ["a", "b", "a"] -> [0, 0, 1],
    so repeated prompts in one batch are different samples."""
    seen: dict[str, int] = {}
    out = []
    for text in texts:
        out.append(seen.get(text, 0))
        seen[text] = out[-1] + 1
    return out


def sample_generators(
    seed: int, texts: Sequence[str], samples: Sequence[int] | None = None
) -> list[torch.Generator]:
    """One CPU generator per text, seeded by `sample_seed(seed, text, sample)`; `samples`
    defaults to `occurrence_indices(texts)`."""
    samples = occurrence_indices(texts) if samples is None else list(samples)
    if len(samples) != len(texts):
        raise ValueError(f"{len(samples)} sample indices for {len(texts)} texts")
    return [torch.Generator().manual_seed(sample_seed(seed, t, k)) for t, k in zip(texts, samples)]


def _per_row(generator: Generators, shape: Sequence[int]) -> list[torch.Generator] | None:
    if generator is None or isinstance(generator, torch.Generator):
        return None
    rows = list(generator)
    if not shape or len(rows) != shape[0]:
        raise ValueError(f"{len(rows)} generators for a batch of shape {tuple(shape)}")
    return rows


def rand(
    shape: Sequence[int],
    generator: Generators = None,
    *,
    device=None,
    dtype: torch.dtype | None = None,
) -> Tensor:
    """U[0, 1) of `shape` (B, ...): row b from generator b when given one per sample."""
    rows = _per_row(generator, shape)
    if rows is None:
        return torch.rand(tuple(shape), generator=generator, device=device, dtype=dtype)
    out = torch.stack([torch.rand(tuple(shape[1:]), generator=g, dtype=dtype) for g in rows])
    return out.to(device) if device is not None else out


def randn(
    shape: Sequence[int],
    generator: Generators = None,
    *,
    device=None,
    dtype: torch.dtype | None = None,
) -> Tensor:
    """N(0, 1) of `shape` (B, ...): row b from generator b when given one per sample."""
    rows = _per_row(generator, shape)
    if rows is None:
        return torch.randn(tuple(shape), generator=generator, device=device, dtype=dtype)
    out = torch.stack([torch.randn(tuple(shape[1:]), generator=g, dtype=dtype) for g in rows])
    return out.to(device) if device is not None else out


def multinomial(probs: Tensor, generator: Generators = None) -> Tensor:
    """One class per row of probs (B, K) -> (B,) int64, row b from generator b when given one
    per sample."""
    rows = _per_row(generator, probs.shape)
    if rows is None:
        return torch.multinomial(probs, 1, generator=generator).squeeze(-1)
    cpu = probs.detach().float().cpu()
    out = [torch.multinomial(cpu[b], 1, generator=g) for b, g in enumerate(rows)]
    return torch.cat(out).to(probs.device)
