"""The paper's comparison and ablation tables as recipes: `dcmotion tables NAME --data DIR`.

A table is a list of rows; a row is one model, evaluated with the T2M protocol
(`dcmotion evaluate`); a model is a chain of training jobs (tokenizer -> generator ->
diffusion), each a preset plus overrides. Rows of different tables share jobs (DC-Motion's
tokenizer, generator and residual diffusion appear in four tables), so the runner builds one
graph of jobs, trains each once, in dependency order, `--workers` at a time, each in its own
process (`python -m dcmotion train ...` with one torch thread), and skips every job whose run
has already reached its step budget, resumes every one that stopped early: an interrupted
`dcmotion tables` continues where it stopped.

Every job of every table is trained with the same budget (steps per stage, `DEFAULT_STEPS`,
changed with `--steps stage=N`) from the same preset: the rows differ only in what the paper's
rows differ in. Stand-ins for the paper's baselines (section IV-A; built in this framework, not
the original code; see docs/results.md):

- MMM-like: DC-VAE without the residual (`kind=vq`, the EMA codebook) + the masked generator,
  decoded from z_q alone.
- MoMask-like: RVQ (6 levels) + the masked generator on the base level + a residual diffusion
  of the levels above the base (`Tokenizer.residual`), conditioned on text and the base level:
  a continuous stand-in for MoMask's residual transformer, which predicts those levels as
  tokens. (Until the eighth session this row diffused the full latent z instead, which at this
  budget is Table IV's failing full-latent row: docs/results.md.)
- MLD-like: the continuous VAE (`kind=cont`) + latent diffusion of z conditioned on text.
- T2M-GPT-like: `kind=vq` + the autoregressive generator.

Table III (`tokenizer`) puts each tokenizer's reconstruction (`dcmotion evaluate
--reconstruction`: MPJPE, reconstruction FID) beside the generation of a model built on it: the
classic VQ-VAE (`CLASSIC_VQ`) + the masked generator, RVQ / continuous VAE / w/o Residual as the
MoMask-, MLD- and MMM-like rows above, w/o Discrete (`kind=ae`) + latent diffusion of z given
the text, DC-VAE = DC-Motion. The paper's internal variants (w/o Skip, D, K) are reconstruction
rows of `dcmotion ablate tokenizer` (a generator and a diffusion each would double the table's
cost).
"""

from __future__ import annotations

import json
import os
import platform
import re
import shlex
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from dcmotion.tokenizer.ablation import CLASSIC_VQ, RECONSTRUCTION_COLUMNS

__all__ = [
    "DEFAULT_STEPS", "JOBS", "TABLES", "Job", "Row", "Table", "include_tables", "plan",
    "run_tables", "write_table",
]  # fmt: skip

# steps per stage for every job of every table (the `cpu` presets' schedules, shortened so
# that all tables train in about two hours on two CPU cores)
DEFAULT_STEPS = {"tokenizer": 1000, "generator": 1000, "ar": 1000, "diffusion": 600}


@dataclass(frozen=True)
class Job:
    """One training run: `dcmotion train STAGE --config cpu [parents] overrides`."""

    name: str  # run folder name under --runs
    stage: str  # tokenizer | generator | ar | diffusion
    overrides: tuple[str, ...] = ()
    tokenizer: str | None = None  # parent job names
    generator: str | None = None

    @property
    def parents(self) -> tuple[str, ...]:
        return tuple(p for p in (self.tokenizer, self.generator) if p)


@dataclass(frozen=True)
class Row:
    name: str  # the row label
    model: str  # the job whose run `dcmotion evaluate --model` takes
    note: str = ""


@dataclass(frozen=True)
class Table:
    name: str
    title: str
    rows: tuple[Row, ...]
    paper: str  # what the paper reports, to read our numbers against
    # extra columns: "train_s_per_step", "params", and the reconstruction of the row's
    # tokenizer (`dcmotion evaluate --reconstruction`): "recon_mpjpe", "recon_fid"
    extra: tuple[str, ...] = field(default=())
    subsets: tuple[str, ...] = field(default=())  # Table VI: also score "long", "complex"


