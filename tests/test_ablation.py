"""The tokenizer ablation (Table III and its internal variants) as a table of the job graph:
`dcmotion tables tokenizer_ablation`, every row a tokenizer job of the `cpu` preset scored by
its reconstruction alone."""

import json
import re

import numpy as np
import pytest

from dcmotion.app.cli import main
from dcmotion.recipes.paper import CLASSIC_VQ, CPU_TOKENIZER, JOBS, TABLES, tokenizer_job
from dcmotion.recipes.tables import run_tables
from tests.test_tokenizer import tiny_folder  # noqa: F401  (module-scoped fixture)

# tokenizer overrides that make a run take seconds (also imported by other tests)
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

TABLE = TABLES["tokenizer_ablation"]


def _cpu_config(overrides=()):
    from dcmotion.tokenizer.stage import TokenizerConfig
    from dcmotion.training.config import load_config

    return load_config(TokenizerConfig, "tokenizer", "cpu", list(overrides))  # ConfigError if not


def test_rows_cover_table_three_and_every_internal_variant():
    assert TABLE.kind == "reconstruction" and TABLE.preset == "cpu"
    assert [r.name for r in TABLE.rows] == [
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
        "DC-VAE, global tokens",
    ]
    assert all(JOBS[r.model].stage == "tokenizer" for r in TABLE.rows)
    assert len({r.model for r in TABLE.rows}) == len(TABLE.rows)
    # the kinds are the tokenizers of Table III's generation rows, the same jobs
    kinds = {r.model for r in TABLE.rows[:5]} | {"tok_dc"}
    assert kinds == {tokenizer_job(r.model) for r in TABLES["tokenizer"].rows}
    assert JOBS["tok_vq_classic"].overrides == CLASSIC_VQ
    # the paper's numbers for every row it reports (Table III), none for the layout row
    for name in [r.name for r in TABLE.rows[:6]] + ["DC-VAE"]:
        assert name in TABLE.paper
    for paper_row in ("D=128", "D=512", "K=1024", "K=4096"):
        assert paper_row in TABLE.paper
    assert "58.0 / 0.141" in TABLE.paper and "25.8 / 0.014" in TABLE.paper
    assert "31.2 / 0.021" in TABLE.paper  # w/o Skip


