"""What `dcmotion.io.fastrender` promises: the camera's known answers, bones drawn where the
projection puts the joints, and frames that GIF and MP4 readers get back unchanged in count,
rate and colours."""

from __future__ import annotations

import numpy as np
import pytest

from dcmotion.io import render
from dcmotion.io.fastrender import Camera
from dcmotion.io.render import CENTER_COLOR, LEFT_COLOR, RIGHT_COLOR, render_motion
from dcmotion.motion import get_skeleton
from tests.test_render import color_mask, gif_durations, rest_pose, walking_pose


def test_camera_from_the_front_keeps_the_right_hand_rule():
    """elev 0, azim -90: the eye is on +Z looking at -Z; +X is screen right, +Y screen up, and
    a point straight behind another along the line of sight lands on the same spot."""
    cam = Camera(np.zeros(3), radius=1.0, elev=0.0, azim=-90.0)
    np.testing.assert_allclose(cam.towards, [0.0, 0.0, 1.0], atol=1e-12)
    uv = cam.project(np.array([[0, 0, 0], [0.5, 0, 0], [0, 0.5, 0]], dtype=float))
    np.testing.assert_allclose(uv[0], [0.0, 0.0], atol=1e-12)
    assert uv[1, 0] > 0 and abs(uv[1, 1]) < 1e-12  # +X right
    assert uv[2, 1] > 0 and abs(uv[2, 0]) < 1e-12  # +Y up
    near, far = cam.eye + 0.5 * (np.array([0.3, 0.2, 0.0]) - cam.eye), np.array([0.3, 0.2, 0.0])
    np.testing.assert_allclose(cam.project(near), cam.project(far), atol=1e-12)
    # perspective: the same offset looks smaller farther away
    assert cam.project(np.array([0.5, 0, -1.0]))[0] < uv[1, 0]


def test_camera_fit_fills_the_box_and_centres_the_content():
    cam = Camera(np.zeros(3), radius=1.0, elev=20.0, azim=-60.0)
    content = np.random.default_rng(0).normal(size=(50, 3))
    cam.fit(content, (10.0, 20.0, 210.0, 120.0))
    px = cam.pixels(content)
    lo, hi = px.min(0), px.max(0)
    np.testing.assert_allclose((lo + hi) / 2, [110.0, 70.0], atol=1e-9)
    # one side fills 94% of the box, the other fits inside it
    fill = (hi - lo) / np.array([200.0, 100.0])
    assert max(fill) == pytest.approx(0.94) and min(fill) <= 0.94 + 1e-9


def _scene(joints, size=(200, 200), **kwargs):
    skel = get_skeleton("t2m")
    return render._scene(
        joints * skel.unit_scale,
        skel,
        fps=20.0,
        caption=None,
        size=size,
        elev=kwargs.pop("elev", 20.0),
        azim=kwargs.pop("azim", -60.0),
        show_clock=False,
        show_legend=False,
    )


def test_bones_are_drawn_where_the_projection_puts_them():
    """A known answer on the rest pose: the middle of every bone's projected segment has that
    chain's side colour (or a nearer chain's, where two cross), the head joint has the head's
    colour, and a pixel far from every joint is page or ground."""
    skel = get_skeleton("t2m")
    joints = rest_pose()[None]
    scene = _scene(joints, elev=5.0, azim=-90.0)
    frame = scene.frame(0)
    px = scene.camera.pixels(joints[0] * skel.unit_scale)
    colours = {"left": LEFT_COLOR, "right": RIGHT_COLOR, "center": CENTER_COLOR}
    hits = checked = 0
    for chain, side in zip(skel.kinematic_chains, render.chain_sides(skel)):
        for a, b in zip(chain[:-1], chain[1:]):
            x, y = np.round((px[a] + px[b]) / 2).astype(int)
            checked += 1
            hits += color_mask(frame[y : y + 1, x : x + 1], colours[side], tol=1.0).all()
    assert hits >= checked - 2  # the two hip bones may lie under the spine's start
    hx, hy = np.round(px[scene.head]).astype(int)
    assert color_mask(frame[hy : hy + 1, hx : hx + 1], CENTER_COLOR, tol=1.0).all()
    body = np.any([color_mask(frame, c) for c in colours.values()], axis=0)
    rows, cols = np.nonzero(body)
    dist = np.hypot(cols[:, None] - px[None, :, 0], rows[:, None] - px[None, :, 1]).min(1)
    # every drawn pixel is near the skeleton: within half a bone of some joint's segment
    longest = max(np.linalg.norm(px[a] - px[b]) for a, b in skel.bones)
    assert dist.max() <= longest / 2 + scene.bone_width + scene.head_radius


def test_depth_order_puts_the_near_arm_on_top():
    """Seen from the figure's left (+X), the left chains are nearer and are drawn last."""
    skel = get_skeleton("t2m")
    scene = _scene(rest_pose()[None], elev=5.0, azim=0.0)
    sides = render.chain_sides(skel)
    last_two = [sides[i] for i in scene.order[0][-2:]]
    assert last_two == ["left", "left"]


@pytest.mark.parametrize("frames, fps, delay", [(13, None, 50), (5, 12.5, 80)])
def test_gif_frames_rate_and_colours_read_back(tmp_path, frames, fps, delay):
    import imageio.v3 as iio

    joints = walking_pose(frames=frames)
    out = render_motion(tmp_path / "a.gif", joints, fps=fps, size=(160, 120))
    video = iio.imread(out, index=None)[..., :3]
    assert video.shape == (frames, 120, 160, 3)
    assert gif_durations(out) == [delay] * frames
    expected = render.render_frames(joints, fps=fps, size=(160, 120))
    np.testing.assert_array_equal(video, expected)  # palette frames: stored without loss


def test_mp4_frames_and_rate_read_back(tmp_path):
    import imageio.v3 as iio

    joints = walking_pose(frames=9)
    out = render_motion(tmp_path / "a.mp4", joints, size=(160, 120), fps=25.0)
    video = iio.imread(out, index=None, plugin="FFMPEG")
    assert video.shape == (9, 120, 160, 3)
    assert iio.immeta(out, plugin="FFMPEG")["fps"] == pytest.approx(25.0)
    expected = render.render_frames(joints, fps=25.0, size=(160, 120))
    # lossy H.264: close on average, the figure's colours still there
    assert np.abs(video.astype(int) - expected.astype(int)).mean() < 6.0
    assert color_mask(video[0], LEFT_COLOR).sum() > 20
