"""Token generation time of the structural generators (untrained weights; speed only).

Usage:
    .venv/bin/python benchmarks/bench_generators.py [THREADS]

Sizes like a cpu preset: d 256, 6 layers, 4 heads, ff 1024, N 16, K 512, S 10, 120 frames.
Prints the median and minimum of repeated runs for one sentence and a batch of 32.
"""

import statistics
import sys
import time

import torch

from dcmotion.generators import (
    AutoregressiveGenerator,
    AutoregressiveGeneratorConfig,
    MaskedGeneratorConfig,
    MaskedStructuralGenerator,
)

threads = int(sys.argv[1]) if len(sys.argv) > 1 else torch.get_num_threads()
torch.set_num_threads(threads)
sizes = dict(
    num_codes=512,
    num_tokens=16,
    cond_dim=384,
    d_model=256,
    num_layers=6,
    num_heads=4,
    ff_size=1024,
    dropout=0.1,
)
torch.manual_seed(0)
masked = MaskedStructuralGenerator(MaskedGeneratorConfig(**sizes)).eval()
ar = AutoregressiveGenerator(AutoregressiveGeneratorConfig(**sizes)).eval()


def bench(fn, repeats):
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times), min(times)


print(f"threads {threads}")
for b in (1, 32):
    cond = torch.randn(b, 384)
    lengths = torch.full((b,), 120)
    for name, model, kw in [
        ("masked S=10 cos2 g=4", masked, dict(steps=10, guidance=4.0, schedule="cos2")),
        ("masked S=10 cos2 g=1", masked, dict(steps=10, guidance=1.0, schedule="cos2")),
        ("masked S=10 cos  g=4", masked, dict(steps=10, guidance=4.0, schedule="cos")),
        ("AR N=16 g=1", ar, dict(guidance=1.0)),
        ("AR N=16 g=4", ar, dict(guidance=4.0)),
    ]:
        g = torch.Generator().manual_seed(0)
        med, best = bench(
            lambda: model.generate(cond, lengths, generator=g, **kw), 7 if b == 1 else 3
        )
        print(f"B={b:2d} {name:22s} median {med:7.1f} ms  min {best:7.1f} ms")
