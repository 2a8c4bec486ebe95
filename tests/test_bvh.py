"""BVH reading (hand-made files with known forward kinematics, malformed files) and writing
(t2m motions round trip through a file)."""

import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dcmotion.io.bvh import (
    T2M_BVH_REST_DIRECTIONS,
    BvhMotion,
    format_bvh,
    parse_bvh,
    read_bvh,
    t2m_to_bvh,
    tree_forward_kinematics,
    write_bvh,
)
from dcmotion.io.files import MotionFileError
from dcmotion.motion import T2M, MotionShapeError, joints_to_features
from dcmotion.motion.rotation import euler_to_matrix

REFERENCE = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "humanml3d-reference"


def _bvh(text: str) -> str:
    return textwrap.dedent(text).lstrip("\n")


SIMPLE = _bvh("""
    HIERARCHY
    ROOT Hips
    {
      OFFSET 0 0 0
      CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
      JOINT Chest
      {
        OFFSET 0 1 0
        CHANNELS 3 Zrotation Xrotation Yrotation
        End Site
        {
          OFFSET 0 0 1
        }
      }
    }
    MOTION
    Frames: 2
    Frame Time: 0.0333333
    0 0 0 0 0 0 0 0 0
    1 2 3 90 0 0 0 90 0
    """)


def _write(tmp_path, text, name="clip.bvh"):
    path = tmp_path / name
    path.write_text(text)
    return path


# --- reading: known answers ----------------------------------------------------------------------
def test_simple_file_known_forward_kinematics(tmp_path):
    bvh = read_bvh(_write(tmp_path, SIMPLE))
    assert bvh.joint_names == ("Hips", "Chest") and bvh.parents == (-1, 0)
    assert bvh.channels[0] == (
        "Xposition",
        "Yposition",
        "Zposition",
        "Zrotation",
        "Xrotation",
        "Yrotation",
    )
    assert bvh.num_frames == 2 and bvh.fps == 30.0  # 0.0333333 s is 30 fps
    np.testing.assert_allclose(bvh.offsets, [[0, 0, 0], [0, 1, 0]])
    # frame 0: the rest pose; frame 1: root at (1, 2, 3) turned 90° about z (x -> y), so the
    # chest offset (0, 1, 0) points along -x; the chest's own 90° about x turns the end site
    # (0, 0, 1) to -y in its frame, which the root turns to +x
    np.testing.assert_allclose(bvh.positions[0], [[0, 0, 0], [0, 1, 0]], atol=1e-12)
    np.testing.assert_allclose(bvh.positions[1], [[1, 2, 3], [0, 2, 3]], atol=1e-12)
    assert bvh.end_site_names == ("Chest_end",)
    np.testing.assert_allclose(bvh.end_positions[:, 0], [[0, 1, 1], [1, 2, 3]], atol=1e-12)


def test_rotation_channel_order_is_the_multiplication_order():
    def child(order: str) -> np.ndarray:
        text = _bvh(f"""
            HIERARCHY
            ROOT a
            {{
              OFFSET 10 0 0
              CHANNELS 3 {" ".join(c + "rotation" for c in order)}
              JOINT b
              {{
                OFFSET 0 0 1
                CHANNELS 0
              }}
            }}
            MOTION
            Frames: 1
            Frame Time: 0.05
            90 90 0
            """)
        bvh = parse_bvh(text)
        np.testing.assert_allclose(bvh.positions[0, 0], [10, 0, 0])  # no position channels
        return bvh.positions[0, 1]

    # Rx(90) Ry(90) z = Rx(90) x = x;  Ry(90) Rx(90) z = Ry(90) (-y) = -y
    np.testing.assert_allclose(child("XYZ"), [11, 0, 0], atol=1e-12)
    np.testing.assert_allclose(child("YXZ"), [10, -1, 0], atol=1e-12)


