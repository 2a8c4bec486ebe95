"""The residual denoiser eps_psi(r_t, t, c, z_q) and its Table IV / Table V variants.

Section III-D of the paper: a network predicts the noise added to the scaled residual r from the
noisy r_t, the timestep t, the text c and the structural prototype z_q. The paper gives no
architecture; this one is MLD's denoiser (mld/models/architectures/mld_denoiser.py) widened from
MLD's one latent token to our N:

    sequence = [time token, text token, length token, (structure tokens), x_t tokens]

- time token: sinusoidal embedding of t (cos first, MLD's `flip_sin_to_cos`), Linear, SiLU,
  Linear (diffusers' TimestepEmbedding layout);
- text token: ReLU then Linear of the pooled sentence vector (MLD applies the ReLU first); the
  null condition of guidance is c = 0, as for the token generators;
- length token: an embedding of the target length in units of 4 frames (the residual of a
  2-second clip is not that of a 10-second one);
- x_t tokens with learned positions; for `target` "residual" or "latent" the structure enters
  **per token**: Linear(z_q[i]) is added to token i, so each residual token sees the prototype it
  is relative to. For `target` "motion" (frames, not tokens) the N prototypes are extra prefix
  tokens instead;
- MLD's skip-connected post-norm stack (9 layers, 4 heads at width 256 in MLD), then a Linear
  back to the target's width (MLD needs none: its latent width equals the model width).

Variants (configuration, not code):
- `target`: "residual" r = s (z - z_q) (DC-Motion), "latent" z (full-latent diffusion, MLD-like),
  "motion" x (normalised features, frame-level diffusion, MDM-like): Table IV;
- `condition`: "both" (text and structure), "text", "structure": Table V. Without text the model
  has no guidance; without structure the tokens get no prototype.

All tensors batch-first. Shapes: x_t (B, L, in_dim) with L = N tokens (residual / latent, in_dim
= D) or L = T frames (motion, in_dim = F); t (B,) int; cond (B, C); structure (B, N, D);
units (B,) length in units of 4 frames; frame mask (B, T) bool True on valid frames (motion).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import torch
from torch import Tensor, nn

from dcmotion.diffusion.schedule import NoiseScheduleConfig
from dcmotion.generators.length import MAX_LENGTH_UNITS, MIN_LENGTH_UNITS, UNIT_LENGTH
from dcmotion.tokenizer.backbone import SkipTransformerEncoder

__all__ = ["DenoiserConfig", "ResidualDenoiser", "timestep_embedding", "TARGETS", "CONDITIONS"]

Target = Literal["residual", "latent", "motion"]
Condition = Literal["both", "text", "structure"]
TARGETS: tuple[str, ...] = ("residual", "latent", "motion")
CONDITIONS: tuple[str, ...] = ("both", "text", "structure")


@dataclass
class DenoiserConfig:
    """The denoiser and its diffusion process. Sizes marked "from the parents" are filled in by
    the training stage from the tokenizer and the text encoder."""

    target: Target = "residual"
    condition: Condition = "both"
    latent_dim: int = 256  # D, from the parents
    num_tokens: int = 16  # N, from the parents
    feature_dim: int = 263  # F, from the parents (motion target)
    max_frames: int = 196  # longest motion (motion target: one token per frame)
    cond_dim: int = 384  # C, from the parents
    d_model: int = 256  # MLD
    num_layers: int = 9  # MLD
    num_heads: int = 4  # MLD
    ff_size: int = 1024  # MLD
    dropout: float = 0.1  # MLD
    skip: bool = True  # MLD's long skips
    time_dim: int = 256  # sinusoidal frequencies x 2 (MLD uses 768, its text width)
    cond_drop_prob: float = 0.1  # MLD's guidance_uncondp
    unit_length: int = UNIT_LENGTH
    min_length_units: int = MIN_LENGTH_UNITS
    max_length_units: int = MAX_LENGTH_UNITS
    noise: NoiseScheduleConfig = field(default_factory=NoiseScheduleConfig)

    def validate(self) -> None:
        if self.target not in TARGETS:
            raise ValueError(f"target must be one of {TARGETS}, got {self.target!r}")
        if self.condition not in CONDITIONS:
            raise ValueError(f"condition must be one of {CONDITIONS}, got {self.condition!r}")
        for name in (
            "latent_dim",
            "num_tokens",
            "feature_dim",
            "max_frames",
            "cond_dim",
            "d_model",
            "num_layers",
            "num_heads",
            "ff_size",
            "time_dim",
        ):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        if self.time_dim % 2:
            raise ValueError(f"time_dim must be even, got {self.time_dim}")
        if not 0.0 <= self.cond_drop_prob <= 1.0:
            raise ValueError(f"cond_drop_prob must be in [0, 1], got {self.cond_drop_prob}")
        self.noise.validate()

    @property
    def uses_text(self) -> bool:
        return self.condition in ("both", "text")

    @property
    def uses_structure(self) -> bool:
        return self.condition in ("both", "structure")

    @property
    def in_dim(self) -> int:
        """Width of one diffused token: D for residual / latent, F for motion."""
        return self.feature_dim if self.target == "motion" else self.latent_dim

    @property
    def max_positions(self) -> int:
        return self.max_frames if self.target == "motion" else self.num_tokens


def timestep_embedding(t: Tensor, dim: int, max_period: float = 10000.0) -> Tensor:
    """(B,) timesteps -> (B, dim) sinusoidal features, cos half first (MLD's flip_sin_to_cos,
    freq_shift 0; the frequencies of DDPM / diffusers' get_timestep_embedding)."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, device=t.device) / half)
    args = t.float()[:, None] * freqs[None]
    return torch.cat([torch.cos(args), torch.sin(args)], dim=-1)


class ResidualDenoiser(nn.Module):
    """eps_psi(x_t, t, c, z_q): predicts the noise of x_t (module docstring for the layout)."""

    def __init__(self, config: DenoiserConfig) -> None:
        super().__init__()
        config.validate()
        c = self.config = config
        d = c.d_model
        self.input_proj = nn.Linear(c.in_dim, d)
        self.position = nn.Parameter(torch.randn(c.max_positions, d) * 0.02)
        self.time_mlp = nn.Sequential(nn.Linear(c.time_dim, d), nn.SiLU(), nn.Linear(d, d))
        self.text_proj = nn.Sequential(nn.ReLU(), nn.Linear(c.cond_dim, d)) if c.uses_text else None
        self.length_embedding = nn.Embedding(c.max_length_units + 1, d)
        self.structure_proj = nn.Linear(c.latent_dim, d) if c.uses_structure else None
        if c.uses_structure and c.target == "motion":
            self.structure_position = nn.Parameter(torch.randn(c.num_tokens, d) * 0.02)
        self.stack = SkipTransformerEncoder(
            d, c.num_layers, c.num_heads, c.ff_size, c.dropout, activation="gelu", skip=c.skip
        )
        self.output_proj = nn.Linear(d, c.in_dim)

    @property
    def num_prefix(self) -> int:
        extra = (
            self.config.num_tokens
            if self.config.target == "motion" and self.config.uses_structure
            else 0
        )
        return 3 + extra

    def check_inputs(self, x_t: Tensor, cond: Tensor | None, structure: Tensor | None) -> None:
        c = self.config
        if x_t.dim() != 3 or x_t.shape[2] != c.in_dim or x_t.shape[1] > c.max_positions:
            what = "T <= max_frames" if c.target == "motion" else f"N = {c.num_tokens}"
            raise ValueError(f"x_t must be (B, {what}, {c.in_dim}), got {tuple(x_t.shape)}")
        if c.target != "motion" and x_t.shape[1] != c.num_tokens:
            raise ValueError(f"x_t must have N = {c.num_tokens} tokens, got {x_t.shape[1]}")
        if c.uses_text and (cond is None or cond.shape != (x_t.shape[0], c.cond_dim)):
            raise ValueError(
                f"cond must be (B = {x_t.shape[0]}, C = {c.cond_dim}), got "
                f"{None if cond is None else tuple(cond.shape)}"
            )
        if c.uses_structure:
            want = (x_t.shape[0], c.num_tokens, c.latent_dim)
            if structure is None or tuple(structure.shape) != want:
                raise ValueError(
                    f"structure (z_q) must be {want}, got "
                    f"{None if structure is None else tuple(structure.shape)}"
                )

    def forward(
        self,
        x_t: Tensor,
        t: Tensor,
        cond: Tensor | None,
        structure: Tensor | None,
        units: Tensor,
        frame_mask: Tensor | None = None,
    ) -> Tensor:
        """Predicted noise (B, L, in_dim) for x_t (B, L, in_dim) (shapes: module docstring).

        `cond` is ignored (may be None) without text conditioning, `structure` without
        structure conditioning; `frame_mask` (B, T) marks valid frames (motion target only;
        padded frames are never attended to).
        """
        c = self.config
        self.check_inputs(x_t, cond, structure)
        batch, length = x_t.shape[:2]
        h = self.input_proj(x_t) + self.position[:length]
        if c.uses_structure and c.target != "motion":
            h = h + self.structure_proj(structure)
        time = self.time_mlp(timestep_embedding(t.to(x_t.device), c.time_dim).to(x_t.dtype))
        text = self.text_proj(cond) if c.uses_text else torch.zeros_like(time)
        prefix = [time[:, None], text[:, None], self.length_embedding(units)[:, None]]
        if c.uses_structure and c.target == "motion":
            prefix.append(self.structure_proj(structure) + self.structure_position)
        seq = torch.cat([*prefix, h], dim=1)
        padding = None
        if frame_mask is not None:
            keep = torch.cat(
                [
                    torch.ones(batch, seq.shape[1] - length, dtype=torch.bool, device=x_t.device),
                    frame_mask,
                ],
                dim=1,
            )
            padding = ~keep
        out = self.stack(seq, src_key_padding_mask=padding)
        return self.output_proj(out[:, -length:])

    def guided_eps(
        self,
        x_t: Tensor,
        t: Tensor,
        cond: Tensor | None,
        structure: Tensor | None,
        units: Tensor,
        frame_mask: Tensor | None,
        guidance: float,
    ) -> Tensor:
        """Classifier-free guidance on the text: eps_u + s (eps_c - eps_u), the unconditional
        pass with c = 0 (structure and length kept). s = 1, or a model without text, is the
        conditional model alone (one pass)."""
        if guidance == 1.0 or not self.config.uses_text:
            return self(x_t, t, cond, structure, units, frame_mask)
        two = lambda a: None if a is None else torch.cat([a, a])  # noqa: E731
        both = self(
            two(x_t),
            two(t),
            torch.cat([cond, torch.zeros_like(cond)]),
            two(structure),
            two(units),
            two(frame_mask),
        )
        eps_c, eps_u = both.chunk(2)
        return eps_u + guidance * (eps_c - eps_u)
