"""The rigid skeleton fit: rigid joints come back exactly, generated joints get the skeleton's
bone lengths with the hands and feet where the model put them, planted feet stand still."""

import numpy as np
import pytest

from dcmotion.motion import T2M, MotionShapeError, feature_layout, features_to_joints
from dcmotion.motion.fit import RigidMotion, fit_skeleton, foot_targets
from tests.conftest import HUMANML3D_REF, require
from tests.test_bvh import synthetic_t2m_joints

MM, CM = 1e-3, 1e-2
END_EFFECTORS = [
    T2M.index(n)
    for n in ("left_wrist", "right_wrist", "left_ankle", "right_ankle", "left_foot", "right_foot")
]
FEET = list(T2M.foot_joints)

#: 12 varied sentences nobody tuned the fit to.
SENTENCES = [
    "a person walks forward and then turns around.",
    "a man waves with his right hand.",
    "someone jumps up and down twice.",
    "a person kicks with the left leg.",
    "a person runs in a circle.",
    "a person sits down on a chair.",
    "the person raises both arms above the head.",
    "a person walks backwards slowly.",
    "a man dances happily.",
    "a person crawls on the floor.",
    "someone throws a ball with the right hand.",
    "a person stretches the arms to the sides and bends forward.",
]


def _bone_lengths(joints: np.ndarray) -> np.ndarray:
    parents = [max(p, 0) for p in T2M.parents]
    return np.linalg.norm(joints - joints[:, parents], axis=-1)[:, 1:]


@pytest.fixture(scope="module")
def generated() -> list[np.ndarray]:
    """Features (T, 263) of the 12 sentences from the bundled model, one thread."""
    import torch

    try:
        from dcmotion.app.assets import default_model
        from dcmotion.pipelines import TextToMotion
    except ImportError:
        from dcmotion.cli import default_model
        from dcmotion.pipeline import TextToMotion

    torch.set_num_threads(1)
    model = default_model()
    assert model is not None, "the bundled model is missing"
    pipe = TextToMotion.from_pretrained(model)
    return [pipe(text, seed=i).features[0].astype(np.float64) for i, text in enumerate(SENTENCES)]


def test_rigid_synthetic_joints_come_back_exactly():
    joints = synthetic_t2m_joints(frames=80, turn=np.pi)
    rigid = fit_skeleton(joints)
    assert isinstance(rigid, RigidMotion)
    assert np.abs(rigid.joints - joints).max() < 1 * MM
    np.testing.assert_allclose(rigid.root_translation, joints[:, 0], atol=1e-9)
    # rotations are proper and the leaves carry none of their own
    det = np.linalg.det(rigid.local_rotations)
    np.testing.assert_allclose(det, 1.0, atol=1e-9)
    for leaf in ("head", "left_wrist", "right_wrist", "left_foot", "right_foot"):
        assert (rigid.local_rotations[:, T2M.index(leaf)] == np.eye(3)).all()


def test_real_humanml3d_clip_comes_back_below_a_millimetre():
    joints = np.load(require(HUMANML3D_REF / "new_joints" / "000000.npy")).astype(np.float64)
    rigid = fit_skeleton(joints)
    assert np.abs(rigid.joints - joints).max() < 1 * MM  # measured 4e-7 m


def test_noisy_real_clip_keeps_the_skeleton_and_removes_noise():
    clean = np.load(require(HUMANML3D_REF / "new_joints" / "000000.npy")).astype(np.float64)
    noisy = clean + np.random.default_rng(0).normal(0.0, 1 * CM, clean.shape)
    rigid = fit_skeleton(noisy)
    np.testing.assert_allclose(
        _bone_lengths(rigid.joints),
        np.broadcast_to(T2M.target_bone_lengths[1:], (len(clean), 21)),
        atol=1 * MM,
    )
    err_noisy = np.linalg.norm(noisy - clean, axis=-1).mean()
    err_fit = np.linalg.norm(rigid.joints - clean, axis=-1).mean()
    assert err_fit < 0.8 * err_noisy, (err_fit, err_noisy)
    ends = np.linalg.norm(rigid.joints - noisy, axis=-1)[:, END_EFFECTORS]
    assert ends.mean() < 1.5 * CM


