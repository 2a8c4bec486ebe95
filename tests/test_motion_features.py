"""Invariants of joints_to_features / features_to_joints on synthetic motions (t2m and kit)."""

import warnings

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dcmotion.motion import (
    HeadingWrapWarning,
    MotionShapeError,
    canonicalize_joints,
    feature_layout,
    features_to_joints,
    features_to_root,
    get_skeleton,
    joints_to_features,
)
from tests.conftest import synthetic_motion


@pytest.mark.parametrize("skeleton, dim", [("t2m", 263), ("kit", 251)])
def test_feature_sizes(skeleton, dim):
    joints = synthetic_motion(skeleton, frames=30)
    feats = joints_to_features(joints, skeleton)
    assert feats.shape == (29, dim)
    assert feature_layout(skeleton).dim == dim
    assert features_to_joints(feats, skeleton).shape == (29, get_skeleton(skeleton).num_joints, 3)


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 10_000),
    frames=st.integers(2, 90),
    turn=st.floats(-170.0, 170.0),
    skeleton=st.sampled_from(["t2m", "kit"]),
)
def test_round_trip_equals_canonical_input(seed, frames, turn, skeleton):
    """joints -> features -> joints reproduces the canonicalised joints within 1 mm: always with
    fix_heading_wrap, and in HumanML3D's compatibility mode whenever the IK heading does not
    cross ±180° (when it does, quirk Q5 rotates what follows and a HeadingWrapWarning says so;
    e.g. seed 43, 7 frames, a -82° turn)."""
    joints = synthetic_motion(skeleton, frames=frames, seed=seed, turn_degrees=turn)
    canonical = canonicalize_joints(joints, skeleton)
    metres = get_skeleton(skeleton).unit_scale
    fixed = features_to_joints(
        joints_to_features(joints, skeleton, fix_heading_wrap=True), skeleton
    )
    assert np.abs(fixed - canonical[:-1]).max() * metres < 1e-3
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        compat = features_to_joints(joints_to_features(joints, skeleton), skeleton)
    if not any(issubclass(w.category, HeadingWrapWarning) for w in caught):
        assert np.abs(compat - canonical[:-1]).max() * metres < 1e-3


def test_compat_mode_round_trip_breaks_exactly_where_the_heading_wraps():
    """The example hypothesis found: the compatibility-mode error is zero up to the wrap frame
    and large after it; fixed mode is exact."""
    joints = synthetic_motion("t2m", frames=7, seed=43, turn_degrees=-82.0)
    canonical = canonicalize_joints(joints)
    with pytest.warns(HeadingWrapWarning, match=r"frame\(s\) \[4\]"):
        compat = features_to_joints(joints_to_features(joints))
    err = np.abs(compat - canonical[:-1]).max(axis=(1, 2))
    assert err[:5].max() < 1e-9 and err[5] > 0.1
    fixed = features_to_joints(joints_to_features(joints, fix_heading_wrap=True))
    assert np.abs(fixed - canonical[:-1]).max() < 1e-9


def test_rot_recovery_agrees_with_ric_recovery():
    joints = synthetic_motion("t2m", frames=50, seed=3, turn_degrees=60)
    feats = joints_to_features(joints)
    ric = features_to_joints(feats, method="ric")
    rot = features_to_joints(feats, method="rot")
    assert np.abs(ric - rot).max() < 1e-3


def test_bone_length_error_is_zero_for_canonical_joints_and_measures_a_stretch():
    """Canonical joints have the target bone lengths; scaling the whole body by 1.1 makes every
    bone 10% too long, in `skeleton.bones` order."""
    from dcmotion.motion.kinematics import bone_length_error

    skel = get_skeleton("t2m")
    canon = torch.from_numpy(canonicalize_joints(synthetic_motion("t2m", frames=30, seed=2)))
    assert bone_length_error(canon, skel).abs().max() < 1e-9
    err = bone_length_error(canon * 1.1, skel)
    want = 0.1 * np.array([skel.target_bone_lengths[c] for _, c in skel.bones])
    assert err.shape == (30, 21)
    assert np.allclose(err.numpy(), np.broadcast_to(want, (30, 21)), atol=1e-9)


