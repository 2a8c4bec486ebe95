"""The Markdown of the paper's tables: one file per table from the evaluation JSONs of its rows
(`dcmotion evaluate --json` for a generation table, `dcmotion evaluate --reconstruction --json`
for a reconstruction table), and `include_tables`, which copies the written tables into one
document."""

from __future__ import annotations

import json
import os
import platform
import re
import time
from pathlib import Path

from dcmotion.io.markdown import markdown_table
from dcmotion.recipes.paper import (
    EXTRA_COLUMNS,
    JOBS,
    TABLES,
    Table,
    eval_json,
    plan,
    recon_json,
    tokenizer_job,
)
from dcmotion.tokenizer.reconstruction import RECONSTRUCTION_COLUMNS

__all__ = ["RECONSTRUCTION_TABLE_COLUMNS", "write_table", "include_tables"]

# A reconstruction table's columns, (key of the `reconstruction` record, heading, format):
# Table III's, the decoding from a perturbed residual beside the one from z_q alone, and the
# tokenizer's size in millions of parameters.
RECONSTRUCTION_TABLE_COLUMNS = (
    *RECONSTRUCTION_COLUMNS[:3],
    ("val/mpjpe_mm_noisy_residual", "MPJPE noisy r", ".1f"),
    *RECONSTRUCTION_COLUMNS[3:],
    ("params_m", "params (M)", ".2f"),
)


def _train_seconds_per_step(run: Path) -> float | None:
    """Median wall seconds per training step from RUN/metrics.jsonl (train records' times)."""
    import numpy as np

    points = []
    try:
        for line in (run / "metrics.jsonl").read_text().splitlines():
            rec = json.loads(line)
            if "time" in rec and "step" in rec and not any(k.startswith("val/") for k in rec):
                points.append((rec["step"], rec["time"]))
    except (OSError, ValueError):
        return None
    rates = [(t1 - t0) / (s1 - s0) for (s0, t0), (s1, t1) in zip(points, points[1:]) if s1 > s0]
    return float(np.median(rates)) if rates else None


def _params(run: Path) -> int | None:
    from dcmotion.training.checkpoint import load_checkpoint

    try:
        ckpt = load_checkpoint(run / "best", verify=False)
    except Exception:  # noqa: BLE001
        return None
    return sum(v.numel() for k, v in ckpt.state_dict.items() if not k.endswith("target_std"))


def _recon_cell(runs: Path, job: str, column: str) -> str:
    """A reconstruction cell of job's tokenizer ("not run" without its evaluation)."""
    key = {"recon_mpjpe": "val/mpjpe_mm", "recon_fid": "recon_fid"}[column]
    spec = next(fmt for k, _, fmt in RECONSTRUCTION_COLUMNS if k == key)
    try:
        value = json.loads(recon_json(runs, tokenizer_job(job)).read_text())["reconstruction"][key]
    except (OSError, ValueError, KeyError, TypeError):
        return "not run"
    return format(value, spec)


def _read_evaluation(path: Path) -> tuple[dict, dict | None, dict] | None:
    """(model row, Real row, protocol) of a `dcmotion evaluate --json` file (rows "Real" and
    "<name> (GT lengths)"); None when it is missing, unreadable or holds no model row."""
    try:
        res = json.loads(path.read_text())
        model = next(v for k, v in res["rows"].items() if k != "Real")
        return model, res["rows"].get("Real"), res["protocol"]
    except (OSError, ValueError, KeyError, TypeError, StopIteration):
        return None


def _setup_line(preset: str, steps: dict[str, int]) -> str:
    """The header sentence every table starts with: preset, steps, machine, date."""
    import torch

    return (
        f"Preset `{preset}`, steps per stage {json.dumps(steps)} for every job; machine: "
        f"{platform.machine()} CPU, torch {torch.__version__}, one torch thread per job; "
        f"written {time.strftime('%Y-%m-%d', time.gmtime())}."
    )


def _read_reconstruction(path: Path) -> tuple[dict, dict] | None:
    """(reconstruction metrics, protocol) of a `dcmotion evaluate --reconstruction --json` file;
    None when it is missing or unreadable."""
    try:
        res = json.loads(path.read_text())
        if not isinstance(res["reconstruction"], dict) or not isinstance(res["protocol"], dict):
            return None
        return res["reconstruction"], res["protocol"]
    except (OSError, ValueError, KeyError, TypeError):
        return None


