"""The paper's comparison and ablation tables as recipes: `dcmotion tables NAME --data DIR`.

A table is a list of rows; a row is one model, evaluated with the T2M protocol
(`dcmotion evaluate`), or in a reconstruction table (`tokenizer_ablation`) one tokenizer, scored
by its reconstruction alone (`dcmotion evaluate --reconstruction`); a model is a chain of
training jobs (tokenizer -> generator -> diffusion), each a preset plus overrides. Rows of
different tables share jobs (DC-Motion's tokenizer, generator and residual diffusion appear in
four tables), so the runner builds one graph of jobs, trains each once, in dependency order,
`--workers` at a time, each in its own process (`python -m dcmotion train ...` with one torch
thread), and skips every job whose run has already reached its step budget, resumes every one
that stopped early: an interrupted `dcmotion tables` continues where it stopped. (A run that
reached a larger budget counts as done too: tables trained at other budgets need their own
`--runs` folders.)

Every job of every table is trained with the same budget (steps per stage, `DEFAULT_STEPS`,
changed with `--steps stage=N`) from the same preset: the rows differ only in what the paper's
rows differ in. Stand-ins for the paper's baselines (section IV-A; built in this framework, not
the original code; see docs/results.md):

- MMM-like: DC-VAE without the residual (`kind=vq`, the EMA codebook) + the masked generator,
  decoded from z_q alone.
- MoMask-like: RVQ (6 levels) + the masked generator on the base level + a residual diffusion
  of the levels above the base (`Tokenizer.residual`), conditioned on text and the base level:
  a continuous stand-in for MoMask's residual transformer, which predicts those levels as
  tokens. (Diffusing the full latent z instead is Table IV's full-latent row.)
- MLD-like: the continuous VAE (`kind=cont`) + latent diffusion of z conditioned on text.
- T2M-GPT-like: `kind=vq` + the autoregressive generator.

Table III (`tokenizer`) puts each tokenizer's reconstruction (`dcmotion evaluate
--reconstruction`: MPJPE, reconstruction FID) beside the generation of a model built on it: the
classic VQ-VAE (`CLASSIC_VQ`) + the masked generator, RVQ / continuous VAE / w/o Residual as the
MoMask-, MLD- and MMM-like rows above, w/o Discrete (`kind=ae`) + latent diffusion of z given
the text, DC-VAE = DC-Motion. The paper's internal variants (w/o Skip, D, K) and the other token
layout are rows of the reconstruction table `tokenizer_ablation`, beside the same six
tokenizers (a generator and a diffusion each would double the table's cost): a reconstruction
table's rows are tokenizer jobs, each scored by `dcmotion evaluate --reconstruction` alone, with
no T2M evaluation.
"""

from __future__ import annotations

import json
import os
import shlex
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from dcmotion.recipes.markdown import write_table
from dcmotion.recipes.paper import (
    DEFAULT_STEPS,
    JOBS,
    TABLES,
    Job,
    ancestors,
    eval_json,
    plan,
    recon_json,
    tokenizer_job,
)

__all__ = ["parse_steps", "parse_overrides", "run_tables"]


def _is_evaluation(task: str) -> bool:
    return task.startswith(("eval:", "recon:"))


def parse_steps(items: list[str]) -> dict[str, int]:
    """["diffusion=300", ...] -> DEFAULT_STEPS updated; bad entries raise ValueError."""
    steps = dict(DEFAULT_STEPS)
    for item in items:
        stage, _, value = item.partition("=")
        if stage not in steps or not value.isdigit() or int(value) < 1:
            raise ValueError(
                f"--steps {item!r}: expected STAGE=N with STAGE one of "
                f"{sorted(steps)} and N a positive integer"
            )
        steps[stage] = int(value)
    return steps


def parse_overrides(items: list[str]) -> dict[str, list[str]]:
    """["tokenizer:model.dim=32", "train.progress=false"] -> overrides per stage ("*": all)."""
    out: dict[str, list[str]] = {}
    for item in items:
        head, sep, rest = item.partition(":")
        stage, kv = (head, rest) if sep and "=" not in head else ("*", item)
        if "=" not in kv or (stage != "*" and stage not in DEFAULT_STEPS):
            raise ValueError(
                f"override {item!r}: expected [STAGE:]key=value with STAGE one of "
                f"{sorted(DEFAULT_STEPS)}"
            )
        out.setdefault(stage, []).append(kv)
    return out


