"""Table III of the paper (tokenizer ablation) as configuration: one row = overrides of a preset.

`dcmotion ablate tokenizer --data DIR` trains every row with the same preset and step budget,
evaluates each on the test split (MPJPE in mm, root-aligned; feature L1; codebook usage and
perplexity; for DC-VAE also decoding from the prototype alone and from a perturbed residual) and
writes a Markdown table with the command that produced it. Rows whose run already finished are
not trained again, so an interrupted ablation continues where it stopped.

What each row means here (the paper leaves them loosely defined; see docs/tokenizer.md):

- DC-VAE: `kind=dc`, the preset as it is.
- VQ-VAE: the classic VQ-VAE objective on the same backbone: `kind=vq`, codebook learned by
  the codebook loss (no EMA, no dead-code reset), commitment 0.25 (van den Oord et al.). The
  paper's 58 mm equals T2M-GPT's convolutional VQ-VAE, which is not built here.
- w/o Residual: `kind=vq` with DC-VAE's codebook training (EMA, reset, commitment 0.02).
- RVQ: `kind=rvq`, 6 levels (MoMask), quantize dropout 0.2.
- Cont. VAE: `kind=cont`, MLD's VAE (Gaussian latent, KL weight 1e-4).
- w/o Discrete: `kind=ae`, the same encoder and decoder with no codebook and no KL.
- w/o Skip: DC-VAE with plain transformer stacks.
- DC-VAE, temporal tokens (not in the paper): token i attends only to its own span of frames, so
  the tokens form a temporal layout (what editing a time range needs).
- D and K: the paper halves and doubles its D = 256 and K = 2048; rows here halve and double the
  preset's D and K (the row label gives the values used).
"""

from __future__ import annotations

import json
import platform
import time
from dataclasses import dataclass
from pathlib import Path

import torch

from dcmotion.io.markdown import markdown_table
from dcmotion.tokenizer.reconstruction import reconstruction_metrics
from dcmotion.training.checkpoint import load_checkpoint
from dcmotion.training.config import load_config
from dcmotion.training.loop import fit

__all__ = ["AblationRow", "CLASSIC_VQ", "ablation_rows", "run_tokenizer_ablation", "format_table"]

# The classic VQ-VAE objective (van den Oord et al. 2017): the codebook learned by its own loss
# (no EMA, no dead-code reset), commitment weight 0.25. Table III's VQ-VAE row here and in
# `dcmotion tables tokenizer`.
CLASSIC_VQ = (
    "model.kind=vq",
    "model.ema=false",
    "model.dead_code_threshold=0",
    "model.commitment_weight=0.25",
    "model.codebook_weight=1.0",
)


@dataclass(frozen=True)
class AblationRow:
    name: str  # the paper's row name
    overrides: tuple[str, ...]
    note: str = ""


def ablation_rows(dim: int, codes: int, token_mode: str = "global") -> list[AblationRow]:
    """Table III's rows relative to a preset with latent size `dim`, `codes` codes and tokens
    laid out as `token_mode`; the last row is the other layout (docs/tokenizer.md)."""
    if token_mode == "temporal":  # the `cpu` preset: the paper's 16 global tokens as the extra row
        layout = AblationRow(
            "DC-VAE, global tokens",
            ("model.token_mode=global", "model.num_tokens=16", "model.decoder_reach=null"),
            "the paper's N=16 tokens that each read the whole clip",
        )
    else:
        layout = AblationRow(
            "DC-VAE, temporal tokens",
            ("model.token_mode=temporal",),
            "token i reads its own window of frames",
        )
    return [
        AblationRow("VQ-VAE", CLASSIC_VQ, "classic VQ-VAE objective, same backbone"),
        AblationRow("RVQ", ("model.kind=rvq", "model.num_levels=6"), "6 levels"),
        AblationRow("Cont. VAE", ("model.kind=cont",), "MLD VAE, KL 1e-4"),
        AblationRow("w/o Discrete", ("model.kind=ae",), "no codebook, no KL"),
        AblationRow("w/o Residual", ("model.kind=vq",), "z_q only, EMA codebook"),
        AblationRow("w/o Skip", ("model.skip=false",)),
        AblationRow(f"D={dim // 2}", (f"model.dim={dim // 2}",), "paper: D=128"),
        AblationRow(f"D={dim * 2}", (f"model.dim={dim * 2}",), "paper: D=512"),
        AblationRow(f"K={codes // 2}", (f"model.num_codes={codes // 2}",), "paper: K=1024"),
        AblationRow(f"K={codes * 2}", (f"model.num_codes={codes * 2}",), "paper: K=4096"),
        AblationRow("DC-VAE", (), f"D={dim}, K={codes}"),
        layout,  # not in the paper
    ]