_DIFF = dict(tokenizer="tok_dc", generator="gen_dc")
JOBS: dict[str, Job] = {j.name: j for j in [
    Job("tok_dc", "tokenizer"),
    Job("tok_vq", "tokenizer", ("model.kind=vq",)),
    Job("tok_rvq", "tokenizer", ("model.kind=rvq", "model.num_levels=6")),
    Job("tok_cont", "tokenizer", ("model.kind=cont",)),
    Job("tok_vq_classic", "tokenizer", CLASSIC_VQ),
    Job("tok_ae", "tokenizer", ("model.kind=ae",)),
    Job("gen_dc", "generator", tokenizer="tok_dc"),
    Job("gen_vq", "generator", tokenizer="tok_vq"),
    Job("gen_rvq", "generator", tokenizer="tok_rvq"),
    Job("gen_vq_classic", "generator", tokenizer="tok_vq_classic"),
    Job("gen_dc_words", "generator", ("model.cross_attention=true",), tokenizer="tok_dc"),
    Job("ar_dc", "ar", tokenizer="tok_dc"),
    Job("ar_vq", "ar", tokenizer="tok_vq"),
    Job("diff_residual", "diffusion", (), **_DIFF),
    Job("diff_latent", "diffusion", ("model.target=latent",), **_DIFF),
    Job("diff_motion", "diffusion", ("model.target=motion",), **_DIFF),
    Job("diff_text", "diffusion", ("model.condition=text",), **_DIFF),
    Job("diff_structure", "diffusion", ("model.condition=structure",), **_DIFF),
    Job("diff_rvq", "diffusion", (), tokenizer="tok_rvq", generator="gen_rvq"),  # residual levels
    Job("diff_cont", "diffusion", ("model.target=latent", "model.condition=text"),
        tokenizer="tok_cont"),
    Job("diff_ae", "diffusion", ("model.target=latent", "model.condition=text"),
        tokenizer="tok_ae"),
]}  # fmt: skip

TABLES: dict[str, Table] = {t.name: t for t in [
    Table("comparison", "DC-Motion against in-framework stand-ins for the paper's baselines (Table I)", (
        Row("MLD-like (VAE + latent diffusion)", "diff_cont", "kind=cont, diffusion of z, text"),
        Row("T2M-GPT-like (VQ + autoregressive)", "ar_vq", "kind=vq, AR generator, z_q"),
        Row("MMM-like (VQ + masked)", "gen_vq", "kind=vq, masked generator, z_q"),
        Row("MoMask-like (RVQ + masked + residual)", "diff_rvq",
            "RVQ 6 levels, masked base level, diffusion of the upper levels | text, base z_q"),
        Row("DC-Motion", "diff_residual", "DC-VAE, masked generator, residual diffusion"),
    ), "HumanML3D FID: MLD 0.473, T2M-GPT 0.141, MMM 0.080, MoMask 0.045, DC-Motion 0.041; "
       "R@1 0.481, 0.492, 0.504, 0.521, 0.528"),
    Table("target", "Diffusion target space (Table IV)", (
        Row("Raw motion x", "diff_motion", "one token per frame, N prototypes as prefix"),
        Row("Full latent z", "diff_latent", "z | text, z_q"),
        Row("Residual r", "diff_residual", "r | text, z_q (DC-Motion)"),
    ), "HumanML3D FID 0.121 / 0.081 / 0.041, MM-Dist 3.25 / 3.089 / 2.945, time 2.87x / 1x / 1x",
        ("train_s_per_step", "params")),
    Table("conditioning", "Residual diffusion conditioning (Table V)", (
        Row("Text only", "diff_text"),
        Row("Structure only", "diff_structure"),
        Row("Text + Structure", "diff_residual", "DC-Motion"),
    ), "HumanML3D FID 0.062 / 0.058 / 0.041, MM-Dist 3.06 / 3.03 / 2.945, R@1 0.492 / 0.309 / 0.528"),
    Table("generator", "Structural token generation (Table VI), decoded from z_q alone", (
        Row("Autoregressive", "ar_dc", "left-to-right, T2M-GPT style"),
        Row("Masked", "gen_dc", "DC-Motion's generator"),
        Row("Masked + cross-attention to words", "gen_dc_words",
            "not in the paper: every layer also attends to the per-word features"),
    ), "HumanML3D FID 0.213 / 0.182, R@1 0.611 / 0.642 overall, 0.574 / 0.623 long, "
       "0.552 / 0.601 complex; the cross-attention row is ours, not a paper row",
        subsets=("long", "complex")),
    Table("tokenizer", "Tokenizers: reconstruction and generation (Table III)", (
        Row("VQ-VAE", "gen_vq_classic", "classic VQ objective; masked generator, z_q"),
        Row("RVQ", "diff_rvq", "6 levels; the MoMask-like row of the comparison"),
        Row("Cont. VAE", "diff_cont", "MLD VAE; diffusion of z | text (MLD-like)"),
        Row("w/o Discrete", "diff_ae", "no codebook, no KL; diffusion of z | text"),
        Row("w/o Residual", "gen_vq", "EMA codebook, z_q only; masked generator (MMM-like)"),
        Row("DC-VAE", "diff_residual", "masked generator + residual diffusion (DC-Motion)"),
    ), "HumanML3D recon FID / MPJPE mm / generation FID / MM-Dist: VQ-VAE 0.141 / 58.0 / 0.151 / "
       "3.121, RVQ 0.051 / 29.5 / 0.059 / 2.957, Cont. VAE 0.083 / 22.3 / 0.083 / 3.102, "
       "w/o Discrete 0.012 / 23.1 / 0.081 / 3.089, w/o Residual 0.041 / 41.7 / 0.072 / 2.991, "
       "DC-VAE 0.014 / 25.8 / 0.041 / 2.945. The internal variants (w/o Skip, D, K) are "
       "reconstruction rows here: `dcmotion ablate tokenizer` (docs/results/tokenizer_ablation.md)",
        ("recon_mpjpe", "recon_fid")),
]}  # fmt: skip

