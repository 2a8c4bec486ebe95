"""Training a T2M-style text-motion evaluator: `dcmotion train evaluator --data DIR --out RUN`.

T2M trains its evaluator (`Evaluator`: T2M networks/modules.py, train_tex_mot_match.py) in
two phases, and so does this stage; each phase is one ordinary `fit` run with the one
checkpoint format:

    RUN/movement   phase "movement": the movement autoencoder. `MovementConvEncoder` (features
                   without the foot contacts -> one code per 4 frames) and `MovementConvDecoder`
                   (codes -> all F features) on fixed windows of `autoencoder.window_size` frames,
                   loss = L1(reconstruction) + sparsity_weight * mean|code|
                          + smooth_weight * L1(code[t+1], code[t])      (T2M DecompTrainerV3)
    RUN/matching   phase "matching": text-motion matching. The movement encoder of RUN/movement,
                   frozen (eval mode, outside the gradient, as T2M); the text encoder and the
                   motion encoder learn a shared space with T2M's margin loss on the T2M loader's
                   crops, one random caption per entry:
                       positives  d(t_i, m_i)^2
                       negatives  max(0, margin - d(t_i, m_(i+k) mod B))^2,  k uniform in [1, B-1]
                   (the batch's motions shifted by k, a new k each step). RUN/matching is the
                   evaluator: `load_evaluator(RUN)` reads it.

`train_evaluator(config, RUN)` runs both; `EvaluatorStage(config)` is one phase (`config.phase`),
the matching phase reading its movement run from `config.movement` (a run folder: its best/, the
lowest validation reconstruction error; T2M takes the autoencoder's latest.tar).

Configuration. `train` is the optimisation of the phase being run, so every phase run's
`config.yaml` has the usual `train:` section (and `--resume` may change `train.max_steps`). A
two-phase preset carries the movement phase's own optimisation in `autoencoder.train`;
`train_evaluator` moves it to `train` for RUN/movement and drops it from both phase configs.
The sizes that follow from the parents are not in the preset: `dataset` (263 / 251 features)
from the data folder, `dim_word` from the word vectorizer.

Normalisation. T2M trains both phases (and runs its evaluator) on features normalised with
Mean / Std, the std of the root and foot-contact groups divided by 25 (feat_bias 5 applied twice,
T2M train_comp_v6.py, MoMask train_vq.py); so `data.feat_bias` is 25 here. The movement run's
statistics travel in its checkpoint, the matching phase reuses them, and `load_evaluator`
returns them as `evaluator.normalizer`: feed the evaluator
`evaluator.normalizer.normalize(raw_features)`.

Words. The text encoder reads word vectors + POS one-hots of HumanML3D's `word/POS` tokens
(`dcmotion.evaluation.words`): `words.vectorizer` "minilm" (384-d, no download; the default) or
"glove" (T2M's 300-d `our_vab_*` files in `words.path`). The checkpoint records the vectorizer's
identity (kind, size, sha256 of its vectors); `load_evaluator_vectorizer(evaluator)` rebuilds it
and refuses a different one. An evaluator trained here on other data or other word vectors is a
different evaluator: its numbers are comparable with each other, not with the literature's.

Validation (matching). `matching.val_replications` passes over the validation split (a new
caption and crop per entry and pass, the same at every validation). In each pass the pairs are
shuffled with a fixed seed and cut into galleries of 32, T2M's protocol: R-precision top-1/2/3,
MM-Dist, and the margin loss averaged over every mismatched pair of a gallery (the expectation of
the training loss over the shift). `best/` keeps the lowest validation loss, as T2M (finest.tar):
R-precision top-3 saturates on an easy dataset (on Bandai-Namco it is 0.999 from step 1,500 of the
cpu preset, while top-1 and the loss still improve), so it cannot tell later checkpoints apart.
A validation split of fewer than 32 entries gives the loss and MM-Dist (each pass one gallery)
and no R-precision.

Where this departs from T2M (train_tex_mot_match.py, train_decomp_v3.py):
- the negative shift is uniform in [1, B-1]; T2M draws [0, B-2], where 0 makes the "negatives"
  the positives;
- gradients are clipped by their joint norm over both encoders (T2M: each encoder's at 0.5);
- the movement loader draws one window per clip and epoch (T2M enumerates every window start,
  weighting clips by their length); AdamW with weight decay 0 is Adam.
"""

from __future__ import annotations

import copy
import hashlib
import json
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal, NamedTuple

