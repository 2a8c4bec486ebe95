"""The shared training framework: configs, checkpoints, the loop, resume, DDP."""

import json
import os
from dataclasses import dataclass, field
from typing import Literal

import pytest
import torch
import torch.multiprocessing as mp

from dcmotion.training import (
    CheckpointError,
    ConfigError,
    TrainConfig,
    fit,
    from_dict,
    load_checkpoint,
    load_config,
    save_checkpoint,
    to_dict,
)
from dcmotion.training.config import apply_overrides
from tests.conftest import free_port
from tests.toy_stage import ToyConfig, ToyStage


# --- configs -------------------------------------------------------------------------------------
@dataclass
class Inner:
    size: int = 4
    mode: Literal["a", "b"] = "a"
    scale: float = 1.0
    dims: tuple[int, int] = (1, 2)
    note: str | None = None


@dataclass
class Outer:
    inner: Inner = field(default_factory=Inner)
    flag: bool = False


def test_config_round_trip_and_defaults():
    cfg = from_dict(Outer, {"inner": {"size": 8, "scale": 2, "dims": [3, 4]}, "flag": True})
    assert cfg.inner.size == 8 and cfg.inner.scale == 2.0 and cfg.inner.dims == (3, 4)
    assert isinstance(cfg.inner.scale, float) and cfg.flag is True
    assert from_dict(Outer, to_dict(cfg)) == cfg


@pytest.mark.parametrize(
    "data, message",
    [
        ({"inner": {"szie": 8}}, r"unknown key \['szie'\].*size"),
        ({"inner": {"size": "8"}}, r"inner\.size: expected an integer"),
        ({"inner": {"size": 2.5}}, r"inner\.size: expected an integer"),
        ({"inner": {"mode": "c"}}, r"inner\.mode: expected one of \['a', 'b'\]"),
        ({"inner": {"dims": [1]}}, r"inner\.dims: expected 2 values"),
        ({"flag": "yes"}, r"flag: expected true or false"),
        ({"inner": 3}, r"inner: expected a mapping"),
    ],
)
def test_config_rejects_unknown_keys_and_wrong_types(data, message):
    with pytest.raises(ConfigError, match=message):
        from_dict(Outer, data, where="my.yaml")


def test_overrides():
    data = apply_overrides(
        {"inner": {"size": 4}},
        ["inner.size=16", "inner.scale=2e-4", "flag=true", "inner.note=hello"],
    )
    cfg = from_dict(Outer, data)
    assert (cfg.inner.size, cfg.inner.scale, cfg.flag, cfg.inner.note) == (16, 2e-4, True, "hello")
    with pytest.raises(ConfigError, match="key=value"):
        apply_overrides({}, ["inner.size"])
    with pytest.raises(ConfigError, match="unknown key"):
        from_dict(Outer, apply_overrides({}, ["inner.nope=1"]))


def test_train_config_validation():
    with pytest.raises(ConfigError, match="batch_size must be at least 1"):
        from_dict(TrainConfig, {"batch_size": 0})
    with pytest.raises(ConfigError, match="lr must be positive"):
        from_dict(TrainConfig, {"lr": -1})


def test_load_config_from_file_and_missing_preset(tmp_path):
    path = tmp_path / "toy.yaml"
    path.write_text("model:\n  width: 3\ntrain:\n  lr: 1e-3\n  max_steps: 5\n")
    cfg = load_config(ToyConfig, "toy", path, ["train.batch_size=4"])
    assert cfg.model.width == 3 and cfg.train.lr == 1e-3 and cfg.train.batch_size == 4
    with pytest.raises(ConfigError, match="no such config file or toy preset"):
        load_config(ToyConfig, "toy", "nonexistent")


# --- checkpoints ---------------------------------------------------------------------------------
def _ckpt(tmp_path):
    state = {"w": torch.arange(6.0).reshape(2, 3), "b": torch.zeros(2)}
    return save_checkpoint(
        tmp_path / "ck", state, stage="toy", config={"a": 1}, extra={"scale": 2.5}
    )


def test_checkpoint_round_trip(tmp_path):
    path = _ckpt(tmp_path)
    ck = load_checkpoint(path, stage="toy")
    assert torch.equal(ck.state_dict["w"], torch.arange(6.0).reshape(2, 3))
    assert ck.extra == {"scale": 2.5} and ck.config == {"a": 1} and len(ck.sha256) == 64
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temp folders


