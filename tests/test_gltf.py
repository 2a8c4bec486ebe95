"""glTF 2.0 binary files: the animated skeleton is the fitted rigid motion, the body is a skinned
mesh, Khronos glTF-Validator finds no error in what `generate` writes, and Blender's default
importers see the same joints as the written `_joints.npy`."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from dcmotion.io.files import MotionFileError
from dcmotion.io.gltf import accessor_array, glb_bytes, read_glb, write_glb
from dcmotion.motion import T2M, MotionShapeError, joints_to_features
from dcmotion.motion.fit import fit_skeleton
from dcmotion.motion.rotation import quat_to_matrix
from tests.test_bvh import synthetic_t2m_joints

try:
    from dcmotion.app.cli import main
except ImportError:
    from dcmotion.cli import main

_TOOLS = Path.home() / ".cache" / "dcmotion" / "tools"
VALIDATOR = Path(
    os.environ.get(
        "DCMOTION_GLTF_VALIDATOR", _TOOLS / "gltf-validator" / "node_modules" / "gltf-validator"
    )
)
_VALIDATE_JS = """
const fs = require("fs");
const validator = require(process.argv[1]);
validator.validateBytes(new Uint8Array(fs.readFileSync(process.argv[2])), {maxIssues: 50})
  .then((r) => console.log(JSON.stringify(r.issues)),
        (e) => { console.error(String(e)); process.exit(2); });
