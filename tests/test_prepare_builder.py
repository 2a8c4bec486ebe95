"""The dataset builder: parallel, idempotent, atomic, reports bad clips and carries on."""

import json
from pathlib import Path

import numpy as np
import pytest

from dcmotion.data import HumanML3DFolder, read_captions
from dcmotion.io.files import MotionFileError
from dcmotion.motion import canonicalize_joints, features_to_joints, joints_to_features
from dcmotion.prepare.builder import ClipJob, build_dataset, segment_windows
from dcmotion.prepare.bvh_folder import prepare_bvh_folder, read_captions_table
from tests.conftest import synthetic_motion


class FakeSource:
    """Picklable converter: the 'BVH file' holds a seed and a frame count, or is broken."""

    def __call__(self, path: Path) -> np.ndarray:
        text = Path(path).read_text()
        if text.startswith("broken"):
            raise ValueError("malformed BVH: missing MOTION section")
        seed, frames = map(int, text.split())
        return synthetic_motion("t2m", frames=frames, seed=seed, turn_degrees=300)


def _jobs(tmp_path, spec):
    jobs = []
    for name, content in spec.items():
        path = tmp_path / "src" / f"{name}.bvh"
        path.parent.mkdir(exist_ok=True)
        path.write_text(content)
        jobs.append(
            ClipJob(
                name, path, (("a person walks.", ("a/DET", "person/NOUN", "walk/VERB"), 0.0, 0.0),)
            )
        )
    return jobs


def test_segment_windows():
    assert segment_windows(150, 20) == [(0.0, 0.0)]
    assert segment_windows(180, 20) == [(0.0, 0.0)]
    wins = segment_windows(20 * 25, 20)  # 25 s
    assert wins[0][0] == 0 and wins[-1][1] <= 25
    assert all(b - a == 9 for a, b in wins) and len(wins) == 3
    assert all(float(a).is_integer() for a, _ in wins)


@pytest.mark.parametrize("workers", [1, 2])
def test_build_reports_failures_and_keeps_the_rest(tmp_path, workers):
    jobs = _jobs(tmp_path, {"good": "1 60", "long": "2 600", "bad": "broken", "short": "3 5"})
    out = tmp_path / "out"
    report = build_dataset(
        jobs,
        out,
        FakeSource(),
        splits={"train": ["good", "long", "bad"]},
        workers=workers,
        progress=False,
    )
    assert not report.ok
    status = {r.name: r.status for r in report.results}
    assert status == {"good": "converted", "long": "converted", "bad": "failed", "short": "failed"}
    reasons = {r.name: r.reason for r in report.of("failed")}
    assert "missing MOTION" in reasons["bad"] and "bad.bvh" in reasons["bad"]
    assert "too short" in reasons["short"]
    folder = HumanML3DFolder(out)
    pieces = [f"long_{k:02d}" for k in range(4)]
    assert folder.read_split("train") == ["good", *pieces]  # failed clips left out
    assert not (out / "new_joint_vecs" / "bad.npy").exists()
    # no temporary files left behind
    assert not [p for p in out.rglob(".*") if p.is_file()]
    # a 29.95-s clip (599 feature rows) is written as four 9-s pieces at 0, 7, 13, 20 s,
    # each with the whole clip's caption, because the T2M loaders drop clips of 200 rows or more
    assert not (out / "new_joint_vecs" / "long.npy").exists()
    whole = joints_to_features(
        synthetic_motion("t2m", frames=600, seed=2, turn_degrees=300).astype(np.float64),
        "t2m",
        fix_heading_wrap=True,
    )
    for piece, start in zip(pieces, (0, 7, 13, 20)):
        caps = read_captions(out / "texts" / f"{piece}.txt")
        assert [(c.caption, c.start, c.end) for c in caps] == [("a person walks.", 0.0, 0.0)]
        rows = folder.read_motion(piece)
        assert rows.shape == (180, 263)
        np.testing.assert_allclose(rows, whole[20 * start : 20 * start + 180], atol=1e-5)
        assert np.abs(features_to_joints(rows) - folder.read_joints(piece)).max() < 1e-5
    assert {r.name: r.clips for r in report.results}["long"] == tuple(pieces)


def test_a_long_clip_written_whole_before_is_cut_on_the_next_run(tmp_path):
    jobs = _jobs(tmp_path, {"long": "2 300"})
    out = tmp_path / "out"
    # what an earlier version wrote: the whole 15-s clip as one file
    from dcmotion.data import write_clip

    write_clip(
        out, "long", np.zeros((299, 263), np.float32), None, np.zeros((299, 22, 3), np.float32)
    )
    (out / "texts").mkdir(exist_ok=True)
    (out / "texts" / "long.txt").write_text("a person walks.#a/DET#0.0#0.0\n")
    report = build_dataset(
        jobs, out, FakeSource(), splits={"train": ["long"]}, workers=1, progress=False
    )
    assert report.results[0].status == "converted"
    assert HumanML3DFolder(out).read_split("train") == ["long_00", "long_01"]
    assert not (out / "new_joint_vecs" / "long.npy").exists()
    # and a third run skips the pieces
    again = build_dataset(
        jobs, out, FakeSource(), splits={"train": ["long"]}, workers=1, progress=False
    )
    assert again.results[0].status == "skipped" and again.results[0].clips == ("long_00", "long_01")
    assert HumanML3DFolder(out).read_split("train") == ["long_00", "long_01"]