def test_generated_motions_bone_lengths_end_effectors_and_planted_feet(generated):
    contact = feature_layout("t2m")["foot_contact"]
    errors, raw_bone_err = [], []
    for features in generated:
        joints = features_to_joints(features)
        rigid = fit_skeleton(features)
        raw_bone_err.append(np.abs(_bone_lengths(joints) - T2M.target_bone_lengths[1:]).max())
        # bone lengths: the skeleton's, by construction
        assert np.abs(_bone_lengths(rigid.joints) - T2M.target_bone_lengths[1:]).max() < 1 * MM
        ends = np.linalg.norm(rigid.joints - joints, axis=-1)[:, END_EFFECTORS]
        errors.append(ends)
        # feet the fit pins (contact channel on, consistent with the joints) stand still
        _, pinned = foot_targets(
            joints, features[:, contact], FEET, step_limit=T2M.contact_threshold
        )
        both = (pinned[1:] > 0) & (pinned[:-1] > 0)
        moves = np.linalg.norm(np.diff(rigid.joints[:, FEET], axis=0), axis=-1)
        if both.any():
            assert moves[both].max() < 1 * CM
        # smooth: no more acceleration than the generated joints had (plus a little)
        acc = lambda x: np.linalg.norm(np.diff(x, 2, axis=0), axis=-1).mean()  # noqa: E731
        assert acc(rigid.joints) < 1.25 * acc(joints) + 1 * MM
    assert max(raw_bone_err) > 5 * CM  # the generated skeletons are far from rigid
    all_errors = np.concatenate([e.ravel() for e in errors])
    assert all_errors.mean() < 2 * CM  # measured 0.35 cm
    assert np.percentile(all_errors, 99) < 3 * CM  # measured 2.2 cm
    # measured 6.1 cm: a planted toe of "a man dances happily." whose generated foot bone is
    # 4.2 cm longer than the skeleton's, so no rigid foot on the pinned ankle reaches it
    assert all_errors.max() < 8 * CM


def test_planted_foot_pin_is_still_and_fades_out():
    frames = 30
    joints = np.zeros((frames, 22, 3))
    joints[:, FEET[0], 0] = np.linspace(0.0, 0.06, frames)  # slides 6 cm over the clip
    contacts = np.zeros((frames, 4))
    contacts[5:20, 0] = 1.0
    targets, pinned = foot_targets(joints, contacts, FEET, blend=4)
    run = targets[5:20, FEET[0]]
    np.testing.assert_allclose(run, run.mean(0, keepdims=True).repeat(15, 0), atol=1e-12)
    assert pinned[5:20, 0].all() and not pinned[:5, 0].any() and not pinned[20:, 0].any()
    np.testing.assert_allclose(targets[25:, FEET[0]], joints[25:, FEET[0]], atol=1e-12)
    assert np.abs(np.diff(targets[:, FEET[0], 0])).max() < 0.01
    # a foot that slides far while labelled planted is left alone
    joints[:, FEET[1], 0] = np.linspace(0.0, 1.0, frames)
    contacts[:, 1] = 1.0
    targets, pinned = foot_targets(joints, contacts, FEET, step_limit=0.002, max_spread=0.1)
    assert not pinned[:, 1].any()
    np.testing.assert_allclose(targets[:, FEET[1]], joints[:, FEET[1]])


