"""Joint maps (YAML), resampling and BVH -> t2m retargeting, on synthetic and real clips."""

import tarfile
from pathlib import Path

import numpy as np
import pytest
import yaml

from dcmotion.io.bvh import BvhMotion, read_bvh, tree_forward_kinematics, write_bvh
from dcmotion.io.files import MotionFileError
from dcmotion.io.retarget import (
    JointMap,
    JointMapError,
    apply_joint_map,
    bvh_to_t2m_joints,
    load_joint_map,
    resample_positions,
    resample_times,
    shipped_joint_maps,
)
from dcmotion.motion import T2M, canonicalize_joints, features_to_joints, joints_to_features
from dcmotion.motion.rotation import (
    axis_angle_to_quat,
    euler_to_matrix,
    matrix_to_euler,
    quat_to_matrix,
)

BANDAI_NAMCO = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "bandai-namco"


def _map_dict(**changes) -> dict:
    """A valid map from t2m joints to source joints s0..s21 (spine2 a blend)."""
    joints = {name: f"s{i}" for i, name in enumerate(T2M.joint_names)}
    joints["spine2"] = {"s3": 0.25, "s9": 0.75}
    data = {"skeleton": "t2m", "scale": 1.0, "axes": "y_up", "mirror": False, "joints": joints}
    data.update(changes)
    return data


def _write_map(tmp_path, data, name="map.yaml") -> Path:
    path = tmp_path / name
    path.write_text(yaml.safe_dump(data) if not isinstance(data, str) else data)
    return path


# --- joint maps ----------------------------------------------------------------------------------
def test_the_bandai_namco_map_ships_and_loads():
    assert "bandai_namco" in shipped_joint_maps()
    jmap = load_joint_map("bandai_namco")
    assert set(jmap.joints) == set(T2M.joint_names)
    assert jmap.scale == 0.01 and not jmap.mirror
    np.testing.assert_array_equal(jmap.axes, np.eye(3))
    assert jmap.joints["left_wrist"] == {"Hand_L": 1.0}
    assert jmap.joints["pelvis"] == {"Hips": 0.5, "Spine": 0.5}


def test_a_map_file_round_trip(tmp_path):
    jmap = load_joint_map(_write_map(tmp_path, _map_dict(scale="mm", axes="z_up", mirror=True)))
    assert jmap.scale == 0.001 and jmap.mirror
    assert jmap.joints["spine2"] == {"s3": 0.25, "s9": 0.75}
    assert jmap.joints["pelvis"] == {"s0": 1.0}


@pytest.mark.parametrize(
    "changes, expected",
    [
        ({"units": "cm"}, r"unknown key\(s\) \['units'\]"),
        ({"scale": "furlong"}, "scale 'furlong': expected a number or one of"),
        ({"scale": -1}, "expected a positive number"),
        ({"axes": [[1, 0, 0], [0, 1, 0], [0, 1, 0]]}, "orthogonal 3x3"),
        ({"axes": "x_up"}, "one of \\['y_up', 'z_up'\\]"),
        ({"mirror": "yes"}, "expected true or false"),
        ({"skeleton": "smpl"}, "unknown skeleton 'smpl'"),
    ],
)
def test_bad_map_settings_are_reported(tmp_path, changes, expected):
    path = _write_map(tmp_path, _map_dict(**changes))
    with pytest.raises(JointMapError, match=expected) as info:
        load_joint_map(path)
    assert str(info.value).startswith(str(path))


def test_bad_joint_entries_are_reported(tmp_path):
    data = _map_dict()
    data["joints"]["left_hand"] = "s20"
    with pytest.raises(JointMapError, match="'left_hand' is not a t2m joint; t2m joints: .*pelvis"):
        load_joint_map(_write_map(tmp_path, data))
    data = _map_dict()
    del data["joints"]["head"]
    with pytest.raises(JointMapError, match=r"no entry for \['head'\]"):
        load_joint_map(_write_map(tmp_path, data))
    data = _map_dict()
    data["joints"]["spine2"] = {"s3": 0.5, "s9": 0.6}
    with pytest.raises(JointMapError, match="sum to 1.1, expected 1"):
        load_joint_map(_write_map(tmp_path, data))
    with pytest.raises(JointMapError, match="not valid YAML"):
        load_joint_map(_write_map(tmp_path, "joints: [unclosed"))
    with pytest.raises(JointMapError, match="no such joint map file; shipped maps: .*bandai_namco"):
        load_joint_map(tmp_path / "absent.yaml")


def test_an_unknown_source_joint_names_the_map_the_joint_and_the_source_joints(tmp_path):
    path = _write_map(tmp_path, _map_dict())
    bvh = BvhMotion(("s0", "s1"), (-1, 0), np.zeros((2, 3)), ((), ()), np.zeros((3, 0)), 0.05)
    with pytest.raises(JointMapError) as info:
        bvh_to_t2m_joints(bvh, path)
    message = str(info.value)
    assert message.startswith(str(path))
    assert "joint 'right_hip' uses source joint 's2'" in message
    assert "its joints: ['s0', 's1']" in message
    assert isinstance(info.value, MotionFileError)


