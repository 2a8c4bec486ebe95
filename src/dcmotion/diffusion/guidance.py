"""Contact guidance: a few gradient steps on the sampled residual so that planted feet hold.

The residual r^ drawn by the denoiser carries the motion's fine detail, and with it most of
the sliding of planted feet (docs/diffusion.md, "What the skate ratio counts"). Contact
guidance refines r^ after sampling, before the motion is returned, by descending

    L(u) = foot(u) + proximity * mean(u^2) + root * mean_t |root(u)_t - root(0)_t|^2
           + bones * mean_t,b |bone_b(u)_t - bone_b|,
    r = r^ + std(r^) * u,   u starts at 0,

per sample, where foot is the SmoothL1 of the decoded feet's world speed (m/s) on the frame
pairs the decoded motion itself marks as planted (its foot-contact channels, read once from
the unguided decode, so the labels cannot be switched off), root(u) the decoded root channels
(rotation and linear velocity, height; normalised units), and bone_b(u)_t the length (metres)
of bone b at frame t of the decoded joints, bone_b the skeleton's. The proximity term keeps r
near the sample the model drew; the root term keeps the path and the speed it chose, so that a
planted foot is held by moving the legs, not by slowing the body (which is what moving the root,
`--foot-cleanup`, does); the bone term keeps the limbs from stretching to reach the planted
spot. Only r changes: the tokens, the codebook and the decoder do not.

Steering a motion diffusion's output with the gradient of a physical objective follows GMD
(Karunratanakul et al. 2023, "Guided Motion Diffusion for Controllable Human Motion
Synthesis"; korrawe/guided-motion-diffusion) and DNO (Karunratanakul et al. 2024, "Optimizing
Diffusion Noise Can Serve As Universal Motion Priors", arXiv 2312.11994; korrawe/
Diffusion-Noise-Optimization dno.py), which runs Adam on the sampler's noise against a task
loss; here the variable is the continuous residual, not the noise, and the decoder is the
tokenizer's. The foot term is `Tokenizer.foot_contact_loss`'s (MDM, Tevet et al. 2022, Sec. 3).

Each sample's steps use only its own gradient (Adam is element-wise, every term is a
per-sample mean, and the step is scaled by the sample's own std), so a sample is refined the
same whichever batch it is drawn in.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from dcmotion.motion import feature_layout, get_skeleton
from dcmotion.motion.kinematics import bone_length_error

#: Largest number of guidance steps accepted (each is one decode and its backward pass).
MAX_STEPS = 1000


@dataclass(frozen=True)
class ContactGuidance:
    """The refinement's settings; `steps` 0 leaves the residual as sampled."""

    steps: int = 10
    step_size: float = 0.1  # Adam's learning rate on u, i.e. in units of std(r^)
    proximity: float = 0.01  # weight of mean(u^2)
    root: float = 3.0  # weight of the decoded root channels' squared change
    bones: float = 1.0  # weight of the mean bone-length error, metres

    def validate(self) -> None:
        if isinstance(self.steps, bool) or not isinstance(self.steps, int):
            raise ValueError(f"contact guidance steps must be an integer, got {self.steps!r}")
        if not 0 <= self.steps <= MAX_STEPS:
            raise ValueError(
                f"contact guidance steps must be in [0, {MAX_STEPS}], got {self.steps}"
            )
        for name in ("step_size", "proximity", "root", "bones"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float) or not value >= 0:
                raise ValueError(f"contact guidance {name} must be a number >= 0, got {value!r}")
            if value == float("inf"):
                raise ValueError(f"contact guidance {name} must be finite, got {value!r}")


def parse_guidance(text: str) -> ContactGuidance:
    """'10' or '10:bones=3,root=1' (steps, then any weights by field name) -> ContactGuidance;
    ValueError naming the part that is not one."""
    steps, _, rest = str(text).partition(":")
    fields: dict[str, float] = {}
    for item in filter(None, rest.split(",")):
        name, _, value = item.partition("=")
        if name not in ContactGuidance.__dataclass_fields__ or name == "steps":
            weights = [f for f in ContactGuidance.__dataclass_fields__ if f != "steps"]
            raise ValueError(
                f"contact guidance {text!r}: unknown weight {name!r}; one of {weights}"
            )
        try:
            fields[name] = float(value)
        except ValueError:
            raise ValueError(
                f"contact guidance {text!r}: {name}={value!r} is not a number"
            ) from None
    try:
        count = int(steps)
    except ValueError:
        raise ValueError(f"contact guidance {text!r}: steps {steps!r} is not an integer") from None
    setting = ContactGuidance(steps=count, **fields)
    setting.validate()
    return setting


