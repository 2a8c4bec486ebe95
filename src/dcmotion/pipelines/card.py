"""Model cards and portable metadata for pipeline folders (what `dcmotion bundle` writes).

A pipeline folder travels: it is shipped inside the package, copied to other machines, put on
a model hub. Two things make it fit for that:

- **No machine's paths.** Training records where its inputs lived (`/home/me/runs/tok/best`,
  the dataset folder). `portable` rewrites every absolute path in a checkpoint's metadata: a
  stage that is part of the folder becomes its folder name in it ("tokenizer"), anything else
  keeps its last component ("bandai-namco"); the sha256 hashes beside them say exactly which
  files were used. `absolute_paths` finds any that are left (a bundle's test scans every file).
- **A model card** (`model_card`), README.md in the folder, in the sections of Mitchell et al.,
  "Model Cards for Model Reporting" (FAT* 2019): what the model is, what it was trained on
  (the dataset card copied into `dataset/`) and for how long (each stage's steps and epochs,
  from its checkpoint), its licence (the dataset's: models trained on CC BY-NC data carry its
  terms), intended use, metrics with the command that produced them (from `dcmotion evaluate
  --json` files), and known limits.

Everything here reads and returns plain data (dicts, strings); the file writing is
`pipelines.folders.bundle_pipeline`'s.
"""

from __future__ import annotations

import json
import os
import re
import shlex
from collections.abc import Mapping
from pathlib import Path
from typing import Any

__all__ = [
    "portable",
    "absolute_paths",
    "model_card",
    "load_evaluation",
    "source_names",
    "copy_dataset_card",
    "CARD_FILE",
    "DATASET_CARD_FILES",
]

#: The model card's file name in a pipeline folder.
CARD_FILE = "README.md"

#: An absolute path inside text: POSIX (/a/b, two components at least, not part of a URL or a
#: relative path such as m/s), home-relative (~/a) or Windows (C:\a).
_ABSOLUTE = re.compile(
    r"(?<![\w.:/~\\-])/[\w.@+-]+(?:/[\w.@+-]+)+"
    r"|(?<![\w])~/[\w.@+-]+(?:/[\w.@+-]+)*"
    r"|\b[A-Za-z]:\\\\?[\w.@+-]+"
)

#: Validation numbers shown per stage in the card's training table.
MAX_VALIDATION_SHOWN = 3

#: What a stage is, for the card's first table (code names; docs/glossary.md maps them to the
#: paper's symbols).
STAGE_ROLES = {
    "tokenizer": "motion tokenizer: encoder, codebook (structural tokens) and decoder",
    "generator": "token generator: structural tokens from the text",
    "diffusion": "denoiser: draws the continuous residual (or latent) given the text and tokens",
    "length": "length estimator: a motion's duration from the text",
}


# -- portable metadata ------------------------------------------------------------------------
def _is_absolute(text: str) -> bool:
    return text.startswith(("/", "~")) or bool(re.match(r"[A-Za-z]:[\\/]", text))


