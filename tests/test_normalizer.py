"""Normalizer: HumanML3D's group-averaged statistics and feat_bias, for numpy and torch."""

import numpy as np
import pytest
import torch

from dcmotion.motion import Normalizer, compute_statistics, feature_layout
from tests.conftest import HUMANML3D_REF, require


def _clips(rng, dim=263):
    return [rng.normal(size=(n, dim)) * rng.uniform(0.1, 2.0, size=dim) + 3.0 for n in (5, 9, 30)]


def test_statistics_are_per_dimension_mean_and_group_averaged_std():
    rng = np.random.default_rng(0)
    clips = _clips(rng)
    mean, std = compute_statistics(clips)
    rows = np.concatenate(clips)
    assert np.allclose(mean, rows.mean(0), atol=1e-5)
    raw_std = rows.std(0)  # ddof 0, as cal_mean_variance
    for _, sl in feature_layout("t2m").group_slices():
        assert np.allclose(std[sl], raw_std[sl].mean(), atol=1e-5)
    _, ungrouped = compute_statistics(clips, group_average=False)
    assert np.allclose(ungrouped, raw_std, atol=1e-5)


def test_clips_with_nan_are_skipped_like_humanml3d():
    rng = np.random.default_rng(1)
    clips = _clips(rng)
    bad = np.full((4, 263), np.nan)
    assert np.allclose(compute_statistics(clips + [bad])[0], compute_statistics(clips)[0])


def test_normalize_round_trip_numpy_and_torch():
    rng = np.random.default_rng(2)
    norm = Normalizer.fit(_clips(rng), feat_bias=5.0)
    x = rng.normal(size=(2, 7, 263)).astype(np.float32)
    y = norm.normalize(x)
    assert y.dtype == np.float32
    assert np.allclose(norm.denormalize(y), x, atol=1e-5)
    yt = norm.normalize(torch.from_numpy(x))
    assert isinstance(yt, torch.Tensor) and np.allclose(yt.numpy(), y, atol=1e-6)


def test_feat_bias_scales_root_and_contacts_only():
    mean, std = np.zeros(263), np.ones(263)
    layout = feature_layout("t2m")
    x = np.ones(263)
    y = Normalizer(mean, std, feat_bias=25.0).normalize(x)
    assert np.allclose(y[layout["root"]], 25.0)
    assert np.allclose(y[layout["foot_contact"]], 25.0)
    assert np.allclose(y[layout["ric"]], 1.0)
    assert np.allclose(y[layout["local_velocity"]], 1.0)


def test_state_dict_round_trip():
    norm = Normalizer(np.arange(251.0), np.full(251, 2.0), skeleton="kit", feat_bias=5.0)
    again = Normalizer.from_state_dict(norm.state_dict())
    assert again.skeleton == "kit" and again.feat_bias == 5.0
    assert np.array_equal(again.mean, norm.mean) and np.array_equal(again.std, norm.std)


def test_bad_statistics_and_inputs():
    with pytest.raises(ValueError, match=r"shape \(251,\), expected \(263,\)"):
        Normalizer(np.zeros(251), np.ones(251))
    with pytest.raises(ValueError, match="NaN or Inf"):
        Normalizer(np.full(263, np.nan), np.ones(263))
    norm = Normalizer(np.zeros(263), np.ones(263))
    with pytest.raises(ValueError, match=r"\(\.\.\., 263\)"):
        norm.normalize(np.zeros((4, 251)))
    with pytest.raises(ValueError, match="missing"):
        Normalizer.from_state_dict({"mean": np.zeros(263)})


def test_released_humanml3d_statistics_load():
    mean = np.load(require(HUMANML3D_REF / "Mean.npy"))
    std = np.load(require(HUMANML3D_REF / "Std.npy"))
    norm = Normalizer(mean, std)
    feats = np.load(require(HUMANML3D_REF / "new_joint_vecs" / "000000.npy"))
    z = norm.normalize(feats)
    # a real clip normalised with the dataset statistics is of order one
    assert np.abs(z.mean()) < 1.0 and 0.1 < z.std() < 3.0
