"""The training framework every stage shares: typed configs, one checkpoint format, one loop,
and (in `training.common`) the data and text config sections and the frozen parents of the
stages trained on a tokenizer."""

from dcmotion.training.checkpoint import (
    Checkpoint,
    CheckpointError,
    load_checkpoint,
    save_checkpoint,
)
from dcmotion.training.config import ConfigError, from_dict, load_config, to_dict
from dcmotion.training.loop import RunResult, Stage, TrainConfig, fit

__all__ = [
    "Checkpoint",
    "CheckpointError",
    "ConfigError",
    "RunResult",
    "Stage",
    "TrainConfig",
    "fit",
    "from_dict",
    "load_checkpoint",
    "load_config",
    "save_checkpoint",
    "to_dict",
]
