"""How well a trained tokenizer reconstructs motion (the paper's Table III columns).

On a split of a HumanML3D-format folder, with fixed crops: MPJPE in mm (root-aligned, joints
recovered from the features), feature L1, codebook usage and perplexity, for DC-VAE also the
decoding from the prototype alone and from a perturbed residual, and with an evaluator the
reconstruction FID (MoMask's: the evaluator's embeddings of the reconstructed against the real
crops).
"""

from __future__ import annotations

from pathlib import Path

import torch

from dcmotion.data import collate
from dcmotion.training.checkpoint import load_checkpoint

__all__ = [
    "RECONSTRUCTION_COLUMNS",
    "reconstruction_fid",
    "reconstruction_metrics",
    "evaluate_reconstruction",
]

# Table III's reconstruction columns: (metric key, column heading, format)
RECONSTRUCTION_COLUMNS = (
    ("val/mpjpe_mm", "MPJPE mm", ".1f"),
    ("recon_fid", "recon FID", ".3f"),
    ("val/mpjpe_mm_prototype", "MPJPE z_q only", ".1f"),
    ("val/feature_l1", "feature L1", ".3f"),
    ("val/codebook_usage", "usage", ".2f"),
    ("val/perplexity", "perplexity", ".0f"),
)


def reconstruction_fid(model, loader, evaluator) -> float:
    """FID between the evaluator's embeddings of real clips and of their reconstructions
    (MoMask's reconstruction FID: the same crops, decoded from what the tokenizer transmits)."""
    from dcmotion.evaluation.metrics import fid_from_embeddings
    from dcmotion.evaluation.t2m import embed_motions
    from dcmotion.tokenizer.stage import reconstruction_latent

    norm = model.normalizer
    real, recon = [], []
    with torch.no_grad():
        for batch in loader:
            x, lengths = batch.motion, batch.lengths
            out = model.decode(reconstruction_latent(model.encode(x, lengths)), lengths)
            for i, n in enumerate(lengths.tolist()):
                real.append(norm.denormalize(x[i, :n]).numpy())
                recon.append(norm.denormalize(out[i, :n]).numpy())

    def embed(clips):
        return torch.cat(
            [embed_motions(evaluator, clips[k : k + 64], "cpu") for k in range(0, len(clips), 64)]
        ).numpy()

    return fid_from_embeddings(embed(recon), embed(real))


def reconstruction_metrics(stage, run_dir: Path, split: str, evaluator=None) -> dict:
    """The stage's validation metrics on `split` for the best checkpoint of a run, and with an
    evaluator the reconstruction FID."""
    from dcmotion.tokenizer.stage import load_tokenizer

    model = load_tokenizer(run_dir)
    ds = stage._dataset(split, seed=777)
    ds.set_epoch(0)
    loader = torch.utils.data.DataLoader(
        ds, batch_size=32, shuffle=False, collate_fn=lambda items: collate(items, trim=True)
    )
    with torch.no_grad():
        metrics = stage.validate(model, loader)
    metrics["params_m"] = sum(p.numel() for p in model.parameters()) / 1e6
    if evaluator is not None:
        metrics["recon_fid"] = reconstruction_fid(model, loader, evaluator)
    return metrics


def evaluate_reconstruction(
    run: str | Path, data: str | Path, split: str = "test", evaluator=None
) -> dict:
    """Reconstruction metrics of a trained tokenizer run (its best checkpoint) on `split` of the
    HumanML3D-format folder `data`: {"val/mpjpe_mm", "val/feature_l1", ... , "params_m"} as in
    Table III, and with an `Evaluator` "recon_fid". The crops are fixed (seed 777), so two calls
    give the same numbers. Raises ValueError for a folder without the split."""
    from dcmotion.data import HumanML3DFolder
    from dcmotion.tokenizer.stage import TokenizerConfig, TokenizerStage
    from dcmotion.training.config import from_dict

    run = Path(run)
    ckpt = load_checkpoint(
        run / "best" if (run / "best").is_dir() else run, stage="tokenizer", weights=False
    )
    config = from_dict(TokenizerConfig, ckpt.config, where=f"{ckpt.path} config")
    config.data.dir = str(data)
    if not HumanML3DFolder(data).split_path(split).is_file():
        raise ValueError(f"{data}: no split {split!r} ({split}.txt)")
    return reconstruction_metrics(TokenizerStage(config), run, split, evaluator)
