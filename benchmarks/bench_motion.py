"""Throughput of joints_to_features and features_to_joints (frames per second).

Usage:
    .venv/bin/python benchmarks/bench_motion.py [--clips 1500] [--frames 200] [--chunk 64] \
        [--threads N] [--piece-frames N] [--dtype float32|float64]

Converts a batch of synthetic 22-joint clips (the shape of HumanML3D clips: up to 200 frames)
in chunks, as a dataset builder would, and reports frames per second for each direction and the
time for 300,000 frames. Results are recorded in docs/performance.md with the machine.
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from dcmotion.motion import features, features_to_joints, joints_to_features  # noqa: E402
from tests.conftest import synthetic_motion  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clips", type=int, default=1500)
    parser.add_argument("--frames", type=int, default=200)
    parser.add_argument("--chunk", type=int, default=64, help="clips per batched call")
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument(
        "--dtype",
        choices=["float32", "float64"],
        default="float32",
        help="the clips' dtype (float32 as HumanML3D's files; computed in it)",
    )
    parser.add_argument(
        "--piece-frames",
        type=int,
        default=None,
        help="frames joints_to_features converts at once (default: its CONVERT_FRAMES)",
    )
    args = parser.parse_args()
    if args.piece_frames:
        features.CONVERT_FRAMES = args.piece_frames
    if args.threads:
        torch.set_num_threads(args.threads)

    base = np.stack([synthetic_motion("t2m", frames=args.frames, seed=s) for s in range(16)])
    clips = np.concatenate([base] * (args.clips // 16 + 1))[: args.clips].astype(args.dtype)
    total_frames = clips.shape[0] * clips.shape[1]

    joints_to_features(clips[:2])  # warm-up
    start = time.perf_counter()
    feats = [
        joints_to_features(clips[i : i + args.chunk]) for i in range(0, len(clips), args.chunk)
    ]
    j2f = time.perf_counter() - start
    feats = np.concatenate(feats)

    start = time.perf_counter()
    for i in range(0, len(feats), args.chunk):
        features_to_joints(feats[i : i + args.chunk])
    f2j = time.perf_counter() - start

    print(
        f"machine: {platform.processor() or platform.machine()}, torch {torch.__version__}, "
        f"{torch.get_num_threads()} threads, python {platform.python_version()}"
    )
    print(
        f"clips: {len(clips)} x {args.frames} frames = {total_frames} frames, {args.dtype}, "
        f"chunk {args.chunk}, pieces of {features.CONVERT_FRAMES} float64 frames' bytes"
    )
    for name, secs in (("joints_to_features", j2f), ("features_to_joints", f2j)):
        fps = total_frames / secs
        print(f"{name:20s} {secs:7.2f} s  {fps:10.0f} frames/s  300k frames: {3e5 / fps:6.1f} s")


if __name__ == "__main__":
    main()