def test_rigid_features_keep_a_rigid_body_and_make_a_stretched_one_rigid():
    """A real body's features come back unchanged; ric positions jittered by 2 cm (bones up to
    9 cm off) come back with every bone at its target length, the root groups and the foot
    contacts untouched, and the joints within the jitter of where they were."""
    from dcmotion.motion import feature_layout, rigid_features
    from dcmotion.motion.kinematics import bone_length_error

    skel, layout = get_skeleton("t2m"), feature_layout("t2m")
    feats = joints_to_features(
        synthetic_motion("t2m", frames=60, seed=3, turn_degrees=120), fix_heading_wrap=True
    )
    assert np.abs(rigid_features(feats) - feats).max() < 1e-9
    noisy = feats.copy()
    ric = layout["ric"]
    noisy[:, ric] += np.random.default_rng(0).normal(0.0, 0.02, noisy[:, ric].shape)

    def worst_bone(f):
        joints = torch.from_numpy(np.asarray(features_to_joints(f), dtype=np.float64))
        return float(bone_length_error(joints, skel).abs().max())

    assert worst_bone(noisy) > 0.05
    rigid = rigid_features(noisy)
    assert worst_bone(rigid) < 1e-9
    for group in ("root_rot_velocity", "root_linear_velocity", "root_height", "foot_contact"):
        assert np.array_equal(rigid[:, layout[group]], noisy[:, layout[group]]), group
    moved = np.linalg.norm(features_to_joints(rigid) - features_to_joints(noisy), axis=-1)
    assert moved.max() < 0.2 and np.median(moved) < 0.05
    with pytest.raises(MotionShapeError, match="at least 2 frames"):
        rigid_features(feats[:1])


def test_canonical_frame():
    """Retargeted bone lengths, on the floor, frame-0 root at the XZ origin, facing +Z."""
    skel = get_skeleton("t2m")
    joints = synthetic_motion("t2m", frames=40, seed=1) * 1.3 + np.array([2.0, 0.5, -1.0])
    canon = canonicalize_joints(joints)
    lengths = np.linalg.norm(canon[:, 1:] - canon[:, list(skel.parents[1:])], axis=-1)
    assert np.abs(lengths - skel.target_bone_lengths[1:]).max() < 1e-9
    assert canon[..., 1].min() == pytest.approx(0.0, abs=1e-12)
    assert np.abs(canon[0, 0, [0, 2]]).max() < 1e-12
    r_hip, l_hip, r_sdr, l_sdr = skel.face_joints
    across = canon[0, r_hip] - canon[0, l_hip] + canon[0, r_sdr] - canon[0, l_sdr]
    forward = np.cross([0.0, 1.0, 0.0], across)
    forward /= np.linalg.norm(forward)
    assert np.allclose(forward, [0, 0, 1], atol=1e-9)
    # the body's left (+X) is where the left hip is
    assert canon[0, skel.index("left_hip"), 0] > canon[0, skel.index("right_hip"), 0]


def test_features_invariant_to_global_placement():
    """Translating and turning a whole clip about +Y changes nothing in the features."""
    joints = synthetic_motion("t2m", frames=40, seed=5)
    yaw = np.deg2rad(123.0)
    rot = np.array([[np.cos(yaw), 0, np.sin(yaw)], [0, 1, 0], [-np.sin(yaw), 0, np.cos(yaw)]])
    moved = joints @ rot.T + np.array([3.0, 0.7, -5.0])
    a, b = joints_to_features(joints), joints_to_features(moved)
    assert np.abs(a - b).max() < 1e-6


