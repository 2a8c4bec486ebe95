"""Model folders: find the stages of a model path, and assemble a self-contained pipeline folder.

A *pipeline folder* holds one checkpoint folder per stage and a `pipeline.json`
{"format": "dcmotion-pipeline", "stages": {name: {"path", "sha256", ...}}, ...}; it is what
`dcmotion bundle` writes and the package ships in `assets/model`. A model path may also be a
training run of the diffusion stage (its checkpoint records the tokenizer, generator and
length-estimator runs it belongs to) or a generator run (tokens only, no residual).
"""

from __future__ import annotations

import json
from pathlib import Path

from dcmotion.io.files import OutputExistsError

__all__ = [
    "PipelineError",
    "PIPELINE_FILE",
    "PIPELINE_FORMAT",
    "STAGE_ORDER",
    "resolve_stages",
    "bundle_pipeline",
    "write_pipeline_folder",
    "inside_folder",
]

#: The file that makes a folder a pipeline folder.
PIPELINE_FILE = "pipeline.json"
PIPELINE_FORMAT = "dcmotion-pipeline"
STAGE_ORDER = ("tokenizer", "generator", "diffusion", "length")


class PipelineError(ValueError):
    """A pipeline that cannot be assembled or run: names the folder or value at fault."""


class PipelineExistsError(PipelineError, OutputExistsError):
    """The pipeline folder to write exists and may not be replaced (no force)."""