def test_every_row_is_a_valid_cpu_config_with_half_and_double_d_and_k():
    base = _cpu_config()
    assert CPU_TOKENIZER == {
        "dim": base.model.dim,
        "num_codes": base.model.num_codes,
        "token_mode": base.model.token_mode,
    }
    configs = {r.name: _cpu_config(JOBS[r.model].overrides).model for r in TABLE.rows}
    d, k = base.model.dim, base.model.num_codes
    assert (configs[f"D={d // 2}"].dim, configs[f"D={d * 2}"].dim) == (d // 2, d * 2)
    assert (configs[f"K={k // 2}"].num_codes, configs[f"K={k * 2}"].num_codes) == (k // 2, k * 2)
    assert configs["w/o Skip"].skip is False and base.model.skip is True
    # the preset has temporal tokens; the layout row is the paper's 16 global tokens
    assert base.model.token_mode == "temporal"
    glob = configs["DC-VAE, global tokens"]
    assert (glob.token_mode, glob.num_tokens, glob.decoder_reach) == ("global", 16, None)
    assert configs["DC-VAE"] == base.model
    # every variant of DC-VAE differs from the preset in its own setting alone
    for name in ("w/o Skip", f"D={d // 2}", f"K={k * 2}"):
        assert configs[name].kind == "dc"


def test_dry_run_plans_only_tokenizer_trainings_and_reconstructions(tiny_folder, tmp_path):  # noqa: F811
    lines = []
    written = run_tables(
        ["tokenizer_ablation"],
        data=tiny_folder,
        runs=tmp_path / "runs",
        out_dir=tmp_path / "docs",
        command="x",
        steps={"tokenizer": 2, "generator": 2, "ar": 2, "diffusion": 2},
        held_out="val",  # no row of a reconstruction table is evaluated on it either
        dry_run=True,
        log=lines.append,
    )
    assert written == {} and not (tmp_path / "runs").exists()
    tasks = {line.split()[1]: line for line in lines}
    jobs = {r.model for r in TABLE.rows}
    assert set(tasks) == jobs | {f"recon:{j}" for j in jobs}
    assert not any(name.startswith("eval:") for name in tasks)
    for job in jobs:
        assert " train tokenizer --config cpu " in tasks[job]
        assert " train.max_steps=2 " in tasks[job]
        recon = tasks[f"recon:{job}"]
        assert f"evaluate --reconstruction --model {tmp_path / 'runs' / job} " in recon
    with pytest.raises(
        ValueError, match="'tokenizer_ablation'.*--preset cpu; got --preset 'paper'"
    ):
        run_tables(
            ["tokenizer_ablation"],
            data=tiny_folder,
            runs=tmp_path / "runs",
            out_dir=tmp_path / "docs",
            command="x",
            preset="paper",
            dry_run=True,
            log=lines.append,
        )


def test_the_table_is_written_with_the_reconstruction_columns(tmp_path):
    from dcmotion.recipes.markdown import RECONSTRUCTION_TABLE_COLUMNS, write_table
    from dcmotion.recipes.paper import DEFAULT_STEPS, recon_json

    runs = tmp_path / "runs"
    (runs / "evaluations").mkdir(parents=True)
    metrics = {k: 1.0 + i for i, (k, _, _) in enumerate(RECONSTRUCTION_TABLE_COLUMNS)}
    no_codes = ("val/mpjpe_mm_prototype", "val/mpjpe_mm_noisy_residual", "val/codebook_usage")
    without_codebook = {k: v for k, v in metrics.items() if k not in (*no_codes, "val/perplexity")}
    for job, m in (("tok_dc", metrics), ("tok_ae", without_codebook)):
        record = {"protocol": {"kind": "reconstruction", "split": "val"}, "reconstruction": m}
        recon_json(runs, job).write_text(json.dumps(record))
    text = write_table(
        "tokenizer_ablation",
        runs,
        tmp_path / "t.md",
        command="dcmotion tables tokenizer_ablation --data ~/d",
        steps=dict(DEFAULT_STEPS),
        held_out="test_unseen",
    ).read_text()
    assert text.startswith(f"# {TABLE.title}\n\nCommand: `dcmotion tables tokenizer_ablation")
    assert 'steps per stage {"tokenizer": 1000} for every job' in text  # its only stage
    assert "torch " in text and "written 20" in text and "split `val`" in text
    assert (
        "| Method | MPJPE mm | recon FID | MPJPE z_q only | MPJPE noisy r | feature L1 | usage "
        "| perplexity | params (M) | note |" in text
    )
    assert "R@1" not in text and "Held-out" not in text  # no T2M column, no held-out table
    rows = {line.split(" | ")[0][2:]: line.split(" | ")[1:-1] for line in text.splitlines()}
    assert rows["DC-VAE"] == ["1.0", "2.000", "3.0", "4.0", "5.000", "6.00", "7", "8.00"]
    assert rows["w/o Discrete"] == ["1.0", "2.000", "-", "-", "5.000", "-", "-", "8.00"]
    assert rows["w/o Skip"] == ["not run"] * 8
    assert text.rstrip().endswith(f"The paper (HumanML3D): {TABLE.paper}.")


def test_the_table_end_to_end(tiny_folder, tmp_path, capsys, monkeypatch):  # noqa: F811
    """Two rows (one with a codebook and a residual, one with neither) trained (2 steps, tiny
    sizes) and scored in subprocesses; the Markdown has a number in every cell a row's
    tokenizer has; a second run reuses everything. (The runner takes a table's rows as they
    are; the test keeps two of them, which the whole table's 12 would take minutes.)"""
    import dataclasses

    two = tuple(r for r in TABLE.rows if r.name in ("w/o Discrete", "DC-VAE"))
    monkeypatch.setitem(TABLES, "tokenizer_ablation", dataclasses.replace(TABLE, rows=two))
    runs, out = tmp_path / "runs", tmp_path / "docs"
    args = [
        "tables",
        "tokenizer_ablation",
        "--data",
        str(tiny_folder),
        "--runs",
        str(runs),
        "--out-dir",
        str(out),
        "--steps",
        "tokenizer=2",
        "--split",
        "val",
        *[f"tokenizer:{o}" for o in TINY],
    ]
    assert main(args) == 0, capsys.readouterr()
    first = capsys.readouterr().out
    assert "eval:" not in first and first.count("started recon:") == 2
    assert first.count("started tok_") == 2
    text = (out / "tokenizer_ablation.md").read_text()
    assert "Command: `dcmotion tables tokenizer_ablation --data" in text
    assert "--steps tokenizer=2" in text and "--replications" not in text
    number = re.compile(r"^-?\d+(\.\d+)?$")
    for row in two:
        line = next(x for x in text.splitlines() if x.startswith(f"| {row.name} |"))
        cells = [c.strip() for c in line.split(" | ")[1:-1]]
        assert number.match(cells[0]) and number.match(cells[1]), line  # MPJPE, recon FID
        assert all(number.match(c) or c == "-" for c in cells), line
        kind = row.name in ("VQ-VAE", "RVQ", "Cont. VAE", "w/o Discrete", "w/o Residual")
        assert (cells[2] == "-") == kind, line  # the prototype: DC-VAE rows only
    assert main(args) == 0
    again = capsys.readouterr().out
    assert "started" not in again


def test_the_ablate_command_is_gone(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["ablate", "tokenizer", "--data", "x"])
    assert exc.value.code == 2 and "invalid choice: 'ablate'" in capsys.readouterr().err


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
    """`dcmotion evaluate --reconstruction`: the library's numbers (fixed crops), a JSON naming
    its protocol; a missing split or a run of another stage exits 1 with nothing written. A
    latent diffusion trains on the codebook-free tokenizer (Table III's w/o Discrete generation
    row)."""
    from dcmotion.app.assets import default_evaluator
    from dcmotion.evaluation.stage import load_evaluator
    from dcmotion.tokenizer.reconstruction import evaluate_reconstruction
    from tests.test_pipeline import DIFFUSION

    runs = tmp_path / "runs"
    tokenizer = runs / "w_o_discrete"
    train = ["train", "tokenizer", "--data", str(tiny_folder), "--out", str(tokenizer)]
    assert main([*train, *JOBS["tok_ae"].overrides, "train.max_steps=2", *TINY]) == 0
    direct = evaluate_reconstruction(
        tokenizer, tiny_folder, "val", load_evaluator(default_evaluator())
    )
    out = tmp_path / "recon.json"
    args = [
        "evaluate",
        "--reconstruction",
        "--model",
        str(tokenizer),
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
    assert record["reconstruction"]["val/mpjpe_mm"] == direct["val/mpjpe_mm"]
    assert record["reconstruction"]["recon_fid"] == direct["recon_fid"]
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
                str(tokenizer),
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
