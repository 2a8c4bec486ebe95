"""The tokenizer ablation command: rows as overrides, same budget, a table, reuse of finished rows."""

from dcmotion.cli import main
from dcmotion.tokenizer.ablation import ablation_rows
from tests.test_tokenizer import tiny_folder  # noqa: F401  (module-scoped fixture)

TINY = ["model.num_tokens=4", "model.dim=16", "model.num_codes=8", "model.num_layers=3",
        "model.num_heads=2", "model.ff_size=32", "model.max_len=64",
        "data.max_motion_length=64", "data.min_motion_len=24", "train.batch_size=4",
        "train.val_every=2", "train.save_every=2", "train.progress=false"]  # fmt: skip


def test_rows_cover_table_three():
    names = [r.name for r in ablation_rows(128, 512)]
    assert names == ["VQ-VAE", "RVQ", "Cont. VAE", "w/o Discrete", "w/o Residual", "w/o Skip",
                     "D=64", "D=256", "K=256", "K=1024", "DC-VAE", "DC-VAE, temporal tokens"]  # fmt: skip


def test_ablate_writes_a_table_and_reuses_finished_rows(tiny_folder, tmp_path, capsys):  # noqa: F811
    table = tmp_path / "table.md"
    args = ["ablate", "tokenizer", "--data", str(tiny_folder), "--runs", str(tmp_path / "runs"),
            "--table", str(table), "--steps", "2", "--split", "val",
            "--only", "DC-VAE", "w/o Discrete", *TINY]  # fmt: skip
    assert main(args) == 0
    text = table.read_text()
    assert "dcmotion ablate tokenizer" in text and "--steps 2" in text
    rows = [line for line in text.splitlines() if line.startswith("| DC-VAE") or
            line.startswith("| w/o Discrete")]  # fmt: skip
    assert len(rows) == 2
    dc = next(r for r in rows if r.startswith("| DC-VAE"))
    ae = next(r for r in rows if r.startswith("| w/o Discrete"))
    assert dc.split("|")[4].strip() != "-"  # DC-VAE has a prototype-only MPJPE
    assert ae.split("|")[4].strip() == "-"  # no codebook, no prototype
    first = (tmp_path / "runs" / "dc_vae" / "last" / "model.json").stat().st_mtime_ns
    assert main(args) == 0  # finished rows are evaluated again, not retrained
    assert (tmp_path / "runs" / "dc_vae" / "last" / "model.json").stat().st_mtime_ns == first


def test_ablate_unknown_row(tiny_folder, tmp_path):  # noqa: F811
    assert main(["ablate", "tokenizer", "--data", str(tiny_folder), "--runs", str(tmp_path),
                 "--table", str(tmp_path / "t.md"), "--only", "VQ-GAN", *TINY]) == 2
