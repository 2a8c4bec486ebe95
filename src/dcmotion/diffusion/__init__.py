"""Residual diffusion (paper section III-D): the denoiser eps_psi(r_t, t, c, z_q), its noise
schedule (diffusers' DDPM) and our DDIM sampler, and the training stage."""

from dcmotion.diffusion.denoiser import CONDITIONS, TARGETS, DenoiserConfig, ResidualDenoiser
from dcmotion.diffusion.schedule import (
    NoiseScheduleConfig,
    ddim_sample,
    sampling_scheduler,
    train_scheduler,
)

__all__ = [
    "CONDITIONS",
    "TARGETS",
    "DenoiserConfig",
    "ResidualDenoiser",
    "NoiseScheduleConfig",
    "ddim_sample",
    "sampling_scheduler",
    "train_scheduler",
]
