"""Does the model do each action of its training labels when asked in a plain sentence?

For every action in `dcmotion.evaluation.actions.ACTIONS` (one per Bandai-Namco content label),
its plain sentence is generated with `--seeds` seeds (lengths from the model's length estimator,
as `dcmotion generate` without --seconds) and the geometric check of that action is applied to
the joints. An action passes when at least `--need` of the seeds do it.

    python tools/action_check.py [--model DIR] [--seeds 3] [--need 2] [--guidance G]
        [--json out.json]

With `--tokenizer RUN --data DIR` it checks a tokenizer instead: for every action, the clips
of `--split` labelled with it (`labels.txt`, at most `--clips`, their first 196 frames) are
reconstructed, and the same geometric check is applied to the real clip, its decoding from z
and from z_q alone. An action the tokenizer cannot reconstruct, no generator on it can make.
Beside the counts it prints each decoding's MPJPE (mm, root-aligned as the tokenizer's
validation reports it) averaged over the action's clips.

    python tools/action_check.py --tokenizer RUN --data DIR [--split train] [--clips 12]
"""

from __future__ import annotations

import argparse
import json
from dataclasses import asdict
from pathlib import Path

import torch


def check_tokenizer(args) -> None:
    """The --tokenizer mode (module docstring)."""
    import numpy as np

    from dcmotion.data.folder import HumanML3DFolder
    from dcmotion.evaluation.actions import ACTIONS, does_action
    from dcmotion.evaluation.metrics import mpjpe
    from dcmotion.generators.length import UNIT_LENGTH
    from dcmotion.io.files import atomic_write_text
    from dcmotion.tokenizer.stage import load_tokenizer
    from dcmotion.training.common import DataConfig

    tok = load_tokenizer(args.tokenizer).eval()
    folder = HumanML3DFolder(args.data)
    labels = folder.labels() or {}
    names = folder.read_split(args.split)
    norm = tok.normalizer
    frames = DataConfig().max_motion_length  # the T2M loader's crop
    rows = {}
    print(
        f"| action | {args.split} clips | real | decode(z) | decode(z_q) "
        "| MPJPE z mm | MPJPE z_q mm |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for label in sorted(set(ACTIONS) - {"dance-long"}):
        clips = [n for n in names if labels.get(n) == label][: args.clips]
        counts = np.zeros(3, dtype=int)
        errors = np.zeros(2)
        for name in clips:
            feats = np.load(folder.motion_path(name))
            length = min(len(feats), frames) // UNIT_LENGTH * UNIT_LENGTH
            x = torch.from_numpy(norm.normalize(feats[:length])).float()[None]
            lengths = torch.tensor([length])
            with torch.no_grad():
                enc = tok.encode(x, lengths)
                decoded = (
                    x,
                    tok.decode(enc.latent, lengths),
                    tok.decode_tokens(enc.tokens, lengths),
                )
            joints = [tok.joints(f)[0].numpy() for f in decoded]  # (T, J, 3) m
            for k, j in enumerate(joints):
                counts[k] += does_action(label, j, skeleton=folder.skeleton)
            for k, j in enumerate(joints[1:]):
                errors[k] += mpjpe(j, joints[0]) / len(clips)
        rows[label] = {
            "clips": len(clips),
            "real": int(counts[0]),
            "z": int(counts[1]),
            "z_q": int(counts[2]),
            "mpjpe_mm_z": round(float(errors[0]), 1),
            "mpjpe_mm_z_q": round(float(errors[1]), 1),
        }
        print(
            f"| {label} | {len(clips)} | {counts[0]} | {counts[1]} | {counts[2]} "
            f"| {errors[0]:.1f} | {errors[1]:.1f} |",
            flush=True,
        )
    if args.json:
        record = {"tokenizer": str(args.tokenizer), "split": args.split, "actions": rows}
        atomic_write_text(args.json, json.dumps(record, indent=2) + "\n")


def main() -> None:
    from dcmotion.app.assets import default_model
    from dcmotion.evaluation.actions import ACTIONS, describe
    from dcmotion.io.files import atomic_write_text
    from dcmotion.pipelines import TextToMotion

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", type=Path, default=None, help="default: the bundled model")
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--need", type=int, default=2)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument(
        "--guidance", type=float, default=None, help="token guidance (default: the model's)"
    )
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--tokenizer", type=Path, default=None, help="check a tokenizer run")
    parser.add_argument("--data", type=Path, default=None, help="the prepared folder (--tokenizer)")
    parser.add_argument("--split", default="train", help="clips to reconstruct (--tokenizer)")
    parser.add_argument("--clips", type=int, default=12, help="at most this many per action")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    if args.tokenizer is not None:
        if args.data is None:
            parser.error("--tokenizer needs --data DIR")
        return check_tokenizer(args)
    model = args.model or default_model()
    pipe = TextToMotion.from_pretrained(model)
    rows, passed = {}, 0
    labels = sorted(set(ACTIONS) - {"dance-long"})  # the same check and sentence as dance-short
    print(f"| action | sentence | seeds that do it (of {args.seeds}) | seconds | rule |")
    print("| --- | --- | --- | --- | --- |")
    for label in labels:
        action = ACTIONS[label]
        done, seconds, described = [], [], []
        for seed in range(args.seeds):
            out = pipe(action.prompt, seed=seed, guidance=args.guidance)
            d = describe(out.joints[0], out.fps, out.skeleton)
            done.append(bool(action.check(d)))
            seconds.append(round(out.lengths[0] / out.fps, 1))
            described.append(asdict(d))
        ok = sum(done) >= args.need
        passed += ok
        rows[label] = {
            "prompt": action.prompt,
            "done": done,
            "seconds": seconds,
            "pass": ok,
            "descriptors": described,
        }
        print(
            f"| {label} | {action.prompt} | {sum(done)} {'pass' if ok else 'FAIL'} | "
            f"{', '.join(map(str, seconds))} | {action.rule} |",
            flush=True,
        )
    print(f"\n{passed} of {len(labels)} actions done in at least {args.need} of {args.seeds} seeds")
    if args.json:
        record = {
            "model": str(model),
            "seeds": args.seeds,
            "need": args.need,
            "guidance": pipe.default_guidance if args.guidance is None else args.guidance,
            "actions": rows,
        }
        atomic_write_text(args.json, json.dumps(record, indent=2) + "\n")


if __name__ == "__main__":
    main()
