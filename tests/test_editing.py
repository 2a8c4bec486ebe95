"""Editing with the bundled model: ranges, prefix/suffix, in-betweening, upper body, sequences.

The source is real motion capture (HumanML3D clip 000000, 116 frames at 20 fps, "a man kicks
something or someone with his left leg") so seams are compared with real motion."""

import json

import numpy as np
import pytest

from dcmotion.app.assets import default_model
from dcmotion.app.cli import main
from dcmotion.motion.skeleton import get_skeleton
from dcmotion.pipelines.editing import (
    UPPER_BODY_JOINTS,
    EditError,
    compose,
    edit,
    inbetween,
    load_source,
)
from tests.conftest import HUMANML3D_REF, require

FAST = dict(candidates=4, steps=6, diffusion_steps=5)
CM = 0.01


@pytest.fixture(scope="module")
def pipe():
    import torch

    torch.set_num_threads(1)
    from dcmotion.pipelines import TextToMotion

    model = default_model()
    assert model is not None, "the bundled model is missing from src/dcmotion/assets/model"
    return TextToMotion.from_pretrained(model)


@pytest.fixture(scope="module")
def source():
    return np.load(require(HUMANML3D_REF / "new_joints" / "000000.npy")).astype(np.float64)


def _window_jerk(joints: np.ndarray, fps: float = 20.0) -> np.ndarray:
    """(T - 3,) mean joint jerk magnitude (m/s^3) of each 4-frame window."""
    return np.linalg.norm(np.diff(joints, n=3, axis=0), axis=-1).mean(-1) * fps**3


def test_regenerate_keeps_the_source_outside_and_joins_smoothly(pipe, source):
    res = edit(pipe, source, "a person raises both hands.", regenerate=[(1.5, 3.5)], seed=3, **FAST)
    a, b = 30, 70
    assert res.joints.shape == source.shape and res.features.shape == (len(source) - 1, 263)
    assert res.kept.sum() == len(source) - (b - a) and not res.kept[a:b].any()
    # outside the range: the source's own frames (the blend zones are inside the range)
    err = np.linalg.norm(res.joints[res.kept] - source[res.kept], axis=-1).max()
    assert err < 1e-5, err
    assert np.linalg.norm(res.joints[a:b] - source[a:b], axis=-1).mean() > 0.05  # it did change
    # no pop at the seams: the step across a seam is no bigger than the largest frame-to-frame
    # step of the real source, and the jerk around each seam stays within the source's range
    steps = np.linalg.norm(np.diff(source, axis=0), axis=-1).max(-1)
    for seam in (a, b):
        jump = np.linalg.norm(res.joints[seam] - res.joints[seam - 1], axis=-1).max()
        assert jump <= steps.max(), (seam, jump, steps.max())
        local = _window_jerk(res.joints[seam - 4 : seam + 4])
        assert local.max() <= _window_jerk(source).max(), (seam, local.max())
    seg = res.segments[0]
    assert (seg["start"], seg["end"]) == (a, b) and seg["text"] == "a person raises both hands."
    # the same seed gives the same edit; another seed another one
    again = edit(
        pipe, source, "a person raises both hands.", regenerate=[(1.5, 3.5)], seed=3, **FAST
    )
    np.testing.assert_array_equal(again.joints, res.joints)
    other = edit(
        pipe, source, "a person raises both hands.", regenerate=[(1.5, 3.5)], seed=4, **FAST
    )
    assert not np.allclose(other.joints[a:b], res.joints[a:b])


def test_several_ranges_and_ranges_at_the_ends(pipe, source):
    res = edit(pipe, source, "a person waves.", regenerate=["0-1.0", "3.0-5.8"], seed=0, **FAST)
    assert not res.kept[:20].any() and not res.kept[60:].any() and res.kept[20:60].all()
    np.testing.assert_allclose(res.joints[20:60], source[20:60], atol=1e-5)
    assert len(res.segments) == 2


def test_prefix_and_suffix_keep_their_frames(pipe, source):
    pre = edit(pipe, source, "a person walks forward.", prefix=2.0, seconds=5.0, seed=1, **FAST)
    assert pre.joints.shape[0] == 100 and pre.kept[:40].all() and not pre.kept[40:].any()
    np.testing.assert_allclose(pre.joints[:40], source[:40], atol=1e-5)
    assert np.linalg.norm(pre.joints[40] - pre.joints[39], axis=-1).max() < 0.1
    suf = edit(pipe, source, "a person walks forward.", suffix=2.0, seed=1, **FAST)
    assert suf.joints.shape[0] == len(source) and suf.kept[-40:].all()
    np.testing.assert_allclose(suf.joints[-40:], source[-40:], atol=1e-5)
    assert np.linalg.norm(suf.joints[-40] - suf.joints[-41], axis=-1).max() < 0.1


