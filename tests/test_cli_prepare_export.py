"""`dcmotion export` and `dcmotion prepare bvh` end to end, through the command line."""

import subprocess
import sys

import numpy as np

from dcmotion.app.cli import main
from dcmotion.data import HumanML3DFolder
from dcmotion.io.bvh import read_bvh
from dcmotion.motion import canonicalize_joints
from dcmotion.motion.fit import fit_skeleton
from tests.conftest import HUMANML3D_REF, require


def _run(*args):
    return subprocess.run(
        [sys.executable, "-m", "dcmotion", *args], capture_output=True, text=True, timeout=300
    )


def test_export_then_prepare_bvh_round_trip(tmp_path):
    """Reference motion -> BVH -> HumanML3D folder again: the same motion within 1 mm."""
    feats = require(HUMANML3D_REF / "new_joint_vecs" / "000000.npy")
    ref_joints = np.load(require(HUMANML3D_REF / "new_joints" / "000000.npy"))
    src = tmp_path / "mocap"
    src.mkdir()
    assert main(["export", str(feats), "-o", str(src / "kick.bvh")]) == 0
    bvh = read_bvh(src / "kick.bvh")
    assert bvh.num_frames == 116 and abs(bvh.fps - 20) < 1e-6
    caps = tmp_path / "captions.csv"
    caps.write_text(
        "file,caption\nkick.bvh,a person kicks with the left leg\nkick.bvh,someone kicks forward\n"
    )
    out = tmp_path / "dataset"
    result = _run(
        "prepare",
        "bvh",
        str(src),
        "--captions",
        str(caps),
        "--map",
        "t2m",
        "--out",
        str(out),
        "--workers",
        "1",
    )
    assert result.returncode == 0, result.stderr
    assert "converted 1" in result.stdout
    folder = HumanML3DFolder(out)
    joints = folder.read_joints("kick")
    assert joints.shape == (115, 22, 3)
    # the BVH holds the rigid skeleton fitted to the features (planted feet pinned by their
    # contact channels), which for this real clip is the clip itself within a centimetre
    fitted = fit_skeleton(np.load(feats)).joints
    assert np.abs(fitted - ref_joints).max() < 0.01
    # prepare puts the first frame at the origin facing +Z again (HumanML3D's canonical frame)
    assert np.abs(joints - canonicalize_joints(fitted)[:-1]).max() < 1e-3
    assert [c.caption for c in folder.read_captions("kick")] == [
        "a person kicks with the left leg",
        "someone kicks forward",
    ]
    # a second run skips the finished clip
    again = _run(
        "prepare",
        "bvh",
        str(src),
        "--captions",
        str(caps),
        "--map",
        "t2m",
        "--out",
        str(out),
        "--workers",
        "1",
    )
    assert again.returncode == 0 and "skipped (already complete) 1" in again.stdout


def test_prepare_bvh_bad_inputs_exit_nonzero(tmp_path):
    src = tmp_path / "mocap"
    src.mkdir()
    (src / "broken.bvh").write_text("HIERARCHY\nROOT hips\n{\n OFFSET 0 0 0\n")
    caps = tmp_path / "captions.csv"
    caps.write_text("file,caption\nbroken.bvh,a person waves\nghost.bvh,a person jumps\n")
    result = _run(
        "prepare",
        "bvh",
        str(src),
        "--captions",
        str(caps),
        "--map",
        "t2m",
        "--out",
        str(tmp_path / "out"),
        "--workers",
        "1",
    )
    assert result.returncode == 1
    assert "failed 2" in result.stdout
    assert "broken.bvh" in result.stdout and "ghost.bvh" in result.stdout
    assert not list((tmp_path / "out").rglob("*.npy"))
    # an unknown joint in a map is named before any work
    bad_map = tmp_path / "map.yaml"
    bad_map.write_text("skeleton: t2m\nscale: m\njoints:\n  pelvis: Hipz\n")
    result = _run(
        "prepare",
        "bvh",
        str(src),
        "--captions",
        str(caps),
        "--map",
        str(bad_map),
        "--out",
        str(tmp_path / "out2"),
    )
    assert result.returncode != 0 and "map.yaml" in result.stderr


def test_export_refuses_overwrite_and_bad_input(tmp_path):
    out = tmp_path / "a.bvh"
    out.write_text("keep")
    bad = tmp_path / "bad.npy"
    np.save(bad, np.zeros((10, 251)))
    assert main(["export", str(bad), "-o", str(tmp_path / "b.bvh")]) == 1
    assert not (tmp_path / "b.bvh").exists()
    good = tmp_path / "good.npy"
    np.save(good, np.load(require(HUMANML3D_REF / "new_joints" / "000000.npy")))
    assert main(["export", str(good), "-o", str(out)]) == 2
    assert out.read_text() == "keep"
