"""What every training stage shares: the data and text sections of a config, the frozen
parents (tokenizer and text encoder) of the stages trained on top of a tokenizer, and the check
that a checkpoint is loaded with the parents it was trained with.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import torch

from dcmotion.data import Text2MotionDataset, collate
from dcmotion.training.checkpoint import CheckpointError
from dcmotion.training.distributed import barrier

__all__ = ["DataConfig", "TextConfig", "FrozenTokenizerStage", "check_parents", "text_cache_root"]


@dataclass
class DataConfig:
    """Where the training data is and how it is read."""

    dir: str | None = None  # a HumanML3D-format folder (set by --data)
    train_split: str = "train"
    val_split: str = "val"
    min_motion_len: int | None = None  # None: the folder's protocol, else 40 (t2m) / 24 (kit)
    max_motion_length: int = 196
    feat_bias: float = 1.0  # HumanML3D's Mean/Std as released
    # repeat-factor sampling of the training split by the folder's labels.txt (LVIS's t,
    # `dcmotion.data.dataset.repeat_factors`): clips of labels rarer than this fraction are
    # listed more often; 0: off (every clip once per epoch, as T2M trains)
    repeat_threshold: float = 0.0

    def validate(self) -> None:
        if self.max_motion_length < 4:
            raise ValueError(f"max_motion_length must be at least 4, got {self.max_motion_length}")
        if not 0.0 <= self.repeat_threshold <= 1.0:
            raise ValueError(f"repeat_threshold must be in [0, 1], got {self.repeat_threshold}")

    def training_set(self, dataset):
        """The training split as the stages see it: `dataset` with rare labels repeated when
        repeat_threshold > 0 (`Text2MotionDataset.repeat_rare`)."""
        if self.repeat_threshold > 0:
            dataset.repeat_rare(self.repeat_threshold)
        return dataset


@dataclass
class TextConfig:
    encoder: Literal["minilm", "clip"] = "minilm"
    path: str | None = None  # a local CLIP folder (clip only)
    cache_dir: str | None = None  # pooled-vector cache (default ~/.cache/dcmotion/text)


def text_cache_root(config: TextConfig) -> Path:
    """Where the pooled text vectors are cached: `text.cache_dir`, else
    $XDG_CACHE_HOME/dcmotion/text (default ~/.cache/dcmotion/text)."""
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
        from dcmotion.tokenizer.stage import load_tokenizer  # the stage below, loaded on use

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

            self._cache = TextFeatureCache(
                text_cache_root(self.config.text), self.text_encoder, tokens=self._uses_words
            )
        return self._cache.encode(captions)

    def _texts(self, captions: list[str]) -> torch.Tensor:
        return self._text_features(captions).pooled

    def on_fit_start(self, model, dist) -> None:
        self.device = dist.device
        self.tokenizer.to(dist.device)
        if dist.is_main:  # encode every caption once, before the other ranks read the cache
            from dcmotion.text import TextFeatureCache

            captions = sorted(
                {
                    c.caption
                    for split in (self.config.data.train_split, self.config.data.val_split)
                    if self._has_split(split)
                    for e in self._dataset(split, 0).entries
                    for c in e.captions
                }
            )
            with TextFeatureCache(
                text_cache_root(self.config.text), self.text_encoder, tokens=self._uses_words
            ) as cache:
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
        return Text2MotionDataset(
            self.config.data.dir,
            split,
            self.normalizer,
            min_motion_len=d.min_motion_len,
            max_motion_length=d.max_motion_length,
            seed=seed,
        )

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


def check_parents(ckpt, tokenizer=None, text_encoder=None) -> None:
    """CheckpointError unless `ckpt` was trained with this tokenizer (same weights hash) and
    this text encoder (same identity); a None parent is not checked."""
    parents = ckpt.meta.get("parents", {})
    if tokenizer is not None:
        from dcmotion.tokenizer.stage import matches_parent

        want = parents.get("tokenizer", {}).get("sha256")
        have = tokenizer.checkpoint.sha256
        # a refit decoder keeps its parents' encoder and codebook, so their stages fit it
        if not matches_parent(parents.get("tokenizer", {}), tokenizer.checkpoint):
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
