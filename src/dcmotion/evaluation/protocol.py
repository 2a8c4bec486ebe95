"""Summary statistics of the T2M protocol: every metric is computed over repeated evaluation runs
(20 in the protocol) and reported as mean ± a 95% confidence half-width."""

from __future__ import annotations

import numpy as np
from scipy.stats import norm

from dcmotion.evaluation.metrics import as_float_array

__all__ = ["format_mean_ci", "mean_confidence_interval"]

# The reference writes the 95% normal quantile as the literal 1.96 (not 1.959964...).
_Z95 = 1.96


def mean_confidence_interval(values, confidence: float = 0.95):
    """Mean and confidence half-width over repeated runs, exactly as T2M's
    `get_metric_statistics` (T2M's final_evaluations.py).

    half-width = z * std / sqrt(n), with std the population standard deviation (np.std, ddof 0,
    as the reference; not the sample std) and z = 1.96 for confidence 0.95 (the reference's
    literal); any other confidence uses the normal quantile norm.ppf((1 + confidence) / 2).

    Args:
        values: (n,) one value per run, or (n, K) for K metrics at once (e.g. top-1..3), n >= 1.
            With n == 1 the half-width is 0, which says nothing about the spread.
        confidence: in (0, 1).
    Returns:
        (mean, half_width): floats for (n,) input, (K,) arrays for (n, K) input.
    """
    x = as_float_array(values, "values")
    if x.ndim not in (1, 2) or x.shape[0] < 1:
        raise ValueError(f"values: expected (n,) or (n, K) with n >= 1 runs, got shape {x.shape}")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence: expected a probability in (0, 1), got {confidence!r}")
    z = _Z95 if confidence == 0.95 else float(norm.ppf((1.0 + confidence) / 2.0))
    mean = x.mean(axis=0)
    half = z * x.std(axis=0) / np.sqrt(x.shape[0])
    if x.ndim == 1:
        return float(mean), float(half)
    return mean, half


def format_mean_ci(mean: float, ci: float, digits: int = 3) -> str:
    """'0.123±0.004': mean and half-width with `digits` decimals each, as the paper's tables."""
    if not isinstance(digits, (int, np.integer)) or digits < 0:
        raise ValueError(f"digits: expected a non-negative integer, got {digits!r}")
    mean = float(as_float_array(mean, "mean", ndim=0))
    ci = float(as_float_array(ci, "ci", ndim=0))
    if ci < 0:
        raise ValueError(f"ci: a half-width cannot be negative, got {ci}")
    return f"{mean:.{digits}f}±{ci:.{digits}f}"
