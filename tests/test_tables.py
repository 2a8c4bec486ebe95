"""`dcmotion tables`: the paper's tables as job graphs, trained and evaluated end to end."""

import json

import pytest

from dcmotion.app.cli import main
from dcmotion.recipes.paper import DEFAULT_STEPS, JOBS, TABLES, plan
from dcmotion.recipes.tables import parse_overrides, parse_steps
from tests.test_ablation import TINY as TINY_TOKENIZER
from tests.test_evaluation_stage import toy_folder  # noqa: F401
from tests.test_generator_stage import SMALL
from tests.test_pipeline import DIFFUSION


def test_plan_puts_parents_first_and_shares_jobs():
    order = plan(list(TABLES))
    assert len(order) == len(set(order)) == len(JOBS)  # every job once, none left out
    for i, name in enumerate(order):
        assert all(order.index(p) < i for p in JOBS[name].parents)
    # DC-Motion's residual diffusion is a row of three tables but one job
    assert sum(r.model == "diff_residual" for t in TABLES.values() for r in t.rows) == 4
    assert plan(["conditioning"]) == [
        "tok_dc",
        "gen_dc",
        "diff_text",
        "diff_structure",
        "diff_residual",
    ]
    # the rows of a table differ only in what the table is about
    cond = {JOBS[r.model].overrides for r in TABLES["conditioning"].rows}
    assert cond == {("model.condition=text",), ("model.condition=structure",), ()}


@pytest.mark.parametrize("name", sorted(TABLES))
def test_every_row_of_a_written_table_has_the_header_s_cells(name, tmp_path):
    """A note such as "diffusion of z | text" must not add a column: every table line of the
    Markdown has as many unescaped '|' as its header."""
    import re

    from dcmotion.recipes.markdown import write_table

    dest = write_table(
        name,
        tmp_path / "runs",
        tmp_path / f"{name}.md",
        command="x",
        steps=dict(DEFAULT_STEPS),
        held_out="test_unseen",
    )
    width = None
    for line in dest.read_text().splitlines():
        if not line.startswith("|"):
            width = None
            continue
        bars = len(re.findall(r"(?<!\\)\|", line))
        width = width or bars
        assert bars == width, line


def test_generator_table_scores_the_subsets_too(toy_folder, tmp_path, capsys):  # noqa: F811
    assert (
        main(
            ["tables", "generator", "--data", str(toy_folder), "--runs", str(tmp_path), "--dry-run"]
        )
        == 0
    )
    out = capsys.readouterr().out
    for row in TABLES["generator"].rows:
        for subset in ("long", "complex"):
            assert f"eval:{row.model}#{subset}" in out
    assert "--subset long" in out
    assert (
        main(
            [
                "tables",
                "generator",
                "--data",
                str(toy_folder),
                "--runs",
                str(tmp_path),
                "--dry-run",
                "--no-subsets",
            ]
        )
        == 0
    )
    assert "#long" not in capsys.readouterr().out


