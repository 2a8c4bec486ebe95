"""Feature normalisation: mean/std with HumanML3D's per-group std averaging and `feat_bias`.

HumanML3D's `cal_mean_variance` computes a per-dimension mean and std (ddof 0) over every clip,
then replaces each of the seven groups' stds by the group's average std, so that, e.g., all 63
`ric` dimensions share one scale. The T2M training loaders additionally divide the std of the
root block and of the foot contacts by `feat_bias` (5 in the code, applied twice by accident, so
an effective 25 in the released evaluator statistics; see docs/representation.md).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
import torch

from dcmotion.motion.layout import FeatureLayout, feature_layout
from dcmotion.motion.skeleton import Skeleton

__all__ = ["Normalizer", "compute_statistics"]

_EPS = 1e-8


def compute_statistics(
    features: Iterable[np.ndarray], skeleton: str | Skeleton = "t2m", group_average: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """Mean and std of feature rows over a collection of clips.

    Args:
        features: clips of shape (T_i, F). Clips with any non-finite value are skipped, as
            HumanML3D does.
        skeleton: decides the feature layout (F = 263 for t2m, 251 for kit).
        group_average: replace each group's stds by the group mean (HumanML3D's convention).

    Returns:
        (mean, std), each (F,) float32. Accumulated in float64 in one streaming pass.
    """
    layout = feature_layout(skeleton)
    count, total, total_sq = 0, np.zeros(layout.dim), np.zeros(layout.dim)
    for clip in features:
        clip = np.asarray(clip, dtype=np.float64)
        if clip.ndim != 2 or clip.shape[1] != layout.dim:
            raise ValueError(f"expected clips of shape (T, {layout.dim}), got {clip.shape}")
        if not np.isfinite(clip).all():
            continue
        count += clip.shape[0]
        total += clip.sum(0)
        total_sq += (clip**2).sum(0)
    if count == 0:
        raise ValueError("no finite feature rows to compute statistics from")
    mean = total / count
    std = np.sqrt(np.maximum(total_sq / count - mean**2, 0.0))
    if group_average:
        for _, sl in layout.group_slices():
            std[sl] = std[sl].mean()
    return mean.astype(np.float32), std.astype(np.float32)


@dataclass
class Normalizer:
    """x_norm = (x - mean) / std_eff, with std_eff = std / feat_bias on the root and contacts.

    Works on numpy arrays and torch tensors of shape (..., F). `feat_bias = 1` reproduces the
    released HumanML3D `Mean.npy`/`Std.npy` usage; the T2M evaluator statistics correspond to
    `feat_bias = 25` applied to a (slightly different) std.
    """

    mean: np.ndarray
    std: np.ndarray
    skeleton: str = "t2m"
    feat_bias: float = 1.0

    def __post_init__(self) -> None:
        self.mean = np.asarray(self.mean, dtype=np.float32).reshape(-1)
        self.std = np.asarray(self.std, dtype=np.float32).reshape(-1)
        layout = self.layout
        for name, arr in (("mean", self.mean), ("std", self.std)):
            if arr.shape != (layout.dim,):
                raise ValueError(
                    f"Normalizer {name} has shape {arr.shape}, expected ({layout.dim},) for "
                    f"skeleton {self.skeleton!r}"
                )
            if not np.isfinite(arr).all():
                raise ValueError(f"Normalizer {name} contains NaN or Inf")
        if (self.std < 0).any():
            raise ValueError("Normalizer std must be non-negative")
        if not self.feat_bias > 0:
            raise ValueError(f"feat_bias must be positive, got {self.feat_bias}")

    @property
    def layout(self) -> FeatureLayout:
        return feature_layout(self.skeleton)

    @property
    def effective_std(self) -> np.ndarray:
        """(F,) the std actually divided by, after `feat_bias` and a floor against zero."""
        std = self.std.astype(np.float64).copy()
        layout = self.layout
        std[layout["root"]] /= self.feat_bias
        std[layout["foot_contact"]] /= self.feat_bias
        return np.maximum(std, _EPS).astype(np.float32)

    def _params(self, x):
        mean, std = self.mean, self.effective_std
        if isinstance(x, torch.Tensor):
            return (
                torch.as_tensor(mean, dtype=x.dtype, device=x.device),
                torch.as_tensor(std, dtype=x.dtype, device=x.device),
            )
        return mean.astype(np.result_type(x, np.float32)), std.astype(np.result_type(x, np.float32))

    def _check(self, x) -> None:
        if x.shape[-1] != self.layout.dim:
            raise ValueError(
                f"expected features (..., {self.layout.dim}) for skeleton {self.skeleton!r}, "
                f"got shape {tuple(x.shape)}"
            )

    def normalize(self, x):
        """(..., F) raw features -> normalised features (same type as the input)."""
        self._check(x)
        mean, std = self._params(x)
        return (x - mean) / std

    def denormalize(self, x):
        """(..., F) normalised features -> raw features (same type as the input)."""
        self._check(x)
        mean, std = self._params(x)
        return x * std + mean

    @classmethod
    def fit(
        cls, features: Iterable[np.ndarray], skeleton: str = "t2m", feat_bias: float = 1.0
    ) -> Normalizer:
        """Statistics with HumanML3D's per-group averaging (see `compute_statistics`)."""
        mean, std = compute_statistics(features, skeleton)
        return cls(mean=mean, std=std, skeleton=skeleton, feat_bias=feat_bias)

    # -- persistence: plain arrays + metadata, so it travels inside any checkpoint -----------
    def state_dict(self) -> dict:
        return {
            "mean": self.mean.copy(),
            "std": self.std.copy(),
            "skeleton": self.skeleton,
            "feat_bias": float(self.feat_bias),
        }

    @classmethod
    def from_state_dict(cls, state: dict) -> Normalizer:
        missing = {"mean", "std", "skeleton", "feat_bias"} - set(state)
        if missing:
            raise ValueError(f"Normalizer state is missing {sorted(missing)}")
        return cls(
            mean=np.asarray(state["mean"]),
            std=np.asarray(state["std"]),
            skeleton=str(state["skeleton"]),
            feat_bias=float(state["feat_bias"]),
        )
