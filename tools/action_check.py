"""Does the model do each action of its training labels when asked in a plain sentence?

For every action in `dcmotion.evaluation.actions.ACTIONS` (one per Bandai-Namco content label),
its plain sentence is generated with `--seeds` seeds (lengths from the model's length estimator,
as `dcmotion generate` without --seconds) and the geometric check of that action is applied to
the joints. An action passes when at least `--need` of the seeds do it.

    python tools/action_check.py [--model DIR] [--seeds 3] [--need 2] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
from dataclasses import asdict
from pathlib import Path

import torch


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
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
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
            out = pipe(action.prompt, seed=seed)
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
        record = {"model": str(model), "seeds": args.seeds, "need": args.need, "actions": rows}
        atomic_write_text(args.json, json.dumps(record, indent=2) + "\n")


if __name__ == "__main__":
    main()
