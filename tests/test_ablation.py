"""The tokenizer ablation command.

Rows as overrides, same budget, a table, reuse of finished rows.
"""

import numpy as np

from dcmotion.app.cli import main
from dcmotion.recipes.tokenizer_ablation import ablation_rows
from tests.test_tokenizer import tiny_folder  # noqa: F401  (module-scoped fixture)

TINY = [
    "model.num_tokens=4",
    "model.dim=16",
    "model.num_codes=8",
    "model.num_layers=3",
    "model.num_heads=2",
    "model.ff_size=32",
    "model.max_len=64",
    "data.max_motion_length=64",
    "data.min_motion_len=24",
    "train.batch_size=4",
    "train.val_every=2",
    "train.save_every=2",
    "train.progress=false",
]


def test_rows_cover_table_three():
    names = [r.name for r in ablation_rows(128, 512)]
    assert names == [
        "VQ-VAE",
        "RVQ",
        "Cont. VAE",
        "w/o Discrete",
        "w/o Residual",
        "w/o Skip",
        "D=64",
        "D=256",
        "K=256",
        "K=1024",
        "DC-VAE",
        "DC-VAE, temporal tokens",
    ]
    # a preset with temporal tokens (the `cpu` one) gets the paper's global tokens as its extra row
    extra = ablation_rows(128, 512, "temporal")[-1]
    assert extra.name == "DC-VAE, global tokens" and "model.token_mode=global" in extra.overrides


def test_every_row_of_the_cpu_preset_is_a_valid_config():
    from dcmotion.tokenizer.stage import TokenizerConfig
    from dcmotion.training.config import load_config

    base = load_config(TokenizerConfig, "tokenizer", "cpu", [])
    for row in ablation_rows(base.model.dim, base.model.num_codes, base.model.token_mode):
        load_config(TokenizerConfig, "tokenizer", "cpu", list(row.overrides))  # ConfigError if not


def test_ablate_writes_a_table_and_reuses_finished_rows(tiny_folder, tmp_path, capsys):  # noqa: F811
    table = tmp_path / "table.md"
    args = [
        "ablate",
        "tokenizer",
        "--data",
        str(tiny_folder),
        "--runs",
        str(tmp_path / "runs"),
        "--table",
        str(table),
        "--steps",
        "2",
        "--split",
        "val",
        "--only",
        "DC-VAE",
        "w/o Discrete",
        *TINY,
    ]
    assert main(args) == 0
    text = table.read_text()
    assert "dcmotion ablate tokenizer" in text and "--steps 2" in text
    rows = [
        line
        for line in text.splitlines()
        if line.startswith("| DC-VAE") or line.startswith("| w/o Discrete")
    ]
    assert len(rows) == 2
    dc = next(r for r in rows if r.startswith("| DC-VAE"))
    ae = next(r for r in rows if r.startswith("| w/o Discrete"))
    assert dc.split("|")[4].strip() != "-"  # DC-VAE has a prototype-only MPJPE
    assert ae.split("|")[4].strip() == "-"  # no codebook, no prototype
    assert float(dc.split("|")[6]) >= 0 and float(ae.split("|")[6]) >= 0  # recon FID (bundled)
    first = (tmp_path / "runs" / "dc_vae" / "last" / "model.json").stat().st_mtime_ns
    assert main(args) == 0  # finished rows are evaluated again, not retrained
    assert (tmp_path / "runs" / "dc_vae" / "last" / "model.json").stat().st_mtime_ns == first


def test_ablate_unknown_row(tiny_folder, tmp_path):  # noqa: F811
    assert (
        main(
            [
                "ablate",
                "tokenizer",
                "--data",
                str(tiny_folder),
                "--runs",
                str(tmp_path),
                "--table",
                str(tmp_path / "t.md"),
                "--only",
                "VQ-GAN",
                *TINY,
            ]
        )
        == 1
    )


