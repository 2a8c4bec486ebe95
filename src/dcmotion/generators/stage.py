"""Training the text-conditioned stages on a frozen tokenizer: masked generator, AR, length.

`dcmotion train generator|ar|length --tokenizer RUN --data DIR --out RUN2` runs these stages on
the shared loop. Per batch: the standard T2M loader gives a crop and one caption per clip,
normalised with the *tokenizer's* statistics; the frozen tokenizer turns the crop into structural
tokens (level 0 for an RVQ tokenizer, MoMask's base layer); the frozen text encoder's pooled
vector (cached on disk per caption) is the condition. Neither frozen model is part of the trained
weights; the checkpoint records both (tokenizer path and sha256, text-encoder identity), and
`load_generator` refuses a tokenizer other than the one it was trained with.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import torch

from dcmotion.generators.autoregressive import (
    AutoregressiveGenerator,
    AutoregressiveGeneratorConfig,
)
from dcmotion.generators.length import LengthEstimator, LengthEstimatorConfig
from dcmotion.generators.masked import MaskedGeneratorConfig, MaskedStructuralGenerator
from dcmotion.training.checkpoint import CheckpointError, load_checkpoint
from dcmotion.training.common import DataConfig, FrozenTokenizerStage, TextConfig, check_parents
from dcmotion.training.loop import TrainConfig

__all__ = [
    "MaskedStageConfig",
    "ARStageConfig",
    "LengthStageConfig",
    "GeneratorStage",
    "load_generator",
    "STAGES",
]


@dataclass
class MaskedStageConfig:
    model: MaskedGeneratorConfig = field(default_factory=MaskedGeneratorConfig)
    data: DataConfig = field(default_factory=DataConfig)
    text: TextConfig = field(default_factory=TextConfig)
    tokenizer: str | None = None  # the tokenizer run (set by --tokenizer)
    train: TrainConfig = field(default_factory=TrainConfig)


@dataclass
class ARStageConfig:
    model: AutoregressiveGeneratorConfig = field(default_factory=AutoregressiveGeneratorConfig)
    data: DataConfig = field(default_factory=DataConfig)
    text: TextConfig = field(default_factory=TextConfig)
    tokenizer: str | None = None
    train: TrainConfig = field(default_factory=TrainConfig)


@dataclass
class LengthStageConfig:
    model: LengthEstimatorConfig = field(default_factory=LengthEstimatorConfig)
    data: DataConfig = field(default_factory=DataConfig)
    text: TextConfig = field(default_factory=TextConfig)
    tokenizer: str | None = None  # only for its normalisation statistics and data protocol
    train: TrainConfig = field(default_factory=TrainConfig)


class GeneratorStage(FrozenTokenizerStage):
    """One class for the three stages; `kind` is "generator" (masked), "ar" or "length"."""

    best_mode = "min"
    best_metric = "val/ce"

    def __init__(self, config, kind: str) -> None:
        if kind not in STAGES:
            raise ValueError(f"unknown stage {kind!r}; expected one of {sorted(STAGES)}")
        super().__init__(config, kind)
        # sizes that follow from the frozen parents, not from the preset
        m = config.model
        if kind in ("generator", "ar"):
            tk = self.tokenizer.config
            if self.tokenizer.kind in ("ae", "cont"):
                raise ValueError(
                    f"{config.tokenizer}: a {self.tokenizer.kind!r} tokenizer has no "
                    "structural tokens to generate"
                )
            m.num_codes, m.num_tokens = tk.num_codes, tk.num_tokens
        m.cond_dim = self.text_encoder.dim
        if getattr(m, "cross_attention", False) and m.word_dim is None:
            m.word_dim = self.text_encoder.token_dim

    # -- model ------------------------------------------------------------------------------------
    def build_model(self):
        model_cls = STAGES[self.name][1]
        return model_cls(self.config.model)

    @torch.no_grad()
    def _tokens(self, batch, device) -> torch.Tensor:
        enc = self.tokenizer.encode(batch.motion.to(device), batch.lengths.to(device))
        tokens = enc.tokens
        return tokens[..., 0] if tokens.dim() == 3 else tokens  # RVQ: the base level

    def _step(self, model, batch, generator=None):
        device = next(model.parameters()).device
        text = self._text_features(list(batch.captions))
        cond = text.pooled.to(device)
        lengths = batch.lengths.to(device)
        if self.name == "length":
            return model.loss(cond, lengths)
        words = {}
        if self._uses_words:  # per-word features for the cross-attention
            words = {"words": text.tokens.to(device), "word_mask": text.mask.to(device)}
        return model.loss(self._tokens(batch, device), cond, lengths, generator=generator, **words)

    def loss(self, model, batch):
        return self._step(model, batch)

    @torch.no_grad()
    def validate(self, model, loader) -> dict[str, float]:
        generator = torch.Generator().manual_seed(0)  # the same masks at every validation
        sums: dict[str, float] = {}
        count = 0
        for batch in loader:
            _, metrics = self._step(model, batch, generator if self.name != "length" else None)
            n = len(batch)
            for k, v in metrics.items():
                sums[k] = sums.get(k, 0.0) + v * n
            count += n
        return {f"val/{k}": v / max(count, 1) for k, v in sums.items()}


#: stage name -> model config class
MODEL_CONFIGS = {
    "generator": MaskedGeneratorConfig,
    "ar": AutoregressiveGeneratorConfig,
    "length": LengthEstimatorConfig,
}

#: stage name -> (config class, model class)
STAGES = {
    "generator": (MaskedStageConfig, MaskedStructuralGenerator),
    "ar": (ARStageConfig, AutoregressiveGenerator),
    "length": (LengthStageConfig, LengthEstimator),
}


def load_generator(path: str | Path, tokenizer=None, text_encoder=None, map_location: str = "cpu"):
    """A trained generator / AR / length estimator checkpoint, checked against its parents.

    `tokenizer` (a loaded `Tokenizer`) and `text_encoder` must be the ones it was trained with
    (same tokenizer weights hash, same encoder identity), else CheckpointError.
    """
    from dcmotion.training.config import from_dict

    ckpt = load_checkpoint(path, map_location=map_location)
    kind = ckpt.stage
    if kind not in STAGES:
        raise CheckpointError(
            f"{ckpt.path}: a {kind!r} checkpoint, expected one of {sorted(STAGES)}"
        )
    model_cls = STAGES[kind][1]
    model_config = from_dict(MODEL_CONFIGS[kind], ckpt.config["model"], where=f"{ckpt.path} model")
    check_parents(ckpt, None if kind == "length" else tokenizer, text_encoder)
    model = model_cls(model_config)
    model.load_state_dict(ckpt.state_dict)
    model.checkpoint = ckpt
    return model.eval()
