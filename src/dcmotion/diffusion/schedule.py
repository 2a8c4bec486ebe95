"""The noise schedule of the residual diffusion and the DDIM sampling loop, on diffusers.

The paper (Diffusion Settings): DDPM with T_train = 1000 steps, betas that "grow linearly from
8.5e-4 to 0.012, following MLD", T_infer = 50 at inference. MLD's config actually uses diffusers'
`scaled_linear` betas (linspace(sqrt(b0), sqrt(b1), T)^2) with those end points, a DDPM
scheduler for training and a DDIM one for sampling with `clip_sample=False`,
`set_alpha_to_one=False`, `steps_offset=1`, eta 0 (MLD's configs/modules/scheduler.yaml,
ChenFengYe/motion-latent-diffusion @ 081ce31). Both
beta schedules are offered (`beta_schedule`); every run records which one it used in its config.

Training uses diffusers' `DDPMScheduler` (imported only here, only when it is built: the import
takes 0.2 s to seconds, as diffusers scans the metadata of every installed package). Sampling
uses `DDIMSampler`, our own few lines of the same arithmetic as diffusers' `DDIMScheduler` with
MLD's settings (tests/test_diffusion.py checks them equal step by step), so that generating a
motion never imports diffusers. Both are built from the same `NoiseScheduleConfig`, so training
and sampling always agree on the betas.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
from torch import Tensor

from dcmotion.seeding import Generators, randn

__all__ = [
    "NoiseScheduleConfig",
    "train_scheduler",
    "sampling_scheduler",
    "DDIMSampler",
    "ddim_sample",
    "add_noise",
    "regression_target",
    "predicted_x0",
    "PREDICTIONS",
    "SPACINGS",
]

BetaSchedule = Literal["linear", "scaled_linear"]
Prediction = Literal["epsilon", "sample", "v_prediction"]
Spacing = Literal["leading", "trailing"]
#: Where DDIM's S timesteps fall: "leading" (MLD, diffusers' default) t = k * T/S + 1 for
#: k < S, so a few steps start far from pure noise (1 step: t = 1 only); "trailing" t = T - 1 -
#: k * T/S, so the first step is always at t = T - 1 (Lin et al. 2024, "Common Diffusion Noise
#: Schedules and Sample Steps are Flawed", Sec. 3.3), what a few-step sampler needs.
SPACINGS: tuple[str, ...] = ("leading", "trailing")
#: What the network outputs: the noise (MLD, the paper's Eq. 7), x_0 itself (MDM: Tevet et al.
#: 2022, "Human Motion Diffusion Model", Sec. 3) or v = sqrt(abar) eps - sqrt(1 - abar) x_0
#: (Salimans and Ho 2022, "Progressive Distillation for Fast Sampling of Diffusion Models",
#: Sec. 4); diffusers' `prediction_type` names.
PREDICTIONS: tuple[str, ...] = ("epsilon", "sample", "v_prediction")


@dataclass
class NoiseScheduleConfig:
    """The DDPM forward process q(x_t | x_0) and the DDIM sampler's settings."""

    num_train_timesteps: int = 1000  # T_train (paper)
    beta_start: float = 0.00085  # paper / MLD
    beta_end: float = 0.012  # paper / MLD
    beta_schedule: BetaSchedule = "linear"  # the paper's words; MLD runs "scaled_linear"
    sampling_steps: int = 50  # T_infer (paper); generate's default
    # classifier-free guidance scale on the text, generate's default (the paper gives none;
    # 1 is the conditional model alone, one network pass per step)
    sampling_guidance: float = 2.5
    # gradient steps of contact guidance on a sampled residual, generate's default
    # (dcmotion.diffusion.guidance; 0: off)
    sampling_contact_steps: int = 0
    eta: float = 0.0  # DDIM eta (MLD: 0, deterministic given the start noise)
    # the network's output and regression target (PREDICTIONS); the paper's is epsilon
    prediction: Prediction = "epsilon"
    timestep_spacing: Spacing = "leading"  # SPACINGS; MLD's is leading

    def validate(self) -> None:
        if self.num_train_timesteps < 2:
            raise ValueError(
                f"num_train_timesteps must be at least 2, got {self.num_train_timesteps}"
            )
        if not 0.0 < self.beta_start < self.beta_end < 1.0:
            raise ValueError(
                f"need 0 < beta_start ({self.beta_start}) < beta_end ({self.beta_end}) < 1"
            )
        if self.beta_schedule not in ("linear", "scaled_linear"):
            raise ValueError(
                f"beta_schedule must be 'linear' or 'scaled_linear', got {self.beta_schedule!r}"
            )
        check_steps(self.sampling_steps, self.num_train_timesteps)
        if not 0.0 <= self.eta <= 1.0:
            raise ValueError(f"eta must be in [0, 1], got {self.eta}")
        if self.prediction not in PREDICTIONS:
            raise ValueError(f"prediction must be one of {PREDICTIONS}, got {self.prediction!r}")
        if self.timestep_spacing not in SPACINGS:
            raise ValueError(
                f"timestep_spacing must be one of {SPACINGS}, got {self.timestep_spacing!r}"
            )
        check_guidance(self.sampling_guidance)
        check_contact_steps(self.sampling_contact_steps)