# -- resolving a model path ------------------------------------------------------------------------
def _read_pipeline_file(folder: Path) -> dict[str, Path]:
    from dcmotion.training.checkpoint import load_checkpoint

    file = folder / PIPELINE_FILE
    try:
        spec = json.loads(file.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise PipelineError(f"{file}: unreadable pipeline file ({exc})") from None
    if not isinstance(spec, dict) or spec.get("format") != PIPELINE_FORMAT:
        raise PipelineError(f"{file}: not a {PIPELINE_FORMAT} file")
    stages = spec.get("stages", {})
    if not isinstance(stages, dict):
        raise PipelineError(
            f"{file}: 'stages' is {stages!r}; expected an object of stage name -> {{path, sha256}}"
        )
    unknown = set(stages) - set(STAGE_ORDER)
    if unknown or "tokenizer" not in stages:
        raise PipelineError(
            f"{file}: stages must include 'tokenizer' and be among "
            f"{STAGE_ORDER}, got {sorted(stages)}"
        )
    paths = {}
    for name, entry in stages.items():
        if not isinstance(entry, dict) or not isinstance(entry.get("path"), str):
            raise PipelineError(
                f"{file}: stage {name!r} is {entry!r}; expected an object "
                '{"path": "<folder inside the model folder>", "sha256": ...}'
            )
        sub = inside_folder(folder, entry["path"], f"{file}: stage {name!r}")
        # the recorded hash here; the file itself is verified against it when the stage loads
        ckpt = load_checkpoint(sub, weights=False)
        if entry.get("sha256") and ckpt.sha256 != entry["sha256"]:
            raise PipelineError(
                f"{sub}: weights hash {ckpt.sha256[:12]}... is not the "
                f"{entry['sha256'][:12]}... recorded in {file}"
            )
        paths[name] = sub
    return paths


def inside_folder(folder: Path, relative: str, what: str) -> Path:
    """folder / relative, refused (PipelineError naming `what` and the path) when it resolves
    outside `folder`: a model folder is self-contained and never points elsewhere on disk."""
    root = Path(folder).resolve()
    target = (root / relative).resolve()
    if Path(relative).is_absolute() or not target.is_relative_to(root):
        raise PipelineError(
            f"{what}: path {relative!r} points outside the model folder {folder}; "
            "a pipeline folder's paths must stay inside it"
        )
    return Path(folder) / relative


def resolve_stages(path: str | Path) -> dict[str, Path]:
    """Stage name -> checkpoint folder for a pipeline folder, a diffusion run or a generator
    run (see the module docstring)."""
    from dcmotion.training.checkpoint import CheckpointError, load_checkpoint

    path = Path(path)
    if not path.exists():
        raise PipelineError(f"{path}: no such model folder")
    if (path / PIPELINE_FILE).is_file():
        return _read_pipeline_file(path)
    try:
        ckpt = load_checkpoint(path, weights=False)  # the weights are verified when loaded
    except CheckpointError as exc:
        if any((p / "model.json").is_file() for p in (path, path / "best", path / "last")):
            raise  # a checkpoint, but damaged: its own message says how to restore it
        raise PipelineError(
            f"{path}: neither a pipeline folder ({PIPELINE_FILE}) nor a checkpoint ({exc})"
        ) from None
    parents = ckpt.meta.get("parents", {})
    if ckpt.stage == "diffusion":
        out = {"diffusion": ckpt.path}
    elif ckpt.stage in ("generator", "ar"):
        out = {"generator": ckpt.path}
    else:
        raise PipelineError(
            f"{ckpt.path}: a {ckpt.stage!r} checkpoint; give a pipeline folder, "
            "a diffusion run or a generator run"
        )
    for name in ("tokenizer", "generator", "length"):
        if name in parents and name not in out:
            parent = Path(parents[name]["path"])
            if not parent.exists():
                raise PipelineError(
                    f"{ckpt.path}: its {name} {parent} is missing (moved or "
                    "deleted); assemble a pipeline folder with `dcmotion bundle`"
                )
            out[name] = parent
    if "tokenizer" not in out:
        raise PipelineError(f"{ckpt.path}: records no tokenizer")
    return out


# -- assembling a pipeline folder ------------------------------------------------------------------
def bundle_pipeline(
    out: str | Path,
    stages: dict[str, str | Path],
    *,
    half: bool = False,
    dataset_card: str | Path | None = None,
    force: bool = False,
    sampling_steps: int | None = None,
    sampling_guidance: float | None = None,
    token_guidance: float | None = None,
    output_smoothing: float | None = None,
    contact_guidance: int | None = None,
    evaluations: list[dict] | None = None,
) -> Path:
    """Write a self-contained pipeline folder: one checkpoint folder per stage, `pipeline.json`,
    the model card README.md (`dcmotion.pipelines.card`), and no absolute path in any file.

    Args:
        stages: stage name ("tokenizer", "generator", "diffusion", "length") -> checkpoint or
            run folder (a run gives its best/, else last/; training state is not copied).
        half: store floating-point weights as float16 (they are cast back to float32 when
            loaded). The weights hashes change; each copied checkpoint's parents are rewritten
            to the bundled files, and the source hashes are kept as `source_sha256`.
        dataset_card: a dataset folder whose README.md and dataset.json are copied to
            `dataset/` (what the model was trained on; the card reads them).
        sampling_steps: the bundled diffusion's default DDIM steps (None: as trained).
        sampling_guidance: the bundled diffusion's default guidance on the text (None: as
            trained).
        token_guidance: the bundled token generator's default guidance on the text
            (`GeneratorConfig.sampling_guidance`; None: as trained).
        output_smoothing: the bundled tokenizer's Gaussian filter on decoded motion, sigma in
            frames (`TokenizerModelConfig.output_smoothing`; None: as trained).
        contact_guidance: the bundled diffusion's default contact-guidance steps on the
            sampled residual (`NoiseScheduleConfig.sampling_contact_steps`; None: as trained).
        evaluations: `card.load_evaluation` results (`dcmotion evaluate --json` files) for the
            card's metrics (None: "not evaluated").
    Paths in the checkpoints' metadata become portable (`card.portable`): a bundled stage by
    its folder name, anything else by its last component; the hashes say which files they were.
    The folder is written beside `out` and renamed into place, so a failed bundle leaves
    nothing half-written.
    """
    from dcmotion.training.checkpoint import load_checkpoint

    unknown = set(stages) - set(STAGE_ORDER)
    if unknown or "tokenizer" not in stages:
        raise PipelineError(
            f"bundle: stages must include 'tokenizer' and be among "
            f"{STAGE_ORDER}, got {sorted(stages)}"
        )
    loaded = {name: load_checkpoint(stages[name]) for name in STAGE_ORDER if name in stages}
    return write_pipeline_folder(
        out,
        {name: (ckpt.state_dict, ckpt) for name, ckpt in loaded.items()},
        half=half,
        dataset_card=dataset_card,
        force=force,
        sampling_steps=sampling_steps,
        sampling_guidance=sampling_guidance,
        token_guidance=token_guidance,
        output_smoothing=output_smoothing,
        contact_guidance=contact_guidance,
        evaluations=evaluations,
    )


def write_pipeline_folder(
    out: str | Path,
    stages: dict[str, tuple[dict, object]],
    *,
    half: bool = False,
    dataset_card: str | Path | None = None,
    force: bool = False,
    sampling_steps: int | None = None,
    sampling_guidance: float | None = None,
    token_guidance: float | None = None,
    output_smoothing: float | None = None,
    contact_guidance: int | None = None,
    evaluations: list[dict] | None = None,
) -> Path:
    """Write a pipeline folder from stage name -> (weights, the `Checkpoint` they came from:
    its config, metadata and hash); `bundle_pipeline` has the arguments. `TextToMotion.
    save_pretrained` passes the weights of the loaded modules, `bundle_pipeline` those of the
    checkpoint files."""
    from dcmotion.io.files import atomic_dir
    from dcmotion.pipelines.card import (
        CARD_FILE,
        copy_dataset_card,
        model_card,
        portable,
        source_names,
    )
    from dcmotion.tokenizer.stage import matches_parent
    from dcmotion.training.checkpoint import load_checkpoint, save_checkpoint

    out = Path(out)
    unknown = set(stages) - set(STAGE_ORDER)
    if unknown or "tokenizer" not in stages:
        raise PipelineError(
            f"bundle: stages must include 'tokenizer' and be among "
            f"{STAGE_ORDER}, got {sorted(stages)}"
        )
    if output_smoothing is not None and output_smoothing < 0:
        raise PipelineError(f"bundle: output smoothing must be >= 0 frames, got {output_smoothing}")
    if out.exists() and not force:
        raise PipelineExistsError(f"{out}: already exists; pass --force to replace it")
    headers = {name: ckpt for name, (_, ckpt) in stages.items()}
    # the stages that read tokens must read the bundled tokenizer's (a refit decoder shares its
    # codes with earlier checkpoints); the length estimator reads only lengths
    tokenizer = headers["tokenizer"]
    for name in ("generator", "diffusion"):
        recorded = headers.get(name) and headers[name].meta.get("parents", {}).get("tokenizer")
        if recorded and not matches_parent(recorded, tokenizer):
            raise PipelineError(
                f"bundle: {headers[name].path} was trained with tokenizer "
                f"{recorded.get('path')} (sha256 {str(recorded.get('sha256'))[:12]}...), whose "
                f"codes {tokenizer.path} (sha256 {tokenizer.sha256[:12]}...) does not share; "
                "bundle the tokenizer it was trained with, or one refit from it"
            )
    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_dir(out) as tmp:
        new_sha: dict[str, str] = {}
        old_sha: dict[str, str] = {}
        entries = {}
        known = {}  # absolute source paths -> the stage's name in the bundle
        for name, header in headers.items():
            known.update(source_names(name, header.path))
        for name in _parents_first(headers):
            weights, ckpt = stages[name]
            old_sha[name] = ckpt.sha256
            state = {
                k: (v.half() if half and v.is_floating_point() else v) for k, v in weights.items()
            }
            parents = {}
            for pname, info in ckpt.meta.get("parents", {}).items():
                info = dict(info)
                if pname in new_sha and matches_parent(info, headers[pname]):
                    info = {  # the hash it was trained with is kept through re-bundling
                        "path": pname,
                        "sha256": new_sha[pname],
                        "source_sha256": info.get("source_sha256") or info.get("sha256"),
                    }
                parents[pname] = info
            meta = ckpt.meta
            config = meta["config"]
            if sampling_steps is not None and name == "diffusion":
                from dcmotion.diffusion.schedule import check_steps

                check_steps(sampling_steps, config["model"]["noise"]["num_train_timesteps"])
                config = json.loads(json.dumps(config))
                config["model"]["noise"]["sampling_steps"] = sampling_steps
            if sampling_guidance is not None and name == "diffusion":
                from dcmotion.diffusion.schedule import check_guidance

                check_guidance(sampling_guidance)
                config = json.loads(json.dumps(config))
                config["model"]["noise"]["sampling_guidance"] = float(sampling_guidance)
            if contact_guidance is not None and name == "diffusion":
                from dcmotion.diffusion.schedule import check_contact_steps

                if config["model"].get("target", "residual") != "residual":
                    raise PipelineError(
                        f"bundle: contact guidance {contact_guidance} refines a sampled "
                        f"residual; {ckpt.path} samples the {config['model']['target']}"
                    )
                check_contact_steps(contact_guidance)
                config = json.loads(json.dumps(config))
                config["model"]["noise"]["sampling_contact_steps"] = int(contact_guidance)
            if token_guidance is not None and name == "generator":
                from dcmotion.generators.transformer import check_sampling_guidance

                check_sampling_guidance(token_guidance)
                config = json.loads(json.dumps(config))
                config["model"]["sampling_guidance"] = float(token_guidance)
            if output_smoothing is not None and name == "tokenizer":
                config = json.loads(json.dumps(config))
                config["model"]["output_smoothing"] = float(output_smoothing)
            extra = {k: v for k, v in meta.get("extra", {}).items() if k != "source"}
            save_checkpoint(
                tmp / name,
                state,
                stage=meta["stage"],
                config=portable(config, known),
                kind=meta.get("kind"),
                step=meta.get("step", 0),
                epoch=meta.get("epoch", 0),
                metrics=meta.get("metrics"),
                extra={**portable(extra, known), "source_sha256": ckpt.sha256, "half": half},
                parents=portable(parents, known),
            )
            new_sha[name] = load_checkpoint(tmp / name).sha256
            entries[name] = {"path": name, "sha256": new_sha[name], "source_sha256": ckpt.sha256}
        if dataset_card is not None:
            copy_dataset_card(dataset_card, tmp / "dataset")
        spec = {
            "format": PIPELINE_FORMAT,
            "half": half,
            "sampling_steps": sampling_steps,
            "sampling_guidance": sampling_guidance,
            "token_guidance": token_guidance,
            "output_smoothing": output_smoothing,
            "contact_guidance": contact_guidance,
            "stages": {name: entries[name] for name in STAGE_ORDER if name in entries},
        }
        (tmp / PIPELINE_FILE).write_text(json.dumps(spec, indent=2) + "\n", encoding="utf-8")
        (tmp / CARD_FILE).write_text(model_card(tmp, evaluations) + "\n", encoding="utf-8")
    return out


def _parents_first(headers: dict) -> list[str]:
    """The stage names in `STAGE_ORDER`, moved so that every stage comes after the stages it
    records as parents (a diffusion names its length estimator): a copied checkpoint can then
    point its parents at the bundled copies and their new hashes."""
    order: list[str] = []
    pending = [s for s in STAGE_ORDER if s in headers]
    while pending:
        for name in pending:
            needs = set(headers[name].meta.get("parents", {})) & set(pending) - {name}
            if not needs:
                order.append(name)
                pending.remove(name)
                break
        else:  # a cycle cannot come from training; keep the plain order rather than loop
            order += pending
            break
    return order
