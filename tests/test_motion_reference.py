"""The representation against the released HumanML3D data (clip 000000).

`new_joints` is HumanML3D's `recover_from_ric` of `new_joint_vecs`, so recovery must match it
exactly; `joints_to_features` on `new_joints` must reproduce the stored features, except where
HumanML3D's heading smoothing saw one more frame than `new_joints` contains (see below).
"""

import numpy as np
import pytest

from dcmotion.motion import feature_layout, features_to_joints, joints_to_features
from tests.conftest import HUMANML3D_REF, require


def test_recover_from_ric_matches_new_joints(reference_motion):
    joints = features_to_joints(reference_motion["features"])
    assert joints.shape == (116, 22, 3)
    assert np.abs(joints - reference_motion["joints"]).max() < 1e-4
    # in fact it is exact to float32 rounding
    assert np.abs(joints - reference_motion["joints"]).max() < 1e-6


def test_recover_from_rot_matches_new_joints(reference_motion):
    joints = features_to_joints(reference_motion["features"], method="rot")
    assert np.abs(joints - reference_motion["joints"]).max() < 1e-5


# Largest error per group of joints_to_features(new_joints) against new_joint_vecs[:-1] for
# clip 000000, measured: root_rot_velocity 4.3e-6, root_linear_velocity 9.2e-8, root_height
# 6.0e-8, ric 5.8e-5, rotations 2.0e-4, local_velocity 1.1e-6, foot_contact 0 (bit-exact).
# Why ric and rotations are not at float precision everywhere: new_joints has one frame fewer
# than the raw clip, so the sigma-20 Gaussian smoothing of the heading (radius 80 frames, edge
# padded) sees a slightly different window near the end of the clip; the difference grows
# towards the last row. Far from the end every group matches to ~1e-6 (checked below).
GROUP_BOUNDS = {
    "root_rot_velocity": 1e-5,
    "root_linear_velocity": 1e-6,
    "root_height": 1e-6,
    "ric": 1e-4,
    "rotations": 3e-4,
    "local_velocity": 1e-5,
    "foot_contact": 0.0,
}


def test_joints_to_features_reproduces_every_group(reference_motion):
    feats = joints_to_features(reference_motion["joints"])
    ref = reference_motion["features"]
    assert feats.shape == (115, 263)
    layout = feature_layout("t2m")
    for group, sl in layout.group_slices():
        err = np.abs(feats[:, sl] - ref[:-1, sl]).max()
        assert err <= GROUP_BOUNDS[group], (group, err)


def test_joints_to_features_exact_away_from_the_smoothing_edge(reference_motion):
    feats = joints_to_features(reference_motion["joints"])
    ref = reference_motion["features"]
    interior = slice(0, 60)  # rows at least 55 frames from the end
    assert np.abs(feats[interior] - ref[interior]).max() < 2e-6


def test_positions_and_velocities_within_1e4(reference_motion):
    feats = joints_to_features(reference_motion["joints"])
    ref = reference_motion["features"][:-1]
    layout = feature_layout("t2m")
    for group in ("root_linear_velocity", "root_height", "ric", "local_velocity"):
        assert np.abs(feats[:, layout[group]] - ref[:, layout[group]]).max() < 1e-4, group


def test_reference_statistics_have_humanml3d_group_structure():
    mean = np.load(require(HUMANML3D_REF / "Mean.npy"))
    std = np.load(require(HUMANML3D_REF / "Std.npy"))
    layout = feature_layout("t2m")
    # each group shares one std (cal_mean_variance's group averaging)
    for _, sl in layout.group_slices():
        assert np.ptp(std[sl]) < 1e-6
    assert std[layout["ric"]][0] == pytest.approx(0.12224359, abs=1e-7)
    assert mean[layout["root_height"]][0] == pytest.approx(0.938551, abs=1e-5)


def test_reference_features_are_what_the_layout_says(reference_motion):
    """Invariants of the stored data: ric y equals joint height, contacts are bits, 6-D columns
    are orthonormal, root height is the root's y."""
    f, j = reference_motion["features"], reference_motion["joints"]
    layout = feature_layout("t2m")
    ric = f[:, layout["ric"]].reshape(-1, 21, 3)
    assert np.abs(ric[..., 1] - j[:, 1:, 1]).max() < 1e-6
    assert np.abs(f[:, layout["root_height"]][:, 0] - j[:, 0, 1]).max() < 1e-6
    assert set(np.unique(f[:, layout["foot_contact"]])) <= {0.0, 1.0}
    rot = f[:, layout["rotations"]].reshape(-1, 21, 2, 3)
    assert np.abs(np.linalg.norm(rot, axis=-1) - 1).max() < 1e-5
    assert np.abs((rot[..., 0, :] * rot[..., 1, :]).sum(-1)).max() < 1e-5
