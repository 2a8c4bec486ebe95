"""What `dcmotion.io.render` promises: frame counts and rates, sides that can be told apart and are
not mirrored, an upright figure that moves, GIF/MP4/PNG outputs, and no file left on failure."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from dcmotion.io import render
from dcmotion.io.render import (
    CENTER_COLOR,
    LEFT_COLOR,
    RIGHT_COLOR,
    chain_sides,
    load_joints,
    render_frames,
    render_motion,
    save_contact_sheet,
)
from dcmotion.motion import MotionShapeError, get_skeleton
from tests.conftest import HUMANML3D_REF, require, synthetic_motion

SMALL = (160, 160)  # keeps each render in the tens of milliseconds


def rest_pose(skeleton: str = "t2m") -> np.ndarray:
    """(J, 3) the skeleton's rest pose (arms down, feet forward), facing +Z, standing on y = 0."""
    skel = get_skeleton(skeleton)
    pose = np.zeros((skel.num_joints, 3))
    for parent, child in skel.bones:
        pose[child] = pose[parent] + skel.target_offsets[child]
    pose[:, 1] -= pose[:, 1].min()
    return pose


def walking_pose(skeleton: str = "t2m", frames: int = 10) -> np.ndarray:
    """(T, J, 3) the rest pose sliding sideways by 5 cm a frame (in the skeleton's units)."""
    skel = get_skeleton(skeleton)
    joints = np.repeat(rest_pose(skeleton)[None], frames, axis=0)
    joints[:, :, 0] += np.arange(frames)[:, None] * 0.05 / skel.unit_scale
    return joints


def color_mask(image: np.ndarray, rgb: tuple[int, int, int], tol: float = 40.0) -> np.ndarray:
    return np.linalg.norm(image.astype(float) - np.array(rgb, dtype=float), axis=-1) < tol


def gif_durations(path) -> list[int]:
    with Image.open(path) as im:
        out = []
        for i in range(im.n_frames):
            im.seek(i)
            out.append(im.info["duration"])
        return out


# --- sides ---------------------------------------------------------------------------------------
def test_chain_sides_follow_the_skeletons_left_and_right_joints():
    assert chain_sides("t2m") == ["right", "left", "center", "right", "left"]
    # KIT: HumanML3D's face_joints / foot contacts call the 11.. and 5.. chains right
    assert chain_sides("kit") == ["right", "left", "center", "right", "left"]


def test_both_side_colours_are_drawn_and_clearly_different():
    frame = render_frames(walking_pose(frames=2), size=SMALL)[0]
    assert color_mask(frame, LEFT_COLOR).sum() > 30
    assert color_mask(frame, RIGHT_COLOR).sum() > 30
    assert np.linalg.norm(np.subtract(LEFT_COLOR, RIGHT_COLOR)) > 150


def _figure_centroid(frame: np.ndarray, *colors) -> np.ndarray:
    """Mean (x right, y up) screen position of the pixels of these colours."""
    mask = np.any([color_mask(frame, c) for c in colors], axis=0)
    rows, cols = np.nonzero(mask)
    return np.array([cols.mean(), -rows.mean()])


@pytest.mark.parametrize("azim", [-60.0, 30.0, 135.0, -150.0])
def test_not_mirrored_from_any_camera(azim):
    """The picture keeps the data's handedness, and the left colour is on the +X side.

    Seen from above (any camera with elev > 0), turning from +X to +Z is clockwise in a
    right-handed, Y-up world; a mirrored drawing would make it anticlockwise.
    """
    screen = {}
    for axis in (0, 2):
        joints = np.repeat(rest_pose()[None], 11, axis=0)
        joints[:, :, axis] += np.linspace(0.0, 1.0, 11)[:, None]  # walk 1 m along the axis
        first, last = render_frames(
            joints, size=(200, 200), elev=30.0, azim=azim, frames=[0, 10], show_clock=False
        )
        screen[axis] = _figure_centroid(last, LEFT_COLOR, RIGHT_COLOR) - _figure_centroid(
            first, LEFT_COLOR, RIGHT_COLOR
        )
    cross = screen[0][0] * screen[2][1] - screen[0][1] * screen[2][0]
    assert cross < 0, "drawing is mirrored"
    frame = render_frames(rest_pose()[None], size=(200, 200), elev=30.0, azim=azim)[0]
    left_minus_right = _figure_centroid(frame, LEFT_COLOR) - _figure_centroid(frame, RIGHT_COLOR)
    assert left_minus_right @ screen[0] > 0, "left colour is not on the body's +X side"