def _run_step(run: Path) -> int:
    """The step a run's last checkpoint reached (0 if there is none or it does not load)."""
    from dcmotion.training.checkpoint import load_checkpoint

    try:
        return load_checkpoint(run / "last", weights=False).step
    except Exception:  # noqa: BLE001 - a missing or broken run is one to (re)train
        return 0


def _model_mismatch(run: Path, stage: str, preset: str, overrides: list[str]) -> list[str]:
    """The `model` settings in which finished run `run` differs from what the job would train
    now (the preset as it is today plus the job's overrides): ["key: run value != now"]. Only the
    settings the preset or the overrides name are compared (the rest are code defaults)."""
    import yaml

    from dcmotion.training.config import apply_overrides, preset_path

    want = apply_overrides(yaml.safe_load(preset_path(stage, preset).read_text()) or {}, overrides)
    try:
        have = yaml.safe_load((run / "config.yaml").read_text()) or {}
    except (OSError, yaml.YAMLError):
        return []  # no readable config: the training command's own checks decide
    out = []
    for key, value in (want.get("model") or {}).items():
        if isinstance(value, dict):
            continue  # nested groups (noise schedules) are compared by the training command
        if key in (have.get("model") or {}) and have["model"][key] != value:
            out.append(f"model.{key}: {have['model'][key]!r} in the run, {value!r} now")
    return out


def _job_overrides(job: Job, overrides: dict[str, list[str]]) -> list[str]:
    """The key=value overrides a job trains with: its own, then every stage's, then its stage's."""
    return [*job.overrides, *overrides.get("*", []), *overrides.get(job.stage, [])]


def _train_command(
    job: Job, runs: Path, data: Path, steps: int, preset: str, overrides: dict[str, list[str]]
) -> list[str]:
    cmd = [
        sys.executable,
        "-m",
        "dcmotion",
        "train",
        job.stage,
        "--config",
        preset,
        "--data",
        str(data),
        "--out",
        str(runs / job.name),
    ]
    if job.tokenizer:
        cmd += ["--tokenizer", str(runs / job.tokenizer)]
    if job.generator:
        cmd += ["--generator", str(runs / job.generator)]
    if (runs / job.name / "last").exists():
        cmd.append("--resume")
    own, shared = list(job.overrides), _job_overrides(job, overrides)[len(job.overrides) :]
    return cmd + [*own, f"train.max_steps={steps}", "train.progress=false", *shared]


def _recon_done(path: Path, split: str) -> bool:
    try:
        return json.loads(path.read_text())["protocol"] == {
            "kind": "reconstruction",
            "split": split,
        }
    except (OSError, ValueError, KeyError, TypeError):
        return False


def _recon_command(
    tokenizer: str, runs: Path, data: Path, split: str, evaluator: str | None
) -> list[str]:
    cmd = [
        sys.executable,
        "-m",
        "dcmotion",
        "evaluate",
        "--reconstruction",
        "--model",
        str(runs / tokenizer),
        "--data",
        str(data),
        "--split",
        split,
        "--json",
        str(recon_json(runs, tokenizer)),
        "--threads",
        "1",
        "--force",
    ]
    return cmd + (["--evaluator", evaluator] if evaluator else [])


def _eval_done(path: Path, protocol: dict) -> bool:
    """Whether PATH holds an evaluation under `protocol`: at least its replications, and every
    other setting it names (DDIM steps, MultiModality counts, ...) as recorded."""
    try:
        recorded = json.loads(path.read_text())["protocol"]
        return recorded["replications"] >= protocol.get("replications", 20) and all(
            recorded.get(k) == v for k, v in protocol.items() if k != "replications"
        )
    except (OSError, ValueError, KeyError, TypeError):
        return False


def _row_protocol(job: str, protocol: dict) -> dict:
    """The protocol one row is evaluated under: DDIM steps only for models with a diffusion
    (the others record none)."""
    if JOBS[job].stage == "diffusion":
        return protocol
    return {k: v for k, v in protocol.items() if k != "diffusion_steps"}


def _eval_command(
    job: str,
    runs: Path,
    data: Path,
    split: str,
    protocol: dict,
    evaluator: str | None,
    held_out: bool = False,
    subset: str | None = None,
) -> list[str]:
    dest = eval_json(runs, job, split if held_out else None, subset)
    cmd = [
        sys.executable,
        "-m",
        "dcmotion",
        "evaluate",
        "--model",
        str(runs / job),
        "--data",
        str(data),
        "--split",
        split,
        "--lengths",
        "gt",
        "--json",
        str(dest),
        "--name",
        job,
        "--threads",
        "1",
        "--force",
    ]
    for key, value in protocol.items():
        cmd += [f"--{key.replace('_', '-')}", str(value)]
    if evaluator:
        cmd += ["--evaluator", evaluator]
    if subset:
        cmd += ["--subset", subset]
    return cmd


