"""The CPU as torch should use it: threads for the cores that are free now, and whether the
CPU computes bfloat16 natively.

Threads.
torch starts one intra-op thread per core. On a machine where another program keeps a core
busy, every parallel operation then waits for the thread that shares the busy core (it runs
only when the scheduler gives it a slice), and the small networks here run 5-14x slower than
with one thread (docs/performance.md, "Threads on a busy machine"). So the default is measured:

    free cores = usable cores - (CPU time the machine spent busy - our own CPU time) / wall time

over a short window (the time `import torch` takes anyway, at least `MIN_WINDOW_S`), from
`/proc/stat` (per-core busy and idle time, only the cores this process may run on:
`os.sched_getaffinity`) and `os.times()` (this process's own CPU time, which is not load from
others). Threads = free cores rounded, at least 1. Where `/proc/stat` is missing (not Linux),
the usable cores are taken as free.

An explicit count (`--threads N`, or `OMP_NUM_THREADS` set in the environment) is always used
as given.

bfloat16: `native_bfloat16()` is True where the CPU has bfloat16 arithmetic (x86 `avx512_bf16`
or `amx_bf16` in /proc/cpuinfo's flags; oneDNN then runs bfloat16 matrix products at about twice
the float32 rate, docs/performance.md); elsewhere bfloat16 is emulated and not faster.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass

__all__ = [
    "LoadSample",
    "usable_cores",
    "free_cores",
    "choose_threads",
    "set_threads",
    "native_bfloat16",
    "MIN_WINDOW_S",
    "BFLOAT16_FLAGS",
]

#: /proc/cpuinfo flags of CPUs with bfloat16 arithmetic (AVX512-BF16: AMD Zen 4, Intel Cooper
#: Lake and later; AMX: Intel Sapphire Rapids and later).
BFLOAT16_FLAGS = frozenset({"avx512_bf16", "amx_bf16"})

#: Shortest measuring window; shorter windows see too few scheduler ticks (10 ms each).
MIN_WINDOW_S = 0.15
#: A core counts as free when at least this share of it is (0.7: one busy core of two leaves
#: 1.0 free -> 1 thread; a core half used by a bursty program still counts).
FREE_SHARE = 0.7


def usable_cores() -> int:
    """Cores this process may run on (its CPU affinity; all cores where that is unknown)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def _cpu_ids() -> set[int] | None:
    try:
        return set(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return None


def _busy_and_total(path: str = "/proc/stat") -> tuple[float, float] | None:
    """(busy, total) seconds summed over the usable cores since boot, or None if unreadable.

    /proc/stat's per-core lines count clock ticks in user, nice, system, idle, iowait, irq,
    softirq, steal (proc(5)); idle and iowait are not busy.
    """
    ids = _cpu_ids()
    try:
        with open(path, encoding="ascii") as f:
            lines = f.read().splitlines()
    except OSError:
        return None
    tick = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
    busy = total = 0
    for line in lines:
        name, *fields = line.split()
        if not name.startswith("cpu") or name == "cpu":
            continue
        if ids is not None and int(name[3:]) not in ids:
            continue
        values = [int(v) for v in fields[:8]]
        idle = values[3] + values[4]
        total += sum(values)
        busy += sum(values) - idle
    if total == 0:
        return None
    return busy / tick, total / tick


def _own_cpu_s() -> float:
    t = os.times()
    return t.user + t.system


@dataclass
class LoadSample:
    """A point to measure the machine's load from: `LoadSample.now()`, later `free_cores(s)`."""

    wall: float
    own_cpu: float
    machine: tuple[float, float] | None

    @classmethod
    def now(cls) -> LoadSample:
        return cls(time.perf_counter(), _own_cpu_s(), _busy_and_total())


def free_cores(since: LoadSample, min_window: float = MIN_WINDOW_S) -> float:
    """Cores left free by other processes between `since` and now (waits until the window is
    at least `min_window` seconds). Our own CPU time does not count as load."""
    wait = min_window - (time.perf_counter() - since.wall)
    if wait > 0:
        time.sleep(wait)
    end = LoadSample.now()
    cores = usable_cores()
    if since.machine is None or end.machine is None:
        return float(cores)
    busy = end.machine[0] - since.machine[0]
    wall = end.wall - since.wall
    others = max(0.0, busy - (end.own_cpu - since.own_cpu))
    return max(0.0, cores - others / max(wall, 1e-9))


def choose_threads(free: float, cores: int | None = None) -> int:
    """Threads for `free` cores: whole cores with at least `FREE_SHARE` free, 1 to `cores`."""
    cores = usable_cores() if cores is None else cores
    return int(min(cores, max(1, int(free + 1.0 - FREE_SHARE))))


def set_threads(requested: int | None = None, reserve: int = 0) -> int:
    """Import torch and set its intra-op threads; returns the count.

    `requested` (or `OMP_NUM_THREADS` when set) is used as given; otherwise the load is
    measured while torch is imported (module docstring) and the free cores are used, less
    `reserve` cores the caller keeps for its own other threads (e.g. files written in the
    background), at least 1.
    """
    if requested is not None and requested < 1:
        raise ValueError(f"threads must be at least 1, got {requested}")
    if requested is None and os.environ.get("OMP_NUM_THREADS", "").strip().isdigit():
        requested = max(1, int(os.environ["OMP_NUM_THREADS"]))
    start = LoadSample.now()
    import torch

    if requested is None:
        threads = choose_threads(free_cores(start) - max(0, reserve))
    else:
        threads = requested
    if torch.get_num_threads() != threads:
        torch.set_num_threads(threads)
    return threads


def native_bfloat16(cpuinfo: str = "/proc/cpuinfo") -> bool:
    """Whether the CPU computes bfloat16 natively (module docstring); False where unknown."""
    try:
        with open(cpuinfo, encoding="ascii", errors="replace") as f:
            for line in f:
                if line.startswith("flags"):
                    return bool(BFLOAT16_FLAGS & set(line.split(":", 1)[1].split()))
    except OSError:
        pass
    return False
