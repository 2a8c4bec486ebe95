"""The tokenizer family behind one interface: DC-VAE and the paper's baseline tokenizers.

DC-VAE (section III-B of the paper): the encoder maps motion x to N latent tokens z = E(x); the
nearest codebook entry gives the structural token y_i = argmin_k ||z_i - e_k||² and its
prototype z_q = e_y; the quantisation residual r = s (z - z_q) is kept as a continuous latent,
with s the residual scale (estimated so that r has unit variance); the decoder reconstructs
x^ = D(z_q + r / s). Here is where the residual is computed: `Tokenizer.encode`.

Kinds (`TokenizerModelConfig.kind`), i.e. the rows of the paper's Table III:

| kind   | latent given to the decoder          | paper row          |
| ------ | ------------------------------------ | ------------------ |
| `dc`   | z_q + r / s (= z in training)        | DC-VAE             |
| `vq`   | z_q (straight-through)               | w/o Residual       |
| `rvq`  | sum of Q residual levels (ST)        | RVQ                |
| `ae`   | z, no codebook, no KL                | w/o Discrete       |
| `cont` | z ~ N(mu, sigma), KL to N(0, I)      | Cont. VAE (MLD)    |

A diffusion can complete the structure the generators predict with a continuous residual for
two kinds (`RESIDUAL_KINDS`, `Tokenizer.residual`): DC-VAE's r, and for RVQ the sum of the levels
above the base one (z_q minus the base level's vectors, s = 1): what MoMask's residual
transformer predicts as tokens, here as one continuous latent. In both the decoder reads
structure + r / s.

During training z_q + r / s equals z exactly, so a decoder trained only that way has never seen
an imperfect residual, which is what a generator will produce. `residual_dropout` (replace r by
0 for a random fraction of tokens: the decoder learns to decode z_q alone) and `residual_noise`
(add Gaussian noise of that many residual standard deviations) make it robust; the validation
metrics measure decode(z_q), decode(z_q + r / s) and decode(z_q + (r + noise) / s).

Shapes: features (B, T, F) normalised; lengths (B,) frames; latent (B, N, D); tokens (B, N)
(or (B, N, Q) for rvq).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from dcmotion.motion import Normalizer, feature_layout, features_to_joints, get_skeleton
from dcmotion.motion.kinematics import bone_length_error
from dcmotion.tokenizer.backbone import MotionDecoder, MotionEncoder
from dcmotion.tokenizer.quantizer import ResidualVectorQuantizer, VectorQuantizer

__all__ = [
    "TokenizerModelConfig",
    "Tokenizer",
    "Encoding",
    "TokenizerOutput",
    "KINDS",
    "RESIDUAL_KINDS",
    "CODE_FIELDS",
]

KINDS = ("dc", "vq", "rvq", "ae", "cont")
Kind = Literal["dc", "vq", "rvq", "ae", "cont"]
#: Kinds whose structure a residual diffusion can complete (`Tokenizer.residual`).
RESIDUAL_KINDS = ("dc", "rvq")
#: The config fields that decide the weights' shapes and what the encoder and codebook compute:
#: a refit decoder (`Tokenizer.freeze_codes`) keeps its parent's values of all of them.
CODE_FIELDS = (
    "kind",
    "num_tokens",
    "dim",
    "num_codes",
    "num_levels",
    "num_layers",
    "num_heads",
    "ff_size",
    "skip",
    "token_mode",
    "max_len",
    "position",
    "decoder_reach",
    "ema",
)


@dataclass
class TokenizerModelConfig:
    """Sizes and losses of a tokenizer. Paper values in comments."""

    kind: Kind = "dc"
    num_tokens: int = 16  # N
    dim: int = 256  # D
    num_codes: int = 2048  # K
    num_levels: int = 6  # Q, rvq only (MoMask)
    num_layers: int = 9  # per encoder / decoder, odd (skip transformer)
    num_heads: int = 4
    ff_size: int = 1024
    dropout: float = 0.1
    skip: bool = True
    token_mode: Literal["global", "temporal"] = "global"
    max_len: int = 200  # frames
    # frame positions: "learned" (MLD's U[0, 1) table) or "sine" (fixed sinusoids + a learned
    # table from zero); see docs/tokenizer.md for what it changes
    position: Literal["learned", "sine"] = "learned"
    # temporal mode only: frame t of the decoder reads only the tokens within `decoder_reach`
    # windows of its own (None: every token, as in global mode); see docs/tokenizer.md
    decoder_reach: int | None = None
    # a Gaussian filter along time on the decoder's output (sigma in frames; 0: none): the local
    # read switches tokens at window boundaries, which shows as jitter (docs/tokenizer.md)
    output_smoothing: float = 0.0
    # codebook (structural tokens)
    ema: bool = True  # EMA codebook with dead-code reset; else the codebook loss (λ)
    decay: float = 0.99
    dead_code_threshold: float = 1.0
    commitment_weight: float = 0.02  # β (the paper gives none; MoMask's value)
    codebook_weight: float = 1.0  # λ, used when ema is false
    quantize_dropout_prob: float = 0.2  # rvq only (MoMask)
    # residual (dc only)
    residual_dropout: float = 0.1  # fraction of tokens decoded from z_q alone in training
    residual_noise: float = 0.1  # noise std added to r (in residual std units) in training
    # losses
    joints_weight: float = 1.0  # SmoothL1 on recovered joints (MLD uses 1)
    # "global": the recovered joints with the integrated root path (MLD); "root": relative to
    # the root joint per frame, so root-velocity drift does not dominate (docs/tokenizer.md)
    joints_space: Literal["global", "root"] = "global"
    # MDM's foot-contact loss (Tevet et al. 2022, "Human Motion Diffusion Model", Sec. 3): the
    # decoded feet's world velocity (m/s) on the frames where the real foot is in contact, as a
    # SmoothL1 to zero; 0 turns it off. Tried on the cpu preset (docs/tokenizer.md, "Planted
    # feet"): in world space it slows the whole body, in pose space it damps the legs' swing
    foot_weight: float = 0.0
    # "world": MDM's form (the gradient reaches the root trajectory too); "pose": the root
    # channels are detached in this term, so only the pose can plant the foot
    foot_space: Literal["world", "pose"] = "world"
    # rigid bones: L1 (metres) of the decoded joints' bone lengths against the skeleton's target
    # lengths, the ones every prepared clip is retargeted to (HumanML3D's uniform_skeleton), so
    # the decoder keeps limbs from stretching (docs/tokenizer.md, "Rigid bones"); 0 turns it off
    bone_weight: float = 0.0
    kl_weight: float = 1e-4  # cont only (MLD's VAE)

    def validate(self) -> None:
        if self.num_tokens < 1:
            raise ValueError(f"num_tokens (N) must be at least 1, got {self.num_tokens}")
        if self.num_codes < 2:
            raise ValueError(f"num_codes (K) must be at least 2, got {self.num_codes}")
        if self.dim < 1 or self.dim % self.num_heads:
            raise ValueError(
                f"dim (D = {self.dim}) must be a positive multiple of num_heads ({self.num_heads})"
            )
        if self.num_layers < 1 or self.num_layers % 2 == 0:
            raise ValueError(f"num_layers must be odd (skip transformer), got {self.num_layers}")
        if self.num_levels < 1:
            raise ValueError(f"num_levels must be at least 1, got {self.num_levels}")
        for name in ("residual_dropout", "dropout", "quantize_dropout_prob"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {getattr(self, name)}")
        if self.decoder_reach is not None and (
            self.token_mode != "temporal" or self.decoder_reach < 0
        ):
            raise ValueError(
                f"decoder_reach needs token_mode 'temporal' and a value >= 0, got "
                f"{self.decoder_reach} with token_mode {self.token_mode!r}"
            )
        if self.output_smoothing < 0:
            raise ValueError(f"output_smoothing must be >= 0 (frames), got {self.output_smoothing}")
        if self.residual_noise < 0:
            raise ValueError(f"residual_noise must be >= 0, got {self.residual_noise}")
        if self.foot_weight < 0:
            raise ValueError(f"foot_weight must be >= 0, got {self.foot_weight}")
        if self.bone_weight < 0:
            raise ValueError(f"bone_weight must be >= 0, got {self.bone_weight}")
        if self.foot_space not in ("world", "pose"):
            raise ValueError(f"foot_space must be 'world' or 'pose', got {self.foot_space!r}")


@dataclass
class Encoding:
    """What the encoder side gives for a batch.

    latent: (B, N, D) z (for `cont`, the mean mu).
    tokens: (B, N) structural tokens y ((B, N, Q) for rvq), None for `ae`/`cont`.
    prototype: (B, N, D) z_q = C[y], None for `ae`/`cont`.
    residual: (B, N, D) r = s (z - z_q), `dc` only (None otherwise).
    """

    latent: Tensor
    tokens: Tensor | None = None
    prototype: Tensor | None = None
    residual: Tensor | None = None


@dataclass
class TokenizerOutput:
    reconstruction: Tensor  # (B, T, F) normalised features, 0 on padded frames
    loss: Tensor
    terms: dict[str, Tensor]
    encoding: Encoding


def _masked_smooth_l1(pred: Tensor, target: Tensor, mask: Tensor) -> Tensor:
    """SmoothL1 averaged over valid frames (mask (B, T)) and channels."""
    err = F.smooth_l1_loss(pred, target, reduction="none")
    while mask.dim() < err.dim():
        mask = mask.unsqueeze(-1)
    weight = mask.to(err.dtype).expand_as(err)
    return (err * weight).sum() / weight.sum().clamp_min(1.0)


class Tokenizer(nn.Module):
    """One tokenizer of the family; see the module docstring for the kinds.

    Args:
        config: sizes and losses.
        normalizer: the feature statistics the model is trained with (saved with the weights,
            needed to recover joints for the joint loss and for MPJPE).
    """

    def __init__(self, config: TokenizerModelConfig, normalizer: Normalizer) -> None:
        super().__init__()
        config.validate()
        self.config = config
        self.kind = config.kind
        self.skeleton = normalizer.skeleton
        num_features = feature_layout(normalizer.skeleton).dim
        self.num_features = num_features
        backbone = dict(
            num_tokens=config.num_tokens,
            d_model=config.dim,
            num_layers=config.num_layers,
            num_heads=config.num_heads,
            ff_size=config.ff_size,
            dropout=config.dropout,
            skip=config.skip,
            token_mode=config.token_mode,
            max_len=config.max_len,
            position=config.position,
        )
        self.encoder = MotionEncoder(num_features, **backbone)
        self.decoder = MotionDecoder(
            num_features, reach=config.decoder_reach, smoothing=config.output_smoothing, **backbone
        )
        vq = dict(
            decay=config.decay,
            ema=config.ema,
            dead_code_threshold=config.dead_code_threshold,
            commitment_weight=config.commitment_weight,
            codebook_weight=config.codebook_weight,
        )
        if config.kind in ("dc", "vq"):
            self.quantizer = VectorQuantizer(config.num_codes, config.dim, **vq)
        elif config.kind == "rvq":
            self.quantizer = ResidualVectorQuantizer(
                config.num_levels,
                config.num_codes,
                config.dim,
                quantize_dropout_prob=config.quantize_dropout_prob,
                **vq,
            )
        else:
            self.quantizer = None
        if config.kind == "cont":
            self.logvar_head = nn.Linear(config.dim, config.dim)
        # s = 1 / std(z - z_q) over the training data (`estimate_residual_scale`); a buffer, so
        # it is saved with the weights. Training does not use it: z_q + r / s = z for any s.
        self.register_buffer("residual_scale", torch.tensor(1.0))
        self.register_buffer("norm_mean", torch.from_numpy(normalizer.mean.copy()))
        self.register_buffer("norm_std", torch.from_numpy(normalizer.effective_std.copy()))
        self._normalizer_state = normalizer.state_dict()
        self.codes_frozen = False  # `freeze_codes`

    # -- refitting the decoder ----------------------------------------------------------------
    def code_modules(self) -> list[nn.Module]:
        """The modules that make the tokens and the residual from a motion: the encoder, the
        codebook and (`cont`) the variance head."""
        found = [self.encoder, self.quantizer, getattr(self, "logvar_head", None)]
        return [m for m in found if m is not None]

    def freeze_codes(self) -> None:
        """Train the decoder alone from here on: the `code_modules` get no gradient and stay in
        eval mode through `train()` (no EMA update or dead-code reset of the codebook, no
        dropout in the encoder), so every clip keeps its tokens y and residual r, and the
        stages trained on them stay valid with the refit decoder."""
        self.codes_frozen = True
        for module in self.code_modules():
            module.requires_grad_(False)
            module.eval()

    def train(self, mode: bool = True) -> Tokenizer:
        super().train(mode)
        if self.codes_frozen:
            for module in self.code_modules():
                module.eval()
        return self

    # -- helpers ------------------------------------------------------------------------------
    @property
    def normalizer(self) -> Normalizer:
        return Normalizer.from_state_dict(self._normalizer_state)

    def joints(self, features: Tensor) -> Tensor:
        """Normalised features (B, T, F) -> joints (B, T, J, 3) in the skeleton's units."""
        raw = features * self.norm_std + self.norm_mean
        return features_to_joints(raw, self.skeleton)

    def foot_contact_loss(self, joints: Tensor, features: Tensor, mask: Tensor) -> Tensor:
        """SmoothL1 to zero of the decoded feet's world speed (m/s) where the real motion's
        contact label is on; joints (B, T, J, 3) decoded, features (B, T, F) the normalised
        input, mask (B, T) valid frames. Row t's label belongs to the step t -> t+1."""
        skel = get_skeleton(self.skeleton)
        feet = list(skel.foot_joints)
        contact_slice = feature_layout(skel)["foot_contact"]
        raw = (
            features[..., contact_slice] * self.norm_std[contact_slice]
            + self.norm_mean[contact_slice]
        )
        planted = (raw[:, :-1] > 0.5) & mask[:, :-1, None] & mask[:, 1:, None]  # (B, T-1, 4)
        speed = (joints[:, 1:, feet] - joints[:, :-1, feet]) * (skel.fps * skel.unit_scale)
        count = planted.sum() * 3
        if count == 0:
            return joints.new_zeros(())
        loss = F.smooth_l1_loss(speed, torch.zeros_like(speed), reduction="none")
        return (loss * planted[..., None]).sum() / count

    def _bone_loss(self, joints: Tensor, mask: Tensor) -> Tensor:
        """Mean |bone length - target| in metres over the valid frames and bones; joints
        (B, T, J, 3) decoded, mask (B, T)."""
        skel = get_skeleton(self.skeleton)
        err = bone_length_error(joints, skel).abs().mean(-1) * skel.unit_scale  # (B, T)
        return (err * mask).sum() / mask.sum().clamp_min(1)

    @staticmethod
    def mask_from_lengths(lengths: Tensor, frames: int) -> Tensor:
        return torch.arange(frames, device=lengths.device)[None] < lengths[:, None]

    def prototype(self, tokens: Tensor) -> Tensor:
        """Structural tokens -> prototypes z_q = C[y]: (B, N) or (B, N, Q) -> (B, N, D).

        For an RVQ tokenizer, (B, N, Q) tokens give the sum over all Q levels and (B, N) tokens
        (the base level, what the generators predict) the base level's vectors alone.
        """
        if self.quantizer is None:
            raise ValueError(f"a {self.kind!r} tokenizer has no codebook")
        if self.kind == "rvq" and tokens.dim() == 2:
            return self.quantizer.level(0).lookup(tokens)
        return self.quantizer.lookup(tokens)

    def structure(self, encoding: Encoding) -> Tensor:
        """The structure z_q a generator can predict, from an encoding: the prototype, or for
        RVQ the base level's vectors (MoMask's base layer), (B, N, D)."""
        if encoding.tokens is None:
            raise ValueError(f"a {self.kind!r} tokenizer has no structure z_q")
        if self.kind == "rvq":
            return self.prototype(encoding.tokens[..., 0])
        return encoding.prototype

    def residual(self, encoding: Encoding) -> Tensor:
        """The continuous residual that completes `structure(encoding)`, (B, N, D), such that
        the decoder reads structure + r / s: DC-VAE's r = s (z - z_q); for RVQ the levels above
        the base, z_q - C_0[y_0] (s = 1; MoMask's residual layers as one latent)."""
        if self.kind == "dc":
            return encoding.residual
        if self.kind == "rvq":
            return encoding.prototype - self.structure(encoding)
        raise ValueError(
            f"a {self.kind!r} tokenizer has no residual; the kinds with one are {RESIDUAL_KINDS}"
        )

    @torch.no_grad()
    def estimate_residual_scale(self, batches) -> float:
        """Set s = 1 / std(z - z_q) over `batches` of (features (B, T, F), lengths (B,)), so
        that r = s (z - z_q) has unit variance over the data (eval mode, no updates). Kept as
        it is once the codes are frozen: s is part of what the residual means."""
        if self.kind != "dc" or self.codes_frozen:
            return float(self.residual_scale)
        was_training = self.training
        self.eval()
        total, count = 0.0, 0
        for features, lengths in batches:
            z = self.encoder(features, lengths)
            diff = z - self.quantizer(z).prototype
            total += float(diff.double().pow(2).sum())
            count += diff.numel()
        self.train(was_training)
        if count:
            std = max((total / count) ** 0.5, 1e-8)
            self.residual_scale.fill_(1.0 / std)
        return float(self.residual_scale)

    # -- the interface --------------------------------------------------------------------------
    def encode(self, features: Tensor, lengths: Tensor) -> Encoding:
        """features (B, T, F) normalised, lengths (B,) -> `Encoding` (no training updates in
        eval mode). For `cont` the latent is the mean."""
        z = self.encoder(features, lengths)
        if self.kind in ("ae", "cont"):
            return Encoding(latent=z)
        q = self.quantizer(z)
        tokens, proto = q.indices, q.prototype
        residual = None
        if self.kind == "dc":
            residual = self.residual_scale * (z - proto.detach())
        return Encoding(latent=z, tokens=tokens, prototype=proto, residual=residual)

    def decode(self, latent: Tensor, lengths: Tensor) -> Tensor:
        """Decoder input z~ (B, N, D), lengths (B,) -> features (B, T, F), T = max(lengths)."""
        return self.decoder(latent, lengths)

    def decode_tokens(
        self, tokens: Tensor, lengths: Tensor, residual: Tensor | None = None
    ) -> Tensor:
        """Decode from structural tokens alone (z~ = z_q) or with a residual (z~ = z_q + r / s,
        `residual`); an RVQ residual completes the base level, so it goes with (B, N) tokens."""
        latent = self.prototype(tokens)
        if residual is not None:
            if self.kind not in RESIDUAL_KINDS:
                raise ValueError(f"a {self.kind!r} tokenizer takes no residual")
            if self.kind == "rvq" and tokens.dim() == 3:
                raise ValueError(
                    f"an RVQ residual completes the base level: give (B, N) base "
                    f"tokens, got all levels {tuple(tokens.shape)}"
                )
            latent = latent + residual / self.residual_scale
        return self.decode(latent, lengths)

    def forward(self, features: Tensor, lengths: Tensor) -> TokenizerOutput:
        """Reconstruct a batch and compute the training loss.

        Args:
            features: (B, T, F) normalised, zero-padded.
            lengths: (B,) valid frames.
        """
        cfg = self.config
        mask = self.mask_from_lengths(lengths, features.shape[1])
        with torch.set_grad_enabled(torch.is_grad_enabled() and not self.codes_frozen):
            z = self.encoder(features, lengths)
        terms: dict[str, Tensor] = {}
        tokens = proto = residual = None
        if self.kind == "cont":
            logvar = self.logvar_head(z).clamp(-20, 20)
            std = torch.exp(0.5 * logvar)
            latent = z + std * torch.randn_like(z) if self.training else z
            terms["kl"] = 0.5 * (z.pow(2) + logvar.exp() - 1 - logvar).mean()
        elif self.kind == "ae":
            latent = z
        else:
            q = self.quantizer(z)
            tokens, proto = q.indices, q.prototype
            terms["codebook"] = q.loss
            ppl = q.perplexity.detach().float().reshape(-1)
            active = getattr(q, "num_active_levels", ppl.numel())
            terms["perplexity"] = ppl[:active].mean()
            if self.kind == "dc":
                diff = z - proto.detach()  # r / s; z_q + r / s = z exactly
                latent = proto.detach() + diff
                if self.training and cfg.residual_noise > 0:
                    # noise in units of the residual's own std (s only rescales it)
                    std = diff.detach().pow(2).mean().sqrt()
                    latent = latent + cfg.residual_noise * std * torch.randn_like(diff)
                if self.training and cfg.residual_dropout > 0:
                    drop = torch.rand(z.shape[:2], device=z.device) < cfg.residual_dropout
                    latent = torch.where(drop[..., None], q.straight_through, latent)
                residual = self.residual_scale * diff
                terms["residual_rms"] = diff.detach().pow(2).mean().sqrt()  # before scaling
            else:
                latent = q.straight_through
        recon = self.decode(latent, lengths)
        terms["features"] = _masked_smooth_l1(recon, features, mask)
        loss = terms["features"]
        # the decoded joints, recovered once for both terms that read them
        world_foot = cfg.foot_weight > 0 and cfg.foot_space == "world"
        wanted = cfg.joints_weight > 0 or world_foot or cfg.bone_weight > 0
        pred_world = self.joints(recon) if wanted else None
        if cfg.joints_weight > 0:
            pred, true = pred_world, self.joints(features)
            if cfg.joints_space == "root":  # relative to the root joint, frame by frame
                pred, true = pred - pred[..., :1, :], true - true[..., :1, :]
            terms["joints"] = _masked_smooth_l1(pred, true, mask)
            loss = loss + cfg.joints_weight * terms["joints"]
        if cfg.bone_weight > 0:
            terms["bones"] = self._bone_loss(pred_world, mask)
            loss = loss + cfg.bone_weight * terms["bones"]
        if cfg.foot_weight > 0:
            if cfg.foot_space == "pose":
                root = feature_layout(self.skeleton)["root"]
                kept = recon.clone()
                kept[..., root] = recon[..., root].detach()
                pred_world = self.joints(kept)
            terms["foot"] = self.foot_contact_loss(pred_world, features, mask)
            loss = loss + cfg.foot_weight * terms["foot"]
        if "codebook" in terms:
            loss = loss + terms["codebook"]
        if "kl" in terms:
            loss = loss + cfg.kl_weight * terms["kl"]
        encoding = Encoding(latent=z, tokens=tokens, prototype=proto, residual=residual)
        return TokenizerOutput(reconstruction=recon, loss=loss, terms=terms, encoding=encoding)
