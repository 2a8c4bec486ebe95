"""Time to draw a motion and write it as GIF and MP4 (`dcmotion.io.render.render_motion`).

Usage:
    PYTHONPATH=src .venv/bin/python benchmarks/bench_render.py [--frames 196] [--repeats 5]

Renders a synthetic 22-joint walk of `--frames` frames at 480 x 480 with a caption, after one
warm-up render (fonts, imports), and prints the median seconds per file and per frame. The
dcmotion on PYTHONPATH is timed, so an older checkout can be timed the same way
(`PYTHONPATH=OLD/src ... bench_render.py`) for a before/after figure on one machine.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from tests.conftest import synthetic_motion  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=196)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--formats", nargs="+", default=["gif", "mp4"])
    args = parser.parse_args()

    import torch

    torch.set_num_threads(1)
    import dcmotion
    from dcmotion.io.render import render_motion

    joints = synthetic_motion("t2m", frames=args.frames + 1, seed=0)[: args.frames]
    caption = "a person walks forward and turns around"
    print(f"dcmotion from {Path(dcmotion.__file__).parent}; {args.frames} frames, 480 x 480")
    with tempfile.TemporaryDirectory(prefix="bench_render_") as tmp:
        for fmt in args.formats:
            path = Path(tmp) / f"clip.{fmt}"
            render_motion(path, joints, caption=caption)  # warm-up
            times = []
            for _ in range(args.repeats):
                start = time.perf_counter()
                render_motion(path, joints, caption=caption)
                times.append(time.perf_counter() - start)
            median = statistics.median(times)
            print(
                f"{fmt}: {median:.3f} s per file (min {min(times):.3f}), "
                f"{1000 * median / args.frames:.2f} ms per frame, {path.stat().st_size // 1024} KiB"
            )


if __name__ == "__main__":
    main()