def test_tokenizer_table_adds_each_row_s_reconstruction(toy_folder, tmp_path, capsys):  # noqa: F811
    """Table III: one reconstruction evaluation per tokenizer (shared by the rows on it), its
    MPJPE and FID in the row beside the generation scores; the classic VQ-VAE row trains the
    ablation's VQ-VAE job."""
    from dcmotion.recipes.markdown import write_table
    from dcmotion.recipes.paper import CLASSIC_VQ

    vq = next(r for r in TABLES["tokenizer_ablation"].rows if r.name == "VQ-VAE")
    assert vq.model == "tok_vq_classic" and JOBS["tok_vq_classic"].overrides == CLASSIC_VQ
    assert (
        main(
            ["tables", "tokenizer", "--data", str(toy_folder), "--runs", str(tmp_path), "--dry-run"]
        )
        == 0
    )
    out = capsys.readouterr().out
    for tok in ("tok_vq_classic", "tok_rvq", "tok_cont", "tok_ae", "tok_vq", "tok_dc"):
        assert out.count(f"recon:{tok} ") == 1
        assert f"--reconstruction --model {tmp_path / tok} " in out
    evals = tmp_path / "evaluations"
    evals.mkdir()
    (evals / "tok_dc.reconstruction.json").write_text(
        json.dumps(
            {
                "protocol": {"kind": "reconstruction", "split": "test"},
                "reconstruction": {"val/mpjpe_mm": 72.25, "recon_fid": 17.5931},
            }
        )
    )
    text = write_table(
        "tokenizer", tmp_path, tmp_path / "t.md", command="x", steps=dict(DEFAULT_STEPS)
    ).read_text()
    assert "| recon MPJPE mm | recon FID | note |" in text
    dc = next(line for line in text.splitlines() if line.startswith("| DC-VAE |"))
    assert dc.split(" | ")[-3:-1] == ["72.2", "17.593"]  # generation not run, recon in
    assert "not run" in dc
    vq = next(line for line in text.splitlines() if line.startswith("| VQ-VAE |"))
    assert vq.split(" | ")[-3:-1] == ["not run", "not run"]


def test_bad_arguments_are_refused(toy_folder, tmp_path, capsys):  # noqa: F811
    with pytest.raises(ValueError, match="unknown table 'table9'"):
        plan(["table9"])
    with pytest.raises(ValueError, match="STAGE=N"):
        parse_steps(["diffusion=0"])
    with pytest.raises(ValueError, match="STAGE=N"):
        parse_steps(["vae=10"])
    assert parse_steps(["ar=7"]) == {**DEFAULT_STEPS, "ar": 7}
    assert parse_overrides(["tokenizer:model.dim=8", "train.lr=1"]) == {
        "tokenizer": ["model.dim=8"],
        "*": ["train.lr=1"],
    }
    with pytest.raises(ValueError, match="STAGE"):
        parse_overrides(["vae:model.dim=8"])
    assert main(["tables", "comparison", "--data", str(tmp_path / "none")]) == 2
    assert "no such dataset folder" in capsys.readouterr().err
    assert main(["tables", "nope", "--data", str(toy_folder), "--runs", str(tmp_path)]) == 2
    assert "unknown table 'nope'" in capsys.readouterr().err
    assert main(["tables", "target", "--data", str(toy_folder), "--steps", "x=1"]) == 2
    ablation = ["tables", "tokenizer_ablation", "--data", str(toy_folder), "--runs", str(tmp_path)]
    capsys.readouterr()
    assert main([*ablation, "--preset", "paper", "--dry-run"]) == 2
    err = capsys.readouterr().err
    assert "'tokenizer_ablation'" in err and "got --preset 'paper'" in err
    assert not (tmp_path / "logs").exists()


