"""One checkpoint format for every stage: safetensors weights plus a self-describing JSON.

A checkpoint is a folder:

    model.safetensors     the model's state dict (float32; half precision allowed for bundles)
    model.json            format, stage, model kind, the full config, step/epoch, metrics,
                          extra stage data (normalizer, residual scale, ...), the parents it was
                          trained on (e.g. the tokenizer, by path and hash) and the sha256 of
                          model.safetensors
    train_state.*         (only in a run's `last/`) optimizer tensors + JSON with the step,
                          RNG states and best metric, so `--resume` continues exactly

A training run folder holds `last/` (written every `save_every` steps and at the end) and
`best/` (the best validation metric so far), plus `config.yaml`, `metrics.jsonl` and `tb/`.
Folders are written to a temporary sibling and renamed into place, so a killed run never leaves
a half-written checkpoint; a damaged one (truncated file, wrong hash) is detected at load.
"""

from __future__ import annotations

import hashlib
import json
import os
import random
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from dcmotion import __version__
from dcmotion.io.files import atomic_dir

__all__ = [
    "CheckpointError",
    "Checkpoint",
    "save_checkpoint",
    "load_checkpoint",
    "file_sha256",
    "save_train_state",
    "load_train_state",
    "restore_optimizer",
    "rng_state",
    "set_rng_state",
    "FORMAT",
    "recover_partial_writes",
]

FORMAT = "dcmotion-checkpoint"
FORMAT_VERSION = 1
WEIGHTS = "model.safetensors"
META = "model.json"
TRAIN_TENSORS = "train_state.safetensors"
TRAIN_META = "train_state.json"


class CheckpointError(ValueError):
    """A checkpoint that cannot be used: missing, damaged, or from another stage or config."""


@dataclass
class Checkpoint:
    """A loaded checkpoint: weights, its metadata, and where it came from."""

    path: Path
    state_dict: dict[str, torch.Tensor]
    meta: dict[str, Any]

    @property
    def stage(self) -> str:
        return self.meta["stage"]

    @property
    def config(self) -> dict:
        return self.meta["config"]

    @property
    def extra(self) -> dict:
        return self.meta.get("extra", {})

    @property
    def sha256(self) -> str:
        return self.meta["weights_sha256"]

    @property
    def step(self) -> int:
        return int(self.meta.get("step", 0))


def file_sha256(path: str | os.PathLike, chunk: int = 1 << 20) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(chunk):
            digest.update(block)
    return digest.hexdigest()


def recover_partial_writes(
    run_dir: str | os.PathLike,
    names: tuple[str, ...] = ("last", "best"),
) -> list[Path]:
    """Tidy what a run killed while writing a checkpoint leaves in `run_dir`: the hidden
    `.NAME.tmp-*` folders (an unfinished new checkpoint) are removed, and `.NAME.old-*` (the
    previous checkpoint, moved aside by `dcmotion.io.files.atomic_dir`) is moved back to NAME
    when the kill came between its two renames, or removed when NAME is in place. Returns the
    folders removed. Call it only when no other process writes to `run_dir` (a run's start)."""
    import shutil

    run_dir = Path(run_dir)
    removed = []
    if not run_dir.is_dir():
        return removed
    for name in names:
        olds = sorted(run_dir.glob(f".{name}.old-*"), key=lambda p: p.stat().st_mtime)
        dest = run_dir / name
        if olds and not dest.exists():
            os.replace(olds.pop(), dest)  # the newest previous checkpoint is the valid one
        for stale in olds + sorted(run_dir.glob(f".{name}.tmp-*")):
            shutil.rmtree(stale, ignore_errors=True)
            removed.append(stale)
    return removed


