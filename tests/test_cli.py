"""The `dcmotion` command: what it renders, how it infers the skeleton, and that every bad input
gives one clear line naming the file, a non-zero exit and no output file."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from dcmotion import __version__
from dcmotion.app.cli import main
from dcmotion.motion import joints_to_features
from tests.conftest import HUMANML3D_REF, REPO, synthetic_motion

FRAMES = 8  # short clips: every render here takes a fraction of a second


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "dcmotion", *args],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=120,
    )


@pytest.fixture(scope="module")
def motions(tmp_path_factory) -> dict:
    """Small t2m/kit clips as features and as joints, plus a Mean/Std pair."""
    folder = tmp_path_factory.mktemp("motions")
    out = {}
    for skeleton in ("t2m", "kit"):
        joints = synthetic_motion(skeleton, frames=FRAMES + 1).astype(np.float32)
        feats = joints_to_features(joints, skeleton).astype(np.float32)
        for kind, array in (("joints", joints[:FRAMES]), ("features", feats)):
            path = folder / f"{skeleton}_{kind}.npy"
            np.save(path, array)
            out[f"{skeleton}_{kind}"] = path
    feats = np.load(out["t2m_features"])
    mean, std = feats.mean(0), feats.std(0) + 0.1
    np.save(folder / "mean.npy", mean)
    np.save(folder / "std.npy", std)
    np.save(folder / "normalised.npy", (feats - mean) / std)
    out.update(
        mean=folder / "mean.npy",
        std=folder / "std.npy",
        normalised=folder / "normalised.npy",
        folder=folder,
    )
    return out


def gif_frames(path) -> int:
    import imageio.v3 as iio

    return iio.imread(path, index=None).shape[0]


# --- render --------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["t2m_features", "t2m_joints", "kit_features", "kit_joints"])
def test_render_features_and_joints_inferring_the_skeleton(motions, tmp_path, capsys, name):
    out = tmp_path / "clip.gif"
    assert main(["render", str(motions[name]), "-o", str(out)]) == 0
    assert gif_frames(out) == FRAMES
    printed = capsys.readouterr().out
    assert str(out) in printed and f"skeleton {name.split('_')[0]}" in printed


def test_render_mp4_with_caption_and_fps(motions, tmp_path, capsys):
    import imageio.v3 as iio

    out = tmp_path / "clip.mp4"
    argv = [
        "render",
        str(motions["kit_joints"]),
        "-o",
        str(out),
        "--skeleton",
        "kit",
        "--caption",
        "a person waves",
        "--fps",
        "25",
    ]
    assert main(argv) == 0
    assert iio.immeta(out, plugin="FFMPEG")["fps"] == pytest.approx(25.0)
    assert "25 fps" in capsys.readouterr().out


def test_render_denormalises_with_mean_and_std(motions, tmp_path):
    out = tmp_path / "clip.gif"
    argv = [
        "render",
        str(motions["normalised"]),
        "-o",
        str(out),
        "--mean",
        str(motions["mean"]),
        "--std",
        str(motions["std"]),
    ]
    assert main(argv) == 0 and gif_frames(out) == FRAMES


def test_refuses_to_overwrite_without_force(motions, tmp_path, capsys):
    out = tmp_path / "clip.gif"
    out.write_bytes(b"keep me")
    assert main(["render", str(motions["t2m_joints"]), "-o", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("dcmotion: error: ") and str(out) in err and "--force" in err
    assert out.read_bytes() == b"keep me"
    assert main(["render", str(motions["t2m_joints"]), "-o", str(out), "--force"]) == 0
    assert gif_frames(out) == FRAMES


def _bad_inputs(folder) -> dict:
    """name -> (input file, extra args, text the error must contain, file it must name or None)."""
    cases = {}

    def save(name, array):
        np.save(folder / f"{name}.npy", array)
        return folder / f"{name}.npy"

    good = synthetic_motion("t2m", frames=FRAMES).astype(np.float32)
    cases["wrong shape"] = (save("wrong", np.zeros((10, 100), np.float32)), [], "(10, 100)")
    cases["wrong joints"] = (save("wrongj", np.zeros((10, 19, 3), np.float32)), [], "(T, 22, 3)")
    nan = good.copy()
    nan[3, 5, 1] = np.nan
    cases["nan"] = (save("nan", nan), [], "NaN or Inf")
    inf = joints_to_features(good, "t2m")
    inf[2, 0] = np.inf
    cases["inf"] = (save("inf", inf), [], "NaN or Inf")
    cases["too short"] = (save("short", good[:1]), [], "at least 2")
    cases["empty"] = (save("empty", np.zeros((0, 263), np.float32)), [], "0 frame")
    truncated = folder / "truncated.npy"
    truncated.write_bytes(save("full", good).read_bytes()[:300])
    cases["truncated"] = (truncated, [], "truncated")
    garbage = folder / "garbage.npy"
    garbage.write_text("not an array")
    cases["unreadable"] = (garbage, [], "not a .npy file")
    strings = save("strings", np.array(["a", "b"]))
    cases["not numeric"] = (strings, [], "numeric")
    cases["missing"] = (folder / "missing.npy", [], "no such file")
    joints = save("joints", good)
    cases["mismatch"] = (joints, ["--skeleton", "kit"], "'t2m'")
    cases["unknown skeleton"] = (joints, ["--skeleton", "smpl"], "unknown skeleton 'smpl'")
    cases["mean on joints"] = (joints, ["--mean", str(joints), "--std", str(joints)], "features")
    cases["mean alone"] = (joints, ["--mean", str(joints)], "--std")
    feats = save("feats", joints_to_features(good, "t2m"))
    cases["bad mean"] = (feats, ["--mean", str(joints), "--std", str(joints)], "(263,)", joints)
    for name, case in cases.items():
        if len(case) == 3:  # by default the error is about the input file
            no_file = name in ("unknown skeleton", "mean alone")
            cases[name] = (*case, None if no_file else case[0])
    return cases


BAD = [
    "wrong shape",
    "wrong joints",
    "nan",
    "inf",
    "too short",
    "empty",
    "truncated",
    "unreadable",
    "not numeric",
    "missing",
    "mismatch",
    "unknown skeleton",
    "mean on joints",
    "mean alone",
    "bad mean",
]


@pytest.mark.parametrize("case", BAD)
def test_bad_input_is_one_clear_line_and_no_output(tmp_path, capsys, case):
    source, extra, expected, named = _bad_inputs(tmp_path)[case]
    out = tmp_path / "out" / "clip.gif"
    # a file that cannot be used is a runtime error (1); --mean without --std a usage error (2)
    assert main(["render", str(source), "-o", str(out), *extra]) == (
        2 if case == "mean alone" else 1
    )
    err = capsys.readouterr().err
    assert err.startswith("dcmotion: error: ") and err.count("\n") == 1, err
    assert expected in err, err
    if named is not None:
        assert f"error: {named}: " in err, err  # names the file it is about, first
    assert "Traceback" not in err
    assert not out.exists() and not (out.parent.exists() and any(out.parent.iterdir()))


def test_mismatch_names_both_skeletons(motions, capsys):
    main(["render", str(motions["kit_features"]), "-o", "never.gif", "--skeleton", "t2m"])
    err = capsys.readouterr().err
    assert "'kit'" in err and "'t2m'" in err and "(T, 263)" in err


@pytest.mark.parametrize(
    "output, expected, code",
    [
        ("blocker/clip.gif", "output folder is a file", 1),
        ("clip.png", "expected one of .gif, .mp4", 2),
        ("clip", "(no suffix)", 2),
    ],
)
def test_bad_output_paths(motions, tmp_path, capsys, output, expected, code):
    (tmp_path / "blocker").write_text("a file where a folder should be")
    before = sorted(p.name for p in tmp_path.iterdir())
    assert main(["render", str(motions["t2m_joints"]), "-o", str(tmp_path / output)]) == code
    err = capsys.readouterr().err
    assert expected in err and str(tmp_path) in err
    assert sorted(p.name for p in tmp_path.iterdir()) == before


def test_keyboard_interrupt_exits_130_and_leaves_nothing(motions, tmp_path, monkeypatch, capsys):
    import dcmotion.io.render as render

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(render, "_write_gif", interrupted)
    assert main(["render", str(motions["t2m_joints"]), "-o", str(tmp_path / "clip.gif")]) == 130
    assert "interrupted" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


# --- the process: exit codes, --debug, --version -------------------------------------------------
def test_exit_codes_in_a_real_process(motions, tmp_path):
    ok = run_cli("render", str(motions["t2m_features"]), "-o", str(tmp_path / "a.gif"))
    assert ok.returncode == 0, ok.stderr
    bad = run_cli(
        "render", str(motions["t2m_features"]), "-o", str(tmp_path / "b.gif"), "--skeleton", "kit"
    )
    assert bad.returncode == 1  # a runtime error: the file is not a kit motion
    assert bad.stderr.startswith("dcmotion: error: ") and "Traceback" not in bad.stderr
    debug = run_cli(
        "--debug",
        "render",
        str(motions["t2m_features"]),
        "-o",
        str(tmp_path / "c.gif"),
        "--skeleton",
        "kit",
    )
    assert debug.returncode != 0
    assert "Traceback" in debug.stderr and "MotionFileError" in debug.stderr
    usage = run_cli("render")
    assert usage.returncode == 2 and "required" in usage.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.gif"]


@pytest.mark.parametrize("fps", ["0", "-5", "fast", "inf"])
def test_fps_must_be_a_positive_number(motions, tmp_path, capsys, fps):
    with pytest.raises(SystemExit) as exit_info:
        main(["render", str(motions["t2m_joints"]), "-o", str(tmp_path / "x.gif"), "--fps", fps])
    assert exit_info.value.code == 2
    assert f"--fps: expected a positive number, got {fps!r}" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_version(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["--version"])
    assert exit_info.value.code == 0
    assert capsys.readouterr().out.strip() == f"dcmotion {__version__}"


def test_tables_help_lists_every_table_and_no_ablate_command(capsys, monkeypatch):
    from dcmotion.recipes.paper import TABLES

    monkeypatch.setenv("COLUMNS", "2000")  # argparse wraps the help to the terminal's width
    with pytest.raises(SystemExit) as exit_info:
        main(["tables", "--help"])
    assert exit_info.value.code == 0
    text = capsys.readouterr().out
    for name, table in TABLES.items():
        assert f"{name}: {table.title}" in text
    assert "tokenizer_ablation: Tokenizer ablation: reconstruction" in text
    with pytest.raises(SystemExit):
        main(["--help"])
    assert "ablate" not in capsys.readouterr().out


def test_debug_after_the_subcommand_shows_the_traceback(motions):
    with pytest.raises(ValueError, match="'kit'"):
        main(["render", str(motions["t2m_joints"]), "-o", "x.gif", "--skeleton", "kit", "--debug"])


# --- demo ----------------------------------------------------------------------------------------
def test_demo_generates_a_motion_with_the_bundled_model(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "-o", str(out), "--threads", "1"]) == 0
    stem = "000_a_person_walks_forward_and_turns_left"
    names = sorted(p.name for p in out.iterdir())
    assert names == [f"{stem}.gif", f"{stem}_joints.npy", f"{stem}_sheet.png"]
    joints = np.load(out / f"{stem}_joints.npy")
    assert joints.shape == (120, 22, 3)  # 6 s at 20 fps
    assert gif_frames(out / f"{stem}.gif") == 120
    # the rigid skeleton every written motion has, and it walks (the root travels > 1 m)
    from dcmotion.motion import T2M

    parents = [max(p, 0) for p in T2M.parents][1:]
    bones = np.linalg.norm(joints[:, 1:] - joints[:, parents], axis=-1)
    want = np.broadcast_to(T2M.target_bone_lengths[1:], bones.shape)
    np.testing.assert_allclose(bones, want, atol=1e-3)
    assert np.linalg.norm(joints[-1, 0, [0, 2]] - joints[0, 0, [0, 2]]) > 1.0
    printed = capsys.readouterr().out
    for name in names:
        assert str(out / name) in printed
    assert " s)" in printed  # how long each step took
    # another sentence gets its own files; the same one again is refused without --force
    before = (out / f"{stem}_joints.npy").read_bytes()
    assert main(["demo", "-o", str(out), "--text", "a person jumps.", "--threads", "1"]) == 0
    assert (out / "000_a_person_jumps_joints.npy").is_file()
    assert main(["demo", "-o", str(out), "--threads", "1"]) != 0
    assert "--force" in capsys.readouterr().err
    assert (out / f"{stem}_joints.npy").read_bytes() == before


def test_demo_renders_a_reference_clip_with_its_caption(tmp_path, capsys):
    reference = HUMANML3D_REF / "new_joint_vecs" / "000000.npy"
    if not reference.exists():
        pytest.skip(f"needs {reference} (the shared data folder beside the repository)")
    assert main(["demo", "-o", str(tmp_path / "demo"), "--source", str(reference)]) == 0
    names = sorted(p.name for p in (tmp_path / "demo").iterdir())
    assert names == ["000000.gif", "000000_joints.npy", "000000_sheet.png"]
    assert gif_frames(tmp_path / "demo" / "000000.gif") == 116
    assert np.load(tmp_path / "demo" / "000000_joints.npy").shape == (116, 22, 3)
    assert "left leg" in capsys.readouterr().out  # the caption from texts/000000.txt


def test_demo_with_another_source(motions, tmp_path):
    out = tmp_path / "demo"
    assert main(["demo", "-o", str(out), "--source", str(motions["kit_joints"])]) == 0
    assert gif_frames(out / "kit_joints.gif") == FRAMES


def test_demo_missing_source_names_the_path_and_the_option(tmp_path, capsys):
    missing = tmp_path / "nowhere" / "000000.npy"
    assert main(["demo", "-o", str(tmp_path / "demo"), "--source", str(missing)]) == 2
    err = capsys.readouterr().err
    assert str(missing) in err and "--source" in err
    assert not (tmp_path / "demo").exists()
