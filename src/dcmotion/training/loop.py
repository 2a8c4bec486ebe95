"""The one training loop every stage uses.

A stage (tokenizer, generator, diffusion, length estimator, evaluator) supplies only what is
its own: how to build the model, the datasets, the loss of a batch, the validation metrics and
any data it wants saved in the checkpoint (`Stage`). The loop owns everything else: seeding,
AdamW with warm-up, gradient clipping, the epoch order (a permutation of (seed, epoch), sharded
across DDP ranks), the progress bar with loss and throughput, metrics as JSON lines and
TensorBoard, validation with best-checkpoint selection, atomic `last/` checkpoints every
`save_every` steps, and `resume`, which restores weights, optimizer, scheduler, RNG states and
the position in the epoch so that a killed run continues exactly where it stopped.
"""

from __future__ import annotations

import json
import math
import random
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Protocol

import numpy as np
import torch
import yaml
from torch.utils.data import DataLoader, Dataset, Subset

from dcmotion.training.checkpoint import (
    CheckpointError,
    load_checkpoint,
    load_train_state,
    recover_partial_writes,
    restore_optimizer,
    save_checkpoint,
    save_train_state,
)
from dcmotion.training.config import ConfigError, from_dict, to_dict
from dcmotion.training.distributed import (
    DistInfo,
    barrier,
    broadcast_object,
    epoch_indices,
    init_distributed,
)

__all__ = ["TrainConfig", "Stage", "fit", "RunResult", "RESUME_MAY_CHANGE"]

#: Config keys that may differ when resuming (they do not change what is being trained).
RESUME_MAY_CHANGE = {
    "train.max_steps",
    "train.log_every",
    "train.val_every",
    "train.save_every",
    "train.num_workers",
    "train.device",
    "train.progress",
    "data.dir",  # the same data may have moved; its shape is checked when the weights load
}


@dataclass
class TrainConfig:
    """Optimisation settings shared by every stage (one `train:` section per preset)."""

    max_steps: int = 1000
    batch_size: int = 64
    lr: float = 1e-4
    weight_decay: float = 0.0
    betas: tuple[float, float] = (0.9, 0.99)
    warmup_steps: int = 0
    lr_schedule: Literal["constant", "cosine"] = "constant"
    grad_clip: float | None = 1.0
    log_every: int = 25
    val_every: int = 250
    save_every: int = 250
    seed: int = 0
    bucket_by_length: bool = True  # batches of similar lengths (when the dataset has lengths)
    num_workers: int = 0
    device: str = "auto"
    progress: bool = True

    def validate(self) -> None:
        for name in ("max_steps", "batch_size", "log_every", "val_every", "save_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be at least 1, got {getattr(self, name)}")
        if not self.lr > 0:
            raise ValueError(f"lr must be positive, got {self.lr}")
        if self.warmup_steps < 0 or self.num_workers < 0:
            raise ValueError("warmup_steps and num_workers must be non-negative")
        if self.grad_clip is not None and not self.grad_clip > 0:
            raise ValueError(f"grad_clip must be positive or null, got {self.grad_clip}")


class Stage(Protocol):
    """What a stage gives the loop. `batch` is whatever `collate` returns."""

    name: str
    best_metric: str  # a key of `validate`'s result, e.g. "val/mpjpe_mm"
    best_mode: Literal["min", "max"]

    def build_model(self) -> torch.nn.Module: ...
    def train_dataset(self) -> Dataset: ...
    def val_dataset(self) -> Dataset | None: ...
    def collate(self, items: list) -> Any: ...
    def loss(self, model: torch.nn.Module, batch: Any) -> tuple[torch.Tensor, dict[str, float]]: ...
    def validate(self, model: torch.nn.Module, loader: Iterable) -> dict[str, float]: ...
    def frames(self, batch: Any) -> int: ...
    def on_fit_start(self, model: torch.nn.Module, dist: DistInfo) -> None: ...
    def checkpoint_extra(self, model: torch.nn.Module) -> dict: ...
    def parents(self) -> dict: ...


@dataclass
class RunResult:
    run_dir: Path
    step: int
    best: float | None
    last_metrics: dict = field(default_factory=dict)


def _flatten(data: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in data.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flatten(v, key + "."))
        else:
            out[key] = v
    return out


def _check_resume_config(saved: dict, current: dict, where: Path) -> None:
    a, b = _flatten(saved), _flatten(current)
    differ = sorted(
        k for k in set(a) | set(b) if a.get(k) != b.get(k) and k not in RESUME_MAY_CHANGE
    )
    if differ:
        detail = ", ".join(f"{k}: {a.get(k)!r} -> {b.get(k)!r}" for k in differ[:6])
        raise CheckpointError(
            f"{where}: cannot resume, the checkpoint was trained with another configuration "
            f"({detail}); use a new --out folder or the original settings"
        )


