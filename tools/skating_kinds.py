"""What the skate ratio counts: planted feet that slide, or feet that swing low.

GMD's skate ratio (`dcmotion.evaluation.foot_skating`) counts every frame pair where a toe is
within 5 cm of the floor and moves faster than 0.5 m/s. A real walk's toe passes that low during
its swing at 2-4 m/s, so real clips score about 0.06; a stance that slides counts the same. This
splits the counted entries by speed (`skating_entries`) for test clips, their reconstructions
from z and from the true tokens z_q, and each model's motion generated from the clips' captions
and lengths. Each clip is read from its first frame, up to the evaluation's 196 frames (the
T2M evaluation draws its crops and captions at random, so its ratios differ a little):

    python tools/skating_kinds.py --data ~/.cache/dcmotion/datasets/bandai-namco \
        [--model B ...] [--clips N] [--seeds 1] [--threads 1]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from dcmotion.app.assets import default_model
from dcmotion.data.dataset import MIN_MOTION_LEN, UNIT_LENGTH
from dcmotion.evaluation.physical import foot_skating, skating_entries
from dcmotion.motion import features_to_joints
from dcmotion.pipelines import TextToMotion

#: Entries slower than this (m/s) are read as a sliding stance; a swing moves faster.
STANCE_SPEED = 1.5
#: Clips generated per pipeline call.
BATCH = 12


def row(name: str, clips: list[np.ndarray], fps: float) -> str:
    """One markdown row for a list of (T, J, 3) joint clips in metres."""
    ratio = np.mean([foot_skating(j, fps=fps)["skate_ratio"] for j in clips])
    entries = [skating_entries(j, fps=fps) for j in clips]
    speed = np.concatenate([e["speed"] for e in entries])
    height = np.concatenate([e["height"] for e in entries])
    seconds = sum(len(j) - 1 for j in clips) / fps
    slow = speed < STANCE_SPEED
    if not len(speed):
        return f"| {name} | {ratio:.3f} | 0 | 0 | - | - |"
    return (
        f"| {name} | {ratio:.3f} | {len(speed) / seconds:.2f} | {slow.sum() / seconds:.2f} | "
        f"{np.median(speed):.2f} | {100 * np.median(height):.1f} |"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, required=True, help="the prepared dataset folder")
    parser.add_argument("--model", type=Path, nargs="*", default=None, help="default: bundled")
    parser.add_argument("--split", default="test")
    parser.add_argument("--clips", type=int, default=0, help="this many, spread (0: all)")
    parser.add_argument("--seeds", type=int, default=1)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    split = args.data / f"{args.split}.txt"
    if not split.is_file():
        raise SystemExit(f"{split}: no such split file (expected a prepared dataset folder)")
    models = args.model or [default_model()]
    pipes = [TextToMotion.from_pretrained(m) for m in models]
    tok = pipes[0].tokenizer.float()
    fps = pipes[0].fps
    frames = tok.config.max_len - UNIT_LENGTH  # the evaluation crop (T2M's 196 for HumanML3D)
    shortest = MIN_MOTION_LEN[tok.skeleton]  # the clips the T2M evaluation keeps
    feats = {
        n: np.load(args.data / "new_joint_vecs" / f"{n}.npy")[:frames]
        for n in split.read_text().split()
    }
    names = [n for n, f in feats.items() if len(f) >= shortest]
    if 0 < args.clips < len(names):  # evenly spread over the split (its files are sorted)
        names = [names[int(i)] for i in np.linspace(0, len(names) - 1, args.clips).round()]
    feats = [feats[n][: len(feats[n]) // UNIT_LENGTH * UNIT_LENGTH] for n in names]
    captions = [
        (args.data / "texts" / f"{n}.txt").read_text().splitlines()[0].split("#")[0] for n in names
    ]
    real, from_z, from_zq = [], [], []
    for f in feats:
        x = tok.normalizer.normalize(torch.from_numpy(f).float())[None]
        lengths = torch.tensor([len(f)])
        with torch.no_grad():
            enc = tok.encode(x, lengths)
            z = tok.decode(enc.latent, lengths)[0]
            zq = tok.decode(tok.structure(enc), lengths)[0]
        real.append(features_to_joints(f))
        from_z.append(features_to_joints(tok.normalizer.denormalize(z).numpy()))
        from_zq.append(features_to_joints(tok.normalizer.denormalize(zq).numpy()))
    print(
        f"| {args.split} clips ({len(names)}) | skate ratio | skating entries / s | "
        f"of them slower than {STANCE_SPEED} m/s / s | median speed m/s | median height cm |"
    )
    print("| --- | --- | --- | --- | --- | --- |")
    print(row("real", real, fps))
    print(row("reconstruction from z", from_z, fps))
    print(row("from the true tokens z_q", from_zq, fps), flush=True)
    for model, pipe in zip(models, pipes):
        out = []
        for seed in range(args.seeds):
            for k in range(0, len(names), BATCH):
                lengths = [len(f) for f in feats[k : k + BATCH]]
                out += list(pipe(captions[k : k + BATCH], lengths, seed=seed).joints)
        print(row(f"generated by {model}", out, fps), flush=True)


if __name__ == "__main__":
    main()