@pytest.mark.slow  # 22 jobs in subprocesses: about 5 min on 2 cores
def test_conditioning_and_generator_tables_end_to_end(toy_folder, tmp_path, capsys):  # noqa: F811
    """Tiny jobs in subprocesses, two at a time: every row trained, evaluated and written;
    a second run reuses everything (no job starts)."""
    runs, out = tmp_path / "runs", tmp_path / "docs"
    cache = f"text.cache_dir={tmp_path / 'cache'}"
    tiny = (
        [f"tokenizer:{o}" for o in TINY_TOKENIZER]
        + [f"{s}:{o}" for s in ("generator", "ar") for o in SMALL + [cache]]
        + [f"diffusion:{o}" for o in DIFFUSION + [cache]]
    )
    tiny = [o for o in tiny if "max_steps" not in o]
    args = [
        "tables",
        "conditioning",
        "generator",
        "--data",
        str(toy_folder),
        "--runs",
        str(runs),
        "--out-dir",
        str(out),
        "--split",
        "val",
        "--steps",
        "tokenizer=2",
        "generator=2",
        "ar=2",
        "diffusion=2",
        "--replications",
        "2",
        "--mm-prompts",
        "2",
        "--mm-repeats",
        "3",
        "--mm-pairs",
        "2",
        "--diversity-pairs",
        "8",
        "--held-out",
        "train",
        "--no-subsets",
        *tiny,
    ]
    assert main(args) == 0, capsys.readouterr()
    first = capsys.readouterr().out
    for table in ("conditioning", "generator"):
        text = (out / f"{table}.md").read_text()
        assert "Command: `dcmotion tables conditioning generator" in text
        assert "| Real |" in text and "not run" not in text
        for row in TABLES[table].rows:
            assert text.count(f"| {row.name} |") == 2  # the table's split and the held-out one
        assert "Held-out content-style combinations (split `train`" in text
    res = json.loads((runs / "evaluations" / "diff_text.json").read_text())
    assert res["protocol"]["replications"] == 2 and res["protocol"]["split"] == "val"
    assert "started diff_text" in first and "started eval:diff_text@train" in first
    held = json.loads((runs / "evaluations" / "diff_text@train.json").read_text())
    assert held["protocol"]["split"] == "train" and held["protocol"]["diversity_pairs"] == 8
    assert res["protocol"]["diffusion_steps"] == 10  # the default, as the bundled model
    gen = json.loads((runs / "evaluations" / "gen_dc.json").read_text())
    assert gen["protocol"]["diffusion_steps"] is None  # no diffusion in that row
    assert (
        "Diffusion rows sampled with 10 DDIM steps, text guidance 2.5."
        in (out / "conditioning.md").read_text()
    )
    assert main(args) == 0
    again = capsys.readouterr().out
    assert "started" not in again and again.count("done") >= 6
    # other DDIM steps: the diffusion rows are evaluated again, nothing else, nothing retrained
    # (the held-out split left out here: its rows would only repeat the same check)
    assert main(args + ["--diffusion-steps", "3", "--held-out", "none"]) == 0
    third = capsys.readouterr().out
    assert "started eval:diff_text" in third and "started eval:diff_residual" in third
    assert "@train" not in third
    assert "started eval:gen_dc" not in third and "started eval:ar_dc" not in third
    assert "started diff_" not in third and "started gen_" not in third
    res = json.loads((runs / "evaluations" / "diff_text.json").read_text())
    assert res["protocol"]["diffusion_steps"] == 3
    assert (
        "Diffusion rows sampled with 3 DDIM steps, text guidance 2.5."
        in (out / "conditioning.md").read_text()
    )
    # a finished run must match today's configuration: a changed preset or override is refused
    changed = [a.replace("tokenizer:model.dim=16", "tokenizer:model.dim=8") for a in args]
    assert changed != args
    assert main(changed) == 2
    err = capsys.readouterr().err
    assert "finished with another configuration" in err and "model.dim: 16 in the run, 8 now" in err


def test_include_tables_puts_the_written_tables_in_one_document(tmp_path):
    from dcmotion.recipes.markdown import include_tables

    (tmp_path / "results").mkdir()
    (tmp_path / "results" / "a.md").write_text("# Table A\n\n| x |\n| --- |\n| 1 |\n")
    doc = tmp_path / "results.md"
    doc.write_text(
        "# Results\n\n<!-- include: results/a.md -->\nold text\n<!-- end include -->\nafter\n"
    )
    assert include_tables(doc) == ["results/a.md"]
    assert doc.read_text() == (
        "# Results\n\n<!-- include: results/a.md -->\n### Table A\n\n"
        "| x |\n| --- |\n| 1 |\n<!-- end include -->\nafter\n"
    )
    assert include_tables(doc) == ["results/a.md"]  # the same again: unchanged
    before = doc.read_text()
    doc.write_text(before + "<!-- include: results/b.md -->\n<!-- end include -->\n")
    with pytest.raises(FileNotFoundError, match="b.md does not exist"):
        include_tables(doc)
    assert doc.read_text().startswith(before)  # not rewritten