def test_a_toe_pinned_with_its_ankle_is_pinned_at_the_rigid_foot_length():
    """A generated foot 3 cm longer than the skeleton's: with foot_lengths the toe's pin moves
    onto the bone's sphere around the ankle's pin, along the direction between the two; a toe
    planted while its ankle is not keeps its own mean."""
    frames, bone = 20, 0.14
    joints = np.zeros((frames, 22, 3))
    joints[:, FEET[1]] = [0.0, 0.0, bone + 0.03]  # left toe, in front of the left ankle
    joints[:, FEET[3]] = [0.5, 0.0, bone - 0.02]  # right toe; right ankle at x = 0.5
    joints[:, FEET[2]] = [0.5, 0.0, 0.0]
    contacts = np.zeros((frames, 4))
    contacts[2:12, [0, 1]] = 1.0  # left ankle and toe planted together
    contacts[2:12, 3] = 1.0  # right toe planted alone
    targets, pinned = foot_targets(joints, contacts, FEET, foot_lengths=[bone, 0.15])
    np.testing.assert_allclose(targets[2:12, FEET[0]], 0.0, atol=1e-12)  # the ankle's own pin
    np.testing.assert_allclose(targets[2:12, FEET[1]], [[0.0, 0.0, bone]] * 10, atol=1e-12)
    np.testing.assert_allclose(targets[2:12, FEET[3]], joints[2:12, FEET[3]], atol=1e-12)
    plain, plain_pinned = foot_targets(joints, contacts, FEET)
    np.testing.assert_array_equal(pinned, plain_pinned)  # which rows are pinned is unchanged
    np.testing.assert_allclose(plain[2:12, FEET[1]], joints[2:12, FEET[1]], atol=1e-12)
    with pytest.raises(ValueError, match="foot_lengths"):
        foot_targets(joints, contacts, FEET, foot_lengths=[bone, np.nan])


def test_bad_motions_are_refused():
    joints = synthetic_t2m_joints(frames=10)
    with pytest.raises(MotionShapeError, match=r"\(T, 22, 3\)"):
        fit_skeleton(joints[:, :21])
    bad = joints.copy()
    bad[3, 4, 1] = np.nan
    with pytest.raises(MotionShapeError, match="finite"):
        fit_skeleton(bad)
    with pytest.raises(MotionShapeError, match="at least 1 frame"):
        fit_skeleton(joints[:0])
    with pytest.raises(ValueError, match="fps"):
        fit_skeleton(joints, fps=0)


def test_written_generated_motions_keep_every_foot_they_call_planted_still(generated, tmp_path):
    """The files `generate` writes: wherever the written features' contact channels call a foot
    joint planted, the written joints move it less than 1 cm to the next frame; the labels the
    fitted motion cannot honour (a generated foot gliding under "planted") are the ones dropped."""
    import json

    from dcmotion.io.outputs import StagedOutputs, write_motion

    contact = feature_layout("t2m")["foot_contact"]
    model_rows = written_rows = 0
    with StagedOutputs(tmp_path / "out") as out:
        for i, features in enumerate(generated):
            joints = features_to_joints(features)
            write_motion(out, f"m{i}", features, joints, "t2m", 20.0, "x", {}, video=None)
    for i, features in enumerate(generated):
        feats = np.load(tmp_path / "out" / f"m{i}.npy")
        written = np.load(tmp_path / "out" / f"m{i}_joints.npy")
        record = json.loads((tmp_path / "out" / f"m{i}.json").read_text())
        planted = feats[:-1, contact] > 0.5
        moves = np.linalg.norm(np.diff(written[:, FEET], axis=0), axis=-1)
        if planted.any():
            assert moves[planted].max() < 1 * CM
        # every other channel is the model's, and only labels the model set survive
        others = np.ones(feats.shape[1], bool)
        others[contact] = False
        np.testing.assert_allclose(feats[:, others], features[:, others], atol=1e-5)
        assert not (planted & ~(features[:-1, contact] > 0.5)).any()
        model_rows += record["foot_contacts"]["model_planted_steps"]
        written_rows += record["foot_contacts"]["written_planted_steps"]
        assert record["foot_contacts"]["written_planted_steps"] == planted.sum()
    # the bundled model marks gliding feet as planted: measured 41 % of its labels kept
    assert 0.2 * model_rows < written_rows < model_rows


def test_many_iterations_on_generated_motions_stay_solvable_and_converged(generated):
    """The damping has a floor: long runs of accepted steps on non-rigid joints (a twist the
    joints do not constrain) once made the normal matrix singular (LinAlgError at 24 steps)."""
    for features in generated[:4]:
        target = features_to_joints(features)
        six, many = fit_skeleton(features), fit_skeleton(features, iterations=40)
        err = [np.linalg.norm(r.joints - target, axis=-1).mean() for r in (six, many)]
        assert np.isfinite(many.joints).all()
        assert err[1] <= err[0] + 0.5 * MM  # six steps are as close as forty, to 0.5 mm