def _reconstruction_lines(table: Table, runs: Path, steps: dict[str, int], preset: str) -> list:
    """The setup and the table of a reconstruction table: one row per tokenizer job, the cells
    of `RECONSTRUCTION_TABLE_COLUMNS` ("-" where the tokenizer has no such output, "not run"
    for a row without its evaluation)."""
    from dcmotion.tokenizer.stage import ROBUSTNESS_NOISE

    split, body = None, []
    for row in table.rows:
        found = _read_reconstruction(recon_json(runs, tokenizer_job(row.model)))
        if found is None:
            cells = ["not run" for _ in RECONSTRUCTION_TABLE_COLUMNS]
        else:
            metrics, split = found[0], split or found[1].get("split")
            cells = [
                format(metrics[k], f) if isinstance(metrics.get(k), int | float) else "-"
                for k, _, f in RECONSTRUCTION_TABLE_COLUMNS
            ]
        body.append([row.name, *cells, row.note])
    used = {JOBS[j].stage for j in plan([table.name])}
    setup = (
        _setup_line(preset, {k: v for k, v in steps.items() if k in used})
        + " Reconstruction (`dcmotion evaluate --reconstruction`) of each row's best validation "
        + "checkpoint on fixed crops"
        + (f" of split `{split}`" if split else "")
        + ": MPJPE in mm (root-aligned, joints recovered from the features); DC-VAE rows also "
        f"decode from z_q alone and from z_q + (r + {ROBUSTNESS_NOISE:g} noise) / s; "
        "reconstruction FID: the evaluator's embeddings of the reconstructed against the real "
        'crops (MoMask\'s); "-": not an output of that tokenizer (no codebook, no residual).'
    )
    heads = ["Method", *(h for _, h, _ in RECONSTRUCTION_TABLE_COLUMNS), "note"]
    return [setup, "", *markdown_table(heads, body)]