def planted_pairs(tokenizer, decoded: Tensor, lengths: Tensor) -> Tensor:
    """(B, T-1, 4) bool: frame pair (t, t+1) of foot joint k is planted in the decoded motion.

    decoded (B, T, F) normalised features; a pair is planted when the contact channel of frame t
    is above 0.5 (as `Tokenizer.foot_contact_loss` reads the real clip's) and both frames are
    inside the clip's length.
    """
    skel = get_skeleton(tokenizer.skeleton)
    contact = feature_layout(skel)["foot_contact"]
    raw = decoded[..., contact] * tokenizer.norm_std[contact] + tokenizer.norm_mean[contact]
    valid = tokenizer.mask_from_lengths(lengths, decoded.shape[1])
    return (raw[:, :-1] > 0.5) & valid[:, :-1, None] & valid[:, 1:, None]


def planted_speed(tokenizer, decoded: Tensor, planted: Tensor) -> Tensor:
    """(B,) mean SmoothL1 of the feet's world speed (m/s) over each sample's planted pairs
    (0 for a sample with none); decoded (B, T, F) normalised, planted (B, T-1, 4)."""
    skel = get_skeleton(tokenizer.skeleton)
    joints = tokenizer.joints(decoded)[:, :, list(skel.foot_joints)]  # (B, T, 4, 3)
    speed = (joints[:, 1:] - joints[:, :-1]) * (skel.fps * skel.unit_scale)
    loss = F.smooth_l1_loss(speed, torch.zeros_like(speed), reduction="none").sum(-1)
    weight = planted.to(loss.dtype)
    return (loss * weight).sum((1, 2)) / (3 * weight.sum((1, 2))).clamp_min(1)


def bone_error(tokenizer, decoded: Tensor, valid: Tensor) -> Tensor:
    """(B,) mean |bone length - the skeleton's| in metres over each sample's valid frames and
    bones; decoded (B, T, F) normalised, valid (B, T) float."""
    skel = get_skeleton(tokenizer.skeleton)
    err = bone_length_error(tokenizer.joints(decoded), skel).abs().mean(-1) * skel.unit_scale
    return (err * valid).sum(1) / valid.sum(1).clamp_min(1)


def guide_residual(
    tokenizer,
    tokens: Tensor,
    lengths: Tensor,
    residual: Tensor,
    settings: ContactGuidance = ContactGuidance(),
) -> Tensor:
    """Refine a sampled residual so that the decoded planted feet slide less (module docstring).

    Args:
        tokenizer: the `Tokenizer` whose decoder reads z_q + r / s (kept frozen).
        tokens: (B, N) structural tokens y^.
        lengths: (B,) frames of each motion.
        residual: (B, N, D) the sampled residual r^ (un-scaled by the denoiser's target_std).
        settings: steps, step size and weights.
    Returns:
        (B, N, D) the refined residual (float32, no gradient); `residual` itself when steps is 0.
    """
    settings.validate()
    if settings.steps == 0:
        return residual
    r0 = residual.detach().float()
    scale = r0.flatten(1).std(1).clamp_min(1e-6)[:, None, None]  # (B, 1, 1) each sample's own
    root = feature_layout(tokenizer.skeleton)["root"]
    with torch.no_grad():
        start = tokenizer.decode_tokens(tokens, lengths, r0)
    planted = planted_pairs(tokenizer, start, lengths)
    valid = tokenizer.mask_from_lengths(lengths, start.shape[1]).to(start.dtype)  # (B, T)
    root0 = start[..., root]
    u = torch.zeros_like(r0, requires_grad=True)
    opt = torch.optim.Adam([u], lr=settings.step_size)
    frozen = [p for p in tokenizer.parameters() if p.requires_grad]
    for p in frozen:
        p.requires_grad_(False)
    try:
        with torch.enable_grad():
            for _ in range(settings.steps):
                decoded = tokenizer.decode_tokens(tokens, lengths, r0 + scale * u)
                drift = ((decoded[..., root] - root0).pow(2).mean(-1) * valid).sum(1)
                loss = (
                    planted_speed(tokenizer, decoded, planted)
                    + settings.proximity * u.pow(2).flatten(1).mean(1)
                    + settings.root * drift / valid.sum(1).clamp_min(1)
                )  # (B,): each sample's own objective; their sum separates
                if settings.bones:
                    loss = loss + settings.bones * bone_error(tokenizer, decoded, valid)
                opt.zero_grad(set_to_none=True)
                loss.sum().backward()
                opt.step()
    finally:
        for p in frozen:
            p.requires_grad_(True)
    return (r0 + scale * u).detach()