@pytest.mark.parametrize("azim, left_on_viewers_right", [(-90.0, True), (90.0, False)])
def test_front_and_back_views(azim, left_on_viewers_right):
    """azim=-90 looks at the canonical pose (facing +Z) from the front: its left (+X) is on the
    viewer's right, as when facing a person; azim=90 looks from behind."""
    frame = render_frames(rest_pose()[None], size=(200, 200), elev=5.0, azim=azim)[0]
    left_x = np.nonzero(color_mask(frame, LEFT_COLOR))[1].mean()
    right_x = np.nonzero(color_mask(frame, RIGHT_COLOR))[1].mean()
    assert (left_x > right_x) == left_on_viewers_right


@pytest.mark.parametrize("skeleton", ["t2m", "kit"])
def test_upright_head_on_top(skeleton):
    """Y up in the data is up in the picture: the head marker is the highest limb pixel."""
    frame = render_frames(
        rest_pose(skeleton)[None],
        skeleton,
        size=(200, 200),
        elev=5.0,
        azim=-90.0,
        show_clock=False,
        show_legend=False,
    )[0]
    centre_rows = np.nonzero(color_mask(frame, CENTER_COLOR))[0]
    limb_rows = np.nonzero(color_mask(frame, LEFT_COLOR) | color_mask(frame, RIGHT_COLOR))[0]
    assert centre_rows.min() < limb_rows.min()  # head above the shoulders
    assert limb_rows.max() > centre_rows.max()  # feet below the pelvis


def test_whole_motion_stays_in_view():
    """A motion that travels 2 m: the figure never touches the image border."""
    joints = walking_pose(frames=41)
    frames = render_frames(joints, size=SMALL, frames=[0, 40], show_clock=False, show_legend=False)
    for frame in frames:
        drawn = color_mask(frame, LEFT_COLOR) | color_mask(frame, RIGHT_COLOR)
        rows, cols = np.nonzero(drawn)
        assert rows.min() > 0 and cols.min() > 0
        assert rows.max() < frame.shape[0] - 1 and cols.max() < frame.shape[1] - 1


# --- frames --------------------------------------------------------------------------------------
def test_frames_array_shape_and_dtype():
    frames = render_frames(walking_pose(frames=5), size=(180, 140))
    assert frames.shape == (5, 140, 180, 3) and frames.dtype == np.uint8
    assert render_frames(walking_pose(frames=5), size=SMALL, frames=[4, 0]).shape[0] == 2


def test_pixels_change_when_the_figure_moves_and_not_the_background():
    frames = render_frames(walking_pose(frames=3), size=SMALL, show_clock=False)
    assert (frames[0] != frames[2]).any(axis=-1).sum() > 50
    still = render_frames(np.repeat(rest_pose()[None], 3, axis=0), size=SMALL, show_clock=False)
    assert (still[0] == still[2]).all()  # fixed camera and bounds: nothing jumps


def test_caption_title_is_drawn_and_wrapped():
    long = "a person walks forward, turns around to the left, and walks back " * 3
    plain = render_frames(walking_pose(frames=1), size=(240, 240))[0]
    titled = render_frames(walking_pose(frames=1), size=(240, 240), caption=long)[0]
    dark = lambda im: (im[:40].astype(int).sum(-1) < 200).sum()  # noqa: E731
    assert dark(titled) > dark(plain) + 50


# --- files ---------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "skeleton, fps, delay_ms", [("t2m", None, 50), ("kit", None, 80), ("t2m", 10.0, 100)]
)
def test_gif_frame_count_and_rate(tmp_path, skeleton, fps, delay_ms):
    import imageio.v3 as iio

    out = render_motion(
        tmp_path / "clip.gif", walking_pose(skeleton, frames=7), skeleton, fps=fps, size=SMALL
    )
    assert iio.imread(out, index=None).shape == (7, SMALL[1], SMALL[0], 3)
    assert gif_durations(out) == [delay_ms] * 7


def test_gif_keeps_the_colours(tmp_path):
    import imageio.v3 as iio

    out = render_motion(tmp_path / "clip.gif", walking_pose(frames=3), size=SMALL)
    first = iio.imread(out, index=0)[..., :3]
    assert color_mask(first, LEFT_COLOR).sum() > 30 and color_mask(first, RIGHT_COLOR).sum() > 30