@dataclass
class _Task:
    name: str  # job name, or "eval:" + job name
    command: list[str]
    needs: tuple[str, ...]
    log: Path
    proc: subprocess.Popen | None = None
    status: str = "waiting"  # waiting | running | done | failed | skipped
    started: float = 0.0


def run_tables(
    tables: list[str],
    *,
    data: str | os.PathLike,
    runs: str | os.PathLike,
    out_dir: str | os.PathLike,
    command: str,
    workers: int = 2,
    steps: dict[str, int] | None = None,
    preset: str = "cpu",
    overrides: dict[str, list[str]] | None = None,
    protocol: dict | None = None,
    evaluator: str | None = None,
    split: str = "test",
    held_out: str | None = None,
    subsets: bool = True,
    dry_run: bool = False,
    log=print,
    poll: float = 5.0,
) -> dict[str, Path]:
    """Train what the tables need, evaluate every row (the T2M protocol; a reconstruction
    table's rows by their reconstruction alone), write one Markdown file per table.

    Returns {table name: path written}. A failed job fails its dependents; the tables are still
    written with the rows that exist (the missing ones say "not run") and the function raises
    RuntimeError at the end naming the failed jobs and their logs.
    """
    data, runs, out_dir = Path(data), Path(runs), Path(out_dir)
    if not (data / "Mean.npy").is_file():
        raise ValueError(f"{data}: not a prepared dataset (no Mean.npy); run `dcmotion prepare`")
    if workers < 1:
        raise ValueError(f"--workers must be at least 1, got {workers}")
    steps = steps or dict(DEFAULT_STEPS)
    overrides = overrides or {}
    protocol = protocol or {}
    order = plan(tables)
    for t in tables:
        if TABLES[t].preset is not None and preset != TABLES[t].preset:
            raise ValueError(
                f"table {t!r}: its rows vary the sizes of the {TABLES[t].preset!r} preset, so "
                f"it runs with --preset {TABLES[t].preset}; got --preset {preset!r}"
            )
    # the rows scored with the T2M protocol, and the tokenizers scored by their reconstruction
    # (every row of a reconstruction table; Table III's tokenizer of each row)
    generation = [t for t in tables if TABLES[t].kind == "generation"]
    evals = list(dict.fromkeys(row.model for t in generation for row in TABLES[t].rows))
    recons = list(
        dict.fromkeys(
            tokenizer_job(row.model)
            for t in tables
            for row in TABLES[t].rows
            if TABLES[t].kind == "reconstruction"
            or {"recon_mpjpe", "recon_fid"} & set(TABLES[t].extra)
        )
    )
    tasks: dict[str, _Task] = {}
    logs = runs / "logs"
    for name in order:
        job = JOBS[name]
        done = _run_step(runs / name) >= steps[job.stage]
        if done:  # a finished run trained under an older preset must not stand in for this row
            changed = _model_mismatch(
                runs / name, job.stage, preset, _job_overrides(job, overrides)
            )
            if changed:
                raise ValueError(
                    f"{runs / name}: finished with another configuration than the "
                    f"{preset!r} preset gives now ({'; '.join(changed)}); move it "
                    "away or give another --runs folder"
                )
        tasks[name] = _Task(
            name,
            _train_command(job, runs, data, steps[job.stage], preset, overrides),
            job.parents,
            logs / f"{name}.log",
            status="done" if done else "waiting",
        )
    for name in evals:
        key = f"eval:{name}"
        row = _row_protocol(name, protocol)
        done = _eval_done(eval_json(runs, name), row) and tasks[name].status == "done"
        tasks[key] = _Task(
            key,
            _eval_command(name, runs, data, split, row, evaluator),
            (name,),
            logs / f"eval_{name}.log",
            status="done" if done else "waiting",
        )
    for name in recons:
        key = f"recon:{name}"
        done = _recon_done(recon_json(runs, name), split) and tasks[name].status == "done"
        tasks[key] = _Task(
            key,
            _recon_command(name, runs, data, split, evaluator),
            (name,),
            logs / f"recon_{name}.log",
            status="done" if done else "waiting",
        )
    # Table VI's subsets (smaller: Diversity over at most 64 pairs)
    sub_protocol = {**protocol, "diversity_pairs": min(protocol.get("diversity_pairs", 300), 64)}
    for t in generation if subsets else []:
        for subset in TABLES[t].subsets:
            for row in TABLES[t].rows:
                key = f"eval:{row.model}#{subset}"
                sub = _row_protocol(row.model, sub_protocol)
                done = (
                    _eval_done(eval_json(runs, row.model, subset=subset), sub)
                    and tasks[row.model].status == "done"
                )
                tasks[key] = _Task(
                    key,
                    _eval_command(row.model, runs, data, split, sub, evaluator, subset=subset),
                    (row.model,),
                    logs / f"eval_{row.model}#{subset}.log",
                    status="done" if done else "waiting",
                )
    if held_out and evals:  # the same rows on the held-out content-style combinations
        clips = len((data / f"{held_out}.txt").read_text().split())
        usable = clips // 32 * 32
        if usable < 32:
            raise ValueError(
                f"{data}: split {held_out!r} has {clips} clips; the protocol needs "
                "at least 32 (one R-precision batch)"
            )
        small = {
            **protocol,
            "diversity_pairs": min(protocol.get("diversity_pairs", 300), usable),
            "mm_prompts": min(protocol.get("mm_prompts", 32), clips),
        }
        for name in evals:
            key = f"eval:{name}@{held_out}"
            row = _row_protocol(name, small)
            done = _eval_done(eval_json(runs, name, held_out), row) and tasks[name].status == "done"
            tasks[key] = _Task(
                key,
                _eval_command(name, runs, data, held_out, row, evaluator, held_out=True),
                (name,),
                logs / f"eval_{name}@{held_out}.log",
                status="done" if done else "waiting",
            )
    # evaluations first (a row's numbers as soon as they can exist), then the jobs most rows
    # wait for (DC-Motion's tokenizer and generator), then the plan's order
    needed_by = {n: sum(n in ancestors(r) for r in evals + recons) for n in order}
    rank = {n: i for i, n in enumerate(order)}

    def priority(t: _Task) -> tuple:
        if _is_evaluation(t.name):
            return (0, 0, 0)
        return (1, -needed_by[t.name], rank[t.name])

    for t in tasks.values():
        log(
            f"{t.status:8s} {t.name}"
            + ("" if t.status == "done" else "  $ " + shlex.join(t.command[1:]))
        )
    if dry_run:
        return {}
    logs.mkdir(parents=True, exist_ok=True)
    (runs / "evaluations").mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}

    def write_all() -> dict[str, Path]:
        return {
            t: write_table(
                t,
                runs,
                out_dir / f"{t}.md",
                command=command,
                steps=steps,
                preset=preset,
                held_out=held_out,
                subsets=subsets,
            )
            for t in tables
        }

    while True:
        for t in tasks.values():
            if t.proc is not None and t.proc.poll() is not None:
                ok = t.proc.returncode == 0
                t.status, t.proc = ("done" if ok else "failed"), None
                log(
                    f"{t.status} {t.name} ({time.time() - t.started:.0f} s)"
                    + ("" if ok else f"; see {t.log}")
                )
                if ok and _is_evaluation(t.name):  # the tables grow row by row
                    write_all()
        for t in tasks.values():
            if t.status == "waiting" and any(
                tasks[n].status in ("failed", "skipped") for n in t.needs
            ):
                t.status = "skipped"
                log(f"skipped {t.name}: a job it needs failed")
        running = sum(t.status == "running" for t in tasks.values())
        for t in sorted(tasks.values(), key=priority):
            if running >= workers:
                break
            if t.status == "waiting" and all(tasks[n].status == "done" for n in t.needs):
                if not _is_evaluation(t.name):  # a parent may have just finished: resume flag
                    t.command = _train_command(
                        JOBS[t.name], runs, data, steps[JOBS[t.name].stage], preset, overrides
                    )
                with open(t.log, "a") as fh:
                    fh.write(f"$ {shlex.join(t.command)}\n")
                    fh.flush()
                    t.proc = subprocess.Popen(
                        t.command, stdout=fh, stderr=subprocess.STDOUT, env=env
                    )
                t.status, t.started = "running", time.time()
                running += 1
                log(f"started {t.name} (log {t.log})")
        if not any(t.status in ("waiting", "running") for t in tasks.values()):
            break
        time.sleep(poll)
    written = write_all()
    failed = [t for t in tasks.values() if t.status == "failed"]
    if failed:
        raise RuntimeError("failed: " + ", ".join(f"{t.name} (log {t.log})" for t in failed))
    return written