def test_a_timed_caption_goes_to_the_piece_that_holds_it_or_the_clip_fails(tmp_path):
    path = tmp_path / "src" / "long.bvh"
    path.parent.mkdir()
    path.write_text("2 300")
    walk = ("a/DET", "walk/VERB")
    ok = ClipJob("long", path, (("a walk.", walk, 0.0, 0.0), ("a turn.", walk, 7.0, 10.0)))
    out = tmp_path / "out"
    assert build_dataset([ok], out, FakeSource(), workers=1, progress=False).ok
    # 14.95 s (299 rows) -> pieces at 0 and 5 s; 7-10 s lies in the second, shifted to 2-5 s
    second = read_captions(out / "texts" / "long_01.txt")
    assert [(c.caption, c.start, c.end) for c in second] == [
        ("a walk.", 0.0, 0.0),
        ("a turn.", 2.0, 5.0),
    ]
    assert len(read_captions(out / "texts" / "long_00.txt")) == 1
    bad = ClipJob("wide", path, (("a walk.", walk, 1.0, 14.0),))
    report = build_dataset([bad], tmp_path / "out2", FakeSource(), workers=1, progress=False)
    assert not report.ok and "no 9-second piece" in report.results[0].reason


def test_written_clip_is_consistent(tmp_path):
    jobs = _jobs(tmp_path, {"turning": "5 80"})
    out = tmp_path / "out"
    assert build_dataset(jobs, out, FakeSource(), workers=1, progress=False).ok
    folder = HumanML3DFolder(out)
    feats, joints = folder.read_motion("turning"), folder.read_joints("turning")
    # new_joints are the recovery of the features (as in HumanML3D)
    assert np.abs(features_to_joints(feats) - joints).max() < 1e-5
    # and equal the canonicalised source, even though it turns through ±180° (fix applied)
    source = canonicalize_joints(synthetic_motion("t2m", frames=80, seed=5, turn_degrees=300))
    assert np.abs(joints - source[:-1]).max() < 1e-3
    mean, std = folder.statistics()
    assert mean.shape == (263,) and (std > 0).all()


def test_idempotent_and_force(tmp_path):
    jobs = _jobs(tmp_path, {"a": "1 50", "b": "2 50"})
    out = tmp_path / "out"
    build_dataset(jobs, out, FakeSource(), workers=1, progress=False)
    first = (out / "new_joint_vecs" / "a.npy").stat().st_mtime_ns
    again = build_dataset(jobs, out, FakeSource(), workers=1, progress=False)
    assert {r.status for r in again.results} == {"skipped"}
    assert (out / "new_joint_vecs" / "a.npy").stat().st_mtime_ns == first
    (out / "texts" / "b.txt").unlink()  # an incomplete clip is redone
    third = build_dataset(jobs, out, FakeSource(), workers=1, progress=False)
    assert {r.name: r.status for r in third.results} == {"a": "skipped", "b": "converted"}
    forced = build_dataset(jobs, out, FakeSource(), workers=1, force=True, progress=False)
    assert {r.status for r in forced.results} == {"converted"}


def test_output_folder_is_a_file(tmp_path):
    (tmp_path / "out").write_text("x")
    with pytest.raises(NotADirectoryError, match="out"):
        build_dataset(
            _jobs(tmp_path, {"a": "1 50"}), tmp_path / "out", FakeSource(), progress=False
        )


def test_captions_table_csv_and_json(tmp_path):
    csv_path = tmp_path / "caps.csv"
    csv_path.write_text(
        "file,caption,start,end,split\nwalk.bvh,A person walks,,,\n"
        "mix,a person waves,2.0,6.5,test\n"
    )
    rows = read_captions_table(csv_path)
    assert rows[0].file == "walk.bvh" and rows[0].caption == "a person walks"
    assert (rows[1].start, rows[1].end, rows[1].split) == (2.0, 6.5, "test")
    json_path = tmp_path / "caps.json"
    json_path.write_text(json.dumps([{"file": "walk", "caption": "a person walks"}]))
    assert read_captions_table(json_path)[0].start == 0.0


@pytest.mark.parametrize(
    "content, message",
    [
        ("file,caption\nwalk.bvh,\n", "must not be empty"),
        ("name,text\nwalk.bvh,a\n", "header"),
        ("file,caption,start,end\nwalk.bvh,a,3,1\n", "after start"),
        ("file,caption,start\nwalk.bvh,a,soon\n", "not a number"),
        ("file,caption\n", "no captions"),
    ],
)
def test_bad_captions_tables(tmp_path, content, message):
    path = tmp_path / "caps.csv"
    path.write_text(content)
    with pytest.raises(MotionFileError, match=message) as info:
        read_captions_table(path)
    assert str(path) in str(info.value)


def test_prepare_bvh_folder_reports_missing_clips(tmp_path, monkeypatch):
    import dcmotion.prepare.bvh_folder as bvh_folder

    monkeypatch.setattr(bvh_folder, "BvhToT2MJoints", lambda _: FakeSource())
    src = tmp_path / "src"
    src.mkdir()
    (src / "walk.bvh").write_text("1 60")
    caps = tmp_path / "caps.csv"
    caps.write_text(
        "file,caption,split\nwalk.bvh,a person walks,train\nghost.bvh,a person floats,\n"
    )
    report = prepare_bvh_folder(
        src, caps, "unused.yaml", tmp_path / "out", workers=1, progress=False
    )
    assert not report.ok
    failed = report.of("failed")
    assert [r.name for r in failed] == ["ghost"] and "ghost.bvh" in failed[0].reason
    folder = HumanML3DFolder(tmp_path / "out")
    assert folder.read_split("train") == ["walk"]
    assert [c.tokens for c in folder.read_captions("walk")] == [
        ("a/DET", "person/NOUN", "walk/VERB")
    ]
