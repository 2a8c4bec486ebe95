"""Mean wrist height above the pelvis (m) of trained rows on the first test captions.

    .venv/bin/python tools/wrist_height.py --data ~/.cache/dcmotion/datasets/bandai-namco \
        ~/runs/tables/gen_dc ~/runs/tables/diff_residual ~/runs/tables/gen_vq ~/runs/tables/ar_vq

One caption per clip (its first), `--clips` clips of `--split`, `--frames` frames, seed 0, each
model's default sampling; the real clips' own joints for comparison. A check of whether a model
raises the arms more than another (docs/results.md, the comparison's reading).
"""

import argparse

import numpy as np
import torch

from dcmotion.data import HumanML3DFolder
from dcmotion.motion.skeleton import get_skeleton
from dcmotion.pipelines import TextToMotion


def wrist_height(joints: np.ndarray, skeleton: str) -> float:
    """Mean over frames and both wrists of wrist y minus pelvis y; joints (T, J, 3) in m, y up."""
    sk = get_skeleton(skeleton)
    wrists = [sk.index("left_wrist"), sk.index("right_wrist")]
    return float(np.mean(joints[:, wrists, 1] - joints[:, [sk.index("pelvis")], 1]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("models", nargs="+", help="runs or pipeline folders")
    ap.add_argument("--data", required=True)
    ap.add_argument("--split", default="test")
    ap.add_argument("--clips", type=int, default=48)
    ap.add_argument("--frames", type=int, default=120)
    args = ap.parse_args()
    torch.set_num_threads(1)
    folder = HumanML3DFolder(args.data)
    names = folder.read_split(args.split)[: args.clips]
    captions = [folder.read_captions(n)[0].caption for n in names]
    for model in args.models:
        motion = TextToMotion.from_pretrained(model)(
            captions, [args.frames] * len(captions), seed=0
        )
        value = np.mean([wrist_height(j, folder.skeleton) for j in motion.joints])
        print(f"{model}: mean wrist height above the pelvis {value:.3f} m", flush=True)
    real = np.mean([wrist_height(folder.read_joints(n), folder.skeleton) for n in names])
    print(f"real clips: {real:.3f} m")


if __name__ == "__main__":
    main()
