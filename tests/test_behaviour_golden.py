"""The bundled model gives the stored motion for fixed prompts and seeds (behaviour unchanged).

tests/data/golden_generate.npz holds the joints, tokens and a stride of the features the
bundled model generated for two prompts (2 s each, fixed seeds, `dcmotion generate`'s default
settings). A change meant to keep behaviour must keep them; a change meant to alter the samples
regenerates the file with

    PYTHONPATH=src OMP_NUM_THREADS=1 python tools/make_golden.py
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

GOLDEN = Path(__file__).parent / "data" / "golden_generate.npz"


@pytest.fixture(scope="module")
def golden():
    with np.load(GOLDEN) as data:
        return {k: data[k] for k in data.files}


@pytest.fixture(scope="module")
def pipe(bundled_pipeline):
    return bundled_pipeline


def test_the_bundled_model_reproduces_the_stored_samples(golden, pipe):
    spec = json.loads(str(golden["cases"]))
    stride = spec["feature_stride"]
    assert len(spec["cases"]) == 2
    for i, (text, frames, seed) in enumerate(spec["cases"]):
        result = pipe(text, frames, seed=seed, **spec["settings"])
        assert result.lengths == [frames]
        np.testing.assert_array_equal(result.tokens[0], golden[f"tokens_{i}"], err_msg=text)
        # float32 arithmetic may differ in the last bits between thread counts
        np.testing.assert_allclose(
            result.joints[0], golden[f"joints_{i}"], rtol=0, atol=1e-5, err_msg=text
        )
        np.testing.assert_allclose(
            result.features[0][::stride],
            golden[f"features_{i}"],
            rtol=1e-5,
            atol=1e-5,
            err_msg=text,
        )


def test_another_seed_gives_another_motion(golden, pipe):
    """The comparison above can fail: a different seed moves the joints by far more than 1e-5."""
    spec = json.loads(str(golden["cases"]))
    text, frames, seed = spec["cases"][0]
    result = pipe(text, frames, seed=seed + 1, **spec["settings"])
    assert np.abs(result.joints[0] - golden["joints_0"]).max() > 1e-2
