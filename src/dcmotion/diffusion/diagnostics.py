"""Does a denoiser use its text? (`tools/text_sensitivity.py` prints it for trained runs.)

For fixed noisy inputs x_t (standard normal), structure inputs z_q drawn the same way when the
model is conditioned on structure, and B sentence vectors c_b, at timestep t:

    null(t)  = ||eps(x_t, t, c) - eps(x_t, t, 0)||  / ||eps(x_t, t, c)||
    other(t) = ||eps(x_t, t, c) - eps(x_t, t, c')|| / ||eps(x_t, t, c)||

with Frobenius norms over the batch and c' the sentences rolled by one (every sample gets
another sample's sentence); 0 = the null condition of classifier-free guidance. A model that
ignores its text gives 0 for both. Measured values are in docs/results.md ("the tables").
"""

from __future__ import annotations

import torch
from torch import Tensor

from dcmotion.diffusion.denoiser import ResidualDenoiser

__all__ = ["text_sensitivity"]


@torch.no_grad()
def text_sensitivity(
    denoiser: ResidualDenoiser, cond: Tensor, timesteps: list[int], frames: int = 120, seed: int = 0
) -> list[tuple[int, float, float]]:
    """[(t, null, other)] (module docstring) for sentence vectors `cond` (B >= 2, C).

    frames: the motion length the inputs stand for (the length token; the frame count of a
    raw-motion target). Raises ValueError for a denoiser without text conditioning or fewer
    than two sentences.
    """
    c = denoiser.config
    if not c.uses_text:
        raise ValueError(f"the denoiser is not conditioned on text (condition {c.condition!r})")
    if cond.dim() != 2 or cond.shape[0] < 2 or cond.shape[1] != c.cond_dim:
        raise ValueError(f"cond must be (B >= 2, {c.cond_dim}), got {tuple(cond.shape)}")
    batch = cond.shape[0]
    g = torch.Generator().manual_seed(seed)
    length = frames if c.target == "motion" else c.num_tokens
    x = torch.randn(batch, length, c.in_dim, generator=g)
    structure = (
        torch.randn(batch, c.num_tokens, c.latent_dim, generator=g) if c.uses_structure else None
    )
    units = torch.full((batch,), frames // c.unit_length)
    mask = torch.ones(batch, length, dtype=torch.bool) if c.target == "motion" else None
    cond = cond.float()
    out = []
    for t in timesteps:
        tt = torch.full((batch,), int(t))
        eps = denoiser(x, tt, cond, structure, units, mask)
        null = denoiser(x, tt, torch.zeros_like(cond), structure, units, mask)
        other = denoiser(x, tt, cond.roll(1, 0), structure, units, mask)
        norm = eps.norm()
        out.append((int(t), float((eps - null).norm() / norm), float((eps - other).norm() / norm)))
    return out
