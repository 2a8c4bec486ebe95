"""Blender's default BVH and glTF importers read generated motions as the written `_joints.npy`
(every joint within 3 cm at every frame) with a skinned body in the GLB; FBX goes through
Blender. Runs where Blender is installed (`blender` on PATH or $DCMOTION_BLENDER)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from dcmotion.io.blender import BlenderMissing, find_blender, glb_to_fbx, sample_joints
from dcmotion.motion import T2M

try:
    from dcmotion.app.cli import main
except ImportError:
    from dcmotion.cli import main

pytestmark = pytest.mark.slow
needs_blender = pytest.mark.skipif(
    find_blender() is None, reason="Blender is not installed (apt-get install blender)"
)
SENTENCES = ["a person walks forward and then turns around.", "a man dances happily."]


@pytest.fixture(scope="module")
def generated(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("blender")
    prompts = out / "prompts.txt"
    prompts.write_text("\n".join(SENTENCES) + "\n")
    assert (
        main(["generate", "--prompts", str(prompts), "-o", str(out / "motions"), "--threads", "1"])
        == 0
    )
    return out / "motions"


def _as_array(frames: list[dict]) -> np.ndarray:
    return np.array([[frame[name] for name in T2M.joint_names] for frame in frames])


@needs_blender
@pytest.mark.parametrize("suffix", [".bvh", ".glb"])
def test_blender_reads_the_written_joints(generated, suffix):
    for path in sorted(generated.glob(f"*{suffix}")):
        written = np.load(str(path.with_suffix("")) + "_joints.npy").astype(np.float64)
        seen = sample_joints(path, fps=20.0)
        got = _as_array(seen["frames"])
        assert got.shape == written.shape
        error = np.linalg.norm(got - written, axis=-1)
        assert error.max() < 0.03, f"{path.name}: {error.max():.4f} m"  # measured < 0.4 mm
        if suffix == ".glb":
            (body,) = [m for m in seen["meshes"] if m["name"] == "body"]
            assert body["armature_modifier"] and body["vertices"] > 500
            assert body["groups"] == sorted(T2M.joint_names)


@needs_blender
def test_fbx_through_blender(generated, tmp_path):
    glb = sorted(generated.glob("*.glb"))[0]
    glb_to_fbx(glb, tmp_path / "clip.fbx", fps=20.0)
    data = (tmp_path / "clip.fbx").read_bytes()
    assert data.startswith(b"Kaydara FBX Binary")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["clip.fbx"]  # no temporary left
    # Blender reads it back: the same joints, animated (the conversion bakes every frame)
    written = np.load(str(glb.with_suffix("")) + "_joints.npy").astype(np.float64)
    seen = sample_joints(tmp_path / "clip.fbx", fps=20.0)
    error = np.linalg.norm(_as_array(seen["frames"]) - written, axis=-1)
    assert error.shape == written.shape[:2]
    # measured: mean 1.3 mm, up to 5 cm in a few frames of fast knee motion (Blender's FBX
    # exporter re-orients the bones and bakes Euler curves)
    assert error.mean() < 0.01
    assert any(m["armature_modifier"] for m in seen["meshes"])


def test_no_blender_is_a_clear_error(tmp_path, monkeypatch):
    monkeypatch.setenv("DCMOTION_BLENDER", str(tmp_path / "no-such-blender"))
    (tmp_path / "m.glb").write_bytes(b"x")
    with pytest.raises(BlenderMissing, match=r"apt-get install blender.*blender\.org"):
        glb_to_fbx(tmp_path / "m.glb", tmp_path / "clip.fbx", fps=20.0)
    assert not (tmp_path / "clip.fbx").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.glb"]
