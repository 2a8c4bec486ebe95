"""What one more sentence costs through `dcmotion generate`, files included.

Usage:
    .venv/bin/python benchmarks/bench_cli.py [--formats gif none] [--sentences 9] [--repeats 2] \\
        [--seconds 9.8] [--competitor-threads 0] [-- EXTRA GENERATE ARGS]

For each format, times the whole command (`python -m dcmotion generate ...`, a fresh process:
imports, model loading and every file) with 1 prompt and with `--sentences` prompts, and
reports (t_K - t_1) / (K - 1): the cost of each extra sentence, which is what a user pays per
prompt beyond the fixed start-up. Durations are fixed (`--seconds`, 196 frames by default) so
the runs compare. Best of `--repeats` runs each. With `--competitor-threads N` the runs are
made beside a process training a small transformer with N torch threads (`bench_load.py`).
Arguments after `--` go to `dcmotion generate` (e.g. `-- --threads 1`).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_load import PROMPTS, ROOT, start_competitor, stop  # noqa: E402


def run(prompts: list[str], fmt: str, seconds: float, extra: list[str]) -> float:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT / "src") + os.pathsep + env.get("PYTHONPATH", "")
    with tempfile.TemporaryDirectory(prefix="bench_cli_") as out:
        cmd = [
            sys.executable,
            "-m",
            "dcmotion",
            "generate",
            *prompts,
            "--seconds",
            str(seconds),
            "--format",
            fmt,
            "-o",
            out,
            *extra,
        ]
        start = time.perf_counter()
        subprocess.run(cmd, env=env, check=True, stdout=subprocess.DEVNULL)
        return time.perf_counter() - start


def main() -> None:
    argv = sys.argv[1:]
    extra = argv[argv.index("--") + 1 :] if "--" in argv else []
    argv = argv[: argv.index("--")] if "--" in argv else argv
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--formats", nargs="+", default=["gif", "none"])
    parser.add_argument("--sentences", type=int, default=9)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--seconds", type=float, default=9.8)
    parser.add_argument("--competitor-threads", type=int, default=0)
    args = parser.parse_args(argv)
    if args.sentences < 2:
        parser.error("--sentences must be at least 2")

    with open("/proc/loadavg") as f:
        print(f"load average before: {f.read().split()[:3]}; extra arguments: {extra}")
    prompts = [PROMPTS[i % len(PROMPTS)] for i in range(args.sentences)]
    competitor = start_competitor(args.competitor_threads) if args.competitor_threads else None
    try:
        for fmt in args.formats:
            one = min(run(prompts[:1], fmt, args.seconds, extra) for _ in range(args.repeats))
            many = min(run(prompts, fmt, args.seconds, extra) for _ in range(args.repeats))
            per = (many - one) / (args.sentences - 1)
            print(
                f"--format {fmt:4s}: 1 sentence {one:.2f} s, {args.sentences} sentences "
                f"{many:.2f} s, each extra sentence {per:.3f} s",
                flush=True,
            )
    finally:
        if competitor is not None:
            stop(competitor)


if __name__ == "__main__":
    main()
