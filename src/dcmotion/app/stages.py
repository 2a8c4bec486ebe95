"""The stages `dcmotion train` knows: name -> (config class, make(config) -> stage)."""

from __future__ import annotations

__all__ = ["TRAIN_STAGES", "stage_registry"]

TRAIN_STAGES = ["tokenizer", "generator", "ar", "length", "diffusion", "evaluator"]


def stage_registry() -> dict:
    """stage name -> (config class, make(config) -> stage); imported lazily (fast --help)."""
    from dcmotion.diffusion.stage import DiffusionStage, DiffusionStageConfig
    from dcmotion.evaluation.stage import EvaluatorStage, EvaluatorStageConfig
    from dcmotion.generators.stage import STAGES, GeneratorStage
    from dcmotion.tokenizer.stage import TokenizerConfig, TokenizerStage

    registry = {
        "tokenizer": (TokenizerConfig, TokenizerStage),
        "diffusion": (DiffusionStageConfig, DiffusionStage),
        "evaluator": (EvaluatorStageConfig, EvaluatorStage),
    }
    for kind, (config_cls, _) in STAGES.items():
        registry[kind] = (config_cls, lambda config, kind=kind: GeneratorStage(config, kind))
    return registry
