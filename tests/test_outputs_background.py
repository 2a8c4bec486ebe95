"""Files off the hot path: `StagedOutputs(workers=N)` writes the slow files in the background and
still commits all or nothing; `--format none` writes no animation."""

from __future__ import annotations

import json
import threading

import numpy as np
import pytest

from dcmotion.io.outputs import StagedOutputs, motion_files, write_motion
from tests.test_render import walking_pose


def _write(outputs, stem, video="gif"):
    joints = walking_pose(frames=6).astype(np.float32)
    feats = np.zeros((6, 263), dtype=np.float32)
    return write_motion(
        outputs, stem, feats, joints, "t2m", 20.0, "a person slides", {"x": 1}, video=video
    )


def test_motion_files_without_animation():
    assert "animation" not in motion_files("s", "none")
    assert "animation" not in motion_files("s", None)
    assert motion_files("s", "mp4")["animation"] == "s.mp4"
    with pytest.raises(ValueError, match="expected one of"):
        motion_files("s", "avi")


@pytest.mark.parametrize("workers", [0, 2])
def test_background_writing_gives_the_same_files(tmp_path, workers):
    import imageio.v3 as iio

    out = tmp_path / f"w{workers}"
    with StagedOutputs(out, workers=workers) as outputs:
        files = [_write(outputs, f"{i:03d}_slide") for i in range(3)]
    names = sorted(n for f in files for n in f.values())
    assert sorted(p.name for p in out.iterdir()) == names
    assert iio.imread(out / "000_slide.gif", index=None).shape[0] == 6
    assert json.loads((out / "002_slide.json").read_text())["files"] == files[2]


def test_format_none_writes_no_animation(tmp_path):
    with StagedOutputs(tmp_path, workers=1) as outputs:
        files = _write(outputs, "000_slide", video="none")
    assert "animation" not in files
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(files.values())
    assert not list(tmp_path.glob("*.gif")) and not list(tmp_path.glob("*.mp4"))


def test_the_background_runs_beside_the_caller(tmp_path):
    """`submit` returns before the job is done; `commit` waits for it."""
    started, release = threading.Event(), threading.Event()

    def slow(path):
        started.set()
        assert release.wait(10)
        path.write_text("done")

    with StagedOutputs(tmp_path, workers=1) as outputs:
        outputs.submit(slow, outputs.path("slow.txt"))
        assert started.wait(10)
        assert not (tmp_path / "slow.txt").exists()
        release.set()
    assert (tmp_path / "slow.txt").read_text() == "done"


def test_a_failing_background_file_fails_the_batch_and_writes_nothing(tmp_path):
    (tmp_path / "old.txt").write_text("previous")

    def broken(path):
        path.write_text("half")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError, match="disk full"):
        with StagedOutputs(tmp_path, workers=2) as outputs:
            outputs.path("a.txt").write_text("a")
            outputs.submit(broken, outputs.path("b.txt"))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["old.txt"]
    assert (tmp_path / "old.txt").read_text() == "previous"


def test_an_interrupt_waits_for_running_jobs_and_leaves_nothing(tmp_path):
    started = threading.Event()

    def job(path):
        started.set()
        path.write_text("x")

    with pytest.raises(KeyboardInterrupt):
        with StagedOutputs(tmp_path / "o", workers=1) as outputs:
            outputs.submit(job, outputs.path("a.txt"))
            started.wait(10)
            raise KeyboardInterrupt
    # the folder the block created is removed again, with nothing in it
    assert not (tmp_path / "o").exists()


def test_a_drawing_process_gives_the_same_files(tmp_path):
    """The animation drawn by a worker process is byte for byte the one drawn in the caller."""
    files = {}
    for processes in (0, 1):
        out = tmp_path / f"p{processes}"
        outputs = StagedOutputs(out, workers=1, processes=processes)
        outputs.start()
        with outputs:
            files[processes] = _write(outputs, "000_slide")
        assert sorted(p.name for p in out.iterdir()) == sorted(files[processes].values())
    assert files[0] == files[1]
    for name in files[0].values():
        if not name.endswith(".json"):
            assert (tmp_path / "p0" / name).read_bytes() == (tmp_path / "p1" / name).read_bytes()


def test_a_failing_drawing_process_fails_the_batch_and_writes_nothing(tmp_path):
    """An error raised in the worker process (joints with NaN) reaches the caller by name, and
    nothing of the batch is moved into the folder."""
    from dcmotion.io.render import render_motion
    from dcmotion.motion import MotionShapeError

    (tmp_path / "old.txt").write_text("previous")
    bad = walking_pose(frames=6).astype(np.float32)
    bad[3, 5, 1] = np.nan
    with pytest.raises(MotionShapeError, match="NaN"):
        with StagedOutputs(tmp_path, processes=1) as outputs:
            outputs.path("a.txt").write_text("a")
            outputs.submit_process(render_motion, outputs.path("b.gif"), bad, "t2m")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["old.txt"]


def test_an_interrupt_stops_the_drawing_process_and_leaves_nothing(tmp_path):
    outputs = StagedOutputs(tmp_path / "o", processes=1)
    outputs.start()
    with pytest.raises(KeyboardInterrupt):
        with outputs:
            _write(outputs, "000_slide")
            raise KeyboardInterrupt
    assert not (tmp_path / "o").exists()
    assert outputs._process_pool is None  # shut down: no worker left running


def test_the_renderer_does_not_import_torch():
    """What a drawing process imports: the renderer and the skeletons, without torch."""
    import subprocess
    import sys

    code = "import sys, dcmotion.io.render, dcmotion.io.outputs; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
