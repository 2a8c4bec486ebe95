"""Does a trained diffusion model use the text? The relative change of its predicted noise.

Usage:
    .venv/bin/python tools/text_sensitivity.py RUN_OR_PIPELINE [...] [--timesteps 900 500 100]

For each model: a fixed batch of noisy inputs x_t (standard normal, seed 0), structure inputs
z_q drawn the same way when the model is conditioned on structure, and four sentences; at each
timestep t it prints

    null  = |eps(x_t, t, c) - eps(x_t, t, 0)| / |eps(x_t, t, c)|     (the text against none)
    other = |eps(x_t, t, c) - eps(x_t, t, c')| / |eps(x_t, t, c)|    (c' = another sentence)

(Frobenius norms over the batch; `dcmotion.diffusion.diagnostics.text_sensitivity`). A model
that ignores its text gives about 0 for both; the bundled residual denoiser gives about 0.02 and
0.01 at t = 500 (docs/diffusion.md). Only the denoiser runs: no tokens are generated, nothing
is decoded.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

SENTENCES = [
    "a person walks forward.",
    "a person dances happily.",
    "a person kicks with the right leg.",
    "a person raises both hands.",
]


def sensitivity(run: str | Path, timesteps: list[int]) -> list[tuple[int, float, float]] | None:
    """[(t, null, other)] for the diffusion checkpoint of `run`; None without a text condition."""
    from dcmotion.diffusion.diagnostics import text_sensitivity
    from dcmotion.diffusion.stage import load_diffusion
    from dcmotion.pipelines import resolve_stages
    from dcmotion.text import load_text_encoder
    from dcmotion.training.checkpoint import load_checkpoint

    stages = resolve_stages(run)
    if "diffusion" not in stages:
        raise SystemExit(f"{run}: no diffusion stage")
    text_cfg = load_checkpoint(stages["diffusion"], weights=False).config.get("text", {})
    encoder = load_text_encoder(text_cfg.get("encoder", "minilm"), text_cfg.get("path"))
    den = load_diffusion(stages["diffusion"], text_encoder=encoder).float()
    if not den.config.uses_text:
        return None
    return text_sensitivity(den, encoder.encode(SENTENCES).pooled, timesteps)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", help="diffusion runs or pipeline folders")
    parser.add_argument("--timesteps", type=int, nargs="+", default=[900, 500, 100])
    args = parser.parse_args()
    torch.set_num_threads(1)
    print("| model | t | text vs none | text vs another text |")
    print("| --- | --- | --- | --- |")
    for run in args.runs:
        rows = sensitivity(run, args.timesteps)
        if rows is None:
            print(f"| {run} | - | no text condition | |")
        for t, null, other in rows or []:
            print(f"| {run} | {t} | {null:.4f} | {other:.4f} |")


if __name__ == "__main__":
    main()
