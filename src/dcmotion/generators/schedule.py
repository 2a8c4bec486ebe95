"""The masking schedule of iterative masked prediction: how many tokens stay masked after each step.

gamma(x), x in [0, 1], is the masked fraction at normalised time x: gamma(0) = 1 (all masked),
gamma(1) = 0 (none), decreasing in between. Two shapes:

- `"cos2"`: gamma(x) = cos(x pi / 2)^2, the paper's rho(t) = cos((t / S) pi / 2)^2 read as the
  square of the cosine (section III-C). gamma(1/2) = 1/2.
- `"cos"`: gamma(x) = cos(x pi / 2), MoMask's schedule (no square). gamma(1/2) = 0.707.

Our step rule (used by `MaskedStructuralGenerator.generate`): at step t = 0..S-1 the network
predicts every masked position, and afterwards exactly

    round(L * gamma((t + 1) / S))

tokens stay masked (L = the number of free positions, N without editing), so step S-1 leaves
none. This is the paper's rho(t) for t = 1..S evaluated *after* step t.

How MoMask's loop relates (MoMask models/mask_transformer/transformer.py). MoMask evaluates
at t_i = i / (S - 1), i = 0..S-1, and *before* predicting step i re-masks
max(1, round(L cos(pi t_i / 2))) tokens; its last step therefore predicts a single token. Its
counts are [L] + our `"cos"` counts for S - 1 steps (without their final 0) + [1]: MoMask's 10
steps are our 9 plus one step spent on the last token (`momask_remask_counts` gives them, for
comparison only).

Rounding is Python's `round` (half to even, like `torch.round`); the values near .5 that occur in
practice are not exact ties (24.500000000000007 for L = 49, x = 1/2 under "cos2").
"""

from __future__ import annotations

import math
from typing import Literal

import torch
from torch import Tensor

__all__ = ["Schedule", "SCHEDULES", "masking_ratio", "masked_counts", "momask_remask_counts"]

Schedule = Literal["cos2", "cos"]
SCHEDULES: tuple[str, ...] = ("cos2", "cos")


def _check_schedule(schedule: str) -> None:
    if schedule not in SCHEDULES:
        raise ValueError(f"schedule must be one of {SCHEDULES}, got {schedule!r}")


def masking_ratio(x: float | Tensor, schedule: Schedule = "cos2") -> float | Tensor:
    """gamma(x): the masked fraction at normalised time x in [0, 1] (a float or a tensor).

    >>> masking_ratio(0.5, "cos2"), round(masking_ratio(0.5, "cos"), 4)
    (0.5000000000000001, 0.7071)
    """
    _check_schedule(schedule)
    if isinstance(x, Tensor):
        c = torch.cos(x * (math.pi / 2))
    else:
        c = math.cos(x * math.pi / 2)
    return c * c if schedule == "cos2" else c


def masked_counts(num_tokens: int, steps: int, schedule: Schedule = "cos2") -> list[int]:
    """Tokens still masked after each step t = 0..S-1: round(L gamma((t + 1) / S)).

    The list is non-increasing and ends with 0. A step whose count equals the previous one
    (e.g. the first step for L = 16, S = 10, "cos2") fixes no token.

    >>> masked_counts(16, 10, "cos2")
    [16, 14, 13, 10, 8, 6, 3, 2, 0, 0]
    """
    _check_schedule(schedule)
    if num_tokens < 0:
        raise ValueError(f"num_tokens must be >= 0, got {num_tokens}")
    if steps < 1:
        raise ValueError(f"steps must be at least 1, got {steps}")
    counts = [round(num_tokens * masking_ratio((t + 1) / steps, schedule)) for t in range(steps)]
    counts[-1] = 0  # gamma(1) = 0 exactly; cos(pi / 2) is 6e-17 in floating point
    return counts


def momask_remask_counts(num_tokens: int, steps: int) -> list[int]:
    """MoMask's tokens re-masked *before* predicting step i = 0..S-1 (for comparison only):
    max(1, round(L cos(pi t_i / 2))) with t_i = i / (S - 1).

    >>> momask_remask_counts(49, 10)
    [49, 48, 46, 42, 38, 31, 25, 17, 9, 1]
    """
    if steps < 2:
        raise ValueError(f"MoMask's grid linspace(0, 1, S) needs S >= 2, got {steps}")
    grid = [i / (steps - 1) for i in range(steps)]
    return [max(1, round(num_tokens * math.cos(math.pi / 2 * t))) for t in grid]
