"""Motion lengths in units of 4 frames, and the length estimator (text -> length distribution).

The N structural tokens carry no frame count (the tokenizer's decoder takes the length), so the
generators are told the target length and, when the user gives none, the length estimator
proposes one (MoMask's FID doubles with predicted lengths, so a table must say which it used).

Units. The tokenizers' loaders crop clips to multiples of `unit_length` = 4 frames, up to 196
(`dcmotion.data.MAX_MOTION_LENGTH`). A length of `frames` is `frames // 4` units (floor, MoMask's
`m_length // 4`); lengths outside [min_length_units * 4, max_length_units * 4] frames are errors.
The default minimum, 5 units = 20 frames, is the shortest crop the loaders make (a 24-frame KIT
or Bandai-Namco clip cropped one unit short; HumanML3D's shortest is 36).

Classes of the estimator: class k <-> (k + 1) * 4 frames, k = 0..max_length_units - 1, so with
the defaults 49 classes cover 4..196 frames and class 48 is 196 frames. (MoMask uses 50 classes
with frames = class * 4, whose class 0, "0 frames", is never a target.) Classes below the minimum
are masked out, so the estimator never proposes a length a generator would reject.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from dcmotion.seeding import Generators, multinomial

__all__ = [
    "LengthEstimator",
    "LengthEstimatorConfig",
    "check_lengths",
    "class_to_frames",
    "frames_to_class",
    "length_accuracy",
    "UNIT_LENGTH",
    "MIN_LENGTH_UNITS",
    "MAX_LENGTH_UNITS",
]

#: Frames per length unit (the tokenizers' temporal downsampling; crops are multiples of it).
UNIT_LENGTH = 4
#: Shortest length accepted, in units (20 frames: the shortest crop the loaders produce).
MIN_LENGTH_UNITS = 5
#: Longest length accepted, in units (196 frames, the padded length of the loaders).
MAX_LENGTH_UNITS = 49
#: Tolerance of the estimator's accuracy metric, in frames (two units of 4 frames).
ACCURACY_TOLERANCE = 8


def check_lengths(
    lengths: Tensor | Sequence[int],
    min_units: int,
    max_units: int,
    unit_length: int = UNIT_LENGTH,
    batch: int | None = None,
) -> Tensor:
    """Validate target lengths in frames and return them in units.

    lengths: (B,) integer frames (a tensor or a sequence of ints). Returns (B,) int64 units
    (frames // unit_length). Raises ValueError naming the first bad value.
    """
    lengths = torch.as_tensor(lengths)
    if lengths.dim() != 1:
        raise ValueError(f"lengths must be (B,) frames, got shape {tuple(lengths.shape)}")
    if lengths.is_floating_point() or lengths.dtype == torch.bool or lengths.is_complex():
        raise ValueError(f"lengths must be integer frames, got dtype {lengths.dtype}")
    if batch is not None and lengths.shape[0] != batch:
        raise ValueError(f"lengths has {lengths.shape[0]} entries for a batch of {batch}")
    lo, hi = min_units * unit_length, max_units * unit_length
    bad = (lengths < lo) | (lengths > hi)
    if bad.any():
        value = int(lengths[bad][0])
        raise ValueError(
            f"length {value} frames is outside the supported range [{lo}, {hi}] "
            f"frames ({min_units}..{max_units} units of {unit_length})"
        )
    return lengths.long() // unit_length


def frames_to_class(frames: Tensor, unit_length: int = UNIT_LENGTH) -> Tensor:
    """Length class of (B,) frames: frames // unit_length - 1 (so 4 -> 0, 196 -> 48)."""
    return torch.as_tensor(frames).long() // unit_length - 1


def class_to_frames(classes: Tensor, unit_length: int = UNIT_LENGTH) -> Tensor:
    """Frames of (B,) length classes: (class + 1) * unit_length (so 0 -> 4, 48 -> 196)."""
    return (torch.as_tensor(classes).long() + 1) * unit_length


def length_accuracy(
    pred_frames: Tensor, true_frames: Tensor, tolerance: int = ACCURACY_TOLERANCE
) -> float:
    """Fraction of predictions within +-tolerance frames of the truth (inclusive)."""
    pred, true = torch.as_tensor(pred_frames), torch.as_tensor(true_frames)
    if pred.shape != true.shape or pred.numel() == 0:
        raise ValueError(
            f"need two non-empty tensors of one shape, got {tuple(pred.shape)} "
            f"and {tuple(true.shape)}"
        )
    return float(((pred.long() - true.long()).abs() <= tolerance).float().mean())


@dataclass
class LengthEstimatorConfig:
    """MoMask's length estimator MLP (models/vq/model.py `LengthEstimator`).

    With the input size of our text vector.
    """

    cond_dim: int = 384  # C: the text encoder's pooled size (MiniLM 384; MoMask's CLIP 512)
    hidden: tuple[int, ...] = (512, 256, 128)
    dropout: float = 0.2  # after every hidden block but the last (MoMask)
    unit_length: int = UNIT_LENGTH
    min_length_units: int = MIN_LENGTH_UNITS
    max_length_units: int = MAX_LENGTH_UNITS

    def validate(self) -> None:
        if self.cond_dim < 1 or not self.hidden or min(self.hidden) < 1:
            raise ValueError(
                f"cond_dim and hidden sizes must be positive, got {self.cond_dim}, {self.hidden}"
            )
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {self.dropout}")
        if not 1 <= self.min_length_units <= self.max_length_units or self.unit_length < 1:
            raise ValueError(
                f"need 1 <= min_length_units ({self.min_length_units}) <= "
                f"max_length_units ({self.max_length_units}), unit_length >= 1"
            )


class LengthEstimator(nn.Module):
    """Text pooled vector (B, C) -> logits over length classes (B, max_length_units).

    An MLP: Linear, LayerNorm, LeakyReLU(0.2) (+ Dropout) per hidden size, then Linear to the
    classes. Class k is (k + 1) * unit_length frames (module docstring).
    """

    def __init__(self, config: LengthEstimatorConfig) -> None:
        super().__init__()
        config.validate()
        self.config = config
        layers: list[nn.Module] = []
        width = config.cond_dim
        for i, size in enumerate(config.hidden):
            layers += [nn.Linear(width, size), nn.LayerNorm(size), nn.LeakyReLU(0.2)]
            if i < len(config.hidden) - 1:
                layers.append(nn.Dropout(config.dropout))
            width = size
        layers.append(nn.Linear(width, config.max_length_units))
        self.net = nn.Sequential(*layers)

    @property
    def num_classes(self) -> int:
        return self.config.max_length_units

    def _check_cond(self, cond: Tensor) -> None:
        if cond.dim() != 2 or cond.shape[1] != self.config.cond_dim:
            raise ValueError(f"cond must be (B, {self.config.cond_dim}), got {tuple(cond.shape)}")

    def forward(self, cond: Tensor) -> Tensor:
        """(B, C) -> (B, K_len) logits; classes shorter than the minimum are -inf."""
        self._check_cond(cond)
        logits = self.net(cond)
        classes = torch.arange(self.num_classes, device=cond.device)
        too_short = classes < self.config.min_length_units - 1
        return logits.masked_fill(too_short, float("-inf"))

    def loss(self, cond: Tensor, lengths: Tensor) -> tuple[Tensor, dict[str, float]]:
        """Cross-entropy of the length class of `lengths` (B,) frames.

        Metrics: `ce`, `acc` (argmax class exact) and `acc_8` (argmax within +-8 frames).
        """
        c = self.config
        units = check_lengths(
            lengths, c.min_length_units, c.max_length_units, c.unit_length, batch=cond.shape[0]
        ).to(cond.device)
        logits = self(cond)
        target = units - 1
        loss = F.cross_entropy(logits, target)
        pred = logits.detach().argmax(-1)
        metrics = {
            "ce": float(loss.detach()),
            "acc": float((pred == target).float().mean()),
            "acc_8": length_accuracy(
                class_to_frames(pred, c.unit_length).cpu(), torch.as_tensor(lengths).cpu()
            ),
        }
        return loss, metrics

    @torch.no_grad()
    def predict(
        self,
        cond: Tensor,
        mode: Literal["sample", "argmax"] = "sample",
        generator: Generators = None,
    ) -> Tensor:
        """Lengths in frames (B,) int64 for text vectors (B, C): drawn from the predicted
        distribution (`"sample"`, MoMask's choice) or its most likely class (`"argmax"`).
        generator: one, or one per sample (`dcmotion.seeding`). Runs in eval mode (no dropout)
        and restores the previous mode."""
        if mode not in ("sample", "argmax"):
            raise ValueError(f"mode must be 'sample' or 'argmax', got {mode!r}")
        was_training = self.training
        self.eval()
        try:
            logits = self(cond)
        finally:
            self.train(was_training)
        if mode == "argmax":
            classes = logits.argmax(-1)
        else:
            classes = multinomial(logits.softmax(-1), generator)
        return class_to_frames(classes, self.config.unit_length)
