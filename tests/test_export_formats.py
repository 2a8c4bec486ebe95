"""`dcmotion export` to .glb and .fbx: the fitted rigid motion; bad input gives a clear error,
exit 1 (a runtime error: the data, not the command line, is at fault) and nothing written
(earlier outputs intact); no Blender, or a failing one, exit 1."""

from __future__ import annotations

import numpy as np
import pytest

from dcmotion.app.cli import main
from dcmotion.io.blender import find_blender
from dcmotion.io.gltf import read_glb
from dcmotion.motion import joints_to_features
from dcmotion.motion.fit import fit_skeleton
from tests.test_bvh import synthetic_t2m_joints
from tests.test_gltf import glb_joint_positions


@pytest.fixture
def clip(tmp_path):
    joints = synthetic_t2m_joints(frames=30, turn=1.0)
    features = joints_to_features(joints).astype(np.float32)
    np.save(tmp_path / "clip.npy", features)
    return tmp_path / "clip.npy", features


def test_export_glb_from_features_is_the_fitted_motion(clip, tmp_path, capsys):
    path, features = clip
    out = tmp_path / "out" / "clip.glb"
    assert main(["export", str(path), "-o", str(out)]) == 0
    assert "glb" in capsys.readouterr().out
    read_glb(out)
    names, times, pos = glb_joint_positions(out)
    expected = fit_skeleton(features.astype(np.float64)).joints
    assert np.abs(pos - expected).max() < 1e-4
    assert main(["export", str(path), "-o", str(out)]) == 2  # exists: needs --force
    assert main(["export", str(path), "-o", str(out), "--force", "--fps", "30"]) == 0
    _, times, _ = glb_joint_positions(out)
    assert times[1] == pytest.approx(1 / 30)


@pytest.mark.parametrize("suffix", [".glb", ".bvh", ".fbx"])
@pytest.mark.parametrize("bad", ["nan", "shape"])
def test_bad_motion_exits_1_and_writes_nothing(tmp_path, capsys, monkeypatch, suffix, bad):
    monkeypatch.setenv("DCMOTION_BLENDER", "/bin/true")  # FBX: fail on the motion, not Blender
    joints = synthetic_t2m_joints(frames=10)
    if bad == "nan":
        joints[4, 7, 2] = np.nan
    else:
        joints = joints[:, :21]
    src = tmp_path / "bad.npy"
    np.save(src, joints)
    out = tmp_path / f"out{suffix}"
    assert main(["export", str(src), "-o", str(out)]) == 1  # bad data: a runtime error
    err = capsys.readouterr().err
    assert "bad.npy" in err and ("NaN" in err or "shape" in err), err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.npy"]


@pytest.mark.parametrize("suffix", [".glb", ".fbx"])
def test_unwritable_output_exits_1(clip, tmp_path, capsys, monkeypatch, suffix):
    monkeypatch.setenv("DCMOTION_BLENDER", "/bin/true")
    path, _ = clip
    (tmp_path / "folder").write_text("a file where a folder is expected")
    assert main(["export", str(path), "-o", str(tmp_path / "folder" / f"x{suffix}")]) == 1
    assert "output folder is a file" in capsys.readouterr().err


def test_fbx_without_blender_names_it_and_how_to_install(clip, tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("DCMOTION_BLENDER", str(tmp_path / "no-blender"))
    path, _ = clip
    (tmp_path / "old.fbx").write_bytes(b"earlier")
    assert main(["export", str(path), "-o", str(tmp_path / "new.fbx")]) == 1
    err = capsys.readouterr().err
    assert "Blender" in err and "apt-get install blender" in err and "blender.org" in err
    assert not (tmp_path / "new.fbx").exists()
    assert (tmp_path / "old.fbx").read_bytes() == b"earlier"


def test_a_failing_blender_leaves_nothing(clip, tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("DCMOTION_BLENDER", "/bin/false")
    path, _ = clip
    assert main(["export", str(path), "-o", str(tmp_path / "x.fbx")]) == 1
    assert "Blender" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["clip.npy"]


@pytest.mark.skipif(
    find_blender() is None, reason="Blender is not installed (apt-get install blender)"
)
@pytest.mark.slow
def test_export_fbx_with_blender(clip, tmp_path):
    path, _ = clip
    assert main(["export", str(path), "-o", str(tmp_path / "clip.fbx")]) == 0
    assert (tmp_path / "clip.fbx").read_bytes().startswith(b"Kaydara FBX Binary")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["clip.fbx", "clip.npy"]