def write_table(
    name: str,
    runs: str | os.PathLike,
    dest: str | os.PathLike,
    *,
    command: str,
    steps: dict[str, int],
    preset: str = "cpu",
    held_out: str | None = None,
    subsets: bool = True,
) -> Path:
    """Write TABLES[name] from RUNS/evaluations/*.json to `dest` (atomically); rows without an
    evaluation say "not run". A reconstruction table (`Table.kind`) has the reconstruction
    columns (`RECONSTRUCTION_TABLE_COLUMNS`) and no held-out or subset tables."""
    from dcmotion.evaluation.protocol import format_mean_ci
    from dcmotion.evaluation.t2m import METRICS
    from dcmotion.io.files import atomic_write_text

    if name not in TABLES:
        raise ValueError(f"unknown table {name!r}; expected one of {sorted(TABLES)}")
    table, runs, dest = TABLES[name], Path(runs), Path(dest)
    command = command.replace(str(Path.home()), "~")  # no user's home folder in the docs
    if table.kind == "reconstruction":
        lines = [f"# {table.title}", "", f"Command: `{command}`", ""]
        lines += _reconstruction_lines(table, runs, steps, preset)
        lines += ["", f"The paper (HumanML3D): {table.paper}.", ""]
        atomic_write_text(dest, "\n".join(lines))
        return dest
    results, real, proto, ddim = {}, None, None, set()
    for row in table.rows:
        found = _read_evaluation(eval_json(runs, row.model))
        if found is not None:
            results[row.name] = found[0]
            real, proto = real or found[1], proto or found[2]
            if found[2].get("diffusion_steps") is not None:
                ddim.add((found[2]["diffusion_steps"], found[2].get("diffusion_guidance")))
    keys = list(METRICS)
    cols = [METRICS[k][0] for k in keys] + [EXTRA_COLUMNS[e] for e in table.extra]
    lines = [
        f"# {table.title}",
        "",
        f"Command: `{command}`",
        "",
        _setup_line(preset, steps)
        + " Ground-truth lengths; mean ± 95% CI over the protocol's replications"
        + (
            f" ({proto['replications']} replications, split `{proto['split']}`, "
            f"MultiModality {proto['mm_prompts']} prompts x {proto['mm_repeats']})"
            if proto
            else ""
        )
        + "."
        + (
            " Diffusion rows sampled with "
            + " / ".join(
                f"{n} DDIM steps" + ("" if g is None else f", text guidance {g:g}")
                for n, g in sorted(ddim, key=str)
            )
            + "."
            if ddim
            else ""
        ),
        "",
    ]

    def cells(summary):
        return [
            (
                "-"
                if summary.get(k) is None
                else format_mean_ci(summary[k]["mean"], summary[k]["ci95"], 3)
            )
            for k in keys
        ]

    main = []
    if real:
        main.append(["Real", *cells(real), *["" for _ in table.extra], ""])
    for row in table.rows:
        extra = []
        for e in table.extra:
            if e == "train_s_per_step":
                v = _train_seconds_per_step(runs / row.model)
                extra.append("-" if v is None else f"{v:.2f}")
            elif e in ("recon_mpjpe", "recon_fid"):
                extra.append(_recon_cell(runs, row.model, e))
            else:
                v = _params(runs / row.model)
                extra.append("-" if v is None else f"{v / 1e6:.2f}")
        scores = cells(results[row.name]) if row.name in results else ["not run" for _ in keys]
        main.append([row.name, *scores, *extra, row.note])
    lines += markdown_table(["Method", *cols, "note"], main)
    if held_out:
        lines += [
            "",
            f"Held-out content-style combinations (split `{held_out}`, never trained on; "
            "Diversity and MultiModality over the smaller split):",
            "",
        ]
        real_h = None
        rows_h = []
        for row in table.rows:
            found = _read_evaluation(eval_json(runs, row.model, held_out))
            if found is None:
                rows_h.append([row.name, *["not run" for _ in keys]])
                continue
            real_h = real_h or found[1]
            rows_h.append([row.name, *cells(found[0])])
        if real_h:
            rows_h.insert(0, ["Real", *cells(real_h)])
        lines += markdown_table(["Method", *(METRICS[k][0] for k in keys)], rows_h)
    if table.subsets and subsets:
        heads = ["overall"] + list(table.subsets)
        lines += [
            "",
            "R@1 and FID on the subsets (ours: long = entries of at least 6 s, complex = "
            "entries whose caption has two or more verbs, only those captions):",
            "",
        ]
        rows_s = []
        for row in table.rows:
            cells_s = []
            for subset in [None, *table.subsets]:
                found = _read_evaluation(eval_json(runs, row.model, subset=subset))
                if found is None:
                    cells_s += ["not run", "not run"]
                    continue
                cells_s += [
                    format_mean_ci(found[0][k]["mean"], found[0][k]["ci95"], 3)
                    for k in ("r_precision_top1", "fid")
                ]
            rows_s.append([row.name, *cells_s])
        lines += markdown_table(
            ["Method", *(f"{m} {h}" for h in heads for m in ("R@1", "FID"))], rows_s
        )
    lines += ["", f"The paper (HumanML3D): {table.paper}.", ""]
    atomic_write_text(dest, "\n".join(lines))
    return dest


_INCLUDE = re.compile(
    r"(<!-- include: (?P<file>[^ ]+\.md) -->\n)(?P<body>.*?)(<!-- end include -->)", re.DOTALL
)


def include_tables(doc: str | os.PathLike) -> list[str]:
    """Refresh every block of `doc` between `<!-- include: FILE.md -->` and `<!-- end include -->`
    with FILE.md (relative to doc's folder, its headings two levels down), so that one Markdown
    file holds the written tables. Returns the files included; the doc is rewritten atomically;
    a missing FILE raises FileNotFoundError naming it (and the doc is left as it was)."""
    from dcmotion.io.files import atomic_write_text

    doc = Path(doc)
    text, names = doc.read_text(), []

    def body(match: re.Match) -> str:
        source = doc.parent / match["file"]
        if not source.is_file():
            raise FileNotFoundError(f"{doc}: included file {source} does not exist")
        names.append(match["file"])
        lines = [
            ("##" + line if line.startswith("#") else line)
            for line in source.read_text().strip("\n").splitlines()
        ]
        return match[1] + "\n".join(lines) + "\n" + match[4]

    new = _INCLUDE.sub(body, text)
    if new != text:
        atomic_write_text(doc, new)
    return names
