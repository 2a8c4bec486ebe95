"""Time of the rigid skeleton fit and of the GLB writer for a 10-second clip (200 frames).

Usage:
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_fit.py [--frames 200] [--repeats 7]

Generates one motion with the bundled model (one thread), repeats it to `--frames` frames, and
reports the median and best wall time (and the CPU time, which a busy machine does not
inflate) of `fit_skeleton` (features in, contacts used) and of
`glb_bytes` on the fitted motion, plus how far the fit moved the joints. Results are recorded in
docs/performance.md with the machine.
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--prompt", default="a person walks forward and then turns around.")
    args = parser.parse_args()
    torch.set_num_threads(1)
    try:
        from dcmotion.app.assets import default_model
        from dcmotion.pipelines import TextToMotion
    except ImportError:
        from dcmotion.cli import default_model
        from dcmotion.pipeline import TextToMotion
    from dcmotion.io.gltf import glb_bytes
    from dcmotion.motion import features_to_joints
    from dcmotion.motion.fit import fit_skeleton

    features = TextToMotion.from_pretrained(default_model())(args.prompt, seed=0).features[0]
    reps = -(-args.frames // len(features))
    features = np.concatenate([features] * reps)[: args.frames].astype(np.float64)

    def timed(fn, clock=time.perf_counter):
        fn()
        times = []
        for _ in range(args.repeats):
            start = clock()
            out = fn()
            times.append(clock() - start)
        return out, float(np.median(times)), float(min(times))

    rigid, fit_med, fit_min = timed(lambda: fit_skeleton(features))
    _, cpu_med, _ = timed(lambda: fit_skeleton(features), time.process_time)
    blob, glb_med, glb_min = timed(lambda: glb_bytes(rigid))
    err = np.linalg.norm(rigid.joints - features_to_joints(features), axis=-1)
    print(
        f"machine: {platform.processor() or platform.machine()}, torch threads "
        f"{torch.get_num_threads()}, python {platform.python_version()}"
    )
    print(
        f"fit_skeleton, {args.frames} frames: median {fit_med * 1000:.0f} ms, best "
        f"{fit_min * 1000:.0f} ms wall; median {cpu_med * 1000:.0f} ms CPU time"
    )
    print(
        f"glb_bytes: median {glb_med * 1000:.0f} ms, best {glb_min * 1000:.0f} ms, "
        f"{len(blob) / 1024:.0f} KiB"
    )
    print(
        f"fitted joints vs the model's: mean {err.mean() * 100:.2f} cm, "
        f"max {err.max() * 100:.2f} cm"
    )


if __name__ == "__main__":
    main()
