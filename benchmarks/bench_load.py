"""Generation time on an idle machine and beside a competing torch process, per thread policy.

Usage:
    .venv/bin/python benchmarks/bench_load.py [--model DIR] [--sentences 8] \\
        [--policies auto torch 1] [--competitor-threads 2] [--conditions idle load] \\
        [--competitor-session same|new] [--repeats 3]

Each (condition, policy) runs in a fresh process, because torch's threads and its warm-up are
per process: the process chooses its threads, loads the pipeline and generates `--sentences`
sentences of 196 frames one at a time (the bundle's defaults), timing each; the first one
includes the warm-up, where contention hurts most. Policies:

- `auto`: `dcmotion.cpu.set_threads()` (the cores other processes leave free; what
  `dcmotion generate` does without --threads), with OMP_NUM_THREADS removed from the
  environment;
- `torch`: torch's own default (one thread per core), what dcmotion did before;
- `passive`: torch's default threads with `OMP_WAIT_POLICY=PASSIVE` (waiting threads sleep
  instead of spinning);
- a number N: N threads (`--threads N`).

Under `load`, a competing process trains a small transformer layer with
`--competitor-threads` torch threads (forward and backward, as a training job or a notebook
would) from 2 s before the measured process starts until it ends. `--competitor-session new` starts
it in a session of its own, as a job started from another terminal or by a service is; `same`
(the default) keeps it in the benchmark's session, as a job started with `&` from the same shell
is. Linux's scheduler with autogroups (/proc/sys/kernel/sched_autogroup_enabled, on by default
on desktop kernels) shares the cores fairly between sessions first and between threads within
a session second, so the two can differ.

`--repeats R` runs each (condition, policy) R times, alternating conditions, and takes the
median of the runs' first and median sentences (a 2-core machine's idle time varies by tens of
percent from one process to the next); it also gives each loaded run's whole time (all its
sentences, the first included) over the idle runs' median, and how many loaded runs had a first
sentence over twice the idle one. Prints one row per run and, per policy, the loaded time
over the idle time (first sentence and median sentence); results go to docs/performance.md
with the machine and its load.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PROMPTS = [
    "a person walks forward and waves with the right hand",
    "a person jumps up and down",
    "someone turns around and sits down",
    "a man kicks with his left leg",
    "a person runs in a circle",
    "a person bows",
    "a person raises both arms and stretches",
    "a person walks backwards slowly",
]

COMPETITOR = """
import sys, torch
torch.set_num_threads(int(sys.argv[1]))
layer = torch.nn.TransformerEncoderLayer(128, 4, 256, batch_first=True)
opt = torch.optim.SGD(layer.parameters(), lr=1e-4)
x = torch.randn(32, 64, 128)
while True:
    opt.zero_grad()
    layer(x).square().mean().backward()
    opt.step()