def test_mp4(tmp_path):
    import imageio.v3 as iio

    out = render_motion(tmp_path / "clip.mp4", walking_pose(frames=8), size=(161, 161), fps=20)
    frames = iio.imread(out, index=None, plugin="FFMPEG")
    assert frames.shape == (8, 160, 160, 3)  # made even for H.264
    assert iio.immeta(out, plugin="FFMPEG")["fps"] == pytest.approx(20.0)


def test_contact_sheet(tmp_path):
    import imageio.v3 as iio

    out = save_contact_sheet(
        tmp_path / "sheet.png",
        walking_pose(frames=20),
        frames=4,
        tile_size=(100, 120),
        caption="a person slides left",
    )
    sheet = iio.imread(out)
    assert sheet.shape[1] == 400 and sheet.shape[0] > 120
    one = iio.imread(
        save_contact_sheet(
            tmp_path / "one.png", walking_pose(frames=20), frames=[19], tile_size=(100, 120)
        )
    )
    assert one.shape[1] == 100


@pytest.mark.parametrize("error", [RuntimeError("disk full"), KeyboardInterrupt()])
def test_failed_write_leaves_no_file_and_keeps_the_old_one(tmp_path, monkeypatch, error):
    def half_write(path, *args):
        path.write_bytes(b"GIF89a half")
        raise error

    monkeypatch.setattr(render, "_write_video", half_write)
    with pytest.raises(type(error)):
        render_motion(tmp_path / "new.gif", walking_pose(frames=3), size=SMALL)
    (tmp_path / "old.gif").write_bytes(b"previous")
    with pytest.raises(type(error)):
        render_motion(tmp_path / "old.gif", walking_pose(frames=3), size=SMALL)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["old.gif"]
    assert (tmp_path / "old.gif").read_bytes() == b"previous"


# --- bad input -----------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "joints, match",
    [
        (np.zeros((5, 21, 3)), r"\(T, 22, 3\)"),
        (np.zeros((5, 22)), r"\(T, 22, 3\)"),
        (np.zeros((1, 22, 3)), "at least 2"),
        (np.full((5, 22, 3), np.nan), "NaN"),
    ],
)
def test_bad_joints_are_refused_before_any_file(tmp_path, joints, match):
    with pytest.raises(MotionShapeError, match=match):
        render_motion(tmp_path / "x.gif", joints, size=SMALL)
    assert list(tmp_path.iterdir()) == []


def test_unknown_format_and_bad_fps(tmp_path):
    with pytest.raises(ValueError, match="expected one of"):
        render_motion(tmp_path / "x.avi", walking_pose(frames=3))
    with pytest.raises(ValueError, match="fps"):
        render_motion(tmp_path / "x.gif", walking_pose(frames=3), fps=0)
    assert list(tmp_path.iterdir()) == []


# --- loading motions -----------------------------------------------------------------------------
def test_load_joints_reads_features_joints_and_normalised_features(tmp_path):
    from dcmotion.motion import Normalizer, features_to_joints, joints_to_features

    joints = synthetic_motion("kit", frames=12)
    feats = joints_to_features(joints, "kit").astype(np.float32)
    np.save(tmp_path / "feats.npy", feats)
    loaded, skel = load_joints(tmp_path / "feats.npy")
    assert skel.name == "kit" and loaded.shape == (11, 21, 3)
    np.testing.assert_allclose(loaded, features_to_joints(feats, "kit"), atol=1e-3)

    mean, std = feats.mean(0), feats.std(0) + 0.5
    np.save(tmp_path / "mean.npy", mean)
    np.save(tmp_path / "std.npy", std)
    np.save(tmp_path / "norm.npy", Normalizer(mean, std, skeleton="kit").normalize(feats))
    denorm, _ = load_joints(
        tmp_path / "norm.npy", mean=tmp_path / "mean.npy", std=tmp_path / "std.npy"
    )
    np.testing.assert_allclose(denorm, loaded, atol=1e-2)


def test_reference_clip_kicks_with_the_left_leg():
    """The real clip: the left-coloured chain holds the foot that rises over a metre."""
    joints, skel = load_joints(require(HUMANML3D_REF / "new_joint_vecs" / "000000.npy"))
    sides = chain_sides(skel)
    left_leg = next(c for c, s in zip(skel.kinematic_chains, sides) if s == "left" and 0 in c)
    right_leg = next(c for c, s in zip(skel.kinematic_chains, sides) if s == "right" and 0 in c)
    assert joints[:, left_leg[-1], 1].max() > 1.0 > 0.2 > joints[:, right_leg[-1], 1].max()
