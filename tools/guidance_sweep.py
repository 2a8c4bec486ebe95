"""Contact guidance's settings against skating, stride and bone error, on test clips.

Generates each of N test clips spread over the split (its first caption, its length up to 196
frames, clips under 40 frames left out) once per setting, with the same seed, and prints one
markdown row per setting: the skate ratio (`foot_skating`), its counted entries a second split
into sliding stances (< 1.5 m/s) and low swings (`tools/skating_kinds.py`), the stride / root of
the walks (`tools/feet_check.py`), the bone-length error's 95th percentile (`tools/ladder.py`) and
the seconds the generation took. A setting is `STEPS` or `STEPS:field=value,...` with the fields
of `dcmotion.diffusion.guidance.ContactGuidance`:

    python tools/guidance_sweep.py --data ~/.cache/dcmotion/datasets/bandai-namco \
        [--model B] [--clips 96] [--threads 1] 0 10 10:bones=0 10:bones=3
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from dcmotion.app.assets import default_model  # noqa: E402
from dcmotion.data.dataset import MIN_MOTION_LEN, UNIT_LENGTH  # noqa: E402
from dcmotion.diffusion.guidance import parse_guidance  # noqa: E402
from dcmotion.evaluation.physical import foot_skating, skating_entries  # noqa: E402
from dcmotion.motion import get_skeleton  # noqa: E402
from dcmotion.pipelines import TextToMotion  # noqa: E402
from feet_check import stride_ratio  # noqa: E402
from ladder import bone_errors_mm  # noqa: E402
from skating_kinds import STANCE_SPEED  # noqa: E402

#: Clips generated per pipeline call.
BATCH = 12
#: Longest clip generated, frames (the T2M evaluation's crop).
MAX_FRAMES = 196


def clips(data: Path, split: str, count: int, shortest: int) -> tuple[list[str], list[int]]:
    """The first caption and length (frames) of `count` clips spread over the split, those of
    at least `shortest` frames."""
    names = [n.strip() for n in (data / f"{split}.txt").read_text().splitlines() if n.strip()]
    names = names[:: max(1, len(names) // count)][:count]
    texts, lengths = [], []
    for name in names:
        caption = (data / "texts" / f"{name}.txt").read_text().splitlines()[0].split("#")[0]
        frames = min(MAX_FRAMES, len(np.load(data / "new_joint_vecs" / f"{name}.npy")))
        frames = frames // UNIT_LENGTH * UNIT_LENGTH
        if frames >= shortest:
            texts.append(caption)
            lengths.append(frames)
    return texts, lengths


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, required=True, help="the prepared dataset folder")
    parser.add_argument("--model", type=Path, default=None, help="default: the bundled model")
    parser.add_argument("--split", default="test")
    parser.add_argument("--clips", type=int, default=96)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("settings", nargs="+", help="STEPS or STEPS:field=value,...")
    args = parser.parse_args()
    try:
        settings = [parse_guidance(s) for s in args.settings]
    except ValueError as error:
        parser.error(str(error))
    torch.set_num_threads(args.threads)
    pipe = TextToMotion.from_pretrained(args.model or default_model())
    skel = get_skeleton(pipe.skeleton)
    texts, lengths = clips(args.data, args.split, args.clips, MIN_MOTION_LEN[pipe.skeleton])
    walks = ["walk" in t for t in texts]
    print(f"{len(texts)} clips ({sum(walks)} walks), seed {args.seed}\n")
    print(
        "| setting | skate ratio | sliding stances / s | low swings / s | stride / root | "
        "bone error p95 mm | seconds |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for text, setting in zip(args.settings, settings):
        t0 = time.perf_counter()
        joints, feats = [], []
        for i in range(0, len(texts), BATCH):
            out = pipe(
                texts[i : i + BATCH],
                lengths[i : i + BATCH],
                seed=args.seed,
                contact_guidance=setting,
            )
            joints += out.joints
            feats += out.features
        seconds = time.perf_counter() - t0
        ratio = np.mean([foot_skating(j, fps=pipe.fps)["skate_ratio"] for j in joints])
        speed = np.concatenate([skating_entries(j, fps=pipe.fps)["speed"] for j in joints])
        duration = sum(len(j) - 1 for j in joints) / pipe.fps
        stride = np.mean([stride_ratio(f) for f, w in zip(feats, walks) if w])
        bones = np.percentile(np.concatenate([bone_errors_mm(j, skel) for j in joints]), 95)
        print(
            f"| {text} | {ratio:.3f} | {(speed < STANCE_SPEED).sum() / duration:.2f} | "
            f"{(speed >= STANCE_SPEED).sum() / duration:.2f} | {stride:.2f} | {bones:.1f} | "
            f"{seconds:.0f} |",
            flush=True,
        )


if __name__ == "__main__":
    main()