def test_inbetween_starts_at_a_and_ends_at_b(pipe, source):
    a = source[:40]
    b = source[60:].copy()
    b[..., 0] += 1.0  # B one metre to the side: the in-between has to get there
    res = inbetween(pipe, a, b, "a person walks to the right.", 3.0, seed=2, **FAST)
    n = 60
    assert res.joints.shape[0] == len(a) - 1 + n + len(b) - 1
    mid = res.joints[len(a) - 1 : len(a) - 1 + n]
    assert np.linalg.norm(mid[0] - a[-1], axis=-1).max() < 2 * CM
    assert np.linalg.norm(mid[-1] - b[0], axis=-1).max() < 2 * CM
    np.testing.assert_allclose(res.joints[: len(a)], a, atol=1e-5)
    np.testing.assert_allclose(res.joints[-len(b) :], b, atol=1e-5)


def test_upper_body_keeps_legs_and_trajectory(pipe, source):
    res = edit(pipe, source, "a person waves both hands.", upper_body=True, seed=0, **FAST)
    lower = [j for j in range(22) if j not in UPPER_BODY_JOINTS]
    np.testing.assert_allclose(res.joints[:, lower], source[:, lower], atol=1e-5)
    upper = list(UPPER_BODY_JOINTS)
    assert np.linalg.norm(res.joints[:, upper] - source[:, upper], axis=-1).mean() > 0.02
    assert res.segments[0]["joints"] == "upper body"


class RigidPipe:
    """A stand-in pipeline whose every sample is `motion` turned by `angle` about +Y and moved
    by `shift`: the known answer for the geometry of placing and re-attaching."""

    skeleton = "t2m"
    length_range = (40, 196)
    frame_unit = 4
    fps = 20.0

    def __init__(self, motion, angle=1.2, shift=(3.0, 0.0, -2.0)):
        c, s = np.cos(angle), np.sin(angle)
        rot = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
        self.moved = motion @ rot.T + np.asarray(shift)
        self.calls = []

    def __call__(self, texts, lengths, seed=0, **kw):
        from types import SimpleNamespace

        self.calls.append(lengths)
        frames = lengths[0]
        reps = -(-frames // len(self.moved))
        clip = np.concatenate([self.moved] * reps)[:frames]
        return SimpleNamespace(joints=[clip] * len(texts))


def test_geometry_is_exact_on_a_rigidly_moved_copy(source):
    """When the generated motion is the source itself, turned and moved, every edit must give
    the source back: placement undoes the rigid motion, the seams need no blending."""
    pipe = RigidPipe(source)
    up = edit(pipe, source, "x", upper_body=True, candidates=1)
    np.testing.assert_allclose(up.joints, source, atol=1e-5)
    # a range (frames 7-21): the window starting at the candidate's frame 6 is the source's own
    # frames 6-21, so the search must find it (offsets go in steps of 2), with no correction
    res = edit(pipe, source, "x", regenerate=[(0.35, 1.05)], candidates=1, blend=0.5)
    assert res.segments[0]["offset"] == 6 and res.segments[0]["seam_cost"] < 1e-6
    assert res.segments[0]["correction"] < 1e-6
    np.testing.assert_allclose(res.joints, source, atol=1e-5)
    # a continuation from frame 40: the rigid copy continues exactly
    pre = edit(pipe, source, "x", prefix=2.0, seconds=4.0, candidates=1)
    assert pre.segments[0]["offset"] == 0 or pre.segments[0]["seam_cost"] > 0
    skel = get_skeleton("t2m")
    for j in UPPER_BODY_JOINTS:  # bones of the re-attached upper body keep the source's lengths
        p = skel.parents[j]
        np.testing.assert_allclose(
            np.linalg.norm(up.joints[:, j] - up.joints[:, p], axis=-1),
            np.linalg.norm(source[:, j] - source[:, p], axis=-1),
            atol=1e-5,
        )


def test_compose_makes_one_continuous_motion(pipe):
    texts = ["a person walks forward.", "a person waves with the right hand.", "a person bows."]
    res = compose(pipe, texts, [3.0, 3.0, 2.0], seed=0, **FAST)
    assert res.joints.shape[0] == 160 and [s["start"] for s in res.segments] == [0, 60, 120]
    # the largest joint displacement per frame (m); a walk's swinging foot moves up to ~0.2 m a
    # frame, so a seam must be no jump: within what the actions themselves do (95th percentile;
    # concatenating without placing would jump by metres: the walk ends ~3 m from the origin)
    steps = np.linalg.norm(np.diff(res.joints, axis=0), axis=-1).max(-1)
    inside = np.percentile(np.delete(steps, [59, 119]), 95)
    for seam in (60, 120):
        assert steps[seam - 1] <= inside, (seam, steps[seam - 1], inside)
    with pytest.raises(EditError, match="3 actions but 2 durations"):
        compose(pipe, texts, [3.0, 3.0])
    with pytest.raises(EditError, match="action 2; the model generates at most 196 frames"):
        compose(pipe, texts[:2], [3.0, 9.8])


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(regenerate=[(5.0, 9.0)]), "outside the source"),
        (dict(regenerate=[(2.0, 2.0)]), "is empty"),
        (dict(regenerate=[(1.0, 3.0), (2.5, 4.0)]), "overlap"),
        (dict(regenerate=["1-2-3"]), "expected START-END"),
        (dict(regenerate=[(0.0, 5.8)]), "whole source"),
        (dict(prefix=9.0), "at most the source"),
        (dict(regenerate=[(1.0, 2.0)], prefix=1.0), "choose one edit"),
    ],
)
def test_bad_edits_are_refused(pipe, source, kwargs, message):
    with pytest.raises(EditError, match=message):
        edit(pipe, source, "a person waves.", **kwargs)


