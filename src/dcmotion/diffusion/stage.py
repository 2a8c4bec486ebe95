"""Training the residual diffusion: `dcmotion train diffusion --tokenizer RUN [--generator RUN]`.

Per batch (the paper's stage 3, both earlier stages frozen): the T2M loader's crop, normalised
with the tokenizer's statistics, is encoded by the frozen tokenizer into z, z_q = C[y] and
r = s (z - z_q) (for an RVQ tokenizer, r is the levels above the base: `Tokenizer.residual`).
The target x_0 is r (DC-Motion), z (full-latent diffusion) or the normalised
features themselves (raw-motion diffusion), divided by its standard deviation over the training
data (`target_std`, estimated once at the start and stored in the weights; about 1 for r by
construction of s, and for normalised features). Then t ~ U{0, T-1}, eps ~ N(0, I),
x_t = sqrt(abar_t) x_0 + sqrt(1 - abar_t) eps (diffusers' DDPMScheduler.add_noise), and the loss is
||eps - eps_psi(x_t, t, c, z_q)||^2 (paper Eq. 7), averaged over valid frames for the motion
target (with `noise.prediction` "sample" or "v_prediction" the network regresses x_0 or v
instead of eps). The structure is the *ground-truth* z_q (teacher forcing, as the paper trains
it); at inference it is the generator's (`structure_noise` and `generated_structure` train on a
corrupted structure instead: `corrupt_structure`, `generated_tokens`). The text is replaced by
the null condition (c = 0) with probability `cond_drop_prob` for classifier-free guidance.
With `foot_weight` > 0 the loss adds MDM's foot-contact term on the x_0 estimate, decoded through
the frozen decoder (`_foot_term`).

The structural generator and the length estimator are not needed to train this stage; give them
(`--generator`, `--length`) so the checkpoint names the whole DC-Motion pipeline and
`TextToMotion.from_pretrained(RUN)` can load it from this run alone.

Few-step distillation (`distill_from=TEACHER_RUN`): the student, of the teacher's architecture
and initialised from its weights, is trained on the same batches (structure included) to map the
start noise x_T to the sample the teacher's DDIM gives from it in `distill_teacher_steps` steps
with guidance `distill_guidance` (Luhman and Luhman 2021, "Knowledge Distillation in Iterative
Generative Models for Improved Sampling Speed"; for S > 1 student steps each step's input is
where the DDIM path of a perfect student stands, `student_inputs`). Its loss is the squared
error of its x_0 estimate against the teacher's sample; it samples in `distill_steps` trailing
steps with one pass each (the teacher's guidance is in what it learned).

Validation: the diffusion loss at fixed timesteps (the same noise every time), and for targets
with structure a sampled reconstruction: r drawn by DDIM (`val_sampling_steps`) given the true z_q
and text, decoded, MPJPE in mm against the clip, next to decoding z_q alone (how much of the gap
between z_q and z the diffusion closes).
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field
from pathlib import Path

import torch

from dcmotion.diffusion.denoiser import DenoiserConfig, ResidualDenoiser
from dcmotion.diffusion.schedule import (
    add_noise,
    ddim_sample,
    predicted_x0,
    regression_target,
    sampling_scheduler,
    train_scheduler,
)
from dcmotion.evaluation.metrics import mpjpe_sum
from dcmotion.motion import get_skeleton
from dcmotion.tokenizer.model import RESIDUAL_KINDS
from dcmotion.training.checkpoint import CheckpointError, load_checkpoint
from dcmotion.training.common import DataConfig, FrozenTokenizerStage, TextConfig, check_parents
from dcmotion.training.loop import TrainConfig

__all__ = [
    "DiffusionStageConfig",
    "DiffusionStage",
    "load_diffusion",
    "diffusion_target",
    "student_config",
    "student_inputs",
    "generated_tokens",
    "autoregressive_tokens",
]

#: Training crops `target_std` is estimated on.
TARGET_STD_CLIPS = 512
#: Timesteps the validation loss is averaged over (evenly spaced in [0, T)).
VAL_TIMESTEPS = 8


@dataclass
class DiffusionStageConfig:
    model: DenoiserConfig = field(default_factory=DenoiserConfig)
    data: DataConfig = field(default_factory=DataConfig)
    text: TextConfig = field(default_factory=TextConfig)
    tokenizer: str | None = None  # the tokenizer run (--tokenizer)
    generator: str | None = None  # the structural generator run it will be used with (--generator)
    length: str | None = None  # the length estimator run (--length)
    val_sampling_steps: int = 10  # DDIM steps of the sampled validation reconstruction
    # training only: the share of structural tokens replaced by a uniformly drawn code
    # (`corrupt_structure`), 0 = the paper's teacher forcing on the true z_q
    structure_noise: float = 0.0
    # training only: the share of clips whose structural tokens the frozen generator
    # (`generator`) re-predicts (`generated_tokens`, `autoregressive_tokens`), 0 = none
    generated_structure: float = 0.0
    # how a masked generator re-predicts them: 0 = every masked position drawn at once from
    # one pass (as in the generator's training); S >= 1 = its own sampler fills them in S
    # masked steps with classifier-free guidance `generated_structure_guidance`, as the
    # pipeline samples. An autoregressive generator re-draws every token from one
    # teacher-forced pass with that guidance (`autoregressive_tokens`; S must be 0)
    generated_structure_steps: int = 0
    generated_structure_guidance: float = 4.0
    # few-step distillation: a student, initialised from the diffusion run `distill_from`
    # (the teacher) and of its architecture, learns to give in `distill_steps` DDIM steps
    # (trailing spacing, one network pass each) the sample the teacher gives in
    # `distill_teacher_steps` steps with text guidance `distill_guidance`; the teacher samples in
    # `distill_precision` ("float32" or "bfloat16" under autocast)
    distill_from: str | None = None
    distill_steps: int = 1
    distill_teacher_steps: int = 10
    distill_guidance: float = 1.0
    distill_precision: str = "float32"
    # MDM's foot-contact term on the denoiser's x_0 estimate (Tevet et al. 2022, "Human Motion
    # Diffusion Model", Sec. 3, where it acts on the diffusion's x_0 prediction): z_q + x_0 / s
    # is decoded by the frozen decoder and the decoded feet's world speed (m/s) is pulled to
    # zero on the frames where the clip's own foot is in contact (`Tokenizer.foot_contact_loss`,
    # SmoothL1), weighted by `foot_weight` against the diffusion loss; 0 turns it off. Residual
    # target only; it applies to the distillation loss too (the student's x_0 estimate)
    foot_weight: float = 0.0
    train: TrainConfig = field(default_factory=TrainConfig)

    def validate(self) -> None:
        for name in ("structure_noise", "generated_structure"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {value}")
        _check_range("generated_structure_steps", self.generated_structure_steps, 0, 100)
        _check_range("generated_structure_guidance", self.generated_structure_guidance, 0.0, 100.0)
        _check_range("distill_steps", self.distill_steps, 1, 100)
        _check_range("distill_teacher_steps", self.distill_teacher_steps, 1, 1000)
        _check_range("distill_guidance", self.distill_guidance, 0.0, 100.0)
        _check_range("foot_weight", self.foot_weight, 0.0, 1000.0)
        if self.foot_weight > 0 and self.model.target != "residual":
            raise ValueError(
                f"foot_weight={self.foot_weight} decodes the residual's x_0 estimate: it needs "
                f"model.target=residual, got {self.model.target!r}"
            )
        if self.distill_precision not in ("float32", "bfloat16"):
            raise ValueError(
                f"distill_precision must be 'float32' or 'bfloat16', got {self.distill_precision!r}"
            )
        if self.generated_structure > 0 and self.structure_noise > 0:
            raise ValueError(
                "structure_noise and generated_structure are two ways to corrupt the structure; "
                "set one of them"
            )


def _check_range(name: str, value, lo, hi) -> None:
    """ValueError naming the setting unless lo <= value <= hi (and finite)."""
    if not (math.isfinite(value) and lo <= value <= hi):
        if isinstance(lo, int):
            raise ValueError(f"{name} must be {lo} to {hi}, got {value}")
        raise ValueError(f"{name} must be in [{lo:g}, {hi:g}], got {value}")


def corrupt_structure(
    tokenizer, encoding, x0: torch.Tensor, scale: float, share: float, generator=None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Noise-conditioning augmentation of the structure (Ho et al. 2022, "Cascaded Diffusion
    Models for High Fidelity Image Generation", Sec. 3.2: the conditioning a cascaded stage sees
    at inference comes from an imperfect model, so it is trained on a corrupted one).

    Each of the N structural tokens y is replaced, with probability `share`, by a code drawn
    uniformly from the codebook, y'; the structure becomes C[y'] and the target the residual that
    completes it to the same z: r' = r + s (C[y] - C[y']) (for RVQ, s = 1 and the base level),
    so the decoder still reads z = C[y'] + r' / s and the denoiser learns to repair a wrong
    token from the text and its neighbours, as it must on the generator's tokens.

    Args:
        encoding: the frozen tokenizer's `Encoding` of the batch.
        x0: the target r / target_std (B, N, D).
        scale: s / target_std (what one unit of latent is in x0's units).
        share: probability in [0, 1] per token.
    Returns:
        (structure C[y'] (B, N, D), x0 for r' (B, N, D)).
    """
    tokens = base_tokens(tokenizer, encoding)
    flip = torch.rand(tokens.shape, generator=generator).to(tokens.device) < share
    drawn = torch.randint(0, tokenizer.config.num_codes, tokens.shape, generator=generator)
    return restructure(
        tokenizer, encoding, x0, scale, torch.where(flip, drawn.to(tokens.device), tokens)
    )


