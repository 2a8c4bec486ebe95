"""The tokenizer family: the paper's invariants, every variant trains, checkpoints, resume, DDP."""

import os

import numpy as np
import pytest
import torch
import torch.multiprocessing as mp

from dcmotion.data import Caption, write_clip, write_split, write_statistics
from dcmotion.motion import Normalizer, compute_statistics, joints_to_features
from dcmotion.tokenizer.model import KINDS, Tokenizer, TokenizerModelConfig
from dcmotion.tokenizer.stage import TokenizerConfig, TokenizerStage, load_tokenizer
from dcmotion.training import CheckpointError, ConfigError, fit, from_dict, load_checkpoint
from tests.conftest import free_port, synthetic_motion

TINY = dict(
    num_tokens=4,
    dim=16,
    num_codes=8,
    num_levels=2,
    num_layers=3,
    num_heads=2,
    ff_size=32,
    dropout=0.0,
    max_len=64,
)


def _normalizer():
    return Normalizer(np.zeros(263, np.float32), np.ones(263, np.float32))


def _model(kind="dc", **kw) -> Tokenizer:
    torch.manual_seed(0)
    return Tokenizer(TokenizerModelConfig(kind=kind, **{**TINY, **kw}), _normalizer())


def _batch(lengths=(40, 28, 33), seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(len(lengths), max(lengths), 263, generator=g)
    lengths = torch.tensor(lengths)
    x = torch.where((torch.arange(x.shape[1])[None] < lengths[:, None])[..., None], x, 0.0)
    return x, lengths


def _trained(kind="dc", **kw) -> Tokenizer:
    """A model after one training forward (the codebook is initialised from data)."""
    model = _model(kind, **kw)
    model.train()
    model(*_batch())
    return model.eval()


def test_residual_is_scaled_quantisation_error_and_decodes_to_z():
    model = _trained("dc")
    model.residual_scale.fill_(3.7)
    x, lengths = _batch(seed=1)
    enc = model.encode(x, lengths)
    # r = s (z - z_q), exactly
    assert torch.equal(enc.residual, model.residual_scale * (enc.latent - enc.prototype))
    # z_q + r / s decodes like z
    a = model.decode_tokens(enc.tokens, lengths, enc.residual)
    b = model.decode(enc.latent, lengths)
    assert torch.allclose(a, b, atol=1e-5)


@pytest.mark.parametrize("kind", ["vq", "ae", "cont"])
def test_kinds_without_a_residual_refuse_one(kind):
    """Only DC-VAE and RVQ have a residual that completes the structure (RESIDUAL_KINDS)."""
    model = _trained(kind)
    x, lengths = _batch(seed=1)
    enc = model.encode(x, lengths)
    with pytest.raises(ValueError, match=f"a '{kind}' tokenizer has no residual"):
        model.residual(enc)
    if kind == "vq":
        with pytest.raises(ValueError, match="takes no residual"):
            model.decode_tokens(enc.tokens, lengths, torch.zeros_like(enc.latent))


@pytest.mark.parametrize("kind", ["dc", "vq", "rvq"])
def test_decoding_from_indices_equals_decoding_the_prototype(kind):
    model = _trained(kind)
    x, lengths = _batch(seed=2)
    enc = model.encode(x, lengths)
    assert torch.equal(model.prototype(enc.tokens), enc.prototype)
    assert torch.equal(
        model.decode_tokens(enc.tokens, lengths), model.decode(enc.prototype, lengths)
    )


@pytest.mark.parametrize("kind", KINDS)
def test_padding_never_changes_valid_outputs(kind):
    model = _trained(kind)
    x, lengths = _batch((30, 21))
    padded = torch.cat([x, torch.randn(2, 17, 263)], dim=1)  # garbage in the extra padding
    with torch.no_grad():
        a = model.decode(model.encode(x, lengths).latent, lengths)
        b = model.decode(model.encode(padded, lengths).latent, lengths)
        alone = model.decode(model.encode(x[1:, :21], lengths[1:]).latent, lengths[1:])
    assert torch.allclose(a, b[:, : a.shape[1]], atol=1e-5)
    assert torch.allclose(a[1:, :21], alone, atol=1e-5)
    assert (a[1, 21:] == 0).all()


@pytest.mark.parametrize("kind", KINDS)
def test_every_variant_takes_two_training_steps(kind):
    model = _model(kind)
    model.train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    x, lengths = _batch()
    losses = []
    for _ in range(2):
        out = model(x, lengths)
        opt.zero_grad()
        out.loss.backward()
        opt.step()
        losses.append(float(out.loss.detach()))
        assert out.reconstruction.shape == x.shape and torch.isfinite(out.loss)
    assert "features" in out.terms and "joints" in out.terms


def test_residual_dropout_and_noise_only_in_training():
    model = _trained("dc", residual_dropout=0.5, residual_noise=1.0)
    x, lengths = _batch(seed=3)
    with torch.no_grad():
        a = model(x, lengths).reconstruction
        b = model(x, lengths).reconstruction
    assert torch.equal(a, b)  # eval: deterministic, z_q + r / s = z
    model.train()
    with torch.no_grad():
        c = model(x, lengths).reconstruction
    assert not torch.allclose(a, c)


def test_residual_scale_gives_unit_variance():
    model = _trained("dc")
    batches = [_batch(seed=s) for s in range(3)]
    s = model.estimate_residual_scale(batches)
    with torch.no_grad():
        r = torch.cat([model.encode(x, lengths).residual.reshape(-1) for x, lengths in batches])
    assert s > 0 and abs(float(r.pow(2).mean().sqrt()) - 1.0) < 1e-4


@pytest.mark.parametrize(
    "changes, message",
    [
        ({"num_codes": 1}, "num_codes"),
        ({"num_tokens": 0}, "num_tokens"),
        ({"dim": 30, "num_heads": 4}, "multiple of num_heads"),
        ({"num_layers": 4}, "odd"),
        ({"kind": "vqgan"}, "kind"),
        ({"decoder_reach": 1}, "decoder_reach needs token_mode 'temporal'"),
        ({"decoder_reach": -1, "token_mode": "temporal"}, "decoder_reach"),
        ({"output_smoothing": -0.5}, "output_smoothing"),
        ({"foot_weight": -1.0}, "foot_weight"),
        ({"bone_weight": -0.5}, "bone_weight"),
        ({"foot_space": "local"}, "foot_space"),
    ],
)
def test_impossible_sizes_are_rejected(changes, message):
    with pytest.raises(ConfigError, match=message):
        from_dict(TokenizerModelConfig, {**TINY, **changes})


# --- the stage on a tiny synthetic dataset -------------------------------------------------------
@pytest.fixture(scope="module")
def tiny_folder(tmp_path_factory):
    root = tmp_path_factory.mktemp("tiny_hml")
    clips = []
    for i in range(12):
        joints = synthetic_motion("t2m", frames=30 + 3 * i, seed=i, turn_degrees=40 * i)
        feats = joints_to_features(joints, fix_heading_wrap=True).astype(np.float32)
        clips.append(feats)
        write_clip(
            root,
            f"c{i:02d}",
            feats,
            [Caption("a person moves.", ("a/DET", "person/NOUN", "move/VERB"))],
        )
    write_statistics(root, *compute_statistics(clips))
    write_split(root, "train", [f"c{i:02d}" for i in range(9)])
    write_split(root, "val", [f"c{i:02d}" for i in range(9, 12)])
    return root


def _stage_config(folder, **train):
    base = dict(
        max_steps=6,
        batch_size=4,
        lr=1e-3,
        log_every=2,
        val_every=3,
        save_every=2,
        progress=False,
        device="cpu",
    )
    base.update(train)
    return from_dict(
        TokenizerConfig,
        {
            "model": {**TINY, "kind": "dc"},
            "data": {"dir": str(folder), "min_motion_len": 24, "max_motion_length": 64},
            "train": base,
        },
    )


def test_stage_trains_saves_and_loads_identically(tiny_folder, tmp_path):
    cfg = _stage_config(tiny_folder)
    result = fit(TokenizerStage(cfg), cfg, tmp_path / "run")
    assert result.step == 6
    metrics = load_checkpoint(tmp_path / "run" / "best").meta["metrics"]
    for key in (
        "val/mpjpe_mm",
        "val/mpjpe_mm_prototype",
        "val/mpjpe_mm_noisy_residual",
        "val/feature_l1",
        "val/perplexity",
        "val/codebook_usage",
        "val/residual_rms",
    ):
        assert key in metrics and np.isfinite(metrics[key]), key
    model = load_tokenizer(tmp_path / "run" / "last")
    again = load_tokenizer(tmp_path / "run" / "last")
    x, lengths = _batch()
    assert torch.equal(
        model.decode(model.encode(x, lengths).latent, lengths),
        again.decode(again.encode(x, lengths).latent, lengths),
    )
    ckpt = load_checkpoint(tmp_path / "run" / "last")
    assert ckpt.extra["residual_scale"] == pytest.approx(float(model.residual_scale))
    assert ckpt.extra["normalizer"]["skeleton"] == "t2m"


def test_stage_resume_equals_unbroken_run(tiny_folder, tmp_path):
    cfg = _stage_config(tiny_folder)
    fit(TokenizerStage(cfg), cfg, tmp_path / "a")
    fit(TokenizerStage(cfg), cfg, tmp_path / "b", stop_after=3)  # killed after step 3
    fit(TokenizerStage(cfg), cfg, tmp_path / "b", resume=True)
    a = load_checkpoint(tmp_path / "a" / "last").state_dict
    b = load_checkpoint(tmp_path / "b" / "last").state_dict
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_stage_rejects_mismatched_data_and_foreign_checkpoints(tiny_folder, tmp_path):
    cfg = _stage_config(tiny_folder)
    fit(TokenizerStage(cfg), cfg, tmp_path / "run", stop_after=2)
    other = _stage_config(tiny_folder)
    other.model.dim = 32
    with pytest.raises(CheckpointError, match="model.dim"):
        fit(TokenizerStage(other), other, tmp_path / "run", resume=True)
    with pytest.raises(CheckpointError, match="expected a 'tokenizer'"):
        from tests.toy_stage import ToyConfig, ToyStage

        toy = from_dict(ToyConfig, {"train": {"max_steps": 2, "batch_size": 4, "progress": False}})
        fit(ToyStage(toy), toy, tmp_path / "toy")
        load_tokenizer(tmp_path / "toy" / "last")
    bad = _stage_config(tiny_folder)
    bad.model.max_len = 40
    with pytest.raises(ValueError, match="max_len"):
        TokenizerStage(bad)


def _ddp_worker(rank, world, port, folder, run_dir, out):
    os.environ.update(
        RANK=str(rank),
        WORLD_SIZE=str(world),
        LOCAL_RANK=str(rank),
        MASTER_ADDR="127.0.0.1",
        MASTER_PORT=str(port),
    )
    torch.set_num_threads(1)
    from dcmotion.training.distributed import shutdown_distributed

    try:
        cfg = _stage_config(folder, max_steps=2, batch_size=2, val_every=100, save_every=100)
        stage = TokenizerStage(cfg)
        built = {}
        make = stage.build_model
        stage.build_model = lambda: built.setdefault("m", make())
        fit(stage, cfg, run_dir)
        torch.save(built["m"].state_dict(), f"{out}/rank{rank}.pt")
    finally:
        shutdown_distributed()


def test_ddp_two_processes_keep_identical_tokenizers(tiny_folder, tmp_path):
    mp.spawn(
        _ddp_worker,
        args=(2, free_port(), str(tiny_folder), str(tmp_path / "run"), str(tmp_path)),
        nprocs=2,
        join=True,
    )
    w0, w1 = torch.load(tmp_path / "rank0.pt"), torch.load(tmp_path / "rank1.pt")
    # s is estimated by rank 0 alone when it writes the checkpoint; everything trained is equal
    assert all(torch.equal(w0[k], w1[k]) for k in w0 if k != "residual_scale")
    assert load_checkpoint(tmp_path / "run" / "last").step == 2


def test_torchrun_runs_the_same_command_with_two_processes(tiny_folder, tmp_path):
    """`torchrun --nproc_per_node 2 -m dcmotion train tokenizer ...` on CPU (gloo)."""
    import subprocess
    import sys
    from pathlib import Path

    torchrun = Path(sys.executable).with_name("torchrun")
    overrides = [f"model.{k}={v}" for k, v in TINY.items()] + [
        "data.max_motion_length=64",
        "data.min_motion_len=24",
        "train.max_steps=2",
        "train.batch_size=2",
        "train.val_every=2",
        "train.save_every=2",
        "train.progress=false",
        "train.device=cpu",
    ]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    result = subprocess.run(
        [
            str(torchrun),
            "--standalone",
            "--nproc_per_node",
            "2",
            "-m",
            "dcmotion",
            "train",
            "tokenizer",
            "--data",
            str(tiny_folder),
            "--out",
            str(tmp_path / "run"),
            *overrides,
        ],
        capture_output=True,
        text=True,
        timeout=300,
        env=env,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    assert load_checkpoint(tmp_path / "run" / "last").step == 2
    assert result.stdout.count("trained tokenizer") == 2  # both ranks finish; rank 0 wrote


def test_joint_loss_in_root_space_ignores_the_integrated_root_path():
    """joints_space="root": the joint term is SmoothL1 of root-relative joints (the model's own
    term equals the formula), so a reconstruction that differs from the target only in where
    the root has drifted to (root x/z velocity) costs nothing there; the global term charges
    the drift (which kept the cpu models on their mean-pose plateau, docs/tokenizer.md)."""
    from dcmotion.motion import feature_layout

    def term(model, pred_feats, true_feats, mask, space):
        a, b = model.joints(pred_feats), model.joints(true_feats)
        if space == "root":
            a, b = a - a[..., :1, :], b - b[..., :1, :]
        err = torch.nn.functional.smooth_l1_loss(a, b, reduction="none")
        w = mask[..., None, None].to(err.dtype).expand_as(err)
        return float((err * w).sum() / w.sum())

    x, lengths = _batch((30, 24))
    x = x * 0.1
    root_vel = feature_layout("t2m")["root_linear_velocity"]
    for space in ("global", "root"):
        model = _model("ae", joints_space=space).eval()
        with torch.no_grad():
            out = model(x, lengths)
        mask = model.mask_from_lengths(lengths, x.shape[1])
        assert float(out.terms["joints"]) == pytest.approx(
            term(model, out.reconstruction, x, mask, space), rel=1e-5
        )
        shifted = out.reconstruction.detach().clone()
        shifted[..., root_vel] += 0.3  # the root drifts; every frame's pose is unchanged
        drift = term(model, shifted, out.reconstruction.detach(), mask, space)
        if space == "root":
            assert drift < 1e-10
        else:
            assert drift > 1e-3
    with pytest.raises(ConfigError, match="joints_space"):
        from_dict(TokenizerModelConfig, {**TINY, "joints_space": "local"})


def test_foot_contact_loss_known_answer():
    """MDM's foot term: a left toe sliding at 1 m/s along x on planted frames costs SmoothL1
    (0.5 for x, 0 for y and z) averaged over the planted entries' 3 coordinates; unplanted or
    padded frames cost nothing; the term enters the loss with its weight."""
    from dcmotion.motion import feature_layout, get_skeleton

    skel = get_skeleton("t2m")
    toe = skel.foot_joints.index(skel.foot_joints_left[1])
    model = _model("ae", foot_weight=2.0)
    frames = 6
    joints = torch.zeros(1, frames, 22, 3)
    joints[0, :, skel.foot_joints_left[1], 0] = torch.arange(frames) * 0.05  # 1 m/s at 20 fps
    feats = torch.zeros(1, frames, 263)
    contact = feature_layout("t2m")["foot_contact"]
    mask = torch.ones(1, frames, dtype=torch.bool)
    assert float(model.foot_contact_loss(joints, feats, mask)) == 0.0  # nothing planted
    feats[0, :, contact.start + toe] = 1.0
    assert float(model.foot_contact_loss(joints, feats, mask)) == pytest.approx(0.5 / 3)
    mask[0, 3:] = False  # padding: the speed there is not charged, the rest is the same
    joints[0, 3:, skel.foot_joints_left[1], 0] = 100.0
    assert float(model.foot_contact_loss(joints, feats, mask)) == pytest.approx(0.5 / 3)
    x, lengths = _batch((30, 24))
    out = model.eval()(x * 0.1, lengths)
    assert "foot" in out.terms
    assert out.loss.item() == pytest.approx(
        (out.terms["features"] + out.terms["joints"] + 2.0 * out.terms["foot"]).item(), rel=1e-5
    )
    assert "foot" not in _model("ae")(x * 0.1, lengths).terms


def test_bone_length_loss_known_answer():
    """The rigid-bones term: the rest pose at the target lengths costs 0; one bone 2 cm too long
    on every frame costs 0.02 m / 21 bones; padded frames cost nothing; it enters the loss
    with its weight, and its gradient shortens the stretched bone."""
    from dcmotion.motion import get_skeleton

    skel = get_skeleton("t2m")
    rest = torch.tensor(skel.target_offsets)  # (J, 3), each bone at its target length
    for chain in skel.kinematic_chains:  # offsets -> positions along every chain
        for a, b in zip(chain[:-1], chain[1:]):
            rest[b] = rest[a] + torch.tensor(skel.target_offsets[b])
    model = _model("ae", bone_weight=3.0)
    joints = rest.expand(1, 5, -1, -1).clone()
    mask = torch.ones(1, 5, dtype=torch.bool)
    assert float(model._bone_loss(joints, mask)) == pytest.approx(0.0, abs=1e-6)
    hand = skel.index("left_wrist")
    elbow = skel.parents[hand]
    direction = (rest[hand] - rest[elbow]) / (rest[hand] - rest[elbow]).norm()
    joints[0, :, hand] = joints[0, :, hand] + 0.02 * direction  # the forearm 2 cm longer
    assert float(model._bone_loss(joints, mask)) == pytest.approx(0.02 / 21, rel=1e-4)
    mask[0, 2:] = False
    joints[0, 2:, hand] = 50.0  # padding: not charged
    assert float(model._bone_loss(joints, mask)) == pytest.approx(0.02 / 21, rel=1e-4)
    stretched = joints.clone().requires_grad_()
    model._bone_loss(stretched, mask).backward()
    assert float((stretched.grad[0, 0, hand] * direction).sum()) > 0  # descent pulls it in
    x, lengths = _batch((30, 24))
    out = model.eval()(x * 0.1, lengths)
    assert out.loss.item() == pytest.approx(
        (out.terms["features"] + out.terms["joints"] + 3.0 * out.terms["bones"]).item(), rel=1e-5
    )
    assert "bones" not in _model("ae")(x * 0.1, lengths).terms


def test_foot_term_in_pose_space_leaves_the_root_trajectory_alone():
    """foot_space="pose": the foot term sends no gradient into the root channels (root
    velocity, height, yaw velocity) of the reconstruction; "world" does."""
    from dcmotion.motion import feature_layout

    root = feature_layout("t2m")["root"]
    x, lengths = _batch((30, 24))
    x = x * 0.1
    x[..., feature_layout("t2m")["foot_contact"]] = 1.0  # every foot planted
    grads = {}
    for space in ("world", "pose"):
        model = _model("ae", foot_weight=1.0, joints_weight=0.0, foot_space=space).eval()
        recon = {}
        model.decode = lambda z, n, m=model, r=recon: r.setdefault(
            "x", type(m).decode(m, z, n).detach().requires_grad_()
        )
        out = model(x, lengths)
        (out.terms["foot"]).backward()
        grads[space] = recon["x"].grad
    assert grads["world"][..., root].abs().sum() > 0
    assert grads["pose"][..., root].abs().sum() == 0
    assert grads["pose"].abs().sum() > 0  # the pose still gets the term


@pytest.mark.parametrize("kind", KINDS)
def test_reconstruction_reads_what_the_tokenizer_transmits(kind):
    """Validation and the latent diffusion target decode z_q for VQ and RVQ (not the encoder's
    unquantised z, which those tokenizers never send), z = z_q + r / s for DC-VAE."""
    from dcmotion.tokenizer.stage import reconstruction_latent

    model = _trained(kind)
    x, lengths = _batch()
    with torch.no_grad():
        enc = model.encode(x, lengths)
    latent = reconstruction_latent(enc)
    if kind in ("vq", "rvq"):
        assert torch.equal(latent, enc.prototype) and not torch.allclose(latent, enc.latent)
    else:
        assert torch.equal(latent, enc.latent)