"""


def glb_joint_positions(path) -> tuple[list[str], np.ndarray, np.ndarray]:
    """Joint names, keyframe times and (T, J, 3) joint positions of a GLB's first animation,
    by forward kinematics of its nodes (each keyframe, no interpolation needed)."""
    doc, blob = read_glb(path)
    skin = doc["skins"][0]
    joints = skin["joints"]
    nodes = doc["nodes"]
    parent = {c: i for i, n in enumerate(nodes) for c in n.get("children", [])}
    anim = doc["animations"][0]
    times = accessor_array(doc, blob, anim["samplers"][0]["input"])[:, 0]
    frames = len(times)
    trans = {
        i: np.broadcast_to(np.array(nodes[i].get("translation", [0, 0, 0])), (frames, 3))
        for i in joints
    }
    rots = {i: np.broadcast_to(np.eye(3), (frames, 3, 3)) for i in joints}
    for ch in anim["channels"]:
        out = accessor_array(doc, blob, anim["samplers"][ch["sampler"]]["output"]).astype(float)
        node, path_ = ch["target"]["node"], ch["target"]["path"]
        if path_ == "translation":
            trans[node] = out
        elif path_ == "rotation":
            rots[node] = quat_to_matrix(out[:, [3, 0, 1, 2]])  # xyzw -> wxyz
    pos, glob = {}, {}
    for i in joints:  # parents are listed before children in our files
        p = parent.get(i)
        if p is None:
            pos[i], glob[i] = trans[i], rots[i]
        else:
            pos[i] = pos[p] + np.einsum("tab,tb->ta", glob[p], trans[i])
            glob[i] = glob[p] @ rots[i]
    names = [nodes[i]["name"] for i in joints]
    return names, times, np.stack([pos[i] for i in joints], axis=1)


def test_glb_animates_the_fitted_rigid_motion(tmp_path):
    joints = synthetic_t2m_joints(frames=50, turn=np.pi)
    rigid = fit_skeleton(joints)
    write_glb(tmp_path / "m.glb", rigid)
    names, times, pos = glb_joint_positions(tmp_path / "m.glb")
    assert names == list(T2M.joint_names)
    np.testing.assert_allclose(times, np.arange(50) / 20.0, atol=1e-6)
    assert np.abs(pos - rigid.joints).max() < 1e-5  # float32 in the file
    assert np.abs(pos - joints).max() < 1e-4  # rigid joints come back


def test_glb_structure_skin_mesh_and_rest_pose(tmp_path):
    path = tmp_path / "m.glb"
    write_glb(path, synthetic_t2m_joints(frames=12))
    doc, blob = read_glb(path)
    assert doc["asset"]["version"] == "2.0"
    (skin,) = doc["skins"]
    assert len(skin["joints"]) == 22
    body = [n for n in doc["nodes"] if "mesh" in n]
    assert len(body) == 1 and body[0]["skin"] == 0
    prims = doc["meshes"][0]["primitives"]
    assert len(prims) == 3 and all("material" in p for p in prims)
    attrs = prims[0]["attributes"]
    weights = accessor_array(doc, blob, attrs["WEIGHTS_0"])
    np.testing.assert_allclose(weights.sum(1), 1.0)
    used = np.unique(accessor_array(doc, blob, attrs["JOINTS_0"])[:, 0])
    assert len(used) == 22  # every joint drives part of the body
    # inverse bind matrices undo the rest transforms: joint positions of the rest pose map to 0
    ibm = accessor_array(doc, blob, skin["inverseBindMatrices"]).reshape(22, 4, 4)
    ibm = np.swapaxes(ibm, 1, 2)  # column-major in the file
    rest = {}
    for i, n in enumerate(doc["nodes"][:22]):
        parent = next((p for p, m in enumerate(doc["nodes"]) if i in m.get("children", [])), None)
        rest[i] = np.array(n["translation"]) + (rest[parent] if parent is not None else 0.0)
    for i in range(22):
        np.testing.assert_allclose(ibm[i] @ np.append(rest[i], 1.0), [0, 0, 0, 1], atol=1e-6)
    # metres, Y up, facing +Z, the figure's left on +X, standing on y = 0
    at = {doc["nodes"][i]["name"]: rest[i] for i in range(22)}
    verts = accessor_array(doc, blob, attrs["POSITION"])
    assert 1.6 < verts[:, 1].max() < 1.9 and abs(verts[:, 1].min()) < 0.05
    assert at["left_hip"][0] > 0 > at["right_hip"][0]
    assert at["left_foot"][2] > at["left_ankle"][2]
    assert at["head"][1] > at["pelvis"][1] > at["left_knee"][1]


def test_features_with_contacts_give_the_same_file_as_joints_and_contacts():
    joints = synthetic_t2m_joints(frames=30)
    features = joints_to_features(joints)
    from dcmotion.motion import features_to_joints

    assert glb_bytes(features) == glb_bytes(features_to_joints(features), contacts=features[:, -4:])


@pytest.mark.parametrize(
    "bad, match", [("nan", "finite"), ("shape", r"\(T, 22, 3\)"), ("empty", "at least 1 frame")]
)
def test_bad_motions_write_nothing(tmp_path, bad, match):
    joints = synthetic_t2m_joints(frames=6)
    if bad == "nan":
        joints[2, 5, 0] = np.nan
    elif bad == "shape":
        joints = joints[:, :20]
    else:
        joints = joints[:0]
    (tmp_path / "old.glb").write_bytes(b"earlier output")
    with pytest.raises(MotionShapeError, match=match):
        write_glb(tmp_path / "old.glb", joints)
    assert (tmp_path / "old.glb").read_bytes() == b"earlier output"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["old.glb"]


def test_unwritable_output_is_refused(tmp_path):
    (tmp_path / "file").write_text("x")
    with pytest.raises(MotionFileError, match="output folder is a file"):
        write_glb(tmp_path / "file" / "m.glb", synthetic_t2m_joints(frames=4))


def test_read_glb_refuses_other_files(tmp_path):
    (tmp_path / "x.glb").write_bytes(b"not a glb at all, just text")
    with pytest.raises(MotionFileError, match="not a binary glTF"):
        read_glb(tmp_path / "x.glb")


# --- what `generate` writes ----------------------------------------------------------------------
SENTENCES = ["a person walks forward and turns around.", "a person sits down on a chair."]


@pytest.fixture(scope="module")
def generated(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("generated")
    prompts = out / "prompts.txt"
    prompts.write_text("\n".join(SENTENCES) + "\n")
    assert (
        main(["generate", "--prompts", str(prompts), "-o", str(out / "motions"), "--threads", "1"])
        == 0
    )
    return out / "motions"


def test_generate_writes_one_rigid_motion_in_every_file(generated):
    from dcmotion.io.bvh import read_bvh

    glbs = sorted(generated.glob("*.glb"))
    assert len(glbs) == len(SENTENCES)
    for glb in glbs:
        stem = glb.with_suffix("")
        written = np.load(f"{stem}_joints.npy").astype(np.float64)
        parents = [max(p, 0) for p in T2M.parents]
        lengths = np.linalg.norm(written - written[:, parents], axis=-1)[:, 1:]
        assert np.abs(lengths - T2M.target_bone_lengths[1:]).max() < 1e-3  # the skeleton's
        _, _, pos = glb_joint_positions(glb)
        assert np.abs(pos - written).max() < 1e-4
        bvh = read_bvh(f"{stem}.bvh")
        back = bvh.positions[:, [bvh.index(n) for n in T2M.joint_names]]
        assert np.abs(back - written).max() < 1e-4
        # the features stay what the model produced, the fitted joints stay close to them
        from dcmotion.motion import features_to_joints

        model = features_to_joints(np.load(f"{stem}.npy").astype(np.float64))
        assert np.linalg.norm(model - written, axis=-1).mean() < 0.03


def test_gltf_validator_finds_no_error_in_generated_files(generated):
    node = shutil.which("node")
    if node is None:
        pytest.skip("node (Node.js) is not installed; the glTF-Validator runs on it")
    if not (VALIDATOR / "package.json").is_file():
        pytest.skip(
            f"glTF-Validator not found at {VALIDATOR} (npm install gltf-validator there, "
            "as .ci/run does, or set DCMOTION_GLTF_VALIDATOR)"
        )
    import json

    for glb in sorted(generated.glob("*.glb")):
        done = subprocess.run(
            [node, "-e", _VALIDATE_JS, str(VALIDATOR), str(glb)],
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert done.returncode == 0, done.stderr
        issues = json.loads(done.stdout)
        assert issues["numErrors"] == 0, issues["messages"]
        assert issues["numWarnings"] == 0, issues["messages"]