@pytest.mark.parametrize("order", ["XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX"])
def test_every_euler_order_matches_scipy(order):
    rng = np.random.default_rng(0)
    angles = rng.uniform(-180, 180, (5, 3))
    offset = np.array([0.3, -0.5, 0.8])
    rows = "\n".join(" ".join(f"{v:.10f}" for v in row) for row in angles)
    text = (
        "HIERARCHY\nROOT a\n{\n OFFSET 0 0 0\n CHANNELS 3 "
        + " ".join(c + "rotation" for c in order)
        + f"\n JOINT b\n {{\n  OFFSET {offset[0]} {offset[1]} {offset[2]}\n  CHANNELS 0\n }}\n}}\n"
        + f"MOTION\nFrames: 5\nFrame Time: 0.05\n{rows}\n"
    )
    bvh = parse_bvh(text)
    expected = Rotation.from_euler(order, angles, degrees=True).apply(offset)  # intrinsic
    np.testing.assert_allclose(bvh.positions[:, 1], expected, atol=1e-9)


def test_position_channels_replace_the_offset_on_their_axes_and_scale_applies():
    text = _bvh("""
        HIERARCHY
        ROOT root
        {
          OFFSET 5 5 5
          CHANNELS 3 Zrotation Xrotation Yrotation
          JOINT arm
          {
            OFFSET 10 20 30
            CHANNELS 2 Yposition Zrotation
            JOINT hand
            {
              OFFSET 0 10 0
              CHANNELS 6 Xposition Yposition Zposition Xrotation Yrotation Zrotation
              End Site
              {
                OFFSET 1 0 0
              }
            }
          }
        }
        MOTION
        Frames: 1
        Frame Time: 0.01
        0 0 0 -7 90 4 5 6 0 0 0
        """)
    bvh = parse_bvh(text)
    assert bvh.fps == 100.0
    np.testing.assert_allclose(bvh.local_translations[0], [[5, 5, 5], [10, -7, 30], [4, 5, 6]])
    # arm turned 90° about z: the hand's translation (4, 5, 6) becomes (-5, 4, 6)
    np.testing.assert_allclose(bvh.positions[0], [[5, 5, 5], [15, -2, 35], [10, 2, 41]], atol=1e-12)
    np.testing.assert_allclose(bvh.end_positions[0, 0], [10, 3, 41], atol=1e-12)
    scaled = parse_bvh(text, scale=0.01)
    np.testing.assert_allclose(scaled.positions, bvh.positions * 0.01, atol=1e-12)
    np.testing.assert_allclose(scaled.end_positions, bvh.end_positions * 0.01, atol=1e-12)
    np.testing.assert_allclose(scaled.local_rotations, bvh.local_rotations)


def test_several_roots_tabs_crlf_and_braces_on_the_name_line():
    text = (
        "HIERARCHY\r\nROOT first {\r\n\tOFFSET 0 0 0\r\n\tCHANNELS 3 Xposition Yposition "
        "Zposition\r\n}\r\nROOT second\r\n{\r\n\tOFFSET 1 1 1\r\n\tCHANNELS 1 Yrotation\r\n"
        "\tJOINT tip\r\n\t{\r\n\t\tOFFSET 0 0 2\r\n\t\tCHANNELS 0\r\n\t}\r\n}\r\nMOTION\r\n"
        "Frames:\t2\r\nFrame Time:\t0.05\r\n1 2 3 90\r\n\r\n4 5 6 0\r\n"
    )
    bvh = parse_bvh(text)
    assert bvh.joint_names == ("first", "second", "tip") and bvh.parents == (-1, -1, 1)
    np.testing.assert_allclose(bvh.positions[:, 0], [[1, 2, 3], [4, 5, 6]])
    np.testing.assert_allclose(bvh.positions[:, 2], [[3, 1, 1], [1, 1, 3]], atol=1e-12)


def test_format_then_parse_is_lossless_to_six_decimals():
    bvh = parse_bvh(SIMPLE)
    again = parse_bvh(format_bvh(bvh))
    assert again.joint_names == bvh.joint_names and again.channels == bvh.channels
    np.testing.assert_allclose(again.values, bvh.values, atol=1e-6)
    np.testing.assert_allclose(again.end_site_offsets, bvh.end_site_offsets)
    assert again.frame_time == pytest.approx(bvh.frame_time)