def check_contact_steps(steps: int) -> None:
    from dcmotion.diffusion.guidance import ContactGuidance

    ContactGuidance(steps=steps).validate()


def check_guidance(scale: float) -> None:
    if isinstance(scale, bool) or not isinstance(scale, int | float) or not scale >= 0.0:
        raise ValueError(f"diffusion guidance must be a number >= 0, got {scale!r}")


def check_steps(steps: int, num_train_timesteps: int) -> None:
    if (
        not isinstance(steps, int)
        or isinstance(steps, bool)
        or not 1 <= steps <= num_train_timesteps
    ):
        raise ValueError(
            f"diffusion steps must be an integer in [1, {num_train_timesteps}], got {steps!r}"
        )


def train_scheduler(config: NoiseScheduleConfig):
    """diffusers.DDPMScheduler for training (add_noise, the regression target), MLD's settings
    (fixed_small variance, no clipping) with the config's prediction (MLD: epsilon)."""
    from diffusers import DDPMScheduler

    return DDPMScheduler(
        num_train_timesteps=config.num_train_timesteps,
        beta_start=config.beta_start,
        beta_end=config.beta_end,
        beta_schedule=config.beta_schedule,
        variance_type="fixed_small",
        clip_sample=False,
        prediction_type=config.prediction,
    )


@dataclass(frozen=True)
class SamplerSettings:
    """The settings code written for diffusers' schedulers reads from `scheduler.config`."""

    num_train_timesteps: int
    prediction_type: str