def base_tokens(tokenizer, encoding) -> torch.Tensor:
    """The structural tokens y (B, N) of an `Encoding` (for RVQ its base level)."""
    return encoding.tokens if tokenizer.kind != "rvq" else encoding.tokens[..., 0]


def restructure(
    tokenizer, encoding, x0: torch.Tensor, scale: float, tokens: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """The structure C[y'] (B, N, D) of other tokens y' (B, N) and the x0 (B, N, D) of the
    residual that completes it to the encoding's z: r' = r + s (C[y] - C[y'])."""
    noisy = tokenizer.prototype(tokens)
    return noisy, x0 + (tokenizer.structure(encoding) - noisy) * scale


@torch.no_grad()
def autoregressive_tokens(
    structural_generator,
    tokens: torch.Tensor,
    cond: torch.Tensor,
    lengths: torch.Tensor,
    generator=None,
    words: torch.Tensor | None = None,
    word_mask: torch.Tensor | None = None,
    guidance: float = 4.0,
) -> torch.Tensor:
    """Tokens y' (B, N) a frozen autoregressive generator puts where it would: each y'_i drawn
    from its guided next-token distribution given the clip's true prefix y_<i (one
    teacher-forced pass, `AutoregressiveGenerator.logits(tokens[:, :-1])`), text cond (B, C),
    per-word features for cross-attention and lengths (B,) frames. Where it is sure it gives
    the true token back; elsewhere a plausible code in context, the errors its sampler makes at
    one step, anchored to the clip (its own continuation would drift away from it)."""
    logits = structural_generator.logits(
        tokens[:, :-1], cond, lengths, words=words, word_mask=word_mask, guidance=guidance
    )  # (B, N, K)
    probs = torch.softmax(logits.float(), dim=-1)
    return torch.multinomial(probs.flatten(0, 1), 1, generator=generator).view(tokens.shape)


@torch.no_grad()
def generated_tokens(
    structural_generator,
    tokens: torch.Tensor,
    cond: torch.Tensor,
    lengths: torch.Tensor,
    generator=None,
    words: torch.Tensor | None = None,
    word_mask: torch.Tensor | None = None,
    steps: int = 0,
    guidance: float = 4.0,
) -> torch.Tensor:
    """Tokens y' (B, N) the frozen masked generator puts where it would: the true tokens y
    (B, N) are masked as in its training (`MaskedStructuralGenerator.mask_tokens`: a cosine
    share of positions, some of them a random code), and the masked positions are re-predicted
    given the text cond (B, C), for a cross-attention generator the per-word features words
    (B, L, C') with word_mask (B, L), and lengths (B,) frames: with steps = 0 each is drawn from
    one pass's predicted distribution, as in the generator's training; with steps S >= 1 the
    generator's sampler fills them in S masked steps with classifier-free guidance `guidance`
    (`MaskedStructuralGenerator.generate(fixed_tokens=...)`, the unmasked tokens kept), the
    structure the pipeline samples, anchored to the clip. The errors are the generator's own
    (plausible codes in context), unlike uniform `corrupt_structure`.
    """
    inputs, masked = structural_generator.mask_tokens(tokens, generator)
    if steps > 0:
        from dcmotion.generators.masked import FREE

        return structural_generator.generate(
            cond,
            lengths,
            words=words,
            word_mask=word_mask,
            steps=steps,
            guidance=guidance,
            generator=generator,
            fixed_tokens=tokens.masked_fill(masked, FREE),
        )
    logits = structural_generator.logits(
        inputs, cond, lengths, words=words, word_mask=word_mask
    )  # (B, N, K)
    probs = torch.softmax(logits.float(), dim=-1)
    drawn = torch.multinomial(probs.flatten(0, 1), 1, generator=generator).view(tokens.shape)
    return torch.where(masked, drawn, tokens)


def student_config(teacher: DenoiserConfig, steps: int) -> DenoiserConfig:
    """The distilled student's configuration: the teacher's network and noise process, sampled
    in `steps` DDIM steps with trailing spacing (the first at t = T - 1, where the start noise
    is) and no guidance (the teacher's guidance is in what it learns; one pass a step), trained
    without the text dropout guidance needs."""
    student = copy.deepcopy(teacher)
    student.noise.sampling_steps = steps
    student.noise.timestep_spacing = "trailing"
    student.noise.sampling_guidance = 1.0
    student.cond_drop_prob = 0.0
    student.validate()
    return student


def student_inputs(
    scheduler, noise: torch.Tensor, x0: torch.Tensor, step: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Where a student that predicts the teacher's sample exactly stands at each of its DDIM
    steps (Luhman and Luhman 2021, "Knowledge Distillation in Iterative Generative Models for
    Improved Sampling Speed": one network evaluation maps the start noise to the teacher's
    sample; here for S >= 1 student steps).

    With eta = 0 and a perfect x_0 estimate, every DDIM step keeps the noise direction of the
    first, eps_1 = (x_T - sqrt(abar_1) x_0) / sqrt(1 - abar_1) (DDIM's Eq. 12 at sigma = 0: Song
    et al. 2021, "Denoising Diffusion Implicit Models"), so the input at student step i is
    x_i = sqrt(abar_i) x_0 + sqrt(1 - abar_i) eps_1 (x_1 = x_T).

    Args:
        scheduler: the student's sampling scheduler after `set_timesteps(S)`.
        noise: the start x_T (B, ...) the teacher's sample was drawn from.
        x0: the teacher's sample (B, ...).
        step: (B,) int64 student step index in [0, S).
    Returns:
        (x_i (B, ...), t_i (B,) int64 timesteps).
    """
    timesteps = scheduler.timesteps.to(noise.device)
    abar = scheduler.alphas_cumprod.to(device=noise.device, dtype=noise.dtype)
    view = (-1, *([1] * (noise.dim() - 1)))
    first = abar[timesteps[0]]
    eps = (noise - first.sqrt() * x0) / (1 - first).sqrt()
    t = timesteps[step.to(noise.device)]
    a = abar[t].view(view)
    return a.sqrt() * x0 + (1 - a).sqrt() * eps, t


def diffusion_target(
    config: DenoiserConfig, tokenizer, encoding, features: torch.Tensor
) -> torch.Tensor:
    """The un-scaled x_0 of a batch: r (B, N, D) (`Tokenizer.residual`: DC-VAE's, or RVQ's
    levels above the base), z (B, N, D) or features (B, T, F)."""
    if config.target == "residual":
        return tokenizer.residual(encoding)
    if config.target == "latent":  # the latent the decoder reads (z_q for VQ / RVQ)
        from dcmotion.tokenizer.stage import reconstruction_latent

        return reconstruction_latent(encoding)
    return features


class DiffusionStage(FrozenTokenizerStage):
    """The stage `fit` runs for `dcmotion train diffusion`."""

    best_mode = "min"
    best_metric = "val/loss"

    def __init__(self, config: DiffusionStageConfig) -> None:
        if config.generated_structure > 0 and config.generator is None:
            raise ValueError(
                f"generated_structure={config.generated_structure} needs the generator that "
                "re-predicts the tokens (--generator RUN)"
            )
        super().__init__(config, "diffusion")
        if config.generated_structure > 0 and config.generated_structure_steps > 0:
            kind = load_checkpoint(config.generator).stage
            if kind != "generator":
                raise ValueError(
                    f"{config.generator}: generated_structure_steps="
                    f"{config.generated_structure_steps} needs a masked generator, this is an "
                    f"{kind!r} run (an AutoregressiveGenerator re-draws the tokens in one "
                    "teacher-forced pass: set generated_structure_steps=0)"
                )
        self.teacher = None
        if config.distill_from is not None:
            self.teacher = load_diffusion(config.distill_from, self.tokenizer, self.text_encoder)
            for p in self.teacher.parameters():
                p.requires_grad_(False)
            config.model = student_config(self.teacher.config, config.distill_steps)
        m, tk = config.model, self.tokenizer
        if m.target == "residual" and tk.kind not in RESIDUAL_KINDS:
            raise ValueError(
                f"{config.tokenizer}: residual diffusion needs a tokenizer of kind "
                f"{' or '.join(RESIDUAL_KINDS)}, this one is {tk.kind!r} (use "
                "model.target=latent or motion)"
            )
        if m.uses_structure and tk.quantizer is None:
            raise ValueError(
                f"{config.tokenizer}: a {tk.kind!r} tokenizer has no structure z_q; "
                "use model.condition=text"
            )
        # sizes that follow from the frozen parents, not from the preset
        m.latent_dim, m.num_tokens = tk.config.dim, tk.config.num_tokens
        m.feature_dim = int(self.normalizer.mean.shape[0])
        m.max_frames = config.data.max_motion_length
        m.cond_dim = self.text_encoder.dim
        m.validate()
        self.scheduler = train_scheduler(m.noise)
        if self.teacher is not None:
            self.student_scheduler = sampling_scheduler(m.noise)
            self.student_scheduler.set_timesteps(config.distill_steps)

    def structural_generator(self, device):
        """The frozen generator of `generated_structure` (masked or autoregressive), loaded on
        first use."""
        if getattr(self, "_structural_generator", None) is None:
            from dcmotion.generators.stage import load_generator

            model = load_generator(self.config.generator, self.tokenizer, self.text_encoder)
            for p in model.parameters():
                p.requires_grad_(False)
            self._structural_generator = model.to(device)
        return self._structural_generator

    @property
    def _uses_words(self) -> bool:
        """Per-word features are read by the frozen generator of `generated_structure` when it
        cross-attends to words (the denoiser itself reads the pooled sentence only)."""
        if self.config.generated_structure <= 0 or self.config.generator is None:
            return False
        if getattr(self, "_generator_words", None) is None:
            model = load_checkpoint(self.config.generator).config.get("model", {})
            self._generator_words = bool(model.get("cross_attention", False))
        return self._generator_words

    def build_model(self) -> ResidualDenoiser:
        model = ResidualDenoiser(self.config.model)
        model.register_buffer("target_std", torch.ones(()))
        if self.teacher is not None:  # the student starts as the teacher (its target_std too)
            model.load_state_dict(self.teacher.state_dict())
        return model

    # -- batches ------------------------------------------------------------------------------
    @torch.no_grad()
    def _encode(self, batch, device):
        x, lengths = batch.motion.to(device), batch.lengths.to(device)
        enc = self.tokenizer.encode(x, lengths)
        target = diffusion_target(self.config.model, self.tokenizer, enc, x)
        mask = self.tokenizer.mask_from_lengths(lengths, x.shape[1])
        return x, lengths, enc, target, mask

    def _estimate_target_std(self, model, device) -> float:
        ds = self._dataset(self.config.data.train_split, seed=54321)
        ds.set_epoch(0)
        n = min(len(ds), TARGET_STD_CLIPS)
        total, count = 0.0, 0
        for start in range(0, n, 64):
            batch = self.collate([ds[i] for i in range(start, min(n, start + 64))])
            _, _, _, target, mask = self._encode(batch, device)
            if self.config.model.target == "motion":
                target = target[mask]
            total += float(target.double().pow(2).sum())
            count += target.numel()
        std = math.sqrt(total / max(count, 1)) if count else 1.0
        model.target_std.fill_(max(std, 1e-6))
        return std

    def on_fit_start(self, model, dist) -> None:
        super().on_fit_start(model, dist)
        self.scheduler.alphas_cumprod = self.scheduler.alphas_cumprod.to(dist.device)
        base = model.module if hasattr(model, "module") else model
        # deterministic (fixed crops), so every rank and every resume gets the same value;
        # a student keeps its teacher's (it predicts the teacher's samples, in its units)
        if self.teacher is None:
            self._estimate_target_std(base, dist.device)

    def _inputs(self, model, batch, device, generator=None, drop: bool = True):
        x, lengths, enc, target, mask = self._encode(batch, device)
        base = model.module if hasattr(model, "module") else model
        c = self.config.model
        x0 = target / base.target_std
        augment = drop and c.uses_structure and c.target == "residual"
        generating = augment and self.config.generated_structure > 0
        features = self._text_features(list(batch.captions)) if c.uses_text or generating else None
        text = features.pooled.to(device) if features is not None else None
        cond = text if c.uses_text else None
        if cond is not None and drop and c.cond_drop_prob > 0:
            dropped = torch.rand(cond.shape[0], generator=generator).to(device) < c.cond_drop_prob
            cond = cond.masked_fill(dropped[:, None], 0.0)
        structure = self.tokenizer.structure(enc) if c.uses_structure else None
        share = self.config.structure_noise
        s = float(self.tokenizer.residual_scale) if self.tokenizer.kind == "dc" else 1.0
        scale = s / float(base.target_std)
        if augment and share > 0:
            structure, x0 = corrupt_structure(self.tokenizer, enc, x0, scale, share, generator)
        if generating:
            tokens = base_tokens(self.tokenizer, enc)
            picked = (
                torch.rand(tokens.shape[0], generator=generator).to(device)
                < self.config.generated_structure
            )
            redrawn = tokens.clone()
            if picked.any():  # the generator sees only the picked clips
                words = {}
                if features.tokens is not None:  # a cross-attention generator
                    words = {
                        "words": features.tokens.to(device)[picked],
                        "word_mask": features.mask.to(device)[picked],
                    }
                structural = self.structural_generator(device)
                settings = dict(guidance=self.config.generated_structure_guidance)
                if hasattr(structural, "mask_tokens"):
                    draw = generated_tokens
                    settings["steps"] = self.config.generated_structure_steps
                else:
                    draw = autoregressive_tokens
                redrawn[picked] = draw(
                    structural,
                    tokens[picked],
                    text[picked],
                    lengths[picked],
                    generator,
                    **words,
                    **settings,
                )
            structure, x0 = restructure(self.tokenizer, enc, x0, scale, redrawn)
        units = lengths // c.unit_length
        frame_mask = mask if c.target == "motion" else None
        return x, lengths, enc, x0, cond, structure, units, frame_mask, mask

    def _loss(self, model, batch, timesteps=None, generator=None, drop=True):
        device = next(model.parameters()).device
        x, lengths, _, x0, cond, structure, units, frame_mask, mask = self._inputs(
            model, batch, device, generator, drop
        )
        batch_size = x0.shape[0]
        if timesteps is None:
            timesteps = torch.randint(
                0, self.config.model.noise.num_train_timesteps, (batch_size,), generator=generator
            )
        timesteps = timesteps.to(device)
        noise = torch.randn(x0.shape, generator=generator).to(device)
        x_t = add_noise(self.scheduler, x0, noise, timesteps)
        out = model(x_t, timesteps, cond, structure, units, frame_mask)
        target = regression_target(self.scheduler, x0, noise, timesteps)
        err = (out - target).pow(2).mean(-1)  # (B, L)
        if frame_mask is not None:
            loss = err[frame_mask].mean()
        else:
            loss = err.mean()
        if self.config.foot_weight > 0:
            estimate = predicted_x0(self.scheduler, out, x_t, timesteps)
            self._last_foot = self._foot_term(model, estimate, structure, x, lengths, mask)
            loss = loss + self.config.foot_weight * self._last_foot
        return loss

    def _foot_term(self, model, estimate, structure, features, lengths, mask) -> torch.Tensor:
        """The foot-contact term of the residual x_0 estimate (B, N, D) over target_std: decode
        z_q + x_0 target_std / s with the frozen decoder (the gradient flows to the estimate
        only) and read the feet's speed on the clip's contact frames; features (B, T, F) is the
        normalised clip whose contact labels are used, mask (B, T) its valid frames."""
        base = model.module if hasattr(model, "module") else model
        s = self.tokenizer.residual_scale if self.tokenizer.kind == "dc" else 1.0  # as `_inputs`
        decoded = self.tokenizer.decode(structure + estimate * base.target_std / s, lengths)
        frames = decoded.shape[1]
        joints = self.tokenizer.joints(decoded)
        return self.tokenizer.foot_contact_loss(joints, features[:, :frames], mask[:, :frames])

    def teacher_sample(
        self, shape, cond, structure, units, frame_mask, generator=None, device="cpu"
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(x_T, the teacher's DDIM sample from it), both (B, L, in_dim) in the target's units
        over target_std; no gradients."""
        teacher = self.teacher.to(device)
        noise = torch.randn(shape, generator=generator).to(device)
        guidance = self.config.distill_guidance
        bf16 = self.config.distill_precision == "bfloat16"
        with (
            torch.no_grad(),
            torch.autocast(torch.device(device).type, dtype=torch.bfloat16, enabled=bf16),
        ):
            x0 = ddim_sample(
                lambda x_t, t: teacher.guided_eps(
                    x_t, t, cond, structure, units, frame_mask, guidance
                ),
                tuple(shape),
                teacher.config.noise,
                steps=self.config.distill_teacher_steps,
                device=device,
                noise=noise,
            )
        return noise, x0.float()

    def _distill_loss(self, model, batch, generator=None, drop=True):
        """Mean squared error between the student's x_0 estimate at one of its steps (drawn
        per clip) and the teacher's sample, over valid frames for the motion target."""
        device = next(model.parameters()).device
        x, lengths, _, x0, cond, structure, units, frame_mask, mask = self._inputs(
            model, batch, device, generator, drop
        )
        noise, target = self.teacher_sample(
            x0.shape, cond, structure, units, frame_mask, generator, device
        )
        step = torch.randint(0, self.config.distill_steps, (x0.shape[0],), generator=generator)
        x_t, t = student_inputs(self.student_scheduler, noise, target, step)
        out = model(x_t, t, cond, structure, units, frame_mask)
        estimate = predicted_x0(self.student_scheduler, out, x_t, t)
        err = (estimate - target).pow(2).mean(-1)
        loss = err[frame_mask].mean() if frame_mask is not None else err.mean()
        if self.config.foot_weight > 0:
            self._last_foot = self._foot_term(model, estimate, structure, x, lengths, mask)
            loss = loss + self.config.foot_weight * self._last_foot
        return loss

    def loss(self, model, batch):
        if self.teacher is not None:
            loss = self._distill_loss(model, batch)
        else:
            loss = self._loss(model, batch)
        terms = {"loss": float(loss.detach())}
        if self.config.foot_weight > 0:  # the foot term alone, unweighted (m/s, SmoothL1)
            terms["foot"] = float(self._last_foot.detach())
        return loss, terms

    # -- validation -----------------------------------------------------------------------------
    @torch.no_grad()
    def validate(self, model, loader) -> dict[str, float]:
        c = self.config.model
        device = next(model.parameters()).device
        generator = torch.Generator().manual_seed(0)
        grid = torch.linspace(0, c.noise.num_train_timesteps - 1, VAL_TIMESTEPS).long()
        loss_sum, foot_sum, count = 0.0, 0.0, 0
        weight = self.config.foot_weight
        sums: dict[str, float] = {}
        frames = 0
        steps = self.config.val_sampling_steps
        if self.teacher is not None:  # the student's loss and its own few steps
            steps = self.config.distill_steps
        for batch in loader:
            n = len(batch)
            # val/loss is the diffusion (or distillation) loss alone, val/foot the foot term
            draws = [None] if self.teacher is not None else list(grid)
            for t in draws:
                if t is None:
                    loss = self._distill_loss(model, batch, generator, drop=False)
                else:
                    loss = self._loss(model, batch, torch.full((n,), int(t)), generator, False)
                foot = float(self._last_foot) if weight > 0 else 0.0
                loss_sum += (float(loss) - weight * foot) * n / len(draws)
                foot_sum += foot * n / len(draws)
            count += n
            if c.target in ("residual", "latent") and c.uses_structure:
                x, lengths, enc, x0, cond, structure, units, _, mask = self._inputs(
                    model, batch, device, drop=False
                )
                sample = (
                    ddim_sample(
                        lambda x_t, t: model(x_t, t, cond, structure, units),
                        tuple(x0.shape),
                        c.noise,
                        steps=steps,
                        generator=generator,
                        device=device,
                    )
                    * model.target_std
                )
                latent = (
                    structure + sample / self.tokenizer.residual_scale
                    if c.target == "residual"
                    else sample
                )
                truth = self.tokenizer.joints(x)
                variants = {
                    "sampled": self.tokenizer.decode(latent, lengths),
                    "prototype": self.tokenizer.decode(structure, lengths),
                }
                for name, recon in variants.items():
                    s, k = mpjpe_sum(self.tokenizer.joints(recon), truth, mask)
                    sums[name] = sums.get(name, 0.0) + s
                frames += k
        out = {"val/loss": loss_sum / max(count, 1)}
        if weight > 0:
            out["val/foot"] = foot_sum / max(count, 1)
        mm = 1000.0 * get_skeleton(self.folder.skeleton).unit_scale
        for name, total in sums.items():
            out[f"val/mpjpe_mm_{name}"] = total / max(frames, 1) * mm
        out["val/target_std"] = float(model.target_std)
        return out

    # -- checkpoint -----------------------------------------------------------------------------
    def checkpoint_extra(self, model) -> dict:
        c = self.config.model
        return {
            "kind": "diffusion",
            "target": c.target,
            "condition": c.condition,
            "beta_schedule": c.noise.beta_schedule,
            "dataset": str(self.config.data.dir),
            **({"distilled_from": str(self.config.distill_from)} if self.teacher else {}),
        }

    def parents(self) -> dict:
        out = super().parents()
        named = (("generator", "generator"), ("length", "length"), ("teacher", "distill_from"))
        for name, key in named:
            path = getattr(self.config, key)
            if path is not None:
                ckpt = load_checkpoint(path)
                out[name] = {"path": str(ckpt.path), "sha256": ckpt.sha256}
        return out


def load_diffusion(
    path: str | Path, tokenizer=None, text_encoder=None, map_location: str = "cpu"
) -> ResidualDenoiser:
    """A trained denoiser checkpoint, checked against the tokenizer and text encoder it was
    trained with (CheckpointError otherwise). The model gets `.checkpoint`."""
    from dcmotion.training.config import from_dict

    ckpt = load_checkpoint(path, map_location=map_location)
    if ckpt.stage != "diffusion":
        raise CheckpointError(
            f"{ckpt.path}: a {ckpt.stage!r} checkpoint, expected a 'diffusion' one"
        )
    check_parents(ckpt, tokenizer, text_encoder)
    config = from_dict(DenoiserConfig, ckpt.config["model"], where=f"{ckpt.path} model")
    model = ResidualDenoiser(config)
    model.register_buffer("target_std", torch.ones(()))
    model.load_state_dict(ckpt.state_dict)
    model.checkpoint = ckpt
    return model.eval()
