"""The front door: `from dcmotion import TextToMotion` (imported on first use), a pipeline saved
with `save_pretrained` loads back and generates the same motion, and the README's Python
example runs as written."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]


def _python(code: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(REPO / "src"), str(REPO)]),
        "OMP_NUM_THREADS": "1",
    }
    return subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, cwd=cwd, env=env, timeout=300
    )


def test_importing_dcmotion_loads_no_torch_and_the_names_come_on_first_use():
    proc = _python(
        "import sys, dcmotion; print('torch' in sys.modules, 'gradio' in sys.modules); "
        "from dcmotion import TextToMotion; print('torch' in sys.modules)"
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split() == ["False", "False", "True"]


def test_the_top_level_names_are_the_library_objects():
    import dcmotion
    from dcmotion.pipelines import PipelineError, TextToMotion
    from dcmotion.pipelines.editing import edit

    assert dcmotion.TextToMotion is TextToMotion and dcmotion.PipelineError is PipelineError
    assert dcmotion.edit is edit
    assert {"TextToMotion", "default_model", "features_to_joints"} <= set(dir(dcmotion))
    with pytest.raises(AttributeError, match="no attribute 'no_such_name'"):
        dcmotion.no_such_name  # noqa: B018


@pytest.fixture(scope="module")
def bundled():
    import torch

    from dcmotion import TextToMotion, default_model

    torch.set_num_threads(1)
    model = default_model()
    if model is None:
        pytest.skip("this installation has no bundled model (src/dcmotion/assets/model)")
    return TextToMotion.from_pretrained(model)


def test_save_pretrained_round_trips_to_the_same_motion(bundled, tmp_path):
    from dcmotion import PipelineError, TextToMotion
    from dcmotion.pipelines import PIPELINE_FILE

    out = bundled.save_pretrained(tmp_path / "copy")
    spec = json.loads((out / PIPELINE_FILE).read_text())
    assert set(spec["stages"]) == set(bundled.hashes())
    again = TextToMotion.from_pretrained(out)
    assert again.hashes() == {k: v["sha256"] for k, v in spec["stages"].items()}
    a = bundled("a person waves with the right hand.", 40, seed=5)
    b = again("a person waves with the right hand.", 40, seed=5)
    np.testing.assert_array_equal(a.tokens, b.tokens)
    np.testing.assert_array_equal(a.joints[0], b.joints[0])
    # the bundled weights are float16 values: saving them as float32 changes the files only
    assert again.hashes() != bundled.hashes()
    half = bundled.save_pretrained(tmp_path / "half", half=True)
    assert TextToMotion.from_pretrained(half).hashes() == bundled.hashes()
    with pytest.raises(PipelineError, match="already exists"):
        bundled.save_pretrained(out)
    assert again.save_pretrained(out, force=True) == out


def _readme_example() -> str:
    """The ```python block under the README's "## From Python" heading."""
    text = (REPO / "README.md").read_text(encoding="utf-8")
    section = text.split("\n## From Python", 1)[1]
    match = re.search(r"```python\n(.*?)```", section, re.DOTALL)
    assert match, "README.md: no ```python block under '## From Python'"
    return match.group(1)


def test_the_readme_python_example_runs_as_written(tmp_path, bundled):
    code = _readme_example()
    assert len(code.strip().splitlines()) <= 10
    proc = _python(code, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    from dcmotion.io.bvh import read_bvh

    assert read_bvh(tmp_path / "walk.bvh").num_frames == 80
    assert (tmp_path / "my_model" / "pipeline.json").is_file()