class DDIMSampler:
    """DDIM sampling (Song et al. 2021, "Denoising Diffusion Implicit Models", Eq. 12) with MLD's
    settings (MLD configs/modules/scheduler.yaml): no clipping of x_0, the last step towards
    alpha-bar_0 (diffusers' `set_alpha_to_one=False`), leading timesteps offset by 1.

    The interface and the arithmetic of diffusers' `DDIMScheduler` (huggingface/diffusers,
    src/diffusers/schedulers/scheduling_ddim.py: `set_timesteps`, `step`), in the same float32
    operations in the same order, so a sample is the one diffusers gives
    (tests/test_diffusion.py), without importing diffusers.

    alphas_cumprod (T,) float32: alpha-bar_t of the config's betas; timesteps (S,) int64 after
    `set_timesteps(S)`, from high to low.
    """

    init_noise_sigma = 1.0

    def __init__(self, config: NoiseScheduleConfig) -> None:
        self.config = SamplerSettings(config.num_train_timesteps, config.prediction)
        self.spacing = config.timestep_spacing
        self.alphas_cumprod = torch.cumprod(1.0 - _betas(config), dim=0)
        self.final_alpha_cumprod = self.alphas_cumprod[0]
        self.num_inference_steps: int | None = None
        self.timesteps: Tensor | None = None

    def set_timesteps(self, steps: int) -> None:
        """The S timesteps a sampler of `steps` steps visits (SPACINGS)."""
        total = self.config.num_train_timesteps
        check_steps(steps, total)
        self.num_inference_steps = steps
        if self.spacing == "leading":
            timesteps = (np.arange(0, steps) * (total // steps)).round()[::-1].copy()
            timesteps = timesteps.astype(np.int64) + 1  # steps_offset 1
        else:  # trailing
            timesteps = np.round(np.arange(total, 0, -total / steps)).astype(np.int64) - 1
        self.timesteps = torch.from_numpy(timesteps)

    def step(
        self, output: Tensor, t: int, x: Tensor, eta: float = 0.0, noise: Tensor | None = None
    ) -> Tensor:
        """x_{t-1} from x_t (B, ...) and the network's output at timestep t; `noise` (x's
        shape) is DDIM's fresh noise, needed when eta > 0."""
        if self.num_inference_steps is None:
            raise RuntimeError("DDIMSampler.step before set_timesteps")
        prev = t - self.config.num_train_timesteps // self.num_inference_steps
        abar = self.alphas_cumprod[t]
        abar_prev = self.alphas_cumprod[prev] if prev >= 0 else self.final_alpha_cumprod
        beta = 1 - abar
        kind = self.config.prediction_type
        if kind == "epsilon":
            x0 = (x - beta ** (0.5) * output) / abar ** (0.5)
            eps = output
        elif kind == "sample":
            x0 = output
            eps = (x - abar ** (0.5) * x0) / beta ** (0.5)
        else:  # v_prediction
            x0 = (abar**0.5) * x - (beta**0.5) * output
            eps = (abar**0.5) * output + (beta**0.5) * x
        variance = ((1 - abar_prev) / beta) * (1 - abar / abar_prev)
        std = eta * variance ** (0.5)
        out = abar_prev ** (0.5) * x0 + (1 - abar_prev - std**2) ** (0.5) * eps
        if eta > 0:
            if noise is None:
                raise ValueError("DDIM with eta > 0 needs its noise")
            out = out + std * noise
        return out


def _betas(config: NoiseScheduleConfig) -> Tensor:
    """(T,) float32 betas of the config's schedule, as diffusers computes them."""
    n = config.num_train_timesteps
    if config.beta_schedule == "linear":
        return torch.linspace(config.beta_start, config.beta_end, n, dtype=torch.float32)
    root = torch.linspace(config.beta_start**0.5, config.beta_end**0.5, n, dtype=torch.float32)
    return root**2


def sampling_scheduler(config: NoiseScheduleConfig) -> DDIMSampler:
    """The DDIM sampler of the config: MLD's sampling settings and the config's timestep
    spacing (MLD's: leading)."""
    return DDIMSampler(config)


def predicted_x0(scheduler, output: Tensor, x_t: Tensor, timesteps: Tensor) -> Tensor:
    """x_0 from the network's output on x_t (B, ...) at timesteps (B,) int, for the scheduler's
    prediction_type: x_0 itself, (x_t - sqrt(1 - abar) eps) / sqrt(abar), or
    sqrt(abar) x_t - sqrt(1 - abar) v (Salimans and Ho 2022, Sec. 4)."""
    kind = scheduler.config.prediction_type
    if kind == "sample":
        return output
    abar = scheduler.alphas_cumprod.to(x_t.device)[timesteps.to(x_t.device)].to(x_t.dtype)
    abar = abar.view(-1, *([1] * (x_t.dim() - 1)))
    if kind == "epsilon":
        return (x_t - (1 - abar).sqrt() * output) / abar.sqrt()
    return abar.sqrt() * x_t - (1 - abar).sqrt() * output


def add_noise(scheduler, x0: Tensor, noise: Tensor, timesteps: Tensor) -> Tensor:
    """x_t = sqrt(abar_t) x0 + sqrt(1 - abar_t) noise for x0 (B, ...), timesteps (B,) int."""
    return scheduler.add_noise(x0, noise, timesteps)


def regression_target(scheduler, x0: Tensor, noise: Tensor, timesteps: Tensor) -> Tensor:
    """What the network is trained to output for x_t = add_noise(x0, noise, t): the noise, x0,
    or v (`NoiseScheduleConfig.prediction`, the scheduler's prediction_type)."""
    kind = scheduler.config.prediction_type
    if kind == "epsilon":
        return noise
    if kind == "sample":
        return x0
    return scheduler.get_velocity(x0, noise, timesteps)


def ddim_sample(
    eps_fn: Callable[[Tensor, Tensor], Tensor],
    shape: tuple[int, ...],
    config: NoiseScheduleConfig,
    *,
    steps: int | None = None,
    generator: Generators = None,
    device: torch.device | str = "cpu",
    dtype: torch.dtype = torch.float32,
    noise: Tensor | None = None,
) -> Tensor:
    """The reverse process: x_T ~ N(0, I) of `shape`, then `steps` DDIM steps down to x_0.

    Args:
        eps_fn: (x_t (B, ...), t (B,) int64) -> the network's output of x_t's shape, in the
            config's parameterisation (`prediction`: noise, x_0 or v; guidance, if any, is
            inside it: it is linear in the output, so it means the same in each).
        steps: DDIM steps (None: config.sampling_steps). With "leading" spacing and
            steps_offset 1, 50 steps visit t = 981, 961, ..., 1.
        generator: the start noise (and DDIM's own noise when eta > 0) come from it, drawn on the
            CPU so a seed gives the same sample on every device; one per sample
            (`dcmotion.seeding`) draws row b from generator b.
        noise: the start x_T instead of drawing it.
    """
    steps = config.sampling_steps if steps is None else steps
    scheduler = sampling_scheduler(config)
    scheduler.set_timesteps(steps)
    if noise is None:
        noise = randn(shape, generator, dtype=torch.float32)
    elif tuple(noise.shape) != tuple(shape):
        raise ValueError(f"noise must have shape {tuple(shape)}, got {tuple(noise.shape)}")
    x = (noise * scheduler.init_noise_sigma).to(device=device, dtype=dtype)
    for t in scheduler.timesteps.tolist():
        t_batch = torch.full((shape[0],), t, dtype=torch.long, device=device)
        eps = eps_fn(x, t_batch)
        variance_noise = None
        if config.eta > 0:
            variance_noise = randn(shape, generator).to(device=device, dtype=dtype)
        x = scheduler.step(eps, t, x, eta=config.eta, noise=variance_noise)
    return x