import numpy as np
import torch
from torch import Tensor, nn
from torch.nn import functional as F
from torch.utils.data import Dataset

from dcmotion.data import HumanML3DFolder, Text2MotionDataset, collate
from dcmotion.data.dataset import MotionWindowDataset, TrainingBatch
from dcmotion.evaluation.metrics import (
    R_PRECISION_BATCH,
    TOP_K,
    as_float_array,
    text_motion_matching,
)
from dcmotion.evaluation.models import (
    Evaluator,
    EvaluatorConfig,
    MovementConvDecoder,
    MovementConvEncoder,
)
from dcmotion.evaluation.words import (
    CaptionBatch,
    GloveVectorizer,
    MiniLMVectorizer,
    WordVectorizer,
    process_caption_batch,
)
from dcmotion.motion.layout import feature_layout
from dcmotion.motion.normalizer import Normalizer
from dcmotion.training.checkpoint import Checkpoint, CheckpointError, load_checkpoint
from dcmotion.training.common import DataConfig
from dcmotion.training.config import ConfigError, from_dict
from dcmotion.training.loop import RunResult, TrainConfig, fit

__all__ = [
    "EvaluatorDataConfig",
    "WordsConfig",
    "EvaluatorModelConfig",
    "AutoencoderConfig",
    "MatchingConfig",
    "EvaluatorStageConfig",
    "EvaluatorStage",
    "MovementAutoencoder",
    "MatchingBatch",
    "movement_losses",
    "margin_loss",
    "matching_metrics",
    "embed_pairs",
    "build_vectorizer",
    "vectorizer_identity",
    "train_evaluator",
    "load_evaluator",
    "load_evaluator_vectorizer",
    "PHASES",
    "T2M_FEAT_BIAS",
]

#: The phases, in the order `train_evaluator` runs them (also the sub-folders of a run).
PHASES = ("movement", "matching")
#: T2M's effective feat_bias of the evaluator statistics (5, applied twice: T2M train_comp_v6.py).
T2M_FEAT_BIAS = 25.0
#: Seed of the validation shuffles (which pairs share a gallery), the same at every validation.
VAL_SHUFFLE_SEED = 0


# -- configuration ----------------------------------------------------------------------------
@dataclass
class EvaluatorDataConfig(DataConfig):
    """`DataConfig` with T2M's evaluator normalisation as the default (feat_bias 25)."""

    feat_bias: float = T2M_FEAT_BIAS


@dataclass
class WordsConfig:
    """The word vectors the text encoder reads (`dcmotion.evaluation.words`)."""

    vectorizer: Literal["minilm", "glove"] = "minilm"
    path: str | None = None  # glove: T2M's glove folder; minilm: a sentence-transformers folder
    prefix: str = "our_vab"  # glove: the files' common prefix


#: EvaluatorConfig fields a run does not choose: `dataset` follows from the data folder,
#: `dim_word` from the vectorizer, `dim_pos_ohot` from the POS tag set, `max_motion_length` from
#: `data.max_motion_length`.
DERIVED_EVALUATOR_FIELDS = ("dataset", "dim_word", "dim_pos_ohot", "max_motion_length")


@dataclass
class EvaluatorModelConfig:
    """The free sizes of `EvaluatorConfig` (T2M's option names; defaults: the released ones,
    read from `EvaluatorConfig` itself). Its other fields are DERIVED_EVALUATOR_FIELDS; a test
    checks that the two lists together are `EvaluatorConfig`'s fields."""

    dim_text_hidden: int = EvaluatorConfig.dim_text_hidden
    dim_coemb_hidden: int = EvaluatorConfig.dim_coemb_hidden
    dim_motion_hidden: int = EvaluatorConfig.dim_motion_hidden
    dim_movement_enc_hidden: int = EvaluatorConfig.dim_movement_enc_hidden
    dim_movement_dec_hidden: int = EvaluatorConfig.dim_movement_dec_hidden
    dim_movement_latent: int = EvaluatorConfig.dim_movement_latent
    max_text_len: int = EvaluatorConfig.max_text_len

    def validate(self) -> None:
        for name, value in asdict(self).items():
            if value < 1:
                raise ValueError(f"{name} must be a positive int, got {value}")