def test_bad_sources_are_refused(pipe, source, tmp_path):
    bad = source.copy()
    bad[10, 3, 1] = np.nan
    with pytest.raises(EditError, match="NaN or infinite positions \\(first at frame 10\\)"):
        edit(pipe, bad, "a person waves.", regenerate=[(1.0, 2.0)])
    with pytest.raises(EditError, match="expected t2m joints of shape"):
        edit(pipe, source[:, :21], "a person waves.", regenerate=[(1.0, 2.0)])
    with pytest.raises(EditError, match="prompt is empty"):
        edit(pipe, source, "  ", regenerate=[(1.0, 2.0)])
    np.save(tmp_path / "kit.npy", np.zeros((50, 251), np.float32))
    with pytest.raises(
        EditError, match="kit.npy: shape \\(50, 251\\) is a 'kit' motion, but skeleton 't2m'"
    ):
        load_source(tmp_path / "kit.npy")
    (tmp_path / "notes.txt").write_text("hello")
    with pytest.raises(EditError, match="unknown motion file type '.txt'"):
        load_source(tmp_path / "notes.txt")
    (tmp_path / "bad.bvh").write_text("HIERARCHY\nROOT Hips\n{\n")
    with pytest.raises(EditError, match="bad.bvh: not a readable BVH file"):
        load_source(tmp_path / "bad.bvh")


def test_bvh_round_trip_and_other_skeletons(source, tmp_path):
    from dcmotion.io.bvh import write_bvh

    write_bvh(tmp_path / "m.bvh", source, fps=20.0)
    back = load_source(tmp_path / "m.bvh")
    assert back.shape == source.shape
    assert np.linalg.norm(back - source, axis=-1).max() < 0.05  # target bone lengths in the BVH
    text = (tmp_path / "m.bvh").read_text().replace("left_hip", "LeftUpLeg")
    (tmp_path / "other.bvh").write_text(text)
    with pytest.raises(EditError, match="not on the t2m skeleton \\(no joint 'left_hip'"):
        load_source(tmp_path / "other.bvh")


def test_cli_edit_and_sequence_write_files(source, tmp_path, capsys):
    src = tmp_path / "src.npy"
    np.save(src, source.astype(np.float32))
    out = tmp_path / "edited"
    fast = ["--candidates", "3", "--steps", "5", "--diffusion-steps", "4", "--threads", "1"]
    assert (
        main(
            ["edit", str(src), "a person waves.", "--regenerate", "1.0-2.5", "-o", str(out), *fast]
        )
        == 0
    )
    rec = json.loads((out / "000_a_person_waves_edit.json").read_text())
    assert rec["frames"] == len(source) and rec["kept_frames"] == len(source) - 30
    assert rec["segments"][0]["start"] == 20 and rec["sources"] == [str(src)]
    # the written joints are the rigid skeleton fitted to the whole edit (as every output):
    # the kept frames stay within a centimetre of the source (measured 6 mm)
    kept = np.load(out / "000_a_person_waves_edit_joints.npy")[:20]
    assert np.linalg.norm(kept - source[:20], axis=-1).max() < 0.01
    assert (out / "000_a_person_waves_edit.glb").is_file()
    # bad input: exit 2, a message, nothing written
    bad_out = tmp_path / "bad"
    assert (
        main(
            [
                "edit",
                str(src),
                "a person waves.",
                "--regenerate",
                "4.0-9.0",
                "-o",
                str(bad_out),
                *fast,
            ]
        )
        == 2
    )
    assert "outside the source" in capsys.readouterr().err
    assert not bad_out.exists() or not any(bad_out.iterdir())
    assert main(["edit", "a person waves.", "--regenerate", "1-2", "-o", str(bad_out)]) == 2
    assert "expected 2 positional argument(s)" in capsys.readouterr().err
    seq = tmp_path / "seq"
    assert (
        main(
            [
                "generate",
                "--sequence",
                "a person walks forward.",
                "a person bows.",
                "--seconds",
                "2",
                "2",
                "-o",
                str(seq),
                "--steps",
                "5",
                "--diffusion-steps",
                "4",
                "--threads",
                "1",
            ]
        )
        == 0
    )
    rec = json.loads((seq / "000_a_person_walks_forward_sequence.json").read_text())
    assert rec["frames"] == 80 and rec["sequence"] == ["a person walks forward.", "a person bows."]
    assert (seq / "000_a_person_walks_forward_sequence.bvh").is_file()
    assert main(["generate", "--sequence", "a", "b", "--seconds", "2", "-o", str(bad_out)]) == 2
    assert "2 actions but --seconds has 1" in capsys.readouterr().err