# Table.extra columns: heading of each
_EXTRA = {"train_s_per_step": "train s/step", "params": "params (M)",
          "recon_mpjpe": "recon MPJPE mm", "recon_fid": "recon FID"}  # fmt: skip


# -- the job graph ----------------------------------------------------------------------------
def plan(tables: list[str]) -> list[str]:
    """Job names the tables need, parents before children (a stable topological order)."""
    unknown = [t for t in tables if t not in TABLES]
    if unknown:
        raise ValueError(f"unknown table {unknown[0]!r}; expected one of {sorted(TABLES)}")
    order: list[str] = []

    def visit(name: str) -> None:
        if name in order:
            return
        for parent in JOBS[name].parents:
            visit(parent)
        order.append(name)

    for t in tables:
        for row in TABLES[t].rows:
            visit(row.model)
    return order


def _tokenizer_job(name: str) -> str:
    """The tokenizer job at the root of job `name`'s chain."""
    job = JOBS[name]
    return name if job.stage == "tokenizer" else _tokenizer_job(job.tokenizer)


def _is_evaluation(task: str) -> bool:
    return task.startswith(("eval:", "recon:"))


def _ancestors(name: str) -> set[str]:
    """A job and every job it depends on."""
    out = {name}
    for parent in JOBS[name].parents:
        out |= _ancestors(parent)
    return out


def parse_steps(items: list[str]) -> dict[str, int]:
    """["diffusion=300", ...] -> DEFAULT_STEPS updated; bad entries raise ValueError."""
    steps = dict(DEFAULT_STEPS)
    for item in items:
        stage, _, value = item.partition("=")
        if stage not in steps or not value.isdigit() or int(value) < 1:
            raise ValueError(f"--steps {item!r}: expected STAGE=N with STAGE one of "
                             f"{sorted(steps)} and N a positive integer")  # fmt: skip
        steps[stage] = int(value)
    return steps


def parse_overrides(items: list[str]) -> dict[str, list[str]]:
    """["tokenizer:model.dim=32", "train.progress=false"] -> overrides per stage ("*": all)."""
    out: dict[str, list[str]] = {}
    for item in items:
        head, sep, rest = item.partition(":")
        stage, kv = (head, rest) if sep and "=" not in head else ("*", item)
        if "=" not in kv or (stage != "*" and stage not in DEFAULT_STEPS):
            raise ValueError(f"override {item!r}: expected [STAGE:]key=value with STAGE one of "
                             f"{sorted(DEFAULT_STEPS)}")  # fmt: skip
        out.setdefault(stage, []).append(kv)
    return out