@dataclass
class AutoencoderConfig:
    """Phase "movement": the movement autoencoder (T2M train_decomp_v3.py defaults)."""

    window_size: int = 24  # frames per snippet (T2M README's --window_size 24; its default 40)
    sparsity_weight: float = 0.001  # lambda_sparsity: mean |code|
    smooth_weight: float = 0.001  # lambda_smooth: L1 between consecutive codes
    train: TrainConfig | None = None  # its optimisation in a two-phase config (train_evaluator)

    def validate(self) -> None:
        if self.window_size < 4 or self.window_size % 4:
            raise ValueError(
                f"window_size must be a positive multiple of 4 (one code per 4 frames), got "
                f"{self.window_size}"
            )
        if self.sparsity_weight < 0 or self.smooth_weight < 0:
            raise ValueError("sparsity_weight and smooth_weight must be non-negative")


@dataclass
class MatchingConfig:
    """Phase "matching": text-motion matching (T2M train_tex_mot_match.py)."""

    margin: float = 10.0  # T2M's negative_margin, in embedding units
    val_replications: int = 5  # passes over the validation split per validation

    def validate(self) -> None:
        if not self.margin > 0:
            raise ValueError(f"margin must be positive, got {self.margin}")
        if self.val_replications < 1:
            raise ValueError(f"val_replications must be at least 1, got {self.val_replications}")