def test_parsing_is_vectorised_and_fast():
    # 22 joints x 6 channels x 6,000 frames, the size of the longest Bandai-Namco clips x 3
    rng = np.random.default_rng(1)
    names = tuple(f"j{i}" for i in range(22))
    parents = (-1,) + tuple(range(21))
    chans = (("Xposition", "Yposition", "Zposition", "Zrotation", "Xrotation", "Yrotation"),) * 22
    motion = BvhMotion(
        names, parents, rng.normal(size=(22, 3)), chans, rng.uniform(-90, 90, (6000, 132)), 1 / 30
    )
    text = format_bvh(motion).encode()
    start = time.perf_counter()
    bvh = parse_bvh(text)
    bvh.positions
    elapsed = time.perf_counter() - start
    assert bvh.positions.shape == (6000, 22, 3)
    assert elapsed < 3.0, f"parsing and forward kinematics took {elapsed:.2f} s"


# --- reading: malformed files --------------------------------------------------------------------
def _error(tmp_path, text) -> str:
    path = _write(tmp_path, text, "bad.bvh")
    with pytest.raises(MotionFileError) as info:
        read_bvh(path)
    message = str(info.value)
    assert message.startswith(str(path)), message
    return message


def test_missing_file(tmp_path):
    with pytest.raises(MotionFileError, match="no such file"):
        read_bvh(tmp_path / "absent.bvh")


def test_missing_motion_section(tmp_path):
    message = _error(tmp_path, SIMPLE.split("MOTION")[0])
    assert "missing MOTION section" in message
    assert "not a BVH file" in _error(tmp_path, "Frames: 2\n1 2 3\n")


def test_fewer_frames_than_declared(tmp_path):
    message = _error(tmp_path, SIMPLE.replace("Frames: 2", "Frames: 3"))
    assert "ends after 2 frame lines, expected 3" in message


def test_more_frames_than_declared(tmp_path):
    message = _error(tmp_path, SIMPLE.replace("Frames: 2", "Frames: 1"))
    assert "line 20" in message and "more frame lines than the 1 declared" in message


def test_truncated_last_line(tmp_path):
    message = _error(tmp_path, SIMPLE.rstrip()[:-8])
    assert "line 20" in message and "frame 2 has 5 values, expected 9" in message
    assert "truncated" in message


def test_wrong_number_of_values_on_a_line(tmp_path):
    message = _error(tmp_path, SIMPLE.replace("0 0 0 0 0 0 0 0 0", "0 0 0 0 0 0 0 0 0 0"))
    assert "line 19" in message and "frame 1 has 10 values, expected 9" in message


def test_bad_numbers_name_the_line_and_channel(tmp_path):
    message = _error(tmp_path, SIMPLE.replace("1 2 3 90 0 0 0 90 0", "1 2 3 90 0 0 0 9o 0"))
    assert "line 20" in message and "value 8 (Chest Xrotation) is '9o'" in message
    message = _error(tmp_path, SIMPLE.replace("1 2 3 90 0 0 0 90 0", "1 2 nan 90 0 0 0 90 0"))
    assert "value 3 (Hips Zposition) is 'nan'" in message
    message = _error(tmp_path, SIMPLE.replace("OFFSET 0 1 0", "OFFSET 0 one 0"))
    assert "line 8" in message and "'one'" in message and "OFFSET y" in message
    message = _error(tmp_path, SIMPLE.replace("Frame Time: 0.0333333", "Frame Time: fast"))
    assert "line 18" in message and "Frame Time" in message


def test_unknown_channel_name(tmp_path):
    message = _error(
        tmp_path,
        SIMPLE.replace(
            "Zrotation Xrotation Yrotation\n  JOINT", "Zrotation Xrotaton Yrotation\n  JOINT"
        ),
    )
    assert "line 5" in message and "'Xrotaton'" in message and "Xposition" in message


def test_hierarchy_structure_errors(tmp_path):
    message = _error(tmp_path, SIMPLE.replace("CHANNELS 3 Zrotation Xrotation Yrotation\n", ""))
    assert "line 9" in message and "expected 'CHANNELS', got 'End'" in message
    message = _error(tmp_path, SIMPLE.replace("  }\n}\nMOTION", "  }\nMOTION"))
    assert "expected 'JOINT', 'End Site' or '}'" in message
    message = _error(tmp_path, SIMPLE.replace("JOINT Chest", "JOINT Hips"))
    assert "not used before" in message