def test_blends_scale_axes_and_mirror():
    rng = np.random.default_rng(0)
    names = [f"s{i}" for i in range(22)]
    src = rng.normal(size=(4, 22, 3))
    plain = apply_joint_map(JointMap.from_dict(_map_dict()), src, names)
    np.testing.assert_allclose(plain[:, 0], src[:, 0])
    np.testing.assert_allclose(plain[:, 6], 0.25 * src[:, 3] + 0.75 * src[:, 9])
    # centimetres, Z up: (x, y, z) -> (x, z, -y) / 100
    zup = apply_joint_map(JointMap.from_dict(_map_dict(scale="cm", axes="z_up")), src, names)
    np.testing.assert_allclose(
        zup, np.stack((plain[..., 0], plain[..., 2], -plain[..., 1]), -1) / 100
    )
    mirrored = apply_joint_map(JointMap.from_dict(_map_dict(mirror=True)), src, names)
    left_wrist, right_wrist = T2M.index("left_wrist"), T2M.index("right_wrist")
    np.testing.assert_allclose(mirrored[:, left_wrist], plain[:, right_wrist] * [-1, 1, 1])
    np.testing.assert_allclose(mirrored[:, 0], plain[:, 0] * [-1, 1, 1])
    twice = JointMap.from_dict(_map_dict(mirror=True))
    back = apply_joint_map(twice, apply_joint_map(twice, src, names)[:, :22], names)
    np.testing.assert_allclose(back, plain)


# --- resampling ----------------------------------------------------------------------------------
def test_resample_times_and_frame_counts():
    np.testing.assert_allclose(resample_times(31, 30, 20), np.arange(21) * 1.5)
    assert len(resample_times(30, 30, 20)) == 20  # 29/30 s long: frames at 0, 1/20, ... 19/20
    assert len(resample_times(1, 30, 20)) == 1
    np.testing.assert_allclose(resample_times(5, 10, 20), np.arange(9) * 0.5)


def _constant_velocity_clip(fps: float, seconds: float = 1.0, seed: int = 0) -> BvhMotion:
    """A 4-joint chain whose root moves at constant velocity and whose joints all turn at
    constant angular velocity about fixed axes, sampled at `fps`."""
    rng = np.random.default_rng(seed)
    times = np.arange(int(round(seconds * fps)) + 1) / fps
    omega = rng.normal(size=(4, 3)) * 2.0  # rad/s
    start = euler_to_matrix(rng.uniform(-1, 1, (4, 3)), "ZXY")
    rot = quat_to_matrix(axis_angle_to_quat(times[:, None, None] * omega[None])) @ start[None]
    euler = np.degrees(matrix_to_euler(rot, "ZXY"))  # (T, 4, 3)
    root = np.array([0.1, 1.0, -0.2]) + times[:, None] * np.array([1.2, 0.1, -0.7])
    values = np.concatenate((root, euler.reshape(len(times), -1)), axis=-1)
    rotations = ("Zrotation", "Xrotation", "Yrotation")
    return BvhMotion(
        joint_names=("root", "a", "b", "c"),
        parents=(-1, 0, 1, 2),
        offsets=np.array([[0, 0, 0], [0, 0.5, 0], [0.4, 0, 0], [0, 0, 0.3]]),
        channels=(("Xposition", "Yposition", "Zposition", *rotations),) + (rotations,) * 3,
        values=values,
        frame_time=1.0 / fps,
    )


@pytest.mark.parametrize("source_fps", [30.0, 10.0, 24.0])
def test_resampling_constant_velocity_motion_is_exact(source_fps):
    clip = _constant_velocity_clip(source_fps)
    expected = _constant_velocity_clip(20.0)  # the same motion sampled at 20 fps
    positions, _ = resample_positions(clip, 20.0)
    assert positions.shape == expected.positions.shape == (21, 4, 3)
    np.testing.assert_allclose(positions, expected.positions, atol=1e-9)


def test_resampling_keeps_bone_lengths_where_position_interpolation_does_not():
    clip = _constant_velocity_clip(30.0, seed=1)
    positions, _ = resample_positions(clip, 20.0)
    bone = np.linalg.norm(positions[:, 3] - positions[:, 2], axis=-1)
    np.testing.assert_allclose(bone, 0.3, atol=1e-12)
    # the chord between two source frames is shorter than the bone
    src = clip.positions
    mid = 0.5 * (src[1:] + src[:-1])
    chord = np.linalg.norm(mid[:, 3] - mid[:, 2], axis=-1)
    assert chord.min() < 0.3 - 1e-4


