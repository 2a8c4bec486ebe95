"""Training throughput of a stage at a preset (frames per second, seconds per step).

Usage:
    .venv/bin/python benchmarks/bench_train.py --data ~/.cache/dcmotion/datasets/bandai-namco \
        [--stage tokenizer|generator|ar|length|diffusion] [--tokenizer RUN] [--preset cpu]
        [--steps 60] [key=value ...]

Runs `--steps` optimizer steps of the real training loop (a temporary run folder, no
validation) after 10 warm-up steps and reports frames/s and s/step, plus peak resident memory.
A step is timed from its loss call to the next step's, so the validation and checkpoint that
the loop makes after its last step are not counted (before the seventh session they were: the
figures of earlier sessions include one final validation pass over `--steps` steps).
Results are recorded in docs/performance.md with the machine.
"""

from __future__ import annotations

import argparse
import platform
import resource
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))
from dcmotion.training.config import load_config  # noqa: E402
from dcmotion.training.loop import fit  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True)
    parser.add_argument(
        "--stage",
        default="tokenizer",
        choices=["tokenizer", "generator", "ar", "length", "diffusion"],
    )
    parser.add_argument("--tokenizer", help="the tokenizer run (every stage but tokenizer)")
    parser.add_argument("--preset", default="cpu")
    parser.add_argument("--steps", type=int, default=60)
    args, overrides = parser.parse_known_args()
    from dcmotion.app.stages import stage_registry

    config_cls, make_stage = stage_registry()[args.stage]
    warmup = 10
    # one call more than the timed steps: step k's time is from its loss call to the next one,
    # so the final validation and checkpoint that `fit` does at max_steps are not counted
    base = [
        f"train.max_steps={warmup + args.steps + 1}",
        "train.val_every=100000",
        "train.save_every=100000",
        "train.progress=false",
        f"train.log_every={args.steps}",
    ]
    config = load_config(config_cls, args.stage, args.preset, base + overrides)
    config.data.dir = args.data
    if args.stage != "tokenizer":
        if args.tokenizer is None:
            parser.error(f"--stage {args.stage} needs --tokenizer RUN")
        config.tokenizer = args.tokenizer
    stage = make_stage(config)
    calls: list[tuple[float, int]] = []  # (time of the loss call, frames of its batch)
    original = stage.loss

    def timed_loss(model, batch):
        calls.append((time.perf_counter(), stage.frames(batch)))
        return original(model, batch)

    stage.loss = timed_loss
    with tempfile.TemporaryDirectory() as tmp:
        fit(stage, config, Path(tmp) / "run")
    timed = calls[warmup:]  # after the warm-up: args.steps whole steps between args.steps + 1 calls
    elapsed = timed[-1][0] - timed[0][0]
    frames = {"n": sum(n for _, n in timed[:-1])}
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(
        f"machine: {platform.machine()}, torch {torch.__version__}, {torch.get_num_threads()} "
        f"threads; stage {args.stage}, preset {args.preset}, batch {config.train.batch_size}"
    )
    print(
        f"{args.steps} steps: {elapsed / args.steps:.3f} s/step, {frames['n'] / elapsed:,.0f} "
        f"frames/s, peak RSS {peak:,.0f} MiB"
    )


if __name__ == "__main__":
    main()
