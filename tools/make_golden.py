"""Write tests/data/golden_generate.npz: the bundled model's output for fixed prompts and seeds.

tests/test_behaviour_golden.py compares a fresh generation with this file, so that a change
meant to keep behaviour (a move, a refactor) shows when it does not. After a deliberate change
of the samples (new random streams, a new bundled model), regenerate it with

    PYTHONPATH=src OMP_NUM_THREADS=1 python tools/make_golden.py

and commit the new file with the change that explains it.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
GOLDEN = REPO / "tests" / "data" / "golden_generate.npz"

#: (prompt, frames, seed): two prompts, 2 s each at 20 fps, generated one at a time.
CASES = [
    ("a person walks forward and turns left.", 40, 0),
    ("a person raises both hands.", 40, 7),
]
#: the settings `dcmotion generate` uses by default (token guidance: the model's own)
SETTINGS = dict(steps=10)
#: features are kept for every 8th frame only: the joints cover the rest, the file stays small
FEATURE_STRIDE = 8


def generate_cases():
    """-> {name: array}: per case the joints (T, 22, 3) metres, every FEATURE_STRIDE-th frame of
    the features (T / FEATURE_STRIDE, 263) and the structural tokens (N,)."""
    import torch

    torch.set_num_threads(1)
    from importlib import resources

    from dcmotion.pipelines import TextToMotion

    model = Path(str(resources.files("dcmotion") / "assets" / "model"))
    pipe = TextToMotion.from_pretrained(model)
    out = {}
    for i, (text, frames, seed) in enumerate(CASES):
        result = pipe(text, frames, seed=seed, **SETTINGS)
        out[f"joints_{i}"] = result.joints[0]
        out[f"features_{i}"] = result.features[0][::FEATURE_STRIDE]
        out[f"tokens_{i}"] = result.tokens[0]
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=GOLDEN)
    args = parser.parse_args()
    arrays = generate_cases()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    cases = json.dumps({"cases": CASES, "settings": SETTINGS, "feature_stride": FEATURE_STRIDE})
    tmp = args.out.with_suffix(".tmp.npz")
    np.savez_compressed(tmp, cases=np.array(cases), **arrays)
    tmp.replace(args.out)
    print(f"{args.out}: {len(CASES)} cases ({args.out.stat().st_size / 1024:.0f} KiB)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
