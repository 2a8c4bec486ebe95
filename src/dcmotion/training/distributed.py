"""Single-process and multi-process (torchrun / DDP) training set-up.

`torchrun --nproc_per_node N dcmotion train ...` sets RANK, WORLD_SIZE and LOCAL_RANK; then
every process joins one process group (NCCL on GPUs, gloo on CPUs), takes its own shard of each
epoch, and only rank 0 logs and writes checkpoints. Without those variables training runs in one
process and nothing here does anything.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import torch
import torch.distributed as dist

__all__ = [
    "DistInfo",
    "init_distributed",
    "shutdown_distributed",
    "epoch_indices",
    "barrier",
    "broadcast_object",
    "resolve_device",
]


@dataclass(frozen=True)
class DistInfo:
    rank: int
    world_size: int
    local_rank: int
    device: torch.device

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1


def resolve_device(preference: str, local_rank: int = 0) -> torch.device:
    """'auto' -> the local GPU when there is one, else the CPU; 'cpu', 'cuda', 'cuda:1' as given."""
    if preference == "auto":
        return (
            torch.device(f"cuda:{local_rank}") if torch.cuda.is_available() else torch.device("cpu")
        )
    device = torch.device(preference)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {preference!r} requested but CUDA is not available")
    if device.type == "cuda" and device.index is None:
        device = torch.device(f"cuda:{local_rank}")
    return device


def init_distributed(device: str = "auto") -> DistInfo:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    dev = resolve_device(device, local)
    if world > 1 and not dist.is_initialized():
        if dev.type == "cuda":
            torch.cuda.set_device(dev)
        dist.init_process_group(backend="nccl" if dev.type == "cuda" else "gloo")
    return DistInfo(rank=rank, world_size=world, local_rank=local, device=dev)


def shutdown_distributed() -> None:
    if dist.is_initialized():
        dist.destroy_process_group()


def barrier() -> None:
    if dist.is_initialized():
        dist.barrier()


def broadcast_object(obj, src: int = 0):
    if not dist.is_initialized():
        return obj
    box = [obj]
    dist.broadcast_object_list(box, src=src)
    return box[0]


def epoch_indices(
    num_items: int,
    epoch: int,
    seed: int,
    rank: int = 0,
    world_size: int = 1,
    batch_size: int = 1,
    shuffle: bool = True,
    lengths: np.ndarray | None = None,
    bucket_batches: int = 32,
) -> np.ndarray:
    """This rank's item indices for an epoch; consecutive `batch_size` runs are its batches.

    A permutation fixed by (seed, epoch) is cut into global batches of batch_size x world_size
    items (drop_last) and each rank takes its share of every global batch, so all ranks run the
    same number of full batches. With `lengths` (per item), items are first sorted by length
    inside pools of `bucket_batches` global batches and the batch order is shuffled again:
    batches of similar lengths pad less (about half the compute on variable-length clips) while
    every epoch still visits the items in a new random order.
    """
    rng = np.random.default_rng([seed, epoch])
    order = rng.permutation(num_items) if shuffle else np.arange(num_items)
    per_step = batch_size * world_size
    steps = num_items // per_step
    order = order[: steps * per_step]
    if lengths is not None and steps > 1:
        lengths = np.asarray(lengths)
        pool = per_step * max(1, bucket_batches)
        chunks = [order[i : i + pool] for i in range(0, len(order), pool)]
        order = np.concatenate([c[np.argsort(lengths[c], kind="stable")] for c in chunks])
        batches = order.reshape(steps, per_step)
        if shuffle:
            batches = batches[rng.permutation(steps)]
        order = batches.reshape(-1)
    batches = order.reshape(steps, world_size, batch_size)
    return batches[:, rank].reshape(-1)