@dataclass
class EvaluatorStageConfig:
    """One phase run (`phase`), or with `autoencoder.train` set a two-phase config for
    `train_evaluator` (then `train` is the matching phase's optimisation)."""

    phase: Literal["movement", "matching"] = "matching"
    movement: str | None = None  # matching: the movement run (RUN/movement)
    model: EvaluatorModelConfig = field(default_factory=EvaluatorModelConfig)
    data: EvaluatorDataConfig = field(default_factory=EvaluatorDataConfig)
    words: WordsConfig = field(default_factory=WordsConfig)
    autoencoder: AutoencoderConfig = field(default_factory=AutoencoderConfig)
    matching: MatchingConfig = field(default_factory=MatchingConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    def for_phase(
        self, phase: str, movement: str | os.PathLike | None = None
    ) -> EvaluatorStageConfig:
        """The config of one phase run of this two-phase config (see the module docstring)."""
        if phase not in PHASES:
            raise ValueError(f"unknown phase {phase!r}; expected one of {list(PHASES)}")
        if self.autoencoder.train is None:
            raise ConfigError(
                "autoencoder.train is not set: a two-phase evaluator config needs the movement "
                "phase's optimisation there (see the evaluator presets)"
            )
        config = copy.deepcopy(self)  # shares no section with this config
        if phase == "movement":
            config.train = config.autoencoder.train
        config.phase, config.movement = phase, None if movement is None else str(movement)
        config.autoencoder.train = None
        return config


# -- the movement autoencoder -----------------------------------------------------------------
class MovementAutoencoder(nn.Module):
    """Phase "movement": `MovementConvEncoder` + `MovementConvDecoder`, T2M's Decomp model.

    forward: (B, T, F) normalised features, T a multiple of 4 -> (reconstruction (B, T, F),
    codes (B, T / 4, latent)). The encoder reads the F - 4 features without the foot contacts;
    the decoder predicts all F. The attribute name `movement_encoder` is the `Evaluator`'s, so
    its weights move to the evaluator under the same keys.
    """

    kind = "movement"

    def __init__(self, config: EvaluatorConfig) -> None:
        super().__init__()
        self.config = config
        self.movement_encoder = MovementConvEncoder(
            config.dim_movement_input, config.dim_movement_enc_hidden, config.dim_movement_latent
        )
        self.movement_decoder = MovementConvDecoder(
            config.dim_movement_latent, config.dim_movement_dec_hidden, config.dim_pose
        )

    def forward(self, motion: Tensor) -> tuple[Tensor, Tensor]:
        codes = self.movement_encoder(motion[..., : self.config.dim_movement_input])
        return self.movement_decoder(codes), codes


def movement_losses(motion: Tensor, reconstruction: Tensor, codes: Tensor) -> dict[str, Tensor]:
    """T2M DecompTrainerV3's terms: L1 reconstruction (all features), mean |code| (sparsity),
    L1 between consecutive codes (smoothness).

    motion, reconstruction: (B, T, F); codes: (B, T / 4, C).
    """
    return {
        "rec_l1": F.l1_loss(reconstruction, motion),
        "sparsity": codes.abs().mean(),
        "smooth": F.l1_loss(codes[:, 1:], codes[:, :-1]),
    }


# -- text-motion matching ---------------------------------------------------------------------
class _MatchingEvaluator(Evaluator):
    """The evaluator during phase "matching": a `forward` for the loop (and DDP), and the frozen
    movement encoder kept in eval mode (no dropout) whatever mode the rest is in."""

    kind = "matching"

    def forward(self, text: CaptionBatch, motion: Tensor, lengths: Tensor) -> tuple[Tensor, Tensor]:
        """-> text embeddings (B, D), motion embeddings (B, D); row i of each is pair i."""
        return self.embed_text(*text), self.embed_motion(motion, lengths)

    def train(self, mode: bool = True) -> _MatchingEvaluator:
        super().train(mode)
        self.movement_encoder.eval()
        return self


def margin_loss(text_emb: Tensor, motion_emb: Tensor, negative: bool, margin: float) -> Tensor:
    """T2M's ContrastiveLoss over pairs (text_emb[i], motion_emb[i]), both (B, D).

    Matched pairs (negative=False): mean d^2; mismatched pairs: mean max(0, margin - d)^2, where
    d is `F.pairwise_distance` (Euclidean, with its 1e-6 offset, as T2M).
    """
    d = F.pairwise_distance(text_emb, motion_emb)
    if negative:
        return torch.clamp(margin - d, min=0.0).pow(2).mean()
    return d.pow(2).mean()


class MatchingBatch(NamedTuple):
    """A matching batch: the T2M loader's motions (padded to max_motion_length) and captions."""

    motion: TrainingBatch
    text: CaptionBatch

    def __len__(self) -> int:
        return len(self.motion)


def matching_metrics(
    text_emb, motion_emb, margin: float | None = None, seed: int = VAL_SHUFFLE_SEED
) -> dict[str, float]:
    """T2M's retrieval metrics of N matched pairs (row i of each (N, D) array), in a random order.

    The pairs are shuffled (`seed`) and cut into galleries of 32 (the last N mod 32 dropped):
    R-precision top-1..3 and MM-Dist (`text_motion_matching`); with `margin`, also the margin
    loss inside the galleries, its negative term averaged over every mismatched pair.
    """
    text = torch.from_numpy(as_float_array(text_emb, "text_emb", ndim=2, expected="(N, D)"))
    motion = torch.from_numpy(as_float_array(motion_emb, "motion_emb", ndim=2, expected="(N, D)"))
    order = torch.from_numpy(np.random.default_rng(seed).permutation(len(text)))
    text, motion = text[order], motion[order]
    result = text_motion_matching(text.numpy(), motion.numpy(), R_PRECISION_BATCH, TOP_K)
    out = {f"r_precision_top{k + 1}": float(v) for k, v in enumerate(result["r_precision"])}
    out["mm_dist"] = float(result["mm_dist"])
    if margin is not None:
        used = result["num_samples"]
        out.update(
            _gallery_loss(
                text[:used].reshape(-1, R_PRECISION_BATCH, text.shape[-1]),
                motion[:used].reshape(-1, R_PRECISION_BATCH, motion.shape[-1]),
                margin,
            )
        )
    return out


def _gallery_loss(text: Tensor, motion: Tensor, margin: float) -> dict[str, float]:
    """The margin loss in galleries (G, n, D) of n pairs: matched pairs, and every mismatched
    pair of a gallery (the training loss's expectation over the shift)."""
    d = torch.cdist(text, motion)  # (G, n, n)
    off = ~torch.eye(d.shape[-1], dtype=torch.bool)
    pos = float(d.diagonal(dim1=1, dim2=2).pow(2).mean())
    neg = float(torch.clamp(margin - d[:, off], min=0.0).pow(2).mean())
    return {"loss_pos": pos, "loss_neg": neg, "loss": pos + neg}


class _Replications(Dataset):
    """`replications` passes over a seeded dataset: item r * N + i is item i of epoch r."""

    def __init__(self, dataset: Text2MotionDataset, replications: int) -> None:
        self.dataset, self.replications = dataset, replications

    def __len__(self) -> int:
        return len(self.dataset) * self.replications

    def __getitem__(self, index: int):
        replication, i = divmod(index, len(self.dataset))
        self.dataset.set_epoch(replication)  # items are pure functions of (seed, epoch, index)
        return self.dataset[i]


def embed_pairs(evaluator: Evaluator, loader) -> tuple[Tensor, Tensor]:
    """Text and motion embeddings (N, D) of every `MatchingBatch` of `loader`, in its order."""
    device = next(evaluator.parameters()).device
    texts, motions = [], []
    with torch.no_grad():
        for batch in loader:
            text = CaptionBatch(*(x.to(device) for x in batch.text))
            texts.append(evaluator.embed_text(*text).cpu())
            motions.append(
                evaluator.embed_motion(batch.motion.motion.to(device), batch.motion.lengths).cpu()
            )
    return torch.cat(texts), torch.cat(motions)


# -- word vectors -----------------------------------------------------------------------------
def build_vectorizer(words: WordsConfig) -> WordVectorizer:
    """The word vectorizer `words` names (MiniLM's table needs no download; GloVe needs files)."""
    if words.vectorizer == "glove":
        if words.path is None:
            raise ValueError(
                "words.vectorizer is 'glove': set words.path to T2M's glove folder "
                f"({words.prefix}_data.npy, _words.pkl, _idx.pkl), or use words.vectorizer=minilm"
            )
        return GloveVectorizer(words.path, words.prefix)
    return MiniLMVectorizer.load(words.path)


def vectorizer_identity(vectorizer: WordVectorizer) -> dict[str, Any]:
    """What a checkpoint records to recognise a vectorizer: kind, path, size, sha256 of its
    vectors (and, for GloVe, of its word -> row table). JSON-serialisable."""
    digest = hashlib.sha256()
    if isinstance(vectorizer, GloveVectorizer):
        kind, path, extra = "glove", str(vectorizer.folder), {"prefix": vectorizer.prefix}
        digest.update(np.ascontiguousarray(vectorizer.vectors).tobytes())
        digest.update(json.dumps(vectorizer.word2idx, sort_keys=True).encode())
    elif isinstance(vectorizer, MiniLMVectorizer):
        kind, path, extra = "minilm", vectorizer.source, {}
        digest.update(np.ascontiguousarray(vectorizer.table).tobytes())
    else:
        raise TypeError(f"no identity for a {type(vectorizer).__name__}")
    return {
        "vectorizer": kind,
        "path": path,
        **extra,
        "dim": int(vectorizer.dim),
        "sha256": digest.hexdigest(),
    }


# -- the stage --------------------------------------------------------------------------------
def _normalizer_extra(normalizer: Normalizer) -> dict:
    state = normalizer.state_dict()
    return {
        "mean": state["mean"].tolist(),
        "std": state["std"].tolist(),
        "skeleton": state["skeleton"],
        "feat_bias": state["feat_bias"],
    }


def _load_phase(path: str | os.PathLike, phase: str) -> Checkpoint:
    ckpt = load_checkpoint(path, stage=EvaluatorStage.name)
    if ckpt.meta.get("kind") != phase:
        raise CheckpointError(
            f"{ckpt.path}: an evaluator checkpoint of phase {ckpt.meta.get('kind')!r}, expected "
            f"phase {phase!r} (RUN/{phase} of `dcmotion train evaluator`)"
        )
    return ckpt


class EvaluatorStage:
    """One phase of evaluator training (`config.phase`), the stage `fit` runs.

    best/ keeps the lowest validation reconstruction L1 (phase "movement") or the lowest
    validation margin loss (phase "matching"); see the module docstring.
    """

    name = "evaluator"

    def __init__(self, config: EvaluatorStageConfig) -> None:
        if config.data.dir is None:
            raise ValueError("evaluator: give --data DIR (a HumanML3D-format folder)")
        if config.autoencoder.train is not None:
            raise ValueError(
                "evaluator: autoencoder.train is set, so this is a two-phase config: run it with "
                "train_evaluator (or make one phase with config.for_phase(...))"
            )
        self.config, self.phase = config, config.phase
        self.folder = HumanML3DFolder(config.data.dir)
        self.vectorizer: WordVectorizer | None = None
        self._parents: dict = {}
        m, d = config.model, config.data
        sizes = asdict(m) | {"max_motion_length": d.max_motion_length}
        if self.phase == "movement":
            self.best_metric, self.best_mode = "val/rec_l1", "min"
            self.normalizer = self.folder.normalizer(feat_bias=d.feat_bias)
            self.evaluator_config = EvaluatorConfig(dataset=self.folder.skeleton, **sizes)
            self.words = None
            return
        self.best_metric, self.best_mode = "val/loss", "min"
        if config.movement is None:
            raise ValueError(
                "evaluator phase 'matching': set movement to the movement run (RUN/movement)"
            )
        self.movement = _load_phase(config.movement, "movement")
        self.normalizer = self._movement_normalizer(self.movement)
        self.vectorizer = build_vectorizer(config.words)
        self.words = vectorizer_identity(self.vectorizer)
        self.evaluator_config = EvaluatorConfig(
            dataset=self.folder.skeleton, dim_word=self.vectorizer.dim, **sizes
        )
        self._check_movement_sizes(self.movement)
        self._parents = {
            "movement": {"path": str(self.movement.path), "sha256": self.movement.sha256}
        }

    def _movement_normalizer(self, ckpt: Checkpoint) -> Normalizer:
        normalizer = Normalizer.from_state_dict(ckpt.extra["normalizer"])
        dim, have = normalizer.layout.dim, self.folder.layout.dim
        if dim != have:
            raise CheckpointError(
                f"{ckpt.path}: the movement encoder was trained on {dim}-d features "
                f"({normalizer.skeleton!r}), the data {self.folder.root} has {have}-d features "
                f"({self.folder.skeleton!r})"
            )
        if normalizer.feat_bias != self.config.data.feat_bias:
            raise ValueError(
                f"data.feat_bias is {self.config.data.feat_bias} but the movement run "
                f"{ckpt.path} was normalised with feat_bias {normalizer.feat_bias}; both phases "
                "must see the same features"
            )
        return normalizer

    def _check_movement_sizes(self, ckpt: Checkpoint) -> None:
        theirs, ours = ckpt.extra["evaluator"], asdict(self.evaluator_config)
        differ = [
            f"model.{k}: {theirs[k]} in the movement run, {ours[k]} here"
            for k in ("dim_movement_enc_hidden", "dim_movement_latent")
            if theirs[k] != ours[k]
        ]
        if differ:
            raise ValueError(
                f"evaluator: the movement run {ckpt.path} has other sizes ("
                + "; ".join(differ)
                + ")"
            )

    # -- data -------------------------------------------------------------------------------------
    def _pairs(self, split: str, seed: int) -> Text2MotionDataset:
        d = self.config.data
        return Text2MotionDataset(
            self.folder,
            split,
            self.normalizer,
            min_motion_len=d.min_motion_len,
            max_motion_length=d.max_motion_length,
            seed=seed,
        )

    def _windows(self, split: str, seed: int) -> MotionWindowDataset:
        window = self.config.autoencoder.window_size
        return MotionWindowDataset(
            self.folder, split, self.normalizer, window_size=window, seed=seed
        )

    def train_dataset(self):
        split, seed = self.config.data.train_split, self.config.train.seed
        return self._windows(split, seed) if self.phase == "movement" else self._pairs(split, seed)

    def val_dataset(self):
        split = self.config.data.val_split
        if not self.folder.split_path(split).is_file():
            return None
        if self.phase == "movement":
            ds = self._windows(split, seed=12345)
            ds.set_epoch(0)  # the same windows at every validation
            return ds
        return _Replications(self._pairs(split, seed=12345), self.config.matching.val_replications)

    def collate(self, items):
        if self.phase == "movement":
            return collate(items)
        # padded to max_motion_length, never trimmed: T2M's embedding of a crop depends on the
        # zero frames after it (models.py, "Padding"), so it must not depend on the batch
        motion = collate(items, trim=False)
        text = process_caption_batch(
            [it.tokens for it in items], self.vectorizer, self.evaluator_config.max_text_len
        )
        return MatchingBatch(motion, text)

    def frames(self, batch) -> int:
        lengths = batch.lengths if self.phase == "movement" else batch.motion.lengths
        return int(lengths.sum())

    # -- model ------------------------------------------------------------------------------------
    def build_model(self) -> nn.Module:
        if self.phase == "movement":
            return MovementAutoencoder(self.evaluator_config)
        model = _MatchingEvaluator(self.evaluator_config, self.normalizer)
        prefix = "movement_encoder."
        state = {
            k[len(prefix) :]: v for k, v in self.movement.state_dict.items() if k.startswith(prefix)
        }
        model.movement_encoder.load_state_dict(state)
        model.movement_encoder.requires_grad_(False)  # frozen, as T2M: in no optimizer step
        return model

    def on_fit_start(self, model, dist) -> None:
        pass

    def loss(self, model, batch):
        device = next(model.parameters()).device
        if self.phase == "movement":
            motion = batch.motion.to(device)
            terms = movement_losses(motion, *model(motion))
            a = self.config.autoencoder
            loss = (
                terms["rec_l1"]
                + a.sparsity_weight * terms["sparsity"]
                + a.smooth_weight * terms["smooth"]
            )
            return loss, {k: float(v.detach()) for k, v in terms.items()}
        text = CaptionBatch(*(x.to(device) for x in batch.text))
        text_emb, motion_emb = model(text, batch.motion.motion.to(device), batch.motion.lengths)
        size = len(batch)
        if size < 2:
            raise ValueError("evaluator: matching needs batches of at least 2 pairs")
        shift = int(torch.randint(1, size, (1,)))  # global RNG: saved and restored on resume
        margin = self.config.matching.margin
        pos = margin_loss(text_emb, motion_emb, negative=False, margin=margin)
        neg = margin_loss(text_emb, motion_emb.roll(-shift, 0), negative=True, margin=margin)
        return pos + neg, {"loss_pos": float(pos.detach()), "loss_neg": float(neg.detach())}

    def checkpoint_extra(self, model) -> dict:
        extra = {
            "evaluator": asdict(self.evaluator_config),
            "normalizer": _normalizer_extra(self.normalizer),
            "dataset": str(self.folder.root),
        }
        if self.words is not None:
            extra["words"] = self.words
        return extra

    def parents(self) -> dict:
        return self._parents

    # -- validation -------------------------------------------------------------------------------
    @torch.no_grad()
    def validate(self, model, loader) -> dict[str, float]:
        if self.phase == "movement":
            return self._validate_movement(model, loader)
        text, motion = embed_pairs(model, loader)
        per_pass = len(text) // self.config.matching.val_replications
        out: dict[str, float] = {"pairs": float(per_pass)}
        if per_pass < R_PRECISION_BATCH:  # no gallery of 32: no R-precision, each pass a gallery
            reps = self.config.matching.val_replications
            shape = (reps, per_pass, text.shape[-1])
            text, motion = text[: reps * per_pass].double(), motion[: reps * per_pass].double()
            out["mm_dist"] = float(F.pairwise_distance(text, motion).mean())
            out.update(
                _gallery_loss(
                    text.reshape(shape), motion.reshape(shape), self.config.matching.margin
                )
            )
            return {f"val/{k}": v for k, v in out.items()}
        sums: dict[str, float] = {}
        for r in range(self.config.matching.val_replications):
            part = slice(r * per_pass, (r + 1) * per_pass)
            metrics = matching_metrics(
                text[part], motion[part], self.config.matching.margin, seed=VAL_SHUFFLE_SEED + r
            )
            for k, v in metrics.items():
                sums[k] = sums.get(k, 0.0) + v / self.config.matching.val_replications
        return {f"val/{k}": v for k, v in {**out, **sums}.items()}

    def _validate_movement(self, model, loader) -> dict[str, float]:
        device = next(model.parameters()).device
        sums: dict[str, float] = {}
        count = 0
        a = self.config.autoencoder
        for batch in loader:
            motion = batch.motion.to(device)
            terms = movement_losses(motion, *model(motion))
            n = len(batch)
            for k, v in terms.items():
                sums[k] = sums.get(k, 0.0) + float(v) * n
            count += n
        out = {k: v / max(count, 1) for k, v in sums.items()}
        out["loss"] = (
            out["rec_l1"] + a.sparsity_weight * out["sparsity"] + a.smooth_weight * out["smooth"]
        )
        return {f"val/{k}": v for k, v in out.items()}


# -- both phases ------------------------------------------------------------------------------
def _finished(run_dir: Path, config: EvaluatorStageConfig) -> RunResult | None:
    """The result of a phase run that already reached its max_steps, else None."""
    if not (run_dir / "last").is_dir():
        return None
    ckpt = load_checkpoint(run_dir / "last", stage=EvaluatorStage.name, verify=False)
    if ckpt.step < config.train.max_steps:
        return None
    return RunResult(run_dir=run_dir, step=ckpt.step, best=None, last_metrics=ckpt.meta["metrics"])


def train_evaluator(
    config: EvaluatorStageConfig, run_dir: str | os.PathLike, resume: bool = False
) -> dict[str, RunResult]:
    """Both phases of a two-phase `config`: RUN/movement, then RUN/matching on it.

    With `resume`, a phase that finished is skipped and one that stopped continues where it
    stopped (`fit(resume=True)`). Returns {"movement": RunResult, "matching": RunResult}.
    """
    run_dir = Path(run_dir)
    results: dict[str, RunResult] = {}
    for phase in PHASES:
        phase_dir = run_dir / phase
        phase_config = config.for_phase(
            phase, movement=run_dir / "movement" if phase == "matching" else None
        )
        done = _finished(phase_dir, phase_config) if resume else None
        if done is not None:
            results[phase] = done
            continue
        stage = EvaluatorStage(phase_config)
        results[phase] = fit(
            stage, phase_config, phase_dir, resume=resume and (phase_dir / "last").is_dir()
        )
    return results


# -- loading ----------------------------------------------------------------------------------
def load_evaluator(
    path: str | os.PathLike, *, skeleton: str | None = None, map_location: str = "cpu"
) -> Evaluator:
    """A trained evaluator, frozen, in eval mode.

    `path`: a `train_evaluator` run folder (its matching/), a matching run (its best/, else
    last/) or a checkpoint folder.

    `evaluator.normalizer` holds the statistics it was trained on (normalise raw features with
    it); `evaluator.source` has "checkpoint", "step", "sha256" and "words" (the vectorizer's
    identity, see `load_evaluator_vectorizer`).

    Args:
        skeleton: the data it will embed ("t2m", "kit"); a checkpoint of another feature size
            is refused.

    Raises:
        CheckpointError: not a matching-phase evaluator checkpoint, another feature size than
            `skeleton`'s, or weights that do not fit the recorded sizes.
    """
    path = Path(path)
    if (path / "matching").is_dir() and not any(
        (path / sub).exists() for sub in ("model.json", "best", "last")
    ):
        path = path / "matching"
    ckpt = _load_phase(path, "matching")
    try:
        config = from_dict(EvaluatorConfig, ckpt.extra["evaluator"], where=f"{ckpt.path} evaluator")
        normalizer = Normalizer.from_state_dict(ckpt.extra["normalizer"])
    except (KeyError, ValueError) as exc:
        raise CheckpointError(f"{ckpt.path}: unusable evaluator metadata ({exc})") from None
    if skeleton is not None and feature_layout(skeleton).dim != config.dim_pose:
        raise CheckpointError(
            f"{ckpt.path}: an evaluator of {config.dim_pose}-d {config.dataset!r} features, the "
            f"data has {feature_layout(skeleton).dim}-d {skeleton!r} features"
        )
    if normalizer.layout.dim != config.dim_pose:
        raise CheckpointError(
            f"{ckpt.path}: statistics of {normalizer.layout.dim} features for "
            f"an evaluator of {config.dim_pose}"
        )
    evaluator = Evaluator(config, normalizer)
    expected = evaluator.state_dict()
    problems = [f"missing {k}" for k in expected if k not in ckpt.state_dict]
    problems += [f"unexpected {k}" for k in ckpt.state_dict if k not in expected]
    problems += [
        f"{k}: {tuple(v.shape)} in the file, {tuple(expected[k].shape)} in the model"
        for k, v in ckpt.state_dict.items()
        if k in expected and v.shape != expected[k].shape
    ]
    if problems:
        raise CheckpointError(
            f"{ckpt.path}: weights do not fit the recorded evaluator sizes: "
            + "; ".join(problems[:6])
        )
    evaluator.load_state_dict(ckpt.state_dict)
    evaluator.source = {
        "checkpoint": str(ckpt.path),
        "step": ckpt.step,
        "sha256": ckpt.sha256,
        "words": ckpt.extra.get("words"),
    }
    return evaluator.to(map_location).eval().requires_grad_(False)


def load_evaluator_vectorizer(
    evaluator: Evaluator, path: str | os.PathLike | None = None
) -> WordVectorizer:
    """The word vectorizer `evaluator` (from `load_evaluator`) was trained with.

    `path` replaces the recorded folder (moved GloVe files). Raises CheckpointError if the
    vectorizer found is not the recorded one (other vectors, other size).
    """
    words = evaluator.source.get("words")
    if not words:
        raise CheckpointError("this evaluator records no word vectorizer (not from load_evaluator)")
    config = WordsConfig(
        vectorizer=words["vectorizer"],
        path=str(path) if path is not None else words.get("path"),
        prefix=words.get("prefix", "our_vab"),
    )
    vectorizer = build_vectorizer(config)
    found = vectorizer_identity(vectorizer)
    for key in ("vectorizer", "dim", "sha256"):
        if found[key] != words[key]:
            raise CheckpointError(
                f"{evaluator.source.get('checkpoint')}: trained with {words['vectorizer']} word "
                f"vectors ({words['dim']}-d, sha256 {words['sha256'][:12]}...), found "
                f"{found['vectorizer']} ({found['dim']}-d, sha256 {found['sha256'][:12]}...) at "
                f"{found['path']}"
            )
    return vectorizer
