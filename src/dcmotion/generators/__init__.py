"""Text -> structural tokens: the masked generator G_phi, its autoregressive baseline, and the
length estimator.

`masked` is the paper's structural token generator (section III-C); `autoregressive` the
left-to-right baseline of Table VI; `length` the text -> length estimator and the length units
both generators are conditioned on; `schedule` the masking schedule (a pure function);
`sampling` guidance, top-k, temperature; `transformer` what the two generators share. All take
the text as tensors (pooled (B, C), optional words (B, L, C') and mask), never a text encoder.
"""

from dcmotion.generators.autoregressive import (
    AutoregressiveGenerator,
    AutoregressiveGeneratorConfig,
)
from dcmotion.generators.length import (
    LengthEstimator,
    LengthEstimatorConfig,
    check_lengths,
    class_to_frames,
    frames_to_class,
    length_accuracy,
)
from dcmotion.generators.masked import FREE, MaskedGeneratorConfig, MaskedStructuralGenerator
from dcmotion.generators.sampling import draw_ids, guide, sample_logits, top_k_filter
from dcmotion.generators.schedule import (
    SCHEDULES,
    masked_counts,
    masking_ratio,
    momask_remask_counts,
)
from dcmotion.generators.transformer import GeneratorConfig, drop_condition, null_condition

__all__ = [
    "AutoregressiveGenerator",
    "AutoregressiveGeneratorConfig",
    "FREE",
    "GeneratorConfig",
    "LengthEstimator",
    "LengthEstimatorConfig",
    "MaskedGeneratorConfig",
    "MaskedStructuralGenerator",
    "SCHEDULES",
    "check_lengths",
    "class_to_frames",
    "draw_ids",
    "drop_condition",
    "frames_to_class",
    "guide",
    "length_accuracy",
    "masked_counts",
    "masking_ratio",
    "momask_remask_counts",
    "null_condition",
    "sample_logits",
    "top_k_filter",
]