# --- writing t2m motions -------------------------------------------------------------------------
def _t2m_rest_offsets() -> np.ndarray:
    """A t2m rest pose with plausible pelvis and spine3 child directions."""
    dirs = T2M_BVH_REST_DIRECTIONS.copy()
    dirs[[1, 2, 3]] = [[0.6, -0.8, 0.0], [-0.6, -0.8, 0.0], [0.0, 1.0, -0.1]]
    dirs[[12, 13, 14]] = [[0.0, 1.0, 0.05], [0.5, 0.85, -0.05], [-0.5, 0.85, -0.05]]
    dirs[0] = 0.0
    norms = np.linalg.norm(dirs, axis=-1, keepdims=True)
    return (
        np.divide(dirs, norms, out=np.zeros_like(dirs), where=norms > 0)
        * (T2M.target_bone_lengths[:, None])
    )


def synthetic_t2m_joints(frames=120, turn=2 * np.pi, yaw0=0.0, seed=0) -> np.ndarray:
    """(T, 22, 3) joints of a rigid t2m body with target bone lengths: smooth random local
    rotations of every joint (twist included) while the root walks and turns by `turn`."""
    rng = np.random.default_rng(seed)
    t = np.arange(frames)[:, None, None] / 20.0
    freq, phase = rng.uniform(0.2, 0.8, (1, 22, 3)), rng.uniform(0, 2 * np.pi, (1, 22, 3))
    angles = 0.5 * np.sin(2 * np.pi * freq * t + phase)  # (T, 22, 3) radians
    local = euler_to_matrix(angles, "ZXY")
    yaw = yaw0 + turn * np.linspace(0, 1, frames)
    local[:, 0] = euler_to_matrix(
        np.stack((yaw, 0.2 * angles[:, 0, 1], 0.2 * angles[:, 0, 2]), -1), "YXZ"
    )
    trans = np.broadcast_to(_t2m_rest_offsets(), (frames, 22, 3)).copy()
    trans[:, 0] = np.stack((np.sin(yaw), 0.9 + 0.03 * np.sin(6 * t[:, 0, 0]), np.cos(yaw)), -1)
    return tree_forward_kinematics(T2M.parents, trans, local)[0]


def _read_t2m(path) -> np.ndarray:
    bvh = read_bvh(path)
    return bvh.positions[:, [bvh.index(n) for n in T2M.joint_names]]


def test_written_file_has_the_t2m_skeleton(tmp_path):
    path = tmp_path / "out.bvh"
    write_bvh(path, synthetic_t2m_joints(frames=10))
    bvh = read_bvh(path)
    assert sorted(bvh.joint_names) == sorted(T2M.joint_names)
    assert bvh.joint_names[0] == "pelvis" and bvh.parents[0] == -1
    assert bvh.channels[0][:3] == ("Xposition", "Yposition", "Zposition")
    assert all(len(c) == 3 and all(n.endswith("rotation") for n in c) for c in bvh.channels[1:])
    assert bvh.frame_time == pytest.approx(0.05) and bvh.num_frames == 10
    # bone lengths are the t2m target lengths, in metres
    for j, name in enumerate(bvh.joint_names[1:], start=1):
        length = np.linalg.norm(bvh.offsets[j])
        assert length == pytest.approx(T2M.target_bone_lengths[T2M.index(name)], abs=1e-6)
    ends = {bvh.joint_names[p] for p in bvh.end_site_parents}
    assert ends == {"head", "left_wrist", "right_wrist", "left_foot", "right_foot"}
    # rest pose: Y up, facing +Z, left on +X, standing on the floor, about 1.7 m tall
    rest = tree_forward_kinematics(
        bvh.parents, bvh.offsets[None], np.eye(3)[None, None].repeat(22, 1)
    )[0][0]
    at = {n: rest[i] for i, n in enumerate(bvh.joint_names)}
    assert at["head"][1] > at["pelvis"][1] > at["left_knee"][1]
    assert at["left_shoulder"][0] > 0 > at["right_shoulder"][0]
    assert at["left_foot"][2] > at["left_ankle"][2]
    assert rest[:, 1].min() == pytest.approx(0.0, abs=1e-6)
    assert 1.5 < at["head"][1] + 0.12 < 1.9