def _run_step(run: Path) -> int:
    """The step a run's last checkpoint reached (0 if there is none or it does not load)."""
    from dcmotion.training.checkpoint import load_checkpoint

    try:
        return load_checkpoint(run / "last", weights=False).step
    except Exception:  # noqa: BLE001 - a missing or broken run is one to (re)train
        return 0


def _cell(text: str) -> str:
    """Text for a Markdown table cell: a '|' (as in "z | text", diffusion of z given the text)
    would end the cell, so it is escaped."""
    return text.replace("|", "\\|")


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


def _train_command(job: Job, runs: Path, data: Path, steps: int, preset: str,
                   overrides: dict[str, list[str]]) -> list[str]:  # fmt: skip
    cmd = [sys.executable, "-m", "dcmotion", "train", job.stage, "--config", preset,
           "--data", str(data), "--out", str(runs / job.name)]  # fmt: skip
    if job.tokenizer:
        cmd += ["--tokenizer", str(runs / job.tokenizer)]
    if job.generator:
        cmd += ["--generator", str(runs / job.generator)]
    if (runs / job.name / "last").exists():
        cmd.append("--resume")
    own, shared = list(job.overrides), _job_overrides(job, overrides)[len(job.overrides):]
    return cmd + [*own, f"train.max_steps={steps}", "train.progress=false", *shared]


def _eval_json(runs: Path, job: str, split: str | None = None, subset: str | None = None
               ) -> Path:  # fmt: skip
    """RUNS/evaluations/JOB.json (the table's split), JOB@SPLIT.json (the held-out split) or
    JOB#SUBSET.json (a Table VI subset of the table's split)."""
    name = job + (f"@{split}" if split else "") + (f"#{subset}" if subset else "")
    return runs / "evaluations" / f"{name}.json"


def _recon_json(runs: Path, tokenizer: str) -> Path:
    """RUNS/evaluations/TOKENIZER.reconstruction.json (`dcmotion evaluate --reconstruction`)."""
    return runs / "evaluations" / f"{tokenizer}.reconstruction.json"


def _recon_done(path: Path, split: str) -> bool:
    try:
        return json.loads(path.read_text())["protocol"] == {"kind": "reconstruction",
                                                            "split": split}  # fmt: skip
    except (OSError, ValueError, KeyError, TypeError):
        return False


def _recon_command(tokenizer: str, runs: Path, data: Path, split: str, evaluator: str | None
                   ) -> list[str]:  # fmt: skip
    cmd = [sys.executable, "-m", "dcmotion", "evaluate", "--reconstruction",
           "--model", str(runs / tokenizer), "--data", str(data), "--split", split,
           "--json", str(_recon_json(runs, tokenizer)), "--threads", "1", "--force"]  # fmt: skip
    return cmd + (["--evaluator", evaluator] if evaluator else [])


def _eval_done(path: Path, protocol: dict) -> bool:
    """Whether PATH holds an evaluation under `protocol`: at least its replications, and every
    other setting it names (DDIM steps, MultiModality counts, ...) as recorded."""
    try:
        recorded = json.loads(path.read_text())["protocol"]
        return (recorded["replications"] >= protocol.get("replications", 20)
                and all(recorded.get(k) == v for k, v in protocol.items() if k != "replications"))
    except (OSError, ValueError, KeyError, TypeError):
        return False


def _row_protocol(job: str, protocol: dict) -> dict:
    """The protocol one row is evaluated under: DDIM steps only for models with a diffusion
    (the others record none)."""
    if JOBS[job].stage == "diffusion":
        return protocol
    return {k: v for k, v in protocol.items() if k != "diffusion_steps"}


