"""Evaluation: the T2M text-to-motion metrics, reconstruction error, physical plausibility and
the protocol's summary statistics, as pure functions of embeddings or joint positions; the T2M
evaluator models (`models`, loadable from the official checkpoints) and their word front end
(`words`: GloVe files when present, MiniLM's input embeddings otherwise)."""

from dcmotion.evaluation.metrics import (
    activation_statistics,
    diversity,
    fid,
    fid_from_embeddings,
    mm_dist,
    mpjpe,
    multimodality,
    per_joint_error,
    r_precision,
    text_motion_matching,
)
from dcmotion.evaluation.models import (
    Evaluator,
    EvaluatorCheckpointError,
    EvaluatorConfig,
    load_official_evaluator,
)
from dcmotion.evaluation.physical import (
    DEFAULT_FOOT_JOINTS,
    floating,
    foot_skating,
    ground_penetration,
    jerk,
    skating_entries,
)
from dcmotion.evaluation.protocol import format_mean_ci, mean_confidence_interval

__all__ = [
    "DEFAULT_FOOT_JOINTS",
    "Evaluator",
    "EvaluatorCheckpointError",
    "EvaluatorConfig",
    "load_official_evaluator",
    "activation_statistics",
    "diversity",
    "fid",
    "fid_from_embeddings",
    "floating",
    "foot_skating",
    "skating_entries",
    "format_mean_ci",
    "ground_penetration",
    "jerk",
    "mean_confidence_interval",
    "mm_dist",
    "mpjpe",
    "multimodality",
    "per_joint_error",
    "r_precision",
    "text_motion_matching",
]
