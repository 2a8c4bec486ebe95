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

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import torch

from dcmotion.data import Text2MotionDataset, collate
from dcmotion.generators.autoregressive import AutoregressiveGenerator, AutoregressiveGeneratorConfig
from dcmotion.generators.length import LengthEstimator, LengthEstimatorConfig
from dcmotion.generators.masked import MaskedGeneratorConfig, MaskedStructuralGenerator
from dcmotion.tokenizer.stage import DataConfig, load_tokenizer
from dcmotion.training.checkpoint import CheckpointError, load_checkpoint
from dcmotion.training.distributed import barrier
from dcmotion.training.loop import TrainConfig

__all__ = [
    "TextConfig", "FrozenTokenizerStage", "MaskedStageConfig", "ARStageConfig", "LengthStageConfig", "GeneratorStage",
    "load_generator", "check_parents", "STAGES",
]  # fmt: skip


@dataclass
class TextConfig:
    encoder: Literal["minilm", "clip"] = "minilm"
    path: str | None = None  # a local CLIP folder (clip only)
    cache_dir: str | None = None  # pooled-vector cache (default ~/.cache/dcmotion/text)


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


def _cache_root(config: TextConfig) -> Path:
    if config.cache_dir:
        return Path(config.cache_dir)
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "dcmotion" / "text"


class FrozenTokenizerStage:
    """What every stage trained on a frozen tokenizer and a frozen text encoder shares: the
    parents, the cached text vectors, the T2M data normalised with the tokenizer's statistics.
    Subclasses supply the model, the loss and the validation."""

    def __init__(self, config, name: str) -> None:
        if config.tokenizer is None:
            raise ValueError(f"{name}: give --tokenizer RUN (a trained tokenizer)")
        if config.data.dir is None:
            raise ValueError(f"{name}: give --data DIR (a HumanML3D-format folder)")
        self.name, self.config = name, config
        self.tokenizer = load_tokenizer(config.tokenizer)
        for p in self.tokenizer.parameters():
            p.requires_grad_(False)
        self.tokenizer.eval()
        self.normalizer = self.tokenizer.normalizer
        self._encoder = None
        self._cache = None

    # -- frozen parts -----------------------------------------------------------------------------
    @property
    def text_encoder(self):
        if self._encoder is None:
            from dcmotion.text import load_text_encoder

            self._encoder = load_text_encoder(self.config.text.encoder, self.config.text.path)
        return self._encoder

    @property
    def _uses_words(self) -> bool:
        """Whether the model reads per-word features (cross-attention), so the cache keeps them."""
        return bool(getattr(self.config.model, "cross_attention", False))

    def _text_features(self, captions: list[str]):
        """`TextFeatures` of the captions from the cache: pooled (B, C), and with
        cross-attention tokens (B, L, C') and mask (B, L)."""
        if self._cache is None:
            from dcmotion.text import TextFeatureCache

            self._cache = TextFeatureCache(_cache_root(self.config.text), self.text_encoder,
                                           tokens=self._uses_words)  # fmt: skip
        return self._cache.encode(captions)

    def _texts(self, captions: list[str]) -> torch.Tensor:
        return self._text_features(captions).pooled

    def on_fit_start(self, model, dist) -> None:
        self.device = dist.device
        self.tokenizer.to(dist.device)
        if dist.is_main:  # encode every caption once, before the other ranks read the cache
            from dcmotion.text import TextFeatureCache

            captions = sorted({c.caption for split in (self.config.data.train_split,
                                                       self.config.data.val_split)
                               if self._has_split(split)
                               for e in self._dataset(split, 0).entries for c in e.captions})  # fmt: skip
            with TextFeatureCache(_cache_root(self.config.text), self.text_encoder,
                                  tokens=self._uses_words) as cache:  # fmt: skip
                cache.build(captions)
        barrier()

    # -- data -------------------------------------------------------------------------------------
    def _has_split(self, split: str) -> bool:
        return self.folder.split_path(split).is_file()

    @property
    def folder(self):
        from dcmotion.data import HumanML3DFolder

        return HumanML3DFolder(self.config.data.dir)

    def _dataset(self, split: str, seed: int) -> Text2MotionDataset:
        d = self.config.data
        return Text2MotionDataset(self.config.data.dir, split, self.normalizer,
                                  min_motion_len=d.min_motion_len,
                                  max_motion_length=d.max_motion_length, seed=seed)  # fmt: skip

    def train_dataset(self):
        data = self.config.data
        return data.training_set(self._dataset(data.train_split, self.config.train.seed))

    def val_dataset(self):
        if not self._has_split(self.config.data.val_split):
            return None
        ds = self._dataset(self.config.data.val_split, seed=12345)
        ds.set_epoch(0)
        return ds

    def collate(self, items):
        return collate(items, trim=True)

    def frames(self, batch) -> int:
        return int(batch.lengths.sum())

    def checkpoint_extra(self, model) -> dict:
        return {"kind": self.name, "dataset": str(self.config.data.dir)}

    def parents(self) -> dict:
        ckpt = self.tokenizer.checkpoint
        return {
            "tokenizer": {"path": str(ckpt.path), "sha256": ckpt.sha256},
            "text_encoder": self.text_encoder.identity(),
        }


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
                raise ValueError(f"{config.tokenizer}: a {self.tokenizer.kind!r} tokenizer has no "
                                 "structural tokens to generate")  # fmt: skip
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
        return model.loss(self._tokens(batch, device), cond, lengths, generator=generator,
                          **words)  # fmt: skip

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


def check_parents(ckpt, tokenizer=None, text_encoder=None) -> None:
    """CheckpointError unless `ckpt` was trained with this tokenizer (same weights hash) and
    this text encoder (same identity); a None parent is not checked."""
    parents = ckpt.meta.get("parents", {})
    if tokenizer is not None:
        want = parents.get("tokenizer", {}).get("sha256")
        have = tokenizer.checkpoint.sha256
        if want != have:
            raise CheckpointError(
                f"{ckpt.path}: trained with tokenizer {parents.get('tokenizer', {}).get('path')} "
                f"(sha256 {str(want)[:12]}...), not with {tokenizer.checkpoint.path} "
                f"(sha256 {have[:12]}...); use the tokenizer it was trained with"
            )
    if text_encoder is not None and "text_encoder" in parents:
        try:
            text_encoder.check_identity(parents["text_encoder"])
        except Exception as exc:
            raise CheckpointError(f"{ckpt.path}: {exc}") from None


def load_generator(path: str | Path, tokenizer=None, text_encoder=None, map_location: str = "cpu"):
    """A trained generator / AR / length estimator checkpoint, checked against its parents.

    `tokenizer` (a loaded `Tokenizer`) and `text_encoder` must be the ones it was trained with
    (same tokenizer weights hash, same encoder identity), else CheckpointError.
    """
    from dcmotion.training.config import from_dict

    ckpt = load_checkpoint(path, map_location=map_location)
    kind = ckpt.stage
    if kind not in STAGES:
        raise CheckpointError(f"{ckpt.path}: a {kind!r} checkpoint, expected one of "
                              f"{sorted(STAGES)}")  # fmt: skip
    model_cls = STAGES[kind][1]
    model_config = from_dict(MODEL_CONFIGS[kind], ckpt.config["model"], where=f"{ckpt.path} model")
    check_parents(ckpt, None if kind == "length" else tokenizer, text_encoder)
    model = model_cls(model_config)
    model.load_state_dict(ckpt.state_dict)
    model.checkpoint = ckpt
    return model.eval()