def test_batched_equals_one_by_one():
    clips = np.stack([synthetic_motion("t2m", frames=33, seed=s) for s in range(4)])
    batched = joints_to_features(clips)
    assert batched.shape == (4, 32, 263)
    for i in range(4):
        assert np.abs(batched[i] - joints_to_features(clips[i])).max() < 1e-12
    rec = features_to_joints(batched)
    for i in range(4):
        assert np.abs(rec[i] - features_to_joints(batched[i])).max() < 1e-12
    # arbitrary leading dimensions
    assert features_to_joints(batched.reshape(2, 2, 32, 263)).shape == (2, 2, 32, 22, 3)


def test_a_batch_converted_in_pieces_equals_one_by_one(monkeypatch):
    """Batches larger than CONVERT_FRAMES are converted piece by piece: the same values, the
    leading dimensions kept, whatever the piece size (here 2 clips of 33 frames a piece, and a
    piece smaller than one clip)."""
    from dcmotion.motion import features

    clips = np.stack([synthetic_motion("t2m", frames=33, seed=s) for s in range(5)])
    whole = joints_to_features(clips)
    for piece in (70, 10):
        monkeypatch.setattr(features, "CONVERT_FRAMES", piece)
        pieces = joints_to_features(clips)
        assert np.abs(pieces - whole).max() < 1e-12
        for i in range(5):
            assert np.abs(pieces[i] - joints_to_features(clips[i])).max() < 1e-12
        lead = joints_to_features(np.concatenate([clips, clips[:1]]).reshape(2, 3, 33, 22, 3))
        assert lead.shape == (2, 3, 32, 263)
        assert np.abs(lead.reshape(6, 32, 263)[:5] - whole).max() < 1e-12


def test_the_heading_wrap_warning_names_the_callers_line():
    joints = synthetic_motion("t2m", frames=120, seed=2, turn_degrees=400.0, amplitude=0.15)
    with pytest.warns(HeadingWrapWarning) as record:
        joints_to_features(joints)
    assert record[0].filename == __file__


def test_numpy_in_numpy_out_torch_in_torch_out():
    joints = synthetic_motion("t2m", frames=20).astype(np.float32)
    out = joints_to_features(joints)
    assert isinstance(out, np.ndarray) and out.dtype == np.float32
    t = torch.from_numpy(joints).double()
    out_t = joints_to_features(t)
    assert isinstance(out_t, torch.Tensor) and out_t.dtype == torch.float64
    assert np.abs(out_t.numpy() - out).max() < 1e-5
    rec = features_to_joints(torch.from_numpy(out))
    assert isinstance(rec, torch.Tensor) and rec.dtype == torch.float32


def test_float32_arrays_are_computed_in_float32_and_agree_with_float64():
    joints = synthetic_motion("t2m", frames=120, seed=4).astype(np.float32)
    single = joints_to_features(joints)
    double = joints_to_features(joints.astype(np.float64))
    assert single.dtype == np.float32 and double.dtype == np.float64
    assert np.array_equal(single, joints_to_features(torch.from_numpy(joints)).numpy())
    assert np.abs(single - double).max() < 1e-4
    contact = feature_layout("t2m")["foot_contact"]
    assert (single[:, contact] == double[:, contact]).mean() > 0.99


def test_torch_path_is_differentiable():
    feats = torch.from_numpy(
        joints_to_features(synthetic_motion("t2m", frames=20))
    ).requires_grad_()
    features_to_joints(feats).square().sum().backward()
    assert feats.grad is not None and torch.isfinite(feats.grad).all()


def test_foot_contacts_known_answer():
    """A foot that stays still is in contact; one moving 5 cm per frame is not (0.0025 > 0.002)."""
    skel = get_skeleton("t2m")
    joints = synthetic_motion("t2m", frames=10, amplitude=0.0, speed=0.0, turn_degrees=0.0)
    feats = joints_to_features(joints)
    assert (feats[:, feature_layout("t2m")["foot_contact"]] == 1).all()
    moving = joints.copy()
    moving += np.arange(10)[:, None, None] * np.array([0.0, 0.0, 0.05])
    feats = joints_to_features(moving)
    assert (feats[:, feature_layout("t2m")["foot_contact"]] == 0).all()
    assert skel.foot_joints == (7, 10, 8, 11)