def _lr_lambda(cfg: TrainConfig) -> Callable[[int], float]:
    def factor(step: int) -> float:
        if cfg.warmup_steps and step < cfg.warmup_steps:
            return (step + 1) / cfg.warmup_steps
        if cfg.lr_schedule == "cosine":
            span = max(1, cfg.max_steps - cfg.warmup_steps)
            progress = min(1.0, (step - cfg.warmup_steps) / span)
            return 0.5 * (1 + math.cos(math.pi * progress))
        return 1.0

    return factor


def _seed_all(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


class _Logger:
    """JSON lines + TensorBoard on rank 0; silent elsewhere."""

    def __init__(self, run_dir: Path, enabled: bool) -> None:
        self.enabled = enabled
        self.tb = None
        if enabled:
            self.jsonl = open(run_dir / "metrics.jsonl", "a", encoding="utf-8")
            try:
                from torch.utils.tensorboard import SummaryWriter

                self.tb = SummaryWriter(str(run_dir / "tb"))
            except ImportError:  # tensorboard is optional for the loop itself
                self.tb = None

    def log(self, step: int, epoch: int, metrics: dict[str, float]) -> None:
        if not self.enabled:
            return
        record = {"step": step, "epoch": epoch, "time": round(time.time(), 3), **metrics}
        self.jsonl.write(json.dumps(record) + "\n")
        self.jsonl.flush()
        if self.tb is not None:
            for k, v in metrics.items():
                if isinstance(v, int | float) and math.isfinite(v):
                    self.tb.add_scalar(k, v, step)

    def close(self) -> None:
        if self.enabled:
            self.jsonl.close()
            if self.tb is not None:
                self.tb.close()


def fit(
    stage: Stage,
    config,
    run_dir: str | Path,
    *,
    resume: bool = False,
    stop_after: int | None = None,
) -> RunResult:
    """Train `stage` with `config` (a dataclass with a `train: TrainConfig` section) into
    `run_dir`.

    Args:
        resume: continue from `run_dir/last` (weights, optimizer, RNGs, epoch position).
        stop_after: stop after this many optimizer steps in this call (tests simulate a killed
            run with it); the last checkpoint is whatever `save_every` wrote.
    """
    cfg: TrainConfig = config.train
    run_dir = Path(run_dir)
    dist = init_distributed(cfg.device)
    main = dist.is_main
    if main:
        if run_dir.exists() and not run_dir.is_dir():
            raise NotADirectoryError(f"{run_dir}: run folder is a file, expected a directory")
        # a kill during a checkpoint write leaves hidden .last.tmp-* / .last.old-* folders
        recover_partial_writes(run_dir)
        if not resume and (run_dir / "last").exists():
            raise CheckpointError(
                f"{run_dir}: already holds a run (last/); pass --resume to continue it or choose "
                "another --out"
            )
        run_dir.mkdir(parents=True, exist_ok=True)
    barrier()
    config_data = to_dict(config)

    _seed_all(cfg.seed)  # same initial weights on every rank
    model = stage.build_model().to(dist.device)
    optimizer = torch.optim.AdamW(
        model.parameters(), lr=cfg.lr, betas=tuple(cfg.betas), weight_decay=cfg.weight_decay
    )
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, _lr_lambda(cfg))
    step, epoch, batch_in_epoch, best = 0, 0, 0, None
    train_ds = stage.train_dataset()
    if resume:
        ckpt = load_checkpoint(run_dir / "last", stage=stage.name)
        saved = ckpt.config
        try:  # settings added since the checkpoint was written take their defaults
            saved = to_dict(from_dict(type(config), saved, where=str(ckpt.path)))
        except ConfigError:
            pass  # a removed or retyped key: compare as saved (and refuse)
        _check_resume_config(saved, config_data, ckpt.path)
        try:
            model.load_state_dict({k: v.to(dist.device) for k, v in ckpt.state_dict.items()})
        except RuntimeError as exc:
            raise CheckpointError(
                f"{ckpt.path}: its weights do not fit this model and data ({str(exc)[:300]}); "
                "was it trained on data with another feature size?"
            ) from None
        tensors, meta = load_train_state(ckpt.path)
        restore_optimizer(optimizer, scheduler, tensors, meta)
        step, epoch, batch_in_epoch = meta["step"], meta["epoch"], meta["batch_in_epoch"]
        best = meta.get("best")
    else:
        stage.on_fit_start(model, dist)
        if main:
            (run_dir / "config.yaml").write_text(yaml.safe_dump(config_data, sort_keys=False))
        # different dropout / noise streams per rank after the common initialisation
        _seed_all(cfg.seed + 1_000_003 * dist.rank)

    core = model
    if dist.distributed:
        ddp_kwargs = {"device_ids": [dist.device.index]} if dist.device.type == "cuda" else {}
        model = torch.nn.parallel.DistributedDataParallel(model, **ddp_kwargs)

    val_ds = stage.val_dataset() if main else None
    logger = _Logger(run_dir, main)
    bar = None
    if main and cfg.progress:
        from tqdm import tqdm

        bar = tqdm(
            total=cfg.max_steps, initial=step, desc=stage.name, unit="step", dynamic_ncols=True
        )
    frames_seen, clock = 0, time.perf_counter()
    steps_here = 0
    last_metrics: dict = {}

    def save(dest: str, metrics: dict, with_state: bool) -> None:
        extra = stage.checkpoint_extra(core)
        train_state = None
        if with_state:
            train_state = save_train_state(
                optimizer,
                scheduler,
                {"step": step, "epoch": epoch, "batch_in_epoch": batch_in_epoch, "best": best},
            )
        save_checkpoint(
            run_dir / dest,
            core.state_dict(),
            stage=stage.name,
            config=config_data,
            kind=getattr(core, "kind", None),
            step=step,
            epoch=epoch,
            metrics=metrics,
            extra=extra,
            parents=stage.parents(),
            train_state=train_state,
        )

    def run_validation() -> dict:
        nonlocal best
        metrics = {}
        if main and val_ds is not None and len(val_ds) > 0:
            loader = DataLoader(
                val_ds,
                batch_size=cfg.batch_size,
                shuffle=False,
                collate_fn=stage.collate,
                num_workers=cfg.num_workers,
                generator=torch.Generator().manual_seed(cfg.seed),
            )
            core.eval()
            with torch.no_grad():
                metrics = stage.validate(core, loader)
            core.train()
            value = metrics.get(stage.best_metric)
            if value is not None and math.isfinite(value):
                better = best is None or (
                    value < best if stage.best_mode == "min" else value > best
                )
                if better:
                    best = value
                    save("best", metrics, with_state=False)
            logger.log(step, epoch, metrics)
        return broadcast_object(metrics)

    try:
        model.train()
        while step < cfg.max_steps:
            if hasattr(train_ds, "set_epoch"):
                train_ds.set_epoch(epoch)
            lengths = getattr(train_ds, "lengths", None) if cfg.bucket_by_length else None
            indices = epoch_indices(
                len(train_ds),
                epoch,
                cfg.seed,
                dist.rank,
                dist.world_size,
                cfg.batch_size,
                lengths=lengths,
            )
            if len(indices) < cfg.batch_size:
                raise ValueError(
                    f"{stage.name}: the training set has {len(train_ds)} items, fewer than one "
                    f"batch of {cfg.batch_size} per process ({dist.world_size} processes)"
                )
            indices = indices[batch_in_epoch * cfg.batch_size :]
            # its own generator: creating a loader must not draw from the global RNG, or a
            # resumed run (which creates one mid-epoch) would diverge from an unbroken one
            loader = DataLoader(
                Subset(train_ds, indices.tolist()),
                batch_size=cfg.batch_size,
                shuffle=False,
                drop_last=True,
                collate_fn=stage.collate,
                num_workers=cfg.num_workers,
                generator=torch.Generator().manual_seed(cfg.seed + epoch),
            )
            for batch in loader:
                loss, metrics = stage.loss(model, batch)
                if not torch.isfinite(loss):
                    raise FloatingPointError(
                        f"{stage.name}: loss is {loss.item()} at step {step}; lower train.lr or "
                        "check the data"
                    )
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                grad_norm = None
                if cfg.grad_clip is not None:
                    grad_norm = float(
                        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
                    )
                optimizer.step()
                scheduler.step()
                step += 1
                steps_here += 1
                batch_in_epoch += 1
                frames_seen += stage.frames(batch)

                if main and (step % cfg.log_every == 0 or step == cfg.max_steps):
                    elapsed = max(time.perf_counter() - clock, 1e-9)
                    fps = frames_seen * dist.world_size / elapsed
                    record = {
                        "train/loss": float(loss.detach()),
                        "train/lr": scheduler.get_last_lr()[0],
                        "train/frames_per_s": fps,
                        **{f"train/{k}": float(v) for k, v in metrics.items()},
                    }
                    if grad_norm is not None:
                        record["train/grad_norm"] = grad_norm
                    logger.log(step, epoch, record)
                    last_metrics = record
                    frames_seen, clock = 0, time.perf_counter()
                    if bar is not None:
                        bar.set_postfix(loss=f"{float(loss.detach()):.4f}", fps=f"{fps:,.0f}")
                if bar is not None:
                    bar.update(1)
                if step % cfg.val_every == 0 and step < cfg.max_steps:
                    last_metrics = {**last_metrics, **run_validation()}
                if step % cfg.save_every == 0 and step < cfg.max_steps:
                    if main:
                        save("last", last_metrics, with_state=True)
                    barrier()
                if step >= cfg.max_steps or (stop_after is not None and steps_here >= stop_after):
                    break
            else:
                epoch += 1
                batch_in_epoch = 0
                continue
            if step >= cfg.max_steps or (stop_after is not None and steps_here >= stop_after):
                break
        if step >= cfg.max_steps:
            last_metrics = {**last_metrics, **run_validation()}
            if main:
                save("last", last_metrics, with_state=True)
            barrier()
    finally:
        if bar is not None:
            bar.close()
        logger.close()
    return RunResult(run_dir=run_dir, step=step, best=best, last_metrics=last_metrics)