"""


def start_competitor(threads: int, new_session: bool = False) -> subprocess.Popen:
    """A process training a small transformer layer with `threads` torch threads (until
    killed), in a session of its own with `new_session`."""
    env = {k: v for k, v in os.environ.items() if k != "OMP_NUM_THREADS"}
    proc = subprocess.Popen(
        [sys.executable, "-c", COMPETITOR, str(threads)],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=new_session,
    )
    time.sleep(2.0)  # imported and running
    if proc.poll() is not None:
        raise RuntimeError("the competing process did not start")
    return proc


def stop(proc: subprocess.Popen) -> None:
    proc.terminate()
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def child(policy: str, model: str | None, sentences: int, frames: int) -> dict:
    """Runs in the measured process: choose threads, load, generate one sentence at a time."""
    start = time.perf_counter()
    from dcmotion.cpu import set_threads

    if policy in ("torch", "passive"):
        import torch

        threads = torch.get_num_threads()
    else:
        threads = set_threads(None if policy == "auto" else int(policy))
    from dcmotion.pipelines import TextToMotion

    if model is None:  # the bundled model
        from importlib import resources

        model = str(resources.files("dcmotion") / "assets" / "model")
    pipe = TextToMotion.from_pretrained(model)
    load_s = time.perf_counter() - start
    times = []
    for i in range(sentences):
        t0 = time.perf_counter()
        pipe(PROMPTS[i % len(PROMPTS)], frames, seed=i)
        times.append(time.perf_counter() - t0)
    return {
        "threads": threads,
        "load_s": load_s,
        "first_s": times[0],
        "median_s": statistics.median(times[1:] or times),
        "times": times,
    }


def run_child(policy: str, args) -> dict:
    env = dict(os.environ)
    env.pop("OMP_WAIT_POLICY", None)
    if policy in ("auto", "torch", "passive"):
        env.pop("OMP_NUM_THREADS", None)
        if policy == "passive":
            env["OMP_WAIT_POLICY"] = "PASSIVE"
    else:
        env["OMP_NUM_THREADS"] = policy
    env["PYTHONPATH"] = str(ROOT / "src") + os.pathsep + env.get("PYTHONPATH", "")
    cmd = [
        sys.executable,
        __file__,
        "--child",
        policy,
        "--sentences",
        str(args.sentences),
        "--frames",
        str(args.frames),
    ]
    if args.model:
        cmd += ["--model", args.model]
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default=None, help="pipeline folder (default: the bundled one)")
    parser.add_argument("--sentences", type=int, default=8)
    parser.add_argument("--frames", type=int, default=196)
    parser.add_argument("--policies", nargs="+", default=["auto", "torch", "1"])
    parser.add_argument(
        "--conditions", nargs="+", default=["idle", "load"], choices=["idle", "load"]
    )
    parser.add_argument("--competitor-threads", type=int, default=2)
    parser.add_argument("--competitor-session", choices=["same", "new"], default="same")
    parser.add_argument("--repeats", type=int, default=1, help="runs per (condition, policy)")
    parser.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child is not None:
        print(json.dumps(child(args.child, args.model, args.sentences, args.frames)))
        return

    with open("/proc/loadavg") as f:
        print(f"load average before: {f.read().split()[:3]}; cores: {os.cpu_count()}")
    autogroup = Path("/proc/sys/kernel/sched_autogroup_enabled")
    print(
        f"competitor session: {args.competitor_session}; scheduler autogroups: "
        f"{autogroup.read_text().strip() if autogroup.exists() else 'unknown'}"
    )
    runs: dict[tuple[str, str], list[dict]] = {}
    for _ in range(args.repeats):
        for condition in args.conditions:
            for policy in args.policies:
                competitor = None
                if condition == "load":
                    new = args.competitor_session == "new"
                    competitor = start_competitor(args.competitor_threads, new)
                try:
                    res = run_child(policy, args)
                finally:
                    if competitor is not None:
                        stop(competitor)
                runs.setdefault((condition, policy), []).append(res)
                print(
                    f"{condition:4s} policy {policy:5s} threads {res['threads']}: load "
                    f"{res['load_s']:.2f} s, first sentence {res['first_s']:.3f} s, median "
                    f"{res['median_s']:.3f} s  ({', '.join(f'{t:.3f}' for t in res['times'])})",
                    flush=True,
                )
    results = {
        key: {name: statistics.median(r[name] for r in rs) for name in ("first_s", "median_s")}
        for key, rs in runs.items()
    }
    if args.repeats > 1:
        print(f"\nmedians of {args.repeats} runs:")
        for (condition, policy), res in results.items():
            print(
                f"  {condition:4s} {policy:5s}: first {res['first_s']:.3f} s, median "
                f"{res['median_s']:.3f} s"
            )
    for rs in runs.values():  # the whole run: every sentence, the first included
        for r in rs:
            r["run_s"] = sum(r["times"])
    if "idle" in args.conditions and "load" in args.conditions:
        base = results["idle", args.policies[0]]
        base_run = statistics.median(r["run_s"] for r in runs["idle", args.policies[0]])
        print(
            f"\nloaded / idle ({args.policies[0]} idle as the base: first {base['first_s']:.3f} "
            f"s, median {base['median_s']:.3f} s)"
        )
        for policy in args.policies:
            res = results["load", policy]
            print(
                f"  {policy:5s}: first {res['first_s'] / base['first_s']:.2f}x, median "
                f"{res['median_s'] / base['median_s']:.2f}x"
            )
            whole = sorted(r["run_s"] / base_run for r in runs["load", policy])
            over = sum(r["first_s"] > 2 * base["first_s"] for r in runs["load", policy])
            print(
                f"         each run's {args.sentences} sentences against the idle median "
                f"({base_run:.3f} s): {', '.join(f'{x:.2f}x' for x in whole)}; first sentence "
                f"over 2x the idle one in {over} of {len(whole)} runs"
            )


if __name__ == "__main__":
    main()