def test_reconstruction_fid_is_zero_for_a_perfect_tokenizer_and_grows_with_error():
    """The known answers: a tokenizer that gives its input back has reconstruction FID 0; one
    that adds noise has a larger FID the more noise it adds."""
    from types import SimpleNamespace

    import torch

    from dcmotion.app.assets import default_evaluator
    from dcmotion.evaluation.stage import load_evaluator
    from dcmotion.motion import Normalizer
    from dcmotion.tokenizer.model import Encoding
    from dcmotion.tokenizer.reconstruction import reconstruction_fid

    evaluator = load_evaluator(default_evaluator())
    g = torch.Generator().manual_seed(0)
    batches = [
        SimpleNamespace(
            motion=torch.randn(32, 48, 263, generator=g) * 0.5, lengths=torch.full((32,), 48)
        )
        for _ in range(3)
    ]

    class Echo:
        normalizer = Normalizer(evaluator.normalizer.mean, evaluator.normalizer.std)

        def __init__(self, noise):
            self.noise = noise

        def encode(self, x, lengths):
            return Encoding(latent=x)

        def decode(self, latent, lengths):
            return latent + self.noise * torch.randn(latent.shape, generator=g)

    fids = [reconstruction_fid(Echo(s), batches, evaluator) for s in (0.0, 0.3, 1.0)]
    assert abs(fids[0]) < 1e-3 and fids[0] < fids[1] < fids[2], fids


def test_evaluate_reconstruction_scores_one_tokenizer_run(tiny_folder, tmp_path, capsys):  # noqa: F811
    """`dcmotion evaluate --reconstruction`: the same numbers as the ablation's row (fixed
    crops), a JSON naming its protocol; a missing split or a run of another stage exits 2 with
    nothing written. A latent diffusion trains on the codebook-free tokenizer (Table III's
    w/o Discrete generation row)."""
    import json

    from tests.test_pipeline import DIFFUSION

    runs = tmp_path / "runs"
    assert (
        main(
            [
                "ablate",
                "tokenizer",
                "--data",
                str(tiny_folder),
                "--runs",
                str(runs),
                "--table",
                str(tmp_path / "t.md"),
                "--steps",
                "2",
                "--split",
                "val",
                "--only",
                "w/o Discrete",
                *TINY,
            ]
        )
        == 0
    )
    ablated = json.loads((runs / "w_o_discrete" / "eval_val.json").read_text())
    out = tmp_path / "recon.json"
    args = [
        "evaluate",
        "--reconstruction",
        "--model",
        str(runs / "w_o_discrete"),
        "--data",
        str(tiny_folder),
        "--split",
        "val",
        "--json",
        str(out),
    ]
    capsys.readouterr()
    assert main(args) == 0
    assert "| MPJPE mm | recon FID |" in capsys.readouterr().out
    record = json.loads(out.read_text())
    assert record["protocol"] == {"kind": "reconstruction", "split": "val"}
    assert record["reconstruction"]["val/mpjpe_mm"] == ablated["val/mpjpe_mm"]
    assert record["reconstruction"]["recon_fid"] == ablated["recon_fid"]
    assert "val/codebook_usage" not in record["reconstruction"]  # no codebook
    bad = tmp_path / "bad.json"
    assert main([*args[:-1], str(bad), "--split", "test_unseen"]) == 1
    assert "no split 'test_unseen'" in capsys.readouterr().err and not bad.exists()
    cache = f"text.cache_dir={tmp_path / 'cache'}"
    assert (
        main(
            [
                "train",
                "diffusion",
                "--out",
                str(runs / "diff"),
                "--tokenizer",
                str(runs / "w_o_discrete"),
                "--data",
                str(tiny_folder),
                "model.target=latent",
                "model.condition=text",
                *DIFFUSION,
                cache,
            ]
        )
        == 0
    )
    assert main([*args[:-1], str(bad), "--model", str(runs / "diff")]) == 1
    assert "diffusion" in capsys.readouterr().err and not bad.exists()
    from dcmotion.pipelines import TextToMotion

    motion = TextToMotion.from_pretrained(runs / "diff")(
        ["a person walks"], [40], seed=0, diffusion_steps=2
    )
    assert motion.features[0].shape == (40, 263) and np.isfinite(motion.features[0]).all()
