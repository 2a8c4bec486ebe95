"""Token generation time of the structural generators (untrained weights; speed only).

Usage:
    .venv/bin/python benchmarks/bench_generators.py [--threads T] [--tokens N] [--repeats R]
    .venv/bin/python benchmarks/bench_generators.py --compile [--threads T]

Sizes of the `cpu` presets (configs/generator/cpu.yaml, configs/ar/cpu.yaml): d 256, 4 layers,
4 heads, ff 512, K 512; N 49 tokens (196 frames, 4 frames a token); masked S = 10 steps.
The autoregressive generator is timed twice: `generate` (each step runs the new token alone,
with a key/value cache) and a loop over `logits(prefix)` that recomputes the whole prefix every
step, the way a decoder without a cache samples. "AR cache g=3 d=16" runs the same loop (layers,
heads, N, K, guidance 3 as bundled) at width 16: its time is what the step's operations cost
beyond their arithmetic (dispatch, Python), the floor no faster matrix product lowers. Prints
the median and minimum of repeated runs for one sentence and a batch of 32.

--compile: the autoregressive generator's `generate` at batch 1 with guidance 3, with and
without `compiled=True` (each step and its draw one graph built by `torch.compile`, inductor,
which compiles C++ for the CPU), in float32 and with int8 weights (`dcmotion.int8.int8_copy`);
the first compiled call, which compiles, is timed apart.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from dcmotion.generators import (
    AutoregressiveGenerator,
    AutoregressiveGeneratorConfig,
    MaskedGeneratorConfig,
    MaskedStructuralGenerator,
    sample_logits,
)


def bench(fn, repeats: int) -> tuple[float, float]:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times), min(times)


def recompute_prefix(model: AutoregressiveGenerator, cond, lengths, guidance, generator):
    """Left-to-right sampling without a cache: N passes over growing prefixes."""
    tokens = torch.empty(cond.shape[0], 0, dtype=torch.long)
    for _ in range(model.config.num_tokens):
        logits = model.logits(tokens, cond, lengths, guidance=guidance)[:, -1]
        ids, _ = sample_logits(logits, 1.0, None, generator)
        tokens = torch.cat([tokens, ids[:, None]], dim=1)
    return tokens


def compile_comparison(ar: AutoregressiveGenerator, repeats: int) -> None:
    """--compile: one sentence's N tokens with guidance 3 (the bundle's), uncompiled and
    compiled, in float32 and with int8 weights (module docstring)."""
    from dcmotion.int8 import int8_available, int8_copy

    models = [("float32", ar)] + ([("int8", int8_copy(ar))] if int8_available() else [])
    cond, lengths = torch.randn(1, 384), torch.full((1,), 4 * ar.config.num_tokens)
    for name, model in models:

        def run(compiled, model=model):
            g = torch.Generator().manual_seed(0)
            return model.generate(cond, lengths, guidance=3.0, generator=g, compiled=compiled)

        t0 = time.perf_counter()
        run(True)
        compile_s = time.perf_counter() - t0
        for label, compiled in [("uncompiled", False), ("compiled", True)]:
            med, best = bench(lambda c=compiled: run(c), repeats)
            print(f"{name:7s} {label:10s} median {med:6.1f} ms  min {best:6.1f} ms", flush=True)
        print(f"{name:7s} first compiled call (compiling) {compile_s:.1f} s", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    parser.add_argument("--tokens", type=int, default=49, help="N, tokens per motion")
    parser.add_argument("--repeats", type=int, default=7, help="timed runs at batch 1 (3 at 32)")
    parser.add_argument(
        "--compile", action="store_true", help="time torch.compile on the left-to-right steps"
    )
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    sizes = dict(
        num_codes=512,
        num_tokens=args.tokens,
        cond_dim=384,
        d_model=256,
        num_layers=4,
        num_heads=4,
        ff_size=512,
        dropout=0.0,
    )
    torch.manual_seed(0)
    masked = MaskedStructuralGenerator(MaskedGeneratorConfig(**sizes)).eval()
    ar = AutoregressiveGenerator(AutoregressiveGeneratorConfig(**sizes)).eval()
    narrow = AutoregressiveGenerator(
        AutoregressiveGeneratorConfig(**{**sizes, "d_model": 16, "ff_size": 16})
    ).eval()
    frames = 4 * args.tokens
    print(f"threads {args.threads}, N {args.tokens}, {frames} frames")
    if args.compile:
        compile_comparison(ar, args.repeats)
        return
    for b in (1, 32):
        cond = torch.randn(b, 384)
        lengths = torch.full((b,), frames)
        g = torch.Generator().manual_seed(0)

        def masked_run(guidance):
            return lambda: masked.generate(cond, lengths, steps=10, guidance=guidance, generator=g)

        def ar_run(guidance, model=ar):
            return lambda: model.generate(cond, lengths, guidance=guidance, generator=g)

        rows = [
            ("masked S=10 g=4", masked_run(4.0)),
            ("masked S=10 g=1", masked_run(1.0)),
            ("AR cache g=1", ar_run(1.0)),
            ("AR cache g=3", ar_run(3.0)),
            ("AR cache g=4", ar_run(4.0)),
            ("AR cache g=3 d=16", ar_run(3.0, narrow)),
            ("AR no cache g=1", lambda: recompute_prefix(ar, cond, lengths, 1.0, g)),
        ]
        for name, fn in rows:
            with torch.inference_mode():
                med, best = bench(fn, args.repeats if b == 1 else 3)
            print(f"B={b:2d} {name:18s} median {med:7.1f} ms  min {best:7.1f} ms", flush=True)


if __name__ == "__main__":
    main()
