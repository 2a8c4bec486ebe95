"""Foot-contact clean-up (dcmotion.motion.contact): known answers, invariants, real data."""

import numpy as np
import pytest
import torch

from dcmotion.evaluation.physical import foot_skating
from dcmotion.motion import feature_layout, features_to_joints, joints_to_features
from dcmotion.motion.contact import planted_weights, remove_foot_sliding
from tests.conftest import synthetic_motion
from tests.test_retarget import bandai_namco_clips  # noqa: F401  (module-scoped fixture)

LAYOUT = feature_layout("t2m")
KEPT = ("root_rot_velocity", "root_height", "ric", "rotations", "foot_contact")


def _standing(frames=40):
    return synthetic_motion("t2m", frames=frames, amplitude=0.0, speed=0.0, turn_degrees=0.0)


def _sliding(drift=(0.03, 0.0, 0.05), frames=40):
    """A still pose whose whole body slides by `drift` metres per frame, its contact channels
    set to 'planted': the features of a skating generator."""
    joints = _standing(frames) + np.arange(frames)[:, None, None] * np.asarray(drift)
    feats = joints_to_features(joints, fix_heading_wrap=True)
    feats[:, LAYOUT["foot_contact"]] = 1.0
    return feats


@pytest.mark.parametrize("sigma", [0.0, 1.0, 3.0])
def test_a_planted_sliding_body_is_brought_to_rest(sigma):
    """Known answer: the clean-up of a sliding still pose is the still pose, in every channel."""
    still = joints_to_features(_standing(), fix_heading_wrap=True)
    fixed = remove_foot_sliding(_sliding(), sigma=sigma)
    assert np.allclose(fixed[:-1], still[:-1], atol=1e-6)
    joints = features_to_joints(fixed)
    horizontal = joints[..., [0, 2]]  # (the synthetic root bobs up and down)
    assert np.abs(horizontal - horizontal[:1]).max() < 1e-6
    assert foot_skating(features_to_joints(_sliding()))["skate_ratio"] == 1.0
    assert foot_skating(joints)["skate_ratio"] == 0.0


def test_free_feet_are_left_alone():
    feats = _sliding()
    feats[:, LAYOUT["foot_contact"]] = 0.0
    assert np.array_equal(remove_foot_sliding(feats), feats)
    feats[:, LAYOUT["foot_contact"]] = 0.3  # the bottom of the ramp counts for nothing
    assert np.array_equal(remove_foot_sliding(feats), feats)


def test_only_the_root_trajectory_and_its_velocities_change():
    rng = np.random.default_rng(0)
    feats = joints_to_features(synthetic_motion("t2m", frames=50, seed=3), fix_heading_wrap=True)
    feats[:, LAYOUT["foot_contact"]] = rng.uniform(0, 1, (len(feats), 4))
    fixed = remove_foot_sliding(feats)
    for group in KEPT:
        assert np.array_equal(fixed[:, LAYOUT[group]], feats[:, LAYOUT[group]]), group
    assert not np.allclose(
        fixed[:, LAYOUT["root_linear_velocity"]], feats[:, LAYOUT["root_linear_velocity"]]
    )
    # every joint moved by the same horizontal offset per frame: the pose is the same
    a, b = features_to_joints(feats), features_to_joints(fixed)
    offset = b - a
    assert np.allclose(offset, offset[:, :1], atol=1e-9)
    assert np.allclose(offset[..., 1], 0.0, atol=1e-12)


def test_local_velocity_stays_consistent_with_the_recovered_joints():
    """The redundant local_velocity channels describe the corrected motion: joints_to_features
    of the corrected joints gives them back (the rest of the rows is compared as well)."""
    feats = _sliding(drift=(0.0, 0.0, 0.04))
    feats[:, LAYOUT["foot_contact"]] = np.linspace(0.0, 1.0, len(feats))[:, None]
    fixed = remove_foot_sliding(feats, sigma=0.0)
    again = joints_to_features(features_to_joints(fixed), fix_heading_wrap=True)
    vel = LAYOUT["local_velocity"]
    assert np.allclose(again[:, vel], fixed[:-1, vel], atol=1e-6)
    lin = LAYOUT["root_linear_velocity"]
    assert np.allclose(again[:, lin], fixed[:-1, lin], atol=1e-6)


def test_batched_equals_one_by_one_and_torch_matches_numpy():
    feats = np.stack([_sliding(), _sliding(drift=(0.0, 0.0, -0.02))])
    feats[1, :, LAYOUT["foot_contact"]] = 0.6
    batched = remove_foot_sliding(feats)
    for i in range(2):
        assert np.allclose(batched[i], remove_foot_sliding(feats[i]), atol=1e-9)
    t = remove_foot_sliding(torch.from_numpy(feats))
    assert isinstance(t, torch.Tensor) and np.allclose(t.numpy(), batched, atol=1e-9)


def test_planted_weights_ramp_and_bad_thresholds():
    w = planted_weights(torch.tensor([0.0, 0.3, 0.5, 0.7, 1.0]))
    assert torch.allclose(w, torch.tensor([0.0, 0.0, 0.5, 1.0, 1.0]))
    with pytest.raises(ValueError, match="low < high"):
        planted_weights(torch.zeros(4), low=0.7, high=0.3)
    with pytest.raises(ValueError, match="sigma"):
        remove_foot_sliding(_sliding(), sigma=-1)
    with pytest.raises(ValueError, match="263"):
        remove_foot_sliding(np.zeros((10, 100)))


def test_real_walk_keeps_its_trajectory(bandai_namco_clips):  # noqa: F811
    """Real feet do not slide, so the clean-up of a real walk barely moves it: the distance
    walked changes by under 4 % (measured: 1 to 2.4 % on eight Bandai-Namco test walks) and
    the skate ratio does not rise."""
    from dcmotion.io.retarget import bvh_to_t2m_joints

    feats = joints_to_features(
        bvh_to_t2m_joints(bandai_namco_clips["walk"], "bandai_namco"), fix_heading_wrap=True
    )
    before, after = features_to_joints(feats), features_to_joints(remove_foot_sliding(feats))
    walked = np.linalg.norm(before[-1, 0, [0, 2]] - before[0, 0, [0, 2]])
    assert walked > 3.0
    change = np.linalg.norm(after[-1, 0, [0, 2]] - before[-1, 0, [0, 2]])
    assert change < 0.04 * walked
    assert foot_skating(after)["skate_ratio"] <= foot_skating(before)["skate_ratio"] + 1e-9