def test_root_velocity_known_answer():
    """Walking straight ahead at 1 m/s: forward velocity 0.05 m/frame, no yaw velocity."""
    joints = synthetic_motion("t2m", frames=40, amplitude=0.0, speed=1.0, turn_degrees=0.0)
    feats = joints_to_features(joints)
    layout = feature_layout("t2m")
    lin = feats[:, layout["root_linear_velocity"]]
    assert np.allclose(lin[:, 0], 0.0, atol=1e-9)
    assert np.allclose(lin[:, 1], 1.0 / 20, atol=1e-9)
    assert np.allclose(feats[:, layout["root_rot_velocity"]], 0.0, atol=1e-9)
    _, root = features_to_root(feats)
    assert np.allclose(root[:, 2], np.arange(39) / 20, atol=1e-9)


def test_yaw_velocity_is_half_the_turn_per_frame():
    """A steady turn of 90° over the clip: the feature is half the per-frame yaw step, with
    HumanML3D's sign (positive = the facing yaw decreases)."""
    frames = 301
    joints = synthetic_motion("t2m", frames=frames, amplitude=0.0, speed=0.0, turn_degrees=90.0)
    feats = joints_to_features(joints)
    step = np.deg2rad(90.0) / (frames - 1)
    vel = feats[1:-1, feature_layout("t2m")["root_rot_velocity"]][:, 0]
    # more than 80 frames (the smoothing radius) from both ends, the smoothed heading of a
    # steady turn turns at the true rate
    assert np.allclose(vel[100:200], -step / 2, rtol=1e-6)


def test_heading_wrap_quirk_and_fix():
    """Turning through 180°: HumanML3D's arcsin flips the yaw velocity sign at the crossing,
    which breaks recovery after it; fix_heading_wrap keeps recovery exact."""
    joints = synthetic_motion("t2m", frames=120, seed=2, turn_degrees=400.0, amplitude=0.15)
    canonical = canonicalize_joints(joints)
    with pytest.warns(HeadingWrapWarning):
        quirky = joints_to_features(joints)
    assert np.abs(features_to_joints(quirky) - canonical[:-1]).max() > 0.05
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        fixed = joints_to_features(joints, fix_heading_wrap=True)
    assert np.abs(features_to_joints(fixed) - canonical[:-1]).max() < 1e-3
    # before the first crossing the two agree exactly
    first = int(np.argmax(np.abs(quirky[:, 0] - fixed[:, 0]) > 1e-9))
    assert first > 0
    assert np.abs(quirky[:first] - fixed[:first]).max() < 1e-12


@pytest.mark.parametrize(
    "shape, message",
    [((10, 21, 3), "22, 3"), ((10, 22), "(..., T, 22, 3)"), ((1, 22, 3), "at least 2")],
)
def test_bad_joint_shapes(shape, message):
    with pytest.raises(
        MotionShapeError, match=message.replace("(", r"\(").replace(")", r"\)").replace(".", r"\.")
    ):
        joints_to_features(np.zeros(shape))


def test_bad_features():
    with pytest.raises(MotionShapeError, match="263.*251.*kit"):
        features_to_joints(np.zeros((10, 251)))
    with pytest.raises(MotionShapeError, match="263"):
        features_to_joints(np.zeros((10, 100)))
    bad = np.zeros((10, 263))
    bad[3, 7] = np.nan
    with pytest.raises(MotionShapeError, match="NaN or Inf"):
        features_to_joints(bad)
    joints = synthetic_motion("t2m", frames=5)
    joints[2, 4, 1] = np.inf
    with pytest.raises(MotionShapeError, match="NaN or Inf"):
        joints_to_features(joints)
    with pytest.raises(ValueError, match="unknown recovery method"):
        features_to_joints(np.zeros((10, 263)), method="fk")


def test_unknown_skeleton():
    with pytest.raises(ValueError, match="unknown skeleton 'smpl'.*kit.*t2m"):
        joints_to_features(np.zeros((5, 22, 3)), skeleton="smpl")