def portable(value: Any, known: Mapping[str, str] | None = None) -> Any:
    """A copy of JSON-like `value` with every absolute path string made portable.

    known: resolved absolute path -> its name inside the bundle (e.g. a stage's source
        checkpoint folder and its run folder -> "tokenizer"). Any other absolute path keeps
        only its last component (the folder or file name).
    Strings that are not absolute paths, numbers and the structure are unchanged.
    """
    known = dict(known or {})
    if isinstance(value, Mapping):
        return {k: portable(v, known) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [portable(v, known) for v in value]
    if isinstance(value, str) and _is_absolute(value):
        try:
            resolved = str(Path(value).expanduser().resolve())
        except (OSError, RuntimeError):
            resolved = value
        for candidate in (value, resolved):
            if candidate in known:
                return known[candidate]
        return Path(value.replace("\\", "/")).name
    return value


def source_names(name: str, checkpoint: str | os.PathLike) -> dict[str, str]:
    """`portable`'s `known` entries for a stage bundled as `name`: its checkpoint folder and,
    for a run's best/ or last/, the run folder (training configs name runs) -> `name`."""
    path = Path(checkpoint).resolve()
    out = {str(path): name}
    if path.name in ("best", "last"):
        out[str(path.parent)] = name
    return out


#: The files of a dataset card (`dcmotion prepare` writes them into the dataset folder).
DATASET_CARD_FILES = ("README.md", "dataset.json")


def copy_dataset_card(dataset: str | os.PathLike, dest: str | os.PathLike) -> list[str]:
    """Copy a dataset folder's card (`DATASET_CARD_FILES` that exist) into `dest`, with the
    absolute paths in dataset.json made portable -> the names copied."""
    dataset, dest = Path(dataset), Path(dest)
    dest.mkdir(parents=True, exist_ok=True)
    copied = []
    for fname in DATASET_CARD_FILES:
        src = dataset / fname
        if not src.is_file():
            continue
        text = src.read_text(encoding="utf-8")
        if fname.endswith(".json"):
            text = json.dumps(portable(json.loads(text)), indent=2) + "\n"
        (dest / fname).write_text(text, encoding="utf-8")
        copied.append(fname)
    return copied


def absolute_paths(folder: str | os.PathLike) -> list[tuple[str, str]]:
    """(file relative to `folder`, the absolute path found) for every absolute path written in
    the folder's files: text files whole, `.safetensors` by their JSON header (the tensors are
    binary and would match by chance). An empty list for a portable folder."""
    folder = Path(folder)
    found = []
    for path in sorted(p for p in folder.rglob("*") if p.is_file()):
        data = path.read_bytes()
        if path.suffix == ".safetensors":
            size = int.from_bytes(data[:8], "little") if len(data) >= 8 else 0
            data = data[8 : 8 + size]
        text = data.decode("utf-8", errors="replace")
        found += [(str(path.relative_to(folder)), m) for m in _ABSOLUTE.findall(text)]
    return found


# -- evaluations --------------------------------------------------------------------------------
def load_evaluation(path: str | os.PathLike) -> dict:
    """A `dcmotion evaluate --json` file, checked to hold metric rows; ValueError naming the
    file and what was expected otherwise."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ValueError(f"{path}: no such evaluation file") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: not a readable JSON file ({exc})") from None
    if not isinstance(data, dict) or not (
        isinstance(data.get("rows"), dict) or isinstance(data.get("reconstruction"), dict)
    ):
        raise ValueError(
            f"{path}: not a `dcmotion evaluate --json` file (expected an object "
            'with "rows" or "reconstruction")'
        )
    return {**data, "file": path.name}


def _command(evaluation: dict) -> str:
    """The command that produced an evaluation: recorded by `dcmotion evaluate`, else rebuilt
    from its protocol (the recorded settings are the ones that matter for the numbers)."""
    recorded = evaluation.get("command")
    if isinstance(recorded, list):
        return shlex.join(["dcmotion", *map(str, portable(recorded))])
    protocol = evaluation.get("protocol", {})
    parts = ["dcmotion", "evaluate", "--data", Path(str(protocol.get("data", "DIR"))).name]
    for key, flag in (("split", "--split"), ("replications", "--replications")):
        if key in protocol:
            parts += [flag, str(protocol[key])]
    return shlex.join(parts) + f"  (settings from {evaluation['file']}'s protocol)"


def _cell(metric: Any) -> str:
    if isinstance(metric, Mapping) and "mean" in metric:
        ci = metric.get("ci95")
        return f"{metric['mean']:.3f}" + (f"±{ci:.3f}" if isinstance(ci, int | float) else "")
    if isinstance(metric, int | float):
        return f"{metric:.3f}"
    return "-"


def _metrics_section(evaluations: list[dict]) -> list[str]:
    from dcmotion.evaluation.t2m import METRICS, PHYSICAL

    if not evaluations:
        return [
            "Not evaluated: no evaluation was given when this folder was bundled "
            "(`dcmotion evaluate --model DIR --data DATA --json eval.json`, then "
            "`dcmotion bundle ... --metrics eval.json`)."
        ]
    lines: list[str] = []
    for ev in evaluations:
        protocol = ev.get("protocol", {})
        lines += [f"`{_command(ev)}`", ""]
        facts = [f"evaluator: {portable(ev.get('evaluator', 'unknown'))}"]
        if "split" in protocol:
            facts.append(f"split {protocol['split']}")
        if "replications" in protocol:
            facts.append(f"{protocol['replications']} replications, mean ± 95% CI")
        lines += ["; ".join(facts) + ".", ""]
        if "rows" in ev:
            # the protocol's table, then the physical-plausibility one (as `evaluate` prints)
            for titles in ({k: v[0] for k, v in METRICS.items()}, {k: k for k in PHYSICAL}):
                keys = [k for k in titles if any(k in row for row in ev["rows"].values())]
                if not keys:
                    continue
                lines.append("| row | " + " | ".join(titles[k] for k in keys) + " |")
                lines.append("| --- |" + " --- |" * len(keys))
                for name, row in ev["rows"].items():
                    lines.append(
                        f"| {name} | " + " | ".join(_cell(row.get(k)) for k in keys) + " |"
                    )
                lines.append("")
            lines.pop()
        else:
            recon = ev["reconstruction"]
            lines.append("| metric | value |")
            lines.append("| --- | --- |")
            lines += [f"| {k} | {_cell(v)} |" for k, v in recon.items()]
        lines.append("")
    return lines[:-1]


# -- the card -----------------------------------------------------------------------------------
def _read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError):
        return {}


def _seconds(frames: float, fps: float) -> str:
    return f"{frames / fps:.1f} s"


def model_card(folder: str | os.PathLike, evaluations: list[dict] | None = None) -> str:
    """The README.md text for the pipeline folder `folder` (its pipeline.json, each stage's
    model.json and the dataset card in dataset/ are read; nothing is written).

    evaluations: `load_evaluation` results to report (None or empty: "not evaluated").
    """
    folder = Path(folder)
    spec = _read_json(folder / "pipeline.json")
    stages = spec.get("stages", {})
    metas = {
        name: _read_json(folder / entry["path"] / "model.json") for name, entry in stages.items()
    }
    dataset = _read_json(folder / "dataset" / "dataset.json")
    fps = float(dataset.get("fps", 20))
    licence = dataset.get("license")
    data_name = dataset.get("name", "an unrecorded dataset")

    lines = ["# dcmotion text-to-motion model", ""]
    lines += [
        "A DC-Motion pipeline (`dcmotion.pipelines.TextToMotion`): a sentence in, a 22-joint "
        "skeleton motion out, as HumanML3D features (T, 263) and joint positions (T, 22, 3) "
        "in metres, Y up" + (f", {dataset['fps']:g} fps" if "fps" in dataset else "") + ".",
        "",
        '    dcmotion generate "a person walks forward and turns left." --model THIS_FOLDER',
        "",
    ]
    lines += ["| stage | what it does | kind | weights sha256 |", "| --- | --- | --- | --- |"]
    for name, entry in stages.items():
        meta = metas[name]
        kind = meta.get("kind") or meta.get("extra", {}).get("kind") or meta.get("stage", "")
        lines.append(
            f"| {name} | {STAGE_ROLES.get(name, '')} | {kind} | "
            f"`{str(entry.get('sha256', ''))[:16]}…` |"
        )
    storage = "float16 (cast to float32 when loaded)" if spec.get("half") else "float32"
    defaults = [f"weights stored as {storage}"]
    for key, what in (
        ("token_guidance", "token guidance on the text"),
        ("sampling_steps", "DDIM steps"),
        ("sampling_guidance", "the diffusion's guidance on the text"),
        ("output_smoothing", "output smoothing (sigma, frames)"),
        ("contact_guidance", "contact-guidance steps"),
    ):
        if spec.get(key) is not None:
            defaults.append(f"{what} {spec[key]:g}")
    lines += ["", "Bundled settings: " + "; ".join(defaults) + ".", ""]

    # -- training data and duration
    lines += ["## Training data", ""]
    if dataset:
        lines.append(
            f"**{data_name}**"
            + (f", from {dataset['source']}" if "source" in dataset else "")
            + "."
        )
        facts = []
        if "clips" in dataset:
            facts.append(f"{dataset['clips']} clips")
        if "hours" in dataset:
            facts.append(f"{dataset['hours']:g} h of motion")
        if "captions_per_clip" in dataset:
            facts.append(f"{dataset['captions_per_clip']} captions per clip")
        if "splits" in dataset:
            facts.append("splits " + ", ".join(f"{k} {v}" for k, v in dataset["splits"].items()))
        if facts:
            lines += ["", "; ".join(facts) + "."]
        lines += ["", "The full dataset card is `dataset/README.md` (and `dataset/dataset.json`)."]
    else:
        lines.append(
            "No dataset card was bundled (the tokenizer's checkpoint names no dataset "
            "folder that was found)."
        )
    lines += [
        "",
        "## Training",
        "",
        "Each stage's checkpoint is the one kept by its run (best validation, or last); "
        "steps are optimiser steps.",
        "",
        "| stage | checkpoint step | epoch | steps configured | batch | learning rate | "
        "validation at that step |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for name in stages:
        meta = metas[name]
        train = meta.get("config", {}).get("train", {})
        metrics = meta.get("metrics") or {}
        # the first few validation numbers (the checkpoint's model.json has them all)
        shown = ", ".join(
            f"{k.removeprefix('val/')} {v:.3g}"
            for k, v in list(metrics.items())[:MAX_VALIDATION_SHOWN]
            if isinstance(v, int | float)
        )
        lines.append(
            f"| {name} | {meta.get('step', '?')} | {meta.get('epoch', '?')} | "
            f"{train.get('max_steps', '?')} | {train.get('batch_size', '?')} | "
            f"{train.get('lr', '?')} | {shown or '-'} |"
        )
    for name in stages:
        lineage = metas[name].get("extra", {}).get("codes_sha256")
        if lineage:  # a refit decoder (`refit_decoder`): its run trained the decoder alone
            lines.append(
                f"\nThe {name}'s run trained its decoder alone, from a trained tokenizer whose "
                f"encoder and codebook it keeps (weights sha256 `{lineage[-1][:16]}…`)."
            )

    # -- licence and use
    lines += ["", "## Licence", ""]
    if licence:
        lines.append(
            f"**{licence}**, the licence of the training data"
            + (f": {dataset['license_note']}" if dataset.get("license_note") else ".")
            + " The dcmotion code itself is Apache-2.0; the weights in this folder are "
            "not."
        )
    else:
        lines.append(
            "Not recorded: the dataset card gives no licence. Check the training "
            "data's terms before sharing this model."
        )
    lines += [
        "",
        "## Intended use",
        "",
        "- Research on text-to-motion generation, and reproducing or extending the "
        "DC-Motion method on this data.",
        "- Sketching character motion for animation from short English sentences "
        "(the files `dcmotion generate` writes: BVH, `.npy`, GIF, ...), within the "
        "licence" + (f" ({licence})" if licence else "") + ".",
        "- Not for: commercial use where the licence forbids it; judging a real person's "
        "movement, health or identity; anything safety-critical. Metrics on this data are "
        "not comparable with published HumanML3D numbers.",
    ]

    # -- metrics
    lines += ["", "## Metrics", ""] + _metrics_section(list(evaluations or []))

    # -- limits
    lines += ["", "## Known limits", ""]
    limits = []
    lengths = _length_range(metas)
    if lengths is not None:
        lo, hi = lengths
        limits.append(
            f"Durations from {_seconds(lo, fps)} to {_seconds(hi, fps)} ({lo} to {hi} "
            "frames); longer motions need `dcmotion edit` sequences."
        )
    contents = dataset.get("per_content", {})
    if contents:
        limits.append(
            f"It knows only what its data shows: {len(contents)} actions ("
            + ", ".join(sorted(contents))
            + ")"
            + (
                f" in {len(dataset.get('per_style', {}))} styles"
                if dataset.get("per_style")
                else ""
            )
            + "; a sentence about anything else still gets motion of these kinds."
        )
    if dataset.get("captions_per_clip"):
        limits.append(
            "Its captions were generated from the data's labels, so its vocabulary is "
            "small; paraphrases far from those captions are understood less well."
        )
    unseen = dataset.get("test_unseen_combinations") or []
    if unseen:
        limits.append(
            "Held out of training (the `test_unseen` split): "
            + ", ".join(" + ".join(c) for c in unseen)
            + "; such combinations test generalisation beyond what it saw."
        )
    limits.append(
        "One body: the 22-joint HumanML3D (t2m) skeleton, no fingers or face; no "
        "contact with objects or other people."
    )
    if spec.get("half"):
        limits.append(
            "Weights stored in float16: samples differ slightly from the float32 "
            "checkpoints they came from (same seed, same settings)."
        )
    lines += [f"- {item}" for item in limits]
    lines += [
        "",
        "## Files",
        "",
        "`pipeline.json` names each stage's folder and its weights' sha256 (checked when "
        "the folder loads) and the sha256 of the checkpoint each was copied from "
        "(`source_sha256`); each `STAGE/model.json` holds the stage's full training "
        "configuration. Paths outside this folder are recorded by their last component "
        "only.",
        "",
    ]
    # paths inside free text (an evaluator named by its folder, a recorded command) as well
    return _ABSOLUTE.sub(lambda m: Path(m.group().replace("\\", "/")).name, "\n".join(lines))


def _length_range(metas: dict[str, dict]) -> tuple[int, int] | None:
    """(min, max) frames every generating stage accepts, from their model configs (the
    runtime check is `TextToMotion.length_range`)."""
    configs = [
        metas[n].get("config", {}).get("model", {})
        for n in ("generator", "diffusion")
        if n in metas
    ]
    configs = [c for c in configs if "unit_length" in c and "max_length_units" in c]
    if not configs:
        return None
    lo = max(c.get("min_length_units", 1) * c["unit_length"] for c in configs)
    hi = min(c["max_length_units"] * c["unit_length"] for c in configs)
    tok = metas.get("tokenizer", {}).get("config", {}).get("model", {})
    if "max_len" in tok:
        hi = min(hi, tok["max_len"])
    return lo, hi