def test_reference_motion_round_trip(tmp_path):
    path = REFERENCE / "new_joints" / "000000.npy"
    if not path.is_file():
        pytest.skip(f"{path} not found (../shared is absent)")
    joints = np.load(path).astype(np.float64)
    write_bvh(tmp_path / "ref.bvh", joints)
    back = _read_t2m(tmp_path / "ref.bvh")
    assert back.shape == joints.shape
    assert np.abs(back - joints).max() < 1e-5  # measured 1.5e-6 m; 6-decimal text is the limit


def test_features_are_accepted_and_give_the_same_file(tmp_path):
    # features are their joints plus the foot contact channels, which pin planted feet
    joints = synthetic_t2m_joints(frames=40, turn=1.0)
    features = joints_to_features(joints, fix_heading_wrap=True)
    from dcmotion.motion import feature_layout, features_to_joints

    contacts = features[:, feature_layout("t2m")["foot_contact"]]
    assert contacts.max() == 1.0  # some foot is planted, so the contacts matter
    write_bvh(tmp_path / "a.bvh", features)
    write_bvh(tmp_path / "b.bvh", features_to_joints(features), contacts=contacts)
    write_bvh(tmp_path / "c.bvh", features_to_joints(features))
    assert (tmp_path / "a.bvh").read_text() == (tmp_path / "b.bvh").read_text()
    assert (tmp_path / "a.bvh").read_text() != (tmp_path / "c.bvh").read_text()


@pytest.mark.parametrize("turn", [0.0, 2 * np.pi, -3 * np.pi])
def test_turning_motion_round_trip_and_continuous_angles(tmp_path, turn):
    joints = synthetic_t2m_joints(frames=160, turn=turn)
    path = tmp_path / "turn.bvh"
    write_bvh(path, joints)
    assert np.abs(_read_t2m(path) - joints).max() < 1e-5
    bvh = read_bvh(path)
    steps = np.abs(np.diff(bvh.values[:, 3:], axis=0))  # every rotation channel, in degrees
    # the motion turns each joint by at most ~15° a frame; a wrap would jump by 180° or 360°
    assert steps.max() < 30.0, f"an Euler angle jumps by {steps.max():.1f}° between frames"
    yaw = bvh.values[:, 3 + bvh.channels[0][3:].index("Yrotation")]
    assert yaw[-1] - yaw[0] == pytest.approx(np.degrees(turn), abs=15.0)


def test_rotations_do_not_depend_on_which_way_the_body_faces():
    # the same motion facing forwards and backwards: every joint below the root has the same
    # local rotation (the bug of BVH exporters that take swings relative to the world)
    forwards = t2m_to_bvh(synthetic_t2m_joints(frames=60, turn=0.5, yaw0=0.0))
    backwards = t2m_to_bvh(synthetic_t2m_joints(frames=60, turn=0.5, yaw0=np.pi))
    np.testing.assert_allclose(backwards.values[:, 6:], forwards.values[:, 6:], atol=1e-6)
    np.testing.assert_allclose(backwards.offsets, forwards.offsets, atol=1e-9)


def test_fps_and_bad_inputs(tmp_path):
    joints = synthetic_t2m_joints(frames=5)
    assert t2m_to_bvh(joints, fps=30).frame_time == pytest.approx(1 / 30)
    with pytest.raises(MotionShapeError, match=r"\(T, 22, 3\)"):
        write_bvh(tmp_path / "x.bvh", joints[:, :21])
    with pytest.raises(ValueError, match="fps"):
        write_bvh(tmp_path / "x.bvh", parse_bvh(SIMPLE), fps=20)
    assert list(tmp_path.iterdir()) == []  # nothing written, no temporary files left


def test_mean_bone_lengths_for_joints_off_the_target_skeleton(tmp_path):
    joints = synthetic_t2m_joints(frames=30) * 1.1  # a taller person
    write_bvh(tmp_path / "tall.bvh", t2m_to_bvh(joints, bone_lengths="mean"))
    assert np.abs(_read_t2m(tmp_path / "tall.bvh") - joints).max() < 1e-5