def save_checkpoint(
    dest: str | os.PathLike,
    state_dict: dict[str, torch.Tensor],
    *,
    stage: str,
    config: dict,
    kind: str | None = None,
    step: int = 0,
    epoch: int = 0,
    metrics: dict | None = None,
    extra: dict | None = None,
    parents: dict | None = None,
    train_state: tuple[dict[str, torch.Tensor], dict] | None = None,
) -> Path:
    """Write a checkpoint folder atomically; returns its path.

    Args:
        state_dict: tensors to save (made contiguous and moved to the CPU).
        config: the full resolved config (plain data).
        extra: JSON-able stage data (normalizer state, residual scale...).
        parents: other checkpoints this one depends on: {"tokenizer": {"path", "sha256"}}.
        train_state: (tensors, json) from `save_train_state`, for resuming.
    """
    dest = Path(dest)
    with atomic_dir(dest) as tmp:
        tensors = {k: v.detach().to("cpu").contiguous() for k, v in state_dict.items()}
        # no safetensors metadata: its key order is not stable between writes, and the file hash
        # must depend on the tensors alone (the JSON beside it says what the file is)
        save_file(tensors, str(tmp / WEIGHTS))
        meta = {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "dcmotion_version": __version__,
            "stage": stage,
            "kind": kind,
            "step": int(step),
            "epoch": int(epoch),
            "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "config": config,
            "metrics": metrics or {},
            "extra": extra or {},
            "parents": parents or {},
            "weights_sha256": file_sha256(tmp / WEIGHTS),
        }
        (tmp / META).write_text(json.dumps(meta, indent=2, default=_json_default) + "\n")
        if train_state is not None:
            t_tensors, t_meta = train_state
            save_file({k: v.contiguous() for k, v in t_tensors.items()}, str(tmp / TRAIN_TENSORS))
            t_meta = dict(t_meta, tensors_sha256=file_sha256(tmp / TRAIN_TENSORS))
            (tmp / TRAIN_META).write_text(json.dumps(t_meta, default=_json_default) + "\n")
    return dest


def _json_default(value):
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"not JSON-serialisable: {type(value).__name__}")


def _restore_hint(path: Path) -> str:
    return (
        f"restore {path} from its source (re-run training with --resume, or reinstall the "
        "package for a bundled model)"
    )