def test_dcmotion_bvh_comes_back_through_the_identity_map(tmp_path):
    # a rigid t2m body (target offsets) turning on the spot while its joints move
    rng = np.random.default_rng(2)
    frames = 41
    angles = 0.4 * np.sin(np.linspace(0, 3, frames)[:, None, None] + rng.uniform(0, 6, (22, 3)))
    angles[:, 0, 0] = np.linspace(0, np.pi, frames)
    trans = np.broadcast_to(T2M.target_offsets, (frames, 22, 3)).copy()
    trans[:, 0] = [0.0, 0.9, 0.0]
    joints = tree_forward_kinematics(T2M.parents, trans, euler_to_matrix(angles, "YXZ"))[0]
    write_bvh(tmp_path / "m.bvh", joints)
    back = bvh_to_t2m_joints(tmp_path / "m.bvh", JointMap.identity())
    assert np.abs(back - joints).max() < 1e-5
    half = bvh_to_t2m_joints(tmp_path / "m.bvh", JointMap.identity(), target_fps=10)
    assert np.abs(half - joints[::2]).max() < 1e-5


# --- real Bandai-Namco clips ---------------------------------------------------------------------
CLIPS = {
    "walk": ("Bandai-Namco-Research-Motiondataset-1.tar.xz", "dataset-1_walk_normal_001.bvh"),
    "raise_left": (
        "Bandai-Namco-Research-Motiondataset-2.tar.xz",
        "dataset-2_raise-up-left-hand_active_001.bvh",
    ),
}


@pytest.fixture(scope="module")
def bandai_namco_clips(tmp_path_factory):
    """The two clips of CLIPS, unpacked from the archives (about 1.5 s)."""
    folder = tmp_path_factory.mktemp("bandai_namco")
    out = {}
    for key, (archive, member) in CLIPS.items():
        path = BANDAI_NAMCO / archive
        if not path.is_file():
            pytest.skip(f"{path} not found (../shared is absent)")
        with tarfile.open(path, "r:xz") as tar:
            for info in tar:
                if info.name.endswith("/" + member):
                    (folder / member).write_bytes(tar.extractfile(info).read())
                    break
        out[key] = folder / member
    return out


def test_real_clip_converts_upright_on_the_floor_and_facing_forwards(bandai_namco_clips):
    path = bandai_namco_clips["walk"]
    source = read_bvh(path)
    assert source.fps == 30.0
    joints = bvh_to_t2m_joints(path, "bandai_namco")
    assert joints.shape == (int((source.num_frames - 1) * 20 / 30) + 1, 22, 3)
    # the source's proportions, in metres
    bones = {
        n: np.linalg.norm(joints[:, T2M.index(n)] - joints[:, T2M.parents[T2M.index(n)]], axis=-1)
        for n in T2M.joint_names[1:]
    }
    assert all(b.std() < 1e-6 for b in bones.values())  # rigid bones
    for name, (low, high) in {
        "left_knee": (0.35, 0.45),
        "left_ankle": (0.35, 0.48),
        "right_elbow": (0.2, 0.32),
        "left_wrist": (0.18, 0.3),
    }.items():
        assert low < bones[name][0] < high, name
    g = canonicalize_joints(joints)
    head, pelvis = g[:, T2M.index("head"), 1], g[:, 0, 1]
    ankles = g[:, [T2M.index("left_ankle"), T2M.index("right_ankle")], 1].max(axis=1)
    assert (head > pelvis).all() and (pelvis > ankles).all()
    assert 1.4 < np.median(head - g[..., 1].min(axis=1)) < 1.8
    feet = g[:, [7, 8, 10, 11], 1].min(axis=1)
    assert np.median(feet) < 0.03  # a foot on the floor in most frames
    # walking forwards along +Z with the toes ahead of the ankles, left side on +X
    assert g[-1, 0, 2] - g[0, 0, 2] > 1.0
    toes_ahead = (g[:, 10, 2] - g[:, 7, 2]) + (g[:, 11, 2] - g[:, 8, 2])
    assert np.median(toes_ahead) > 0.1
    assert g[0, T2M.index("left_hip"), 0] > g[0, T2M.index("right_hip"), 0]


def test_real_clip_left_and_right_are_not_swapped(bandai_namco_clips):
    g = canonicalize_joints(bvh_to_t2m_joints(bandai_namco_clips["raise_left"], "bandai_namco"))
    left, right = g[:, T2M.index("left_wrist"), 1], g[:, T2M.index("right_wrist"), 1]
    head = g[:, T2M.index("head"), 1]
    assert left.max() > head.max() + 0.2  # the left hand goes up above the head
    assert right.max() < g[:, T2M.index("right_shoulder"), 1].max()


def test_real_clip_features_round_trip(bandai_namco_clips):
    joints = bvh_to_t2m_joints(bandai_namco_clips["walk"], "bandai_namco")
    features = joints_to_features(joints, fix_heading_wrap=True)
    assert features.shape == (len(joints) - 1, 263)
    recovered = features_to_joints(features)
    assert np.abs(recovered - canonicalize_joints(joints)[:-1]).max() < 1e-3
