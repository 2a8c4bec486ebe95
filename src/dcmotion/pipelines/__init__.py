"""Inference pipelines built from trained stages: text-to-motion (`TextToMotion`, Algorithm 1),
editing (regenerate ranges, in-betweening, sequences: `pipelines.editing`) and model folders
(find the stages of a model path, bundle them into one folder: `pipelines.folders`).

A pipeline only runs inference: it loads from saved files and trains nothing.
"""

from dcmotion.pipelines.folders import PIPELINE_FILE, PipelineError, bundle_pipeline, resolve_stages
from dcmotion.pipelines.text_to_motion import MotionBatch, TextToMotion

__all__ = [
    "TextToMotion",
    "MotionBatch",
    "PipelineError",
    "PIPELINE_FILE",
    "bundle_pipeline",
    "resolve_stages",
]
