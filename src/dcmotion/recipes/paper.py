"""The paper's comparison and ablation tables as data: the training jobs, the rows built on
them, what the paper reports for each table, and where each job's results are written.

A table is a list of rows; a row is one model; a model is a chain of training jobs (tokenizer
-> generator -> diffusion), each a preset plus overrides. A generation table evaluates each row
with the T2M protocol (`dcmotion evaluate`); a reconstruction table (`Table.kind`) has tokenizer
jobs as rows and scores each with `dcmotion evaluate --reconstruction` (MPJPE in mm,
reconstruction FID, codebook usage). Rows of different tables share jobs (DC-Motion's
tokenizer, generator and residual diffusion appear in four tables; the tokenizer ablation's
VQ-VAE, RVQ, continuous VAE, w/o Discrete, w/o Residual and DC-VAE rows are the tokenizers of
Table III's generation rows): `JOBS` is one graph for every table, and
`recipes.tables.run_tables` trains each job of it once.

What the tokenizer rows mean here (the paper, Table III, leaves them loosely defined):

- DC-VAE: `kind=dc`, the preset as it is.
- VQ-VAE: the classic VQ-VAE objective on the same backbone (`CLASSIC_VQ`). The paper's 58 mm
  equals T2M-GPT's convolutional VQ-VAE, which is not built here.
- w/o Residual: `kind=vq` with DC-VAE's codebook training (EMA, dead-code reset, commitment
  0.02).
- RVQ: `kind=rvq`, 6 levels (MoMask, Guo et al. 2024), quantize dropout 0.2.
- Cont. VAE: `kind=cont`, MLD's VAE (Chen et al. 2023: Gaussian latent, KL weight 1e-4).
- w/o Discrete: `kind=ae`, the same encoder and decoder with no codebook and no KL.
- w/o Skip: DC-VAE with plain transformer stacks.
- D and K: the paper halves and doubles its D = 256 and K = 2048; the rows here halve and double
  the `cpu` preset's D = 128 and K = 512 (`CPU_TOKENIZER`; the row label gives the value).
- DC-VAE, global tokens (not in the paper's table): the `cpu` preset lays its 49 tokens out in
  time (token i reads its own span of frames); this row has the paper's 16 tokens that each read
  the whole clip.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

__all__ = [
    "CLASSIC_VQ",
    "CPU_TOKENIZER",
    "DEFAULT_STEPS",
    "JOBS",
    "TABLES",
    "TABLE_KINDS",
    "EXTRA_COLUMNS",
    "Job",
    "Row",
    "Table",
    "plan",
    "tokenizer_job",
    "ancestors",
    "eval_json",
    "recon_json",
]

# steps per stage for every job of every table (the `cpu` presets' schedules, shortened so
# that every table trains on a CPU in hours, not days)
DEFAULT_STEPS = {"tokenizer": 1000, "generator": 1000, "ar": 1000, "diffusion": 600}

# The classic VQ-VAE objective (van den Oord et al. 2017, "Neural Discrete Representation
# Learning"): the codebook learned by its own loss (no EMA, no dead-code reset), commitment
# weight 0.25. Table III's VQ-VAE row, in the `tokenizer` and `tokenizer_ablation` tables.
CLASSIC_VQ = (
    "model.kind=vq",
    "model.ema=false",
    "model.dead_code_threshold=0",
    "model.commitment_weight=0.25",
    "model.codebook_weight=1.0",
)

# The `cpu` tokenizer preset's latent size D, codebook size K and token layout, which the
# tokenizer ablation's D, K and layout rows vary (a test checks them against the preset).
CPU_TOKENIZER = {"dim": 128, "num_codes": 512, "token_mode": "temporal"}
_D, _K = CPU_TOKENIZER["dim"], CPU_TOKENIZER["num_codes"]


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


TABLE_KINDS = ("generation", "reconstruction")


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
    # "generation": every row a model scored with the T2M protocol; "reconstruction": every row
    # a tokenizer job, scored by `dcmotion evaluate --reconstruction` alone
    kind: str = "generation"
    preset: str | None = None  # the one preset the rows are defined for (None: any)

    def __post_init__(self) -> None:
        if self.kind not in TABLE_KINDS:
            raise ValueError(
                f"table {self.name!r}: kind {self.kind!r}; expected one of {TABLE_KINDS}"
            )


_DIFF = dict(tokenizer="tok_dc", generator="gen_dc")
JOBS: dict[str, Job] = {
    j.name: j
    for j in [
        Job("tok_dc", "tokenizer"),
        Job("tok_vq", "tokenizer", ("model.kind=vq",)),
        Job("tok_rvq", "tokenizer", ("model.kind=rvq", "model.num_levels=6")),
        Job("tok_cont", "tokenizer", ("model.kind=cont",)),
        Job("tok_vq_classic", "tokenizer", CLASSIC_VQ),
        Job("tok_ae", "tokenizer", ("model.kind=ae",)),
        # the tokenizer ablation's internal variants of DC-VAE (reconstruction only)
        Job("tok_dc_noskip", "tokenizer", ("model.skip=false",)),
        Job(f"tok_dc_d{_D // 2}", "tokenizer", (f"model.dim={_D // 2}",)),
        Job(f"tok_dc_d{_D * 2}", "tokenizer", (f"model.dim={_D * 2}",)),
        Job(f"tok_dc_k{_K // 2}", "tokenizer", (f"model.num_codes={_K // 2}",)),
        Job(f"tok_dc_k{_K * 2}", "tokenizer", (f"model.num_codes={_K * 2}",)),
        Job(
            "tok_dc_global",
            "tokenizer",
            ("model.token_mode=global", "model.num_tokens=16", "model.decoder_reach=null"),
        ),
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
        Job(
            "diff_rvq", "diffusion", (), tokenizer="tok_rvq", generator="gen_rvq"
        ),  # residual levels
        Job(
            "diff_cont",
            "diffusion",
            ("model.target=latent", "model.condition=text"),
            tokenizer="tok_cont",
        ),
        Job(
            "diff_ae",
            "diffusion",
            ("model.target=latent", "model.condition=text"),
            tokenizer="tok_ae",
        ),
    ]
}

TABLES: dict[str, Table] = {
    t.name: t
    for t in [
        Table(
            "comparison",
            "DC-Motion against in-framework stand-ins for the paper's baselines (Table I)",
            (
                Row(
                    "MLD-like (VAE + latent diffusion)",
                    "diff_cont",
                    "kind=cont, diffusion of z, text",
                ),
                Row("T2M-GPT-like (VQ + autoregressive)", "ar_vq", "kind=vq, AR generator, z_q"),
                Row("MMM-like (VQ + masked)", "gen_vq", "kind=vq, masked generator, z_q"),
                Row(
                    "MoMask-like (RVQ + masked + residual)",
                    "diff_rvq",
                    "RVQ 6 levels, masked base level, diffusion of the upper levels "
                    "| text, base z_q",
                ),
                Row("DC-Motion", "diff_residual", "DC-VAE, masked generator, residual diffusion"),
            ),
            "HumanML3D FID: MLD 0.473, T2M-GPT 0.141, MMM 0.080, MoMask 0.045, DC-Motion 0.041; "
            "R@1 0.481, 0.492, 0.504, 0.521, 0.528",
        ),
        Table(
            "target",
            "Diffusion target space (Table IV)",
            (
                Row("Raw motion x", "diff_motion", "one token per frame, N prototypes as prefix"),
                Row("Full latent z", "diff_latent", "z | text, z_q"),
                Row("Residual r", "diff_residual", "r | text, z_q (DC-Motion)"),
            ),
            "HumanML3D FID 0.121 / 0.081 / 0.041, MM-Dist 3.25 / 3.089 / 2.945, "
            "time 2.87x / 1x / 1x",
            ("train_s_per_step", "params"),
        ),
        Table(
            "conditioning",
            "Residual diffusion conditioning (Table V)",
            (
                Row("Text only", "diff_text"),
                Row("Structure only", "diff_structure"),
                Row("Text + Structure", "diff_residual", "DC-Motion"),
            ),
            "HumanML3D FID 0.062 / 0.058 / 0.041, MM-Dist 3.06 / 3.03 / 2.945, "
            "R@1 0.492 / 0.309 / 0.528",
        ),
        Table(
            "generator",
            "Structural token generation (Table VI), decoded from z_q alone",
            (
                Row("Autoregressive", "ar_dc", "left-to-right, T2M-GPT style"),
                Row("Masked", "gen_dc", "DC-Motion's generator"),
                Row(
                    "Masked + cross-attention to words",
                    "gen_dc_words",
                    "not in the paper: every layer also attends to the per-word features",
                ),
            ),
            "HumanML3D FID 0.213 / 0.182, R@1 0.611 / 0.642 overall, 0.574 / 0.623 long, "
            "0.552 / 0.601 complex; the cross-attention row is ours (does attending to the words "
            "help?)",
            subsets=("long", "complex"),
        ),
        Table(
            "tokenizer",
            "Tokenizers: reconstruction and generation (Table III)",
            (
                Row("VQ-VAE", "gen_vq_classic", "classic VQ objective; masked generator, z_q"),
                Row("RVQ", "diff_rvq", "6 levels; the MoMask-like row of the comparison"),
                Row("Cont. VAE", "diff_cont", "MLD VAE; diffusion of z | text (MLD-like)"),
                Row("w/o Discrete", "diff_ae", "no codebook, no KL; diffusion of z | text"),
                Row(
                    "w/o Residual", "gen_vq", "EMA codebook, z_q only; masked generator (MMM-like)"
                ),
                Row("DC-VAE", "diff_residual", "masked generator + residual diffusion (DC-Motion)"),
            ),
            "HumanML3D recon FID / MPJPE mm / generation FID / MM-Dist: "
            "VQ-VAE 0.141 / 58.0 / 0.151 / 3.121, RVQ 0.051 / 29.5 / 0.059 / 2.957, "
            "Cont. VAE 0.083 / 22.3 / 0.083 / 3.102, w/o Discrete 0.012 / 23.1 / 0.081 / 3.089, "
            "w/o Residual 0.041 / 41.7 / 0.072 / 2.991, DC-VAE 0.014 / 25.8 / 0.041 / 2.945. "
            "The internal variants (w/o Skip, D, K) are reconstruction rows here: "
            "`dcmotion tables tokenizer_ablation` (docs/results/tokenizer_ablation.md)",
            ("recon_mpjpe", "recon_fid"),
        ),
        Table(
            "tokenizer_ablation",
            "Tokenizer ablation: reconstruction (Table III and its internal variants)",
            (
                Row("VQ-VAE", "tok_vq_classic", "classic VQ-VAE objective, same backbone"),
                Row("RVQ", "tok_rvq", "6 levels"),
                Row("Cont. VAE", "tok_cont", "MLD VAE, KL 1e-4"),
                Row("w/o Discrete", "tok_ae", "no codebook, no KL"),
                Row("w/o Residual", "tok_vq", "z_q only, EMA codebook"),
                Row("w/o Skip", "tok_dc_noskip"),
                Row(f"D={_D // 2}", f"tok_dc_d{_D // 2}", "paper: D=128"),
                Row(f"D={_D * 2}", f"tok_dc_d{_D * 2}", "paper: D=512"),
                Row(f"K={_K // 2}", f"tok_dc_k{_K // 2}", "paper: K=1024"),
                Row(f"K={_K * 2}", f"tok_dc_k{_K * 2}", "paper: K=4096"),
                Row("DC-VAE", "tok_dc", f"D={_D}, K={_K}"),
                Row(
                    "DC-VAE, global tokens",
                    "tok_dc_global",
                    "the paper's N=16 tokens that each read the whole clip",
                ),
            ),
            "HumanML3D MPJPE mm / recon FID: VQ-VAE 58.0 / 0.141, RVQ 29.5 / 0.051, "
            "Cont. VAE 22.3 / 0.083, w/o Discrete 23.1 / 0.012, w/o Residual 41.7 / 0.041, "
            "w/o Skip 31.2 / 0.021, D=128 28.4 / 0.018, D=512 24.9 / 0.013, "
            "K=1024 30.1 / 0.019, K=4096 25.2 / 0.013, DC-VAE 25.8 / 0.014 (the paper's "
            "D = 256, K = 2048, 16 global tokens); the rows here halve and double the `cpu` "
            f"preset's D = {_D} and K = {_K}; the global-tokens row is ours",
            kind="reconstruction",
            preset="cpu",
        ),
    ]
}

# Table.extra columns: heading of each
EXTRA_COLUMNS = {
    "train_s_per_step": "train s/step",
    "params": "params (M)",
    "recon_mpjpe": "recon MPJPE mm",
    "recon_fid": "recon FID",
}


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


def tokenizer_job(name: str) -> str:
    """The tokenizer job at the root of job `name`'s chain."""
    job = JOBS[name]
    return name if job.stage == "tokenizer" else tokenizer_job(job.tokenizer)


def ancestors(name: str) -> set[str]:
    """A job and every job it depends on."""
    out = {name}
    for parent in JOBS[name].parents:
        out |= ancestors(parent)
    return out


def eval_json(runs: Path, job: str, split: str | None = None, subset: str | None = None) -> Path:
    """RUNS/evaluations/JOB.json (the table's split), JOB@SPLIT.json (the held-out split) or
    JOB#SUBSET.json (a Table VI subset of the table's split)."""
    name = job + (f"@{split}" if split else "") + (f"#{subset}" if subset else "")
    return runs / "evaluations" / f"{name}.json"


def recon_json(runs: Path, tokenizer: str) -> Path:
    """RUNS/evaluations/TOKENIZER.reconstruction.json (`dcmotion evaluate --reconstruction`)."""
    return runs / "evaluations" / f"{tokenizer}.reconstruction.json"
