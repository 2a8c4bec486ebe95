"""A tiny stage (noisy linear regression with dropout) to test the training loop with."""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch.utils.data import Dataset

from dcmotion.training import TrainConfig


@dataclass
class ToyModelConfig:
    width: int = 8
    dropout: float = 0.2


@dataclass
class ToyConfig:
    model: ToyModelConfig = field(default_factory=ToyModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)


class ToyData(Dataset):
    def __init__(self, n: int = 64, seed: int = 0) -> None:
        g = torch.Generator().manual_seed(seed)
        self.x = torch.randn(n, 4, generator=g)
        self.y = self.x @ torch.tensor([1.0, -2.0, 0.5, 3.0]) + 0.1
        self.seed, self.epoch = seed, 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return len(self.x)

    def __getitem__(self, i: int):
        # per-item noise that depends only on (seed, epoch, index), like the real datasets
        g = torch.Generator().manual_seed(self.seed * 100_003 + self.epoch * 1009 + i)
        return self.x[i] + 0.01 * torch.randn(4, generator=g), self.y[i]


class ToyStage:
    name = "toy"
    best_metric = "val/mse"
    best_mode = "min"

    def __init__(self, config: ToyConfig) -> None:
        self.config = config

    def build_model(self):
        c = self.config.model
        return torch.nn.Sequential(
            torch.nn.Linear(4, c.width), torch.nn.Dropout(c.dropout), torch.nn.Linear(c.width, 1)
        )

    def train_dataset(self):
        return ToyData(64, seed=1)

    def val_dataset(self):
        return ToyData(16, seed=2)

    def collate(self, items):
        return torch.stack([x for x, _ in items]), torch.stack([y for _, y in items])

    def loss(self, model, batch):
        x, y = batch
        mse = torch.nn.functional.mse_loss(model(x).squeeze(-1), y)
        return mse, {"mse": float(mse.detach())}

    def validate(self, model, loader):
        errs = [torch.nn.functional.mse_loss(model(x).squeeze(-1), y) for x, y in loader]
        return {"val/mse": float(torch.stack(errs).mean())}

    def frames(self, batch):
        return len(batch[0])

    def on_fit_start(self, model, dist):
        pass

    def checkpoint_extra(self, model):
        return {"note": "toy"}

    def parents(self):
        return {}