def _eval_command(job: str, runs: Path, data: Path, split: str, protocol: dict,
                  evaluator: str | None, held_out: bool = False, subset: str | None = None
                  ) -> list[str]:  # fmt: skip
    dest = _eval_json(runs, job, split if held_out else None, subset)
    cmd = [sys.executable, "-m", "dcmotion", "evaluate", "--model", str(runs / job),
           "--data", str(data), "--split", split, "--lengths", "gt", "--json", str(dest),
           "--name", job, "--threads", "1", "--force"]  # fmt: skip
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
    tables: list[str], *, data: str | os.PathLike, runs: str | os.PathLike, out_dir: str | os.PathLike,
    command: str, workers: int = 2, steps: dict[str, int] | None = None, preset: str = "cpu",
    overrides: dict[str, list[str]] | None = None, protocol: dict | None = None,
    evaluator: str | None = None, split: str = "test", held_out: str | None = None,
    subsets: bool = True, dry_run: bool = False, log=print, poll: float = 5.0,
) -> dict[str, Path]:  # fmt: skip
    """Train what the tables need, evaluate every row, write one Markdown file per table.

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
    evals = list(dict.fromkeys(row.model for t in tables for row in TABLES[t].rows))
    tasks: dict[str, _Task] = {}
    logs = runs / "logs"
    for name in order:
        job = JOBS[name]
        done = _run_step(runs / name) >= steps[job.stage]
        if done:  # a finished run trained under an older preset must not stand in for this row
            changed = _model_mismatch(runs / name, job.stage, preset,
                                      _job_overrides(job, overrides))
            if changed:
                raise ValueError(f"{runs / name}: finished with another configuration than the "
                                 f"{preset!r} preset gives now ({'; '.join(changed)}); move it "
                                 "away or give another --runs folder")  # fmt: skip
        tasks[name] = _Task(name, _train_command(job, runs, data, steps[job.stage], preset, overrides),
                            job.parents, logs / f"{name}.log", status="done" if done else "waiting")  # fmt: skip
    for name in evals:
        key = f"eval:{name}"
        row = _row_protocol(name, protocol)
        done = _eval_done(_eval_json(runs, name), row) and tasks[name].status == "done"
        tasks[key] = _Task(key, _eval_command(name, runs, data, split, row, evaluator), (name,),
                           logs / f"eval_{name}.log", status="done" if done else "waiting")  # fmt: skip
    # Table III: the reconstruction of each row's tokenizer
    for name in dict.fromkeys(_tokenizer_job(row.model) for t in tables for row in TABLES[t].rows
                              if {"recon_mpjpe", "recon_fid"} & set(TABLES[t].extra)):
        key = f"recon:{name}"
        done = _recon_done(_recon_json(runs, name), split) and tasks[name].status == "done"
        tasks[key] = _Task(key, _recon_command(name, runs, data, split, evaluator), (name,),
                           logs / f"recon_{name}.log", status="done" if done else "waiting")  # fmt: skip
    # Table VI's subsets (smaller: Diversity over at most 64 pairs)
    sub_protocol = {**protocol, "diversity_pairs": min(protocol.get("diversity_pairs", 300), 64)}
    for t in tables if subsets else []:
        for subset in TABLES[t].subsets:
            for row in TABLES[t].rows:
                key = f"eval:{row.model}#{subset}"
                sub = _row_protocol(row.model, sub_protocol)
                done = (_eval_done(_eval_json(runs, row.model, subset=subset), sub)
                        and tasks[row.model].status == "done")  # fmt: skip
                tasks[key] = _Task(key, _eval_command(row.model, runs, data, split, sub,
                                                      evaluator, subset=subset), (row.model,),
                                   logs / f"eval_{row.model}#{subset}.log",
                                   status="done" if done else "waiting")  # fmt: skip
    if held_out:  # the same rows on the held-out content-style combinations
        clips = len((data / f"{held_out}.txt").read_text().split())
        usable = clips // 32 * 32
        if usable < 32:
            raise ValueError(f"{data}: split {held_out!r} has {clips} clips; the protocol needs "
                             "at least 32 (one R-precision batch)")  # fmt: skip
        small = {**protocol, "diversity_pairs": min(protocol.get("diversity_pairs", 300), usable),
                 "mm_prompts": min(protocol.get("mm_prompts", 32), clips)}  # fmt: skip
        for name in evals:
            key = f"eval:{name}@{held_out}"
            row = _row_protocol(name, small)
            done = (_eval_done(_eval_json(runs, name, held_out), row)
                    and tasks[name].status == "done")  # fmt: skip
            tasks[key] = _Task(key, _eval_command(name, runs, data, held_out, row, evaluator,
                                                  held_out=True), (name,),
                               logs / f"eval_{name}@{held_out}.log",
                               status="done" if done else "waiting")  # fmt: skip
    # evaluations first (a row's numbers as soon as they can exist), then the jobs most rows
    # wait for (DC-Motion's tokenizer and generator), then the plan's order
    needed_by = {n: sum(n in _ancestors(r) for r in evals) for n in order}
    rank = {n: i for i, n in enumerate(order)}

    def priority(t: _Task) -> tuple:
        if _is_evaluation(t.name):
            return (0, 0, 0)
        return (1, -needed_by[t.name], rank[t.name])

    for t in tasks.values():
        log(f"{t.status:8s} {t.name}" + ("" if t.status == "done" else
                                          "  $ " + shlex.join(t.command[1:])))  # fmt: skip
    if dry_run:
        return {}
    logs.mkdir(parents=True, exist_ok=True)
    (runs / "evaluations").mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}

    def write_all() -> dict[str, Path]:
        return {t: write_table(t, runs, out_dir / f"{t}.md", command=command, steps=steps,
                               preset=preset, held_out=held_out, subsets=subsets)
                for t in tables}  # fmt: skip

    while True:
        for t in tasks.values():
            if t.proc is not None and t.proc.poll() is not None:
                ok = t.proc.returncode == 0
                t.status, t.proc = ("done" if ok else "failed"), None
                log(f"{t.status} {t.name} ({time.time() - t.started:.0f} s)"
                    + ("" if ok else f"; see {t.log}"))  # fmt: skip
                if ok and _is_evaluation(t.name):  # the tables grow row by row
                    write_all()
        for t in tasks.values():
            if t.status == "waiting" and any(tasks[n].status in ("failed", "skipped") for n in t.needs):
                t.status = "skipped"
                log(f"skipped {t.name}: a job it needs failed")
        running = sum(t.status == "running" for t in tasks.values())
        for t in sorted(tasks.values(), key=priority):
            if running >= workers:
                break
            if t.status == "waiting" and all(tasks[n].status == "done" for n in t.needs):
                if not _is_evaluation(t.name):  # a parent may have just finished: resume flag
                    t.command = _train_command(JOBS[t.name], runs, data, steps[JOBS[t.name].stage],
                                               preset, overrides)  # fmt: skip
                with open(t.log, "a") as fh:
                    fh.write(f"$ {shlex.join(t.command)}\n")
                    fh.flush()
                    t.proc = subprocess.Popen(t.command, stdout=fh, stderr=subprocess.STDOUT, env=env)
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


# -- the Markdown -----------------------------------------------------------------------------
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
        value = json.loads(_recon_json(runs, _tokenizer_job(job)).read_text())["reconstruction"][key]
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


def write_table(name: str, runs: str | os.PathLike, dest: str | os.PathLike, *, command: str,
                steps: dict[str, int], preset: str = "cpu", held_out: str | None = None,
                subsets: bool = True) -> Path:  # fmt: skip
    """Write TABLES[name] from RUNS/evaluations/*.json to `dest` (atomically); rows without an
    evaluation say "not run"."""
    from dcmotion.evaluation.t2m import METRICS
    from dcmotion.evaluation.protocol import format_mean_ci
    from dcmotion.io.files import atomic_write_text

    import torch

    table, runs, dest = TABLES[name], Path(runs), Path(dest)
    results, real, proto, ddim = {}, None, None, set()
    for row in table.rows:
        found = _read_evaluation(_eval_json(runs, row.model))
        if found is not None:
            results[row.name] = found[0]
            real, proto = real or found[1], proto or found[2]
            if found[2].get("diffusion_steps") is not None:
                ddim.add((found[2]["diffusion_steps"], found[2].get("diffusion_guidance")))
    keys = list(METRICS)
    cols = [METRICS[k][0] for k in keys] + [_EXTRA[e] for e in table.extra]
    command = command.replace(str(Path.home()), "~")  # no user's home folder in the docs
    lines = [f"# {table.title}", "", f"Command: `{command}`", "",
             f"Preset `{preset}`, steps per stage {json.dumps(steps)} for every job; machine: "
             f"{platform.machine()} CPU, torch {torch.__version__}, one torch thread per job; "
             f"written {time.strftime('%Y-%m-%d', time.gmtime())}. "
             "Ground-truth lengths; mean ± 95% CI over the protocol's replications"
             + (f" ({proto['replications']} replications, split `{proto['split']}`, "
                f"MultiModality {proto['mm_prompts']} prompts x {proto['mm_repeats']})"
                if proto else "") + "."
             + (" Diffusion rows sampled with " + " / ".join(
                 f"{n} DDIM steps" + ("" if g is None else f", text guidance {g:g}")
                 for n, g in sorted(ddim, key=str)) + "." if ddim else ""), "",
             "| Method | " + " | ".join(cols) + " | note |",
             "| --- | " + " | ".join("---" for _ in cols) + " | --- |"]  # fmt: skip

    def cells(summary):
        return [("-" if summary.get(k) is None else
                 format_mean_ci(summary[k]["mean"], summary[k]["ci95"], 3)) for k in keys]  # fmt: skip

    if real:
        lines.append("| Real | " + " | ".join(cells(real) + ["" for _ in table.extra]) + " | |")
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
        lines.append(f"| {row.name} | " + " | ".join(scores + extra) + f" | {_cell(row.note)} |")
    if held_out:
        lines += ["", f"Held-out content-style combinations (split `{held_out}`, never trained on; "
                  "Diversity and MultiModality over the smaller split):", "",
                  "| Method | " + " | ".join(METRICS[k][0] for k in keys) + " |",
                  "| --- | " + " | ".join("---" for _ in keys) + " |"]  # fmt: skip
        real_h = None
        rows_h = []
        for row in table.rows:
            found = _read_evaluation(_eval_json(runs, row.model, held_out))
            if found is None:
                rows_h.append(f"| {row.name} | " + " | ".join("not run" for _ in keys) + " |")
                continue
            real_h = real_h or found[1]
            rows_h.append(f"| {row.name} | " + " | ".join(cells(found[0])) + " |")
        if real_h:
            lines.append("| Real | " + " | ".join(cells(real_h)) + " |")
        lines += rows_h
    if table.subsets and subsets:
        heads = ["overall"] + list(table.subsets)
        lines += ["", "R@1 and FID on the subsets (ours: long = entries of at least 6 s, complex = "
                  "entries whose caption has two or more verbs, only those captions):", "",
                  "| Method | " + " | ".join(f"R@1 {h} | FID {h}" for h in heads) + " |",
                  "| --- | " + " | ".join("--- | ---" for _ in heads) + " |"]  # fmt: skip
        for row in table.rows:
            cells_s = []
            for subset in [None, *table.subsets]:
                found = _read_evaluation(_eval_json(runs, row.model, subset=subset))
                if found is None:
                    cells_s += ["not run", "not run"]
                    continue
                cells_s += [format_mean_ci(found[0][k]["mean"], found[0][k]["ci95"], 3)
                            for k in ("r_precision_top1", "fid")]  # fmt: skip
            lines.append(f"| {row.name} | " + " | ".join(cells_s) + " |")
    lines += ["", f"The paper (HumanML3D): {table.paper}.", ""]
    atomic_write_text(dest, "\n".join(lines))
    return dest


_INCLUDE = re.compile(r"(<!-- include: (?P<file>[^ ]+\.md) -->\n)(?P<body>.*?)(<!-- end include -->)",
                      re.DOTALL)  # fmt: skip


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
        lines = [("##" + line if line.startswith("#") else line)
                 for line in source.read_text().strip("\n").splitlines()]  # fmt: skip
        return match[1] + "\n".join(lines) + "\n" + match[4]

    new = _INCLUDE.sub(body, text)
    if new != text:
        atomic_write_text(doc, new)
    return names

