"""Time `dcmotion prepare bandai-namco` on the whole shared copy (2,656 clips).

Usage:
    .venv/bin/python benchmarks/bench_prepare.py [--src ../shared/data/bandai-namco] [--workers N]

Unpacks the archives into a fresh temporary cache, converts every clip into a fresh temporary
folder, then converts again (every clip is skipped: the idempotent re-run) and prints the times.
Results are recorded in docs/performance.md with the machine.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))
from dcmotion.prepare.bandai_namco import find_parts, prepare_bandai_namco  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    repo = Path(__file__).resolve().parents[1]
    parser.add_argument("--src", type=Path, default=repo.parent / "shared/data/bandai-namco")
    parser.add_argument("--workers", type=int, default=None)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        cache, out = Path(tmp) / "cache", Path(tmp) / "out"
        t0 = time.perf_counter()
        find_parts(args.src, cache)
        t1 = time.perf_counter()
        report = prepare_bandai_namco(
            args.src, out, cache=cache, workers=args.workers, progress=False
        )
        t2 = time.perf_counter()
        again = prepare_bandai_namco(
            args.src, out, cache=cache, workers=args.workers, progress=False
        )
        t3 = time.perf_counter()
    print(
        f"machine: {platform.machine()}, {os.cpu_count()} cores, python {platform.python_version()}"
    )
    print(f"unpack archives     {t1 - t0:6.1f} s")
    print(
        f"convert {len(report.of('converted'))} clips  {t2 - t1:6.1f} s "
        f"({len(report.of('converted')) / (t2 - t1):.0f} clips/s), failed "
        f"{len(report.of('failed'))}, missing {len(report.missing)}"
    )
    print(f"re-run (all skipped) {t3 - t2:6.1f} s ({len(again.of('skipped'))} skipped)")


if __name__ == "__main__":
    main()