def load_checkpoint(
    path: str | os.PathLike,
    *,
    stage: str | None = None,
    map_location: str = "cpu",
    verify: bool = True,
    weights: bool = True,
) -> Checkpoint:
    """Read a checkpoint folder (or a run folder: its `best/`, else `last/`).

    `weights=False` reads the JSON alone (stage, config, parents, recorded hash): no hashing and
    no tensors (`state_dict` is empty), for deciding what to load before loading it.

    Raises CheckpointError naming the path when it is missing, damaged (unreadable JSON,
    truncated weights, hash mismatch) or of another stage than `stage`.
    """
    path = Path(path)
    if path.is_dir() and not (path / META).is_file():
        for sub in ("best", "last"):
            if (path / sub / META).is_file():
                path = path / sub
                break
    meta_path, weights_path = path / META, path / WEIGHTS
    if not meta_path.is_file() or not weights_path.is_file():
        raise CheckpointError(
            f"{path}: not a dcmotion checkpoint (expected {META} and {WEIGHTS}, or a run folder "
            "with best/ or last/)"
        )
    try:
        meta = json.loads(meta_path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise CheckpointError(
            f"{meta_path}: damaged checkpoint metadata ({exc}); {_restore_hint(path)}"
        ) from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise CheckpointError(f"{meta_path}: not a {FORMAT} file")
    if meta.get("format_version", 0) > FORMAT_VERSION:
        raise CheckpointError(
            f"{meta_path}: format version {meta.get('format_version')} is "
            f"newer than this dcmotion ({__version__}) reads; upgrade dcmotion"
        )
    if stage is not None and meta.get("stage") != stage:
        raise CheckpointError(
            f"{path}: a {meta.get('stage')!r} checkpoint, expected a {stage!r} checkpoint"
        )
    if not weights:
        return Checkpoint(path=path, state_dict={}, meta=meta)
    if verify:
        actual = file_sha256(weights_path)
        if actual != meta.get("weights_sha256"):
            raise CheckpointError(
                f"{weights_path}: damaged checkpoint (sha256 {actual[:12]}... does not match the "
                f"recorded {str(meta.get('weights_sha256'))[:12]}...); {_restore_hint(path)}"
            )
    try:
        state = load_file(str(weights_path), device=map_location)
    except Exception as exc:  # safetensors raises its own error types
        raise CheckpointError(
            f"{weights_path}: unreadable weights ({exc}); {_restore_hint(path)}"
        ) from None
    return Checkpoint(path=path, state_dict=state, meta=meta)


# --- training state (resume) ---------------------------------------------------------------------
def rng_state() -> tuple[dict[str, torch.Tensor], dict]:
    """Every global RNG state: torch (CPU and CUDA), numpy, Python."""
    tensors = {"rng.torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        for i, s in enumerate(torch.cuda.get_rng_state_all()):
            tensors[f"rng.cuda.{i}"] = s
    np_state = np.random.get_state()
    tensors["rng.numpy"] = torch.from_numpy(np_state[1].astype(np.int64))
    meta = {
        "numpy": [np_state[0], int(np_state[2]), int(np_state[3]), float(np_state[4])],
        "python": [random.getstate()[0], list(random.getstate()[1]), random.getstate()[2]],
    }
    return tensors, meta


def set_rng_state(tensors: dict[str, torch.Tensor], meta: dict) -> None:
    torch.set_rng_state(tensors["rng.torch"])
    if torch.cuda.is_available():
        states = [tensors[k] for k in sorted(tensors) if k.startswith("rng.cuda.")]
        if len(states) == torch.cuda.device_count():
            torch.cuda.set_rng_state_all(states)
    name, pos, has_gauss, cached = meta["numpy"]
    np.random.set_state(
        (name, tensors["rng.numpy"].numpy().astype(np.uint32), pos, has_gauss, cached)
    )
    version, internal, gauss = meta["python"]
    random.setstate((version, tuple(internal), gauss))


def save_train_state(
    optimizer: torch.optim.Optimizer, scheduler, info: dict
) -> tuple[dict[str, torch.Tensor], dict]:
    """Optimizer (+ scheduler) state and RNG states as (tensors, json) for `save_checkpoint`."""
    opt = optimizer.state_dict()
    tensors: dict[str, torch.Tensor] = {}
    state_meta: dict[str, dict] = {}
    for pid, pstate in opt["state"].items():
        state_meta[str(pid)] = {}
        for name, value in pstate.items():
            if isinstance(value, torch.Tensor):
                tensors[f"optim.{pid}.{name}"] = value.detach().to("cpu")
            else:
                state_meta[str(pid)][name] = value
    rng_tensors, rng_meta = rng_state()
    tensors.update(rng_tensors)
    meta = {
        "optimizer": {"param_groups": opt["param_groups"], "state": state_meta},
        "scheduler": scheduler.state_dict() if scheduler is not None else None,
        "rng": rng_meta,
        **info,
    }
    return tensors, meta


def load_train_state(path: str | os.PathLike) -> tuple[dict[str, torch.Tensor], dict]:
    path = Path(path)
    t_path, m_path = path / TRAIN_TENSORS, path / TRAIN_META
    if not t_path.is_file() or not m_path.is_file():
        raise CheckpointError(
            f"{path}: no training state to resume from (expected {TRAIN_TENSORS} and {TRAIN_META})"
        )
    try:
        meta = json.loads(m_path.read_text())
    except json.JSONDecodeError as exc:
        raise CheckpointError(f"{m_path}: damaged training state ({exc})") from None
    if file_sha256(t_path) != meta.get("tensors_sha256"):
        raise CheckpointError(f"{t_path}: damaged training state (hash mismatch)")
    return load_file(str(t_path)), meta


def restore_optimizer(optimizer: torch.optim.Optimizer, scheduler, tensors, meta) -> None:
    """Inverse of `save_train_state` for the optimizer, scheduler and RNGs."""
    opt_meta = meta["optimizer"]
    state = {}
    for pid, scalars in opt_meta["state"].items():
        entry = dict(scalars)
        prefix = f"optim.{pid}."
        for key, value in tensors.items():
            if key.startswith(prefix):
                entry[key[len(prefix) :]] = value
        state[int(pid)] = entry
    optimizer.load_state_dict({"state": state, "param_groups": opt_meta["param_groups"]})
    if scheduler is not None and meta.get("scheduler") is not None:
        scheduler.load_state_dict(meta["scheduler"])
    set_rng_state(tensors, meta["rng"])
