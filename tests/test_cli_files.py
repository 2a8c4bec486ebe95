"""`dcmotion generate --format none|gif|mp4` with several prompts: the files written in the
background are the same files, listed in each record, and `none` writes no animation;
`--precision auto` is recorded as the precision it chose."""

from __future__ import annotations

import json

import pytest

from dcmotion.app.assets import default_model
from dcmotion.app.cli import main
from dcmotion.io.outputs import VIDEO_FORMATS

FAST = ["--frames", "40", "--steps", "2", "--diffusion-steps", "2", "--threads", "1"]


@pytest.fixture(scope="module")
def bundled():
    model = default_model()
    if model is None:
        pytest.skip("this installation has no bundled model (src/dcmotion/assets/model)")
    return model


def test_format_choices_are_the_writers():
    from dcmotion.app.cli import FORMAT_ARG

    assert FORMAT_ARG[1]["choices"] == list(VIDEO_FORMATS)


@pytest.mark.parametrize("fmt", ["none", "gif"])
def test_several_prompts_write_every_file(bundled, tmp_path, fmt):
    import imageio.v3 as iio

    from dcmotion.cpu import native_bfloat16

    out = tmp_path / fmt
    assert (
        main(
            [
                "generate",
                "a person walks",
                "a person waves",
                "-o",
                str(out),
                "--format",
                fmt,
                "--precision",
                "auto",
                *FAST,
            ]
        )
        == 0
    )
    for stem in ("000_a_person_walks", "001_a_person_waves"):
        record = json.loads((out / f"{stem}.json").read_text())
        expected = {
            "features": f"{stem}.npy",
            "joints": f"{stem}_joints.npy",
            "record": f"{stem}.json",
            "bvh": f"{stem}.bvh",
            "glb": f"{stem}.glb",
        }
        if fmt != "none":
            expected["animation"] = f"{stem}.{fmt}"
        assert record["files"] == expected
        # auto is recorded as the precision it resolved to
        assert record["settings"]["precision"] == ("bfloat16" if native_bfloat16() else "float32")
        for name in expected.values():
            assert (out / name).stat().st_size > 0
        if fmt == "gif":
            assert iio.imread(out / f"{stem}.gif", index=None).shape[0] == 40
    assert not list(out.glob(".dcmotion-staging-*"))
    if fmt == "none":
        assert not list(out.glob("*.gif")) and not list(out.glob("*.mp4"))