def _slug(name: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in name.lower()).strip("_")


def _finished(run_dir: Path, steps: int) -> bool:
    try:
        return load_checkpoint(run_dir / "last", verify=False).step >= steps
    except Exception:
        return False


def run_tokenizer_ablation(
    data: str,
    runs: str | Path,
    *,
    preset: str = "cpu",
    steps: int | None = None,
    split: str = "test",
    only: list[str] | None = None,
    extra: tuple[str, ...] = (),
    evaluator=None,
) -> list[tuple[AblationRow, dict]]:
    """Train (or reuse) every row and evaluate it; returns (row, metrics) pairs. With an
    `Evaluator` each row also gets its reconstruction FID."""
    from dcmotion.tokenizer.stage import TokenizerConfig, TokenizerStage

    base = load_config(TokenizerConfig, "tokenizer", preset, list(extra))
    rows = ablation_rows(base.model.dim, base.model.num_codes, base.model.token_mode)
    if only:
        unknown = sorted(set(only) - {r.name for r in rows})
        if unknown:
            raise ValueError(f"unknown ablation rows {unknown}; rows: {[r.name for r in rows]}")
        rows = [r for r in rows if r.name in only]
    runs = Path(runs)
    results = []
    # train the rows the paper's claims rest on first, so an interrupted ablation has them
    priority = ["DC-VAE", "w/o Residual", "VQ-VAE", "Cont. VAE", "w/o Discrete", "RVQ"]
    order = sorted(rows, key=lambda r: priority.index(r.name) if r.name in priority else 99)
    for row in order:
        overrides = list(extra) + list(row.overrides)
        if steps is not None:
            overrides.append(f"train.max_steps={steps}")
        config = load_config(TokenizerConfig, "tokenizer", preset, overrides)
        config.data.dir = str(data)
        stage = TokenizerStage(config)
        run_dir = runs / _slug(row.name)
        if not _finished(run_dir, config.train.max_steps):
            started = time.perf_counter()
            fit(stage, config, run_dir, resume=(run_dir / "last").exists())
            (run_dir / "train_seconds.txt").write_text(f"{time.perf_counter() - started:.1f}\n")
        metrics = reconstruction_metrics(stage, run_dir, split, evaluator)
        (run_dir / f"eval_{split}.json").write_text(json.dumps(metrics, indent=2) + "\n")
        results.append((row, metrics))
    return sorted(results, key=lambda rm: rows.index(rm[0]))


def format_table(results, command: str, split: str, steps: int | None, preset: str) -> str:
    lines = [
        f"# Tokenizer ablation (Table III) on `{split}`",
        "",
        f"Command: `{command}`",
        "",
        f"Preset `{preset}`, {steps or 'preset'} training steps per row, the same for every row; "
        f"machine: {platform.machine()} CPU, torch {torch.__version__}. MPJPE in mm "
        "(root-aligned, joints recovered from features), best validation checkpoint of each row. "
        "DC-VAE rows also decode from z_q alone and from z_q + (r + 0.5 noise) / s. Reconstruction "
        "FID: the evaluator's embeddings of the reconstructed against the real test crops "
        "(MoMask's).",
        "",
    ]

    def fmt(m, k, spec=".1f"):
        return format(m[k], spec) if k in m else "-"

    header = [
        "row",
        "note",
        "MPJPE mm",
        "MPJPE z_q only",
        "MPJPE noisy r",
        "recon FID",
        "feature L1",
        "usage",
        "perplexity",
        "params (M)",
    ]
    rows = [
        [
            row.name,
            row.note,
            fmt(m, "val/mpjpe_mm"),
            fmt(m, "val/mpjpe_mm_prototype"),
            fmt(m, "val/mpjpe_mm_noisy_residual"),
            fmt(m, "recon_fid", ".3f"),
            fmt(m, "val/feature_l1", ".3f"),
            fmt(m, "val/codebook_usage", ".2f"),
            fmt(m, "val/perplexity", ".0f"),
            fmt(m, "params_m", ".2f"),
        ]
        for row, m in results
    ]
    lines += markdown_table(header, rows)
    lines.append("")
    return "\n".join(lines)