def test_checkpoint_damage_is_detected(tmp_path):
    path = _ckpt(tmp_path)
    weights = path / "model.safetensors"
    data = bytearray(weights.read_bytes())
    data[-1] ^= 0xFF
    weights.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="damaged checkpoint.*restore"):
        load_checkpoint(path)
    weights.write_bytes(bytes(data[: len(data) // 2]))
    with pytest.raises(CheckpointError, match="damaged"):
        load_checkpoint(path)
    (path / "model.json").write_text("{trunc")
    with pytest.raises(CheckpointError, match="damaged checkpoint metadata"):
        load_checkpoint(path)


def test_checkpoint_wrong_stage_and_missing(tmp_path):
    path = _ckpt(tmp_path)
    with pytest.raises(CheckpointError, match="a 'toy' checkpoint, expected a 'tokenizer'"):
        load_checkpoint(path, stage="tokenizer")
    with pytest.raises(CheckpointError, match="not a dcmotion checkpoint"):
        load_checkpoint(tmp_path / "nothing")


# --- the loop ------------------------------------------------------------------------------------
def _config(**train):
    base = dict(
        max_steps=12,
        batch_size=8,
        lr=1e-2,
        log_every=2,
        val_every=4,
        save_every=4,
        progress=False,
        device="cpu",
    )
    base.update(train)
    return from_dict(ToyConfig, {"train": base})


def _weights(run_dir, which="last"):
    return load_checkpoint(run_dir / which).state_dict


def test_fit_trains_logs_and_keeps_the_best(tmp_path):
    result = fit(ToyStage(_config()), _config(), tmp_path / "run")
    assert result.step == 12
    lines = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    train = [x["train/loss"] for x in lines if "train/loss" in x]
    assert train[-1] < train[0]
    assert all("train/frames_per_s" in x for x in lines if "train/loss" in x)
    vals = [x["val/mse"] for x in lines if "val/mse" in x]
    best = load_checkpoint(tmp_path / "run" / "best")
    assert best.meta["metrics"]["val/mse"] == pytest.approx(min(vals))
    assert (tmp_path / "run" / "config.yaml").is_file() and (tmp_path / "run" / "tb").is_dir()


def test_resume_reaches_the_same_state_as_an_unbroken_run(tmp_path):
    fit(ToyStage(_config()), _config(), tmp_path / "unbroken")
    # "killed" after 6 steps: the last checkpoint is the one of step 4
    fit(ToyStage(_config()), _config(), tmp_path / "broken", stop_after=6)
    assert load_checkpoint(tmp_path / "broken" / "last").step == 4
    fit(ToyStage(_config()), _config(), tmp_path / "broken", resume=True)
    a, b = _weights(tmp_path / "unbroken"), _weights(tmp_path / "broken")
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_resume_refuses_another_configuration(tmp_path):
    fit(ToyStage(_config()), _config(), tmp_path / "run", stop_after=5)
    other = _config(lr=5e-2)
    with pytest.raises(CheckpointError, match=r"another configuration.*train\.lr"):
        fit(ToyStage(other), other, tmp_path / "run", resume=True)
    # more steps is allowed
    longer = _config(max_steps=16)
    assert fit(ToyStage(longer), longer, tmp_path / "run", resume=True).step == 16


def test_resume_of_a_checkpoint_older_than_a_setting_takes_its_default(tmp_path):
    """A setting added after a run was checkpointed is not "another configuration" when the
    run is resumed with its default value."""
    fit(ToyStage(_config()), _config(), tmp_path / "run", stop_after=5)
    meta_path = tmp_path / "run" / "last" / "model.json"
    meta = json.loads(meta_path.read_text())
    assert "grad_clip" in meta["config"]["train"]
    del meta["config"]["train"]["grad_clip"]  # as if written before grad_clip existed
    meta_path.write_text(json.dumps(meta))
    assert fit(ToyStage(_config()), _config(), tmp_path / "run", resume=True).step == 12
    # a non-default value for the new setting is another configuration
    fit(ToyStage(_config()), _config(), tmp_path / "run2", stop_after=5)
    meta_path = tmp_path / "run2" / "last" / "model.json"
    meta = json.loads(meta_path.read_text())
    del meta["config"]["train"]["grad_clip"]
    meta_path.write_text(json.dumps(meta))
    other = _config(grad_clip=0.123)
    with pytest.raises(CheckpointError, match="train.grad_clip"):
        fit(ToyStage(other), other, tmp_path / "run2", resume=True)


def test_fresh_run_refuses_to_overwrite_and_resume_needs_a_run(tmp_path):
    fit(ToyStage(_config()), _config(), tmp_path / "run", stop_after=5)
    with pytest.raises(CheckpointError, match="--resume"):
        fit(ToyStage(_config()), _config(), tmp_path / "run")
    with pytest.raises(CheckpointError, match="not a dcmotion checkpoint"):
        fit(ToyStage(_config()), _config(), tmp_path / "empty", resume=True)


def test_non_finite_loss_stops_with_a_clear_error(tmp_path):
    cfg = _config(lr=1e30, grad_clip=None)
    with pytest.raises(FloatingPointError, match="lower train.lr"):
        fit(ToyStage(cfg), cfg, tmp_path / "run")


# --- DDP: two CPU processes on gloo --------------------------------------------------------------


def _ddp_worker(rank: int, world: int, port: int, run_dir: str, out: str) -> None:
    os.environ.update(
        RANK=str(rank),
        WORLD_SIZE=str(world),
        LOCAL_RANK=str(rank),
        MASTER_ADDR="127.0.0.1",
        MASTER_PORT=str(port),
    )
    torch.set_num_threads(1)
    cfg = _config(max_steps=6, batch_size=4)
    try:
        from dcmotion.training import loop

        # keep a handle on the trained module: every rank saves its weights for comparison
        stage = ToyStage(cfg)
        built = {}
        original = stage.build_model

        def build():
            built["model"] = original()
            return built["model"]

        stage.build_model = build
        loop.fit(stage, cfg, run_dir)
        torch.save(built["model"].state_dict(), f"{out}/rank{rank}.pt")
    finally:
        from dcmotion.training.distributed import shutdown_distributed

        shutdown_distributed()


def test_ddp_two_processes_same_weights_rank0_writes(tmp_path):
    run_dir = tmp_path / "run"
    mp.spawn(_ddp_worker, args=(2, free_port(), str(run_dir), str(tmp_path)), nprocs=2, join=True)
    w0 = torch.load(tmp_path / "rank0.pt")
    w1 = torch.load(tmp_path / "rank1.pt")
    assert all(torch.equal(w0[k], w1[k]) for k in w0)
    saved = load_checkpoint(run_dir / "last").state_dict
    assert all(torch.equal(saved[k], w0[k]) for k in w0)
    assert load_checkpoint(run_dir / "last").step == 6
    # one log, written by rank 0 only
    lines = (run_dir / "metrics.jsonl").read_text().splitlines()
    assert len([x for x in lines if '"train/loss"' in x]) == 3


def test_epoch_indices_shard_bucket_and_cover():
    import numpy as np

    from dcmotion.training.distributed import epoch_indices

    lengths = np.random.default_rng(0).integers(20, 200, size=103)
    ranks = [epoch_indices(103, 2, 7, r, 2, 8, lengths=lengths) for r in range(2)]
    assert all(len(r) == 96 // 2 for r in ranks)  # 103 -> 6 global batches of 16
    joined = np.concatenate(ranks)
    assert len(set(joined.tolist())) == 96  # no item twice
    assert np.array_equal(ranks[0], epoch_indices(103, 2, 7, 0, 2, 8, lengths=lengths))
    assert not np.array_equal(ranks[0], epoch_indices(103, 3, 7, 0, 2, 8, lengths=lengths))
    # bucketing: the length spread inside a batch is far below the spread of random batches
    spread = lambda idx: np.mean([np.ptp(lengths[b]) for b in idx.reshape(-1, 8)])  # noqa: E731
    plain = epoch_indices(103, 2, 7, 0, 1, 8)
    assert spread(epoch_indices(103, 2, 7, 0, 1, 8, lengths=lengths)) < 0.5 * spread(plain)


def test_same_weights_same_hash(tmp_path):
    state = {"w": torch.arange(6.0), "b": torch.ones(3)}
    a = save_checkpoint(tmp_path / "a", state, stage="toy", config={})
    b = save_checkpoint(tmp_path / "b", dict(reversed(list(state.items()))), stage="toy", config={})
    assert load_checkpoint(a).sha256 == load_checkpoint(b).sha256
    assert (a / "model.safetensors").stat().st_mode & 0o044  # readable by others, as any file
