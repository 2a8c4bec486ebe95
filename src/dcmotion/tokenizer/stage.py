"""Training the tokenizer: the stage the shared loop runs for `dcmotion train tokenizer`.

Data: the standard T2M loader (`Text2MotionDataset`: random crops of whole clips, multiples of 4
frames, zero-padded; captions unused), as MLD trains its VAE, so the tokenizer learns to encode
every clip length it will later be asked to generate. Validation: the validation split with fixed
crops; MPJPE (mm, root-aligned, on joints recovered from the features), feature error, codebook
usage and perplexity, the residual's norm, and for DC-VAE the reconstruction from z_q alone and
from z_q + a perturbed residual (how robust the decoder is to an imperfect generated residual).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from dcmotion.data import HumanML3DFolder, Text2MotionDataset, collate
from dcmotion.evaluation.metrics import mpjpe_sum
from dcmotion.motion import Normalizer, get_skeleton
from dcmotion.motion.kinematics import bone_length_error
from dcmotion.tokenizer.model import CODE_FIELDS, Tokenizer, TokenizerModelConfig
from dcmotion.training.checkpoint import Checkpoint, load_checkpoint
from dcmotion.training.common import DataConfig
from dcmotion.training.loop import TrainConfig

__all__ = ["TokenizerConfig", "TokenizerStage", "load_tokenizer"]

#: Noise (in residual standard deviations) for the robustness metric "noisy residual".
ROBUSTNESS_NOISE = 0.5
#: Training crops the residual scale s is estimated on at every checkpoint.
RESIDUAL_SCALE_CLIPS = 512


def reconstruction_latent(encoding) -> torch.Tensor:
    """What the decoder reads to reconstruct an encoded clip: z_q for a codebook without a
    residual (VQ, RVQ: what those tokenizers transmit), z otherwise (DC-VAE: z = z_q + r / s;
    the continuous kinds: z or the mean)."""
    if encoding.prototype is not None and encoding.residual is None:
        return encoding.prototype
    return encoding.latent


def _foot_lift(joints: torch.Tensor, mask: torch.Tensor, feet: list[int]) -> float:
    """Sum over clips and foot joints of the height range (max - min of y over valid frames)
    of joints (B, T, J, 3) with mask (B, T)."""
    y = joints[..., feet, 1]  # (B, T, 4)
    big = torch.finfo(y.dtype).max
    hi = torch.where(mask[..., None], y, -big).amax(1)
    lo = torch.where(mask[..., None], y, big).amin(1)
    return float((hi - lo).clamp_min(0).sum())


@dataclass
class TokenizerConfig:
    model: TokenizerModelConfig = field(default_factory=TokenizerModelConfig)
    data: DataConfig = field(default_factory=DataConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    # a trained tokenizer (checkpoint or run folder) to start from, training its decoder alone
    # with this config's losses: its encoder, codebook, residual scale and normaliser are kept,
    # so the tokens and residuals of every clip, and the stages trained on them, stay valid
    # (docs/tokenizer.md, "Refitting the decoder")
    refit_decoder: str | None = None


def codes_lineage(ckpt: Checkpoint) -> list[str]:
    """The weights hashes of every checkpoint whose encoder and codebook the tokenizer
    checkpoint `ckpt` shares: for a refit decoder its parents', for a bundled copy the
    checkpoint it was copied from (`source_sha256`), then its own (a stage trained on any of
    them reads the same tokens and residuals)."""
    source = ckpt.extra.get("source_sha256")
    return [*ckpt.extra.get("codes_sha256", []), *([source] if source else []), ckpt.sha256]


def matches_parent(parent: dict, ckpt: Checkpoint) -> bool:
    """Whether a parent entry in a stage's metadata ({"sha256": ..., optionally
    "source_sha256": the hash the stage was trained with, before a bundle rewrote it}) is the
    checkpoint `ckpt`, a bundled copy of it, or, for a tokenizer, one whose encoder and codebook
    `ckpt` shares (`codes_lineage`): then the stage reads what `ckpt` gives it."""
    lineage = codes_lineage(ckpt)
    return any(parent.get(key) in lineage for key in ("sha256", "source_sha256") if parent.get(key))


def load_tokenizer(path: str | Path, map_location: str = "cpu") -> Tokenizer:
    """A trained tokenizer from a checkpoint (or run folder), in eval mode."""
    from dcmotion.training.config import from_dict

    ckpt: Checkpoint = load_checkpoint(path, stage="tokenizer", map_location=map_location)
    config = from_dict(TokenizerModelConfig, ckpt.config["model"], where=f"{ckpt.path} model")
    state = ckpt.extra["normalizer"]
    normalizer = Normalizer(
        np.asarray(state["mean"], dtype=np.float32),
        np.asarray(state["std"], dtype=np.float32),
        skeleton=state["skeleton"],
        feat_bias=state["feat_bias"],
    )
    model = Tokenizer(config, normalizer)
    missing, unexpected = model.load_state_dict(ckpt.state_dict, strict=False)
    if missing or unexpected:
        from dcmotion.training.checkpoint import CheckpointError

        raise CheckpointError(
            f"{ckpt.path}: weights do not fit a {config.kind!r} tokenizer "
            f"(missing {missing[:4]}, unexpected {unexpected[:4]})"
        )
    model.checkpoint = ckpt  # where it came from (path, hash) for the stages built on it
    return model.eval()


class TokenizerStage:
    name = "tokenizer"
    best_metric = "val/mpjpe_mm"
    best_mode = "min"

    def __init__(self, config: TokenizerConfig) -> None:
        if config.data.dir is None:
            raise ValueError("no training data: give --data DIR (a HumanML3D-format folder)")
        self.config = config
        self.folder = HumanML3DFolder(config.data.dir)
        self.normalizer = self.folder.normalizer(feat_bias=config.data.feat_bias)
        self.metres = get_skeleton(self.folder.skeleton).unit_scale
        self.parent = None
        if config.refit_decoder is not None:
            self.parent = self._refit_parent(config)
            self.normalizer = self.parent.normalizer  # the tokens are defined in its units
        if config.model.max_len < config.data.max_motion_length:
            raise ValueError(
                f"model.max_len ({config.model.max_len}) must cover data.max_motion_length "
                f"({config.data.max_motion_length})"
            )

    def _refit_parent(self, config: TokenizerConfig) -> Tokenizer:
        """The tokenizer whose decoder is refit, checked against this config and data."""
        path = config.refit_decoder
        parent = load_tokenizer(path)
        where = f"refit_decoder={path}"
        for name in CODE_FIELDS:
            mine, theirs = getattr(config.model, name), getattr(parent.config, name)
            if mine != theirs:
                raise ValueError(
                    f"{where}: its model.{name} is {theirs!r}, this config's {mine!r}; a refit "
                    f"decoder keeps its tokenizer's architecture (set model.{name}={theirs})"
                )
        if parent.skeleton != self.folder.skeleton:
            raise ValueError(
                f"{where}: trained on the {parent.skeleton!r} skeleton, the data "
                f"{self.folder.root} is {self.folder.skeleton!r}"
            )
        return parent

    # -- data -------------------------------------------------------------------------------------
    def _dataset(self, split: str, seed: int) -> Text2MotionDataset:
        d = self.config.data
        return Text2MotionDataset(
            self.folder,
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
        if not self.folder.split_path(self.config.data.val_split).is_file():
            return None
        ds = self._dataset(self.config.data.val_split, seed=12345)
        ds.set_epoch(0)  # the same crops at every validation
        return ds

    def collate(self, items):
        return collate(items, trim=True)

    def frames(self, batch) -> int:
        return int(batch.lengths.sum())

    # -- model ------------------------------------------------------------------------------------
    def build_model(self) -> Tokenizer:
        model = Tokenizer(self.config.model, self.normalizer)
        if self.parent is not None:
            model.load_state_dict(self.parent.state_dict())
            model.freeze_codes()
        return model

    def on_fit_start(self, model, dist) -> None:
        pass

    def loss(self, model, batch):
        device = next(model.parameters()).device
        out = model(batch.motion.to(device), batch.lengths.to(device))
        metrics = {k: float(v.detach()) for k, v in out.terms.items()}
        return out.loss, metrics

    def _scale_batches(self, model: Tokenizer):
        """A fixed sample of training crops (the same at every save) to estimate s on."""
        ds = self._dataset(self.config.data.train_split, seed=54321)
        ds.set_epoch(0)
        device = next(model.parameters()).device
        n = min(len(ds), RESIDUAL_SCALE_CLIPS)
        step = self.config.train.batch_size
        for start in range(0, n, step):
            batch = collate([ds[i] for i in range(start, min(n, start + step))], trim=True)
            yield batch.motion.to(device), batch.lengths.to(device)

    def checkpoint_extra(self, model: Tokenizer) -> dict:
        model.estimate_residual_scale(self._scale_batches(model))
        norm = self.normalizer.state_dict()
        return {
            "normalizer": {
                "mean": norm["mean"].tolist(),
                "std": norm["std"].tolist(),
                "skeleton": norm["skeleton"],
                "feat_bias": norm["feat_bias"],
            },
            "residual_scale": float(model.residual_scale),
            "kind": model.kind,
            "dataset": str(self.folder.root),
            **(
                {"codes_sha256": codes_lineage(self.parent.checkpoint)}
                if self.parent is not None
                else {}
            ),
        }

    def parents(self) -> dict:
        return {}

    # -- validation -------------------------------------------------------------------------------
    @torch.no_grad()
    def validate(self, model: Tokenizer, loader) -> dict[str, float]:
        device = next(model.parameters()).device
        model.estimate_residual_scale(self._scale_batches(model))  # s for the current encoder
        sums: dict[str, float] = {}
        frames = 0
        feature_err, feature_n = 0.0, 0
        histogram = None
        residual_sq, residual_n = 0.0, 0
        gen = torch.Generator(device="cpu").manual_seed(0)
        from dcmotion.motion.skeleton import get_skeleton

        skel = get_skeleton(model.skeleton)
        feet = list(skel.foot_joints_left) + list(skel.foot_joints_right)
        lift_rec, lift_real = 0.0, 0.0
        bone_err = []  # |bone length - target| (m) of every valid frame and bone
        for batch in loader:
            x, lengths = batch.motion.to(device), batch.lengths.to(device)
            mask = model.mask_from_lengths(lengths, x.shape[1])
            target = model.joints(x)
            enc = model.encode(x, lengths)
            variants = {"": model.decode(reconstruction_latent(enc), lengths)}
            if enc.tokens is not None:
                tokens = enc.tokens
                flat = (
                    tokens.reshape(-1, tokens.shape[-1])
                    if tokens.dim() == 3
                    else tokens.reshape(-1, 1)
                )
                counts = torch.stack(
                    [
                        torch.bincount(
                            flat[:, q][flat[:, q] >= 0], minlength=model.config.num_codes
                        )
                        for q in range(flat.shape[1])
                    ]
                )
                histogram = counts if histogram is None else histogram + counts
            if model.kind == "dc":
                r = enc.residual
                residual_sq += float(r.pow(2).sum())
                residual_n += r.numel()
                noise = torch.randn(r.shape, generator=gen).to(device) * ROBUSTNESS_NOISE
                variants["_prototype"] = model.decode_tokens(enc.tokens, lengths)
                variants["_residual"] = model.decode_tokens(enc.tokens, lengths, r)
                variants["_noisy_residual"] = model.decode_tokens(enc.tokens, lengths, r + noise)
            for suffix, recon in variants.items():
                joints = model.joints(recon)
                s, n = mpjpe_sum(joints, target, mask)
                sums[suffix] = sums.get(suffix, 0.0) + s
                if suffix == "":
                    lift_rec += _foot_lift(joints, mask, feet)
                    lift_real += _foot_lift(target, mask, feet)
                    err = bone_length_error(joints[mask], skel).abs() * skel.unit_scale
                    bone_err.append(err.reshape(-1).double().cpu())
            frames += n
            err = (variants[""] - x).abs().mean(-1)
            feature_err += float(err[mask].sum())
            feature_n += int(mask.sum())
        mm = 1000.0 * self.metres
        out = {f"val/mpjpe_mm{k}": v / max(frames, 1) * mm for k, v in sums.items()}
        out["val/feature_l1"] = feature_err / max(feature_n, 1)
        # how far the feet rise and fall compared with the data: ~1 for a model that steps,
        # near 0 for one whose feet glide at a constant height (the mean-pose failure)
        out["val/foot_lift_ratio"] = lift_rec / max(lift_real, 1e-9)
        if bone_err:  # how rigid the decoded skeleton is (0 for real clips)
            bones = torch.cat(bone_err).numpy() * 1000.0
            out["val/bone_mean_mm"] = float(bones.mean())
            out["val/bone_p95_mm"] = float(np.percentile(bones, 95))
        if histogram is not None:
            p = histogram.float() / histogram.sum(-1, keepdim=True).clamp_min(1)
            entropy = -(p * p.clamp_min(1e-12).log()).sum(-1)
            out["val/perplexity"] = float(entropy.exp().mean())
            out["val/codebook_usage"] = float((histogram > 0).float().mean())
        if residual_n:
            out["val/residual_rms"] = math.sqrt(residual_sq / residual_n)
            out["val/residual_scale"] = float(model.residual_scale)
        return out
