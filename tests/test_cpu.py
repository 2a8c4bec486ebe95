"""What `dcmotion.cpu` promises: free cores from the machine's busy time minus our own, one
thread per free core (at least one), an explicit count always used as given, and bfloat16
arithmetic read from the CPU flags."""

from __future__ import annotations

import pytest
import torch

from dcmotion import cpu as threads  # the module under test
from dcmotion.cpu import LoadSample, choose_threads, free_cores, set_threads


@pytest.mark.parametrize(
    "free, cores, expected",
    [
        (2.0, 2, 2),
        (1.8, 2, 2),
        (1.0, 2, 1),
        (1.6, 2, 1),
        (0.0, 2, 1),
        (0.4, 2, 1),
        (7.9, 8, 8),
        (12.0, 8, 8),
        (3.2, 8, 3),
    ],
)
def test_one_thread_per_free_core_at_least_one(free, cores, expected):
    assert choose_threads(free, cores) == expected


def _fake_machine(monkeypatch, cores, busy_s, own_s, wall_s):
    """A window of `wall_s` in which the machine was busy `busy_s` CPU-seconds, `own_s` of them
    ours."""
    clock = {"wall": 100.0, "own": 5.0, "busy": 1000.0}
    monkeypatch.setattr(threads, "usable_cores", lambda: cores)
    monkeypatch.setattr(threads.time, "perf_counter", lambda: clock["wall"])
    monkeypatch.setattr(threads, "_own_cpu_s", lambda: clock["own"])
    monkeypatch.setattr(threads, "_busy_and_total", lambda: (clock["busy"], 0.0))
    start = LoadSample.now()
    clock["wall"] += wall_s
    clock["own"] += own_s
    clock["busy"] += busy_s
    return start


@pytest.mark.parametrize(
    "cores, busy, own, expected",
    [
        (2, 0.0, 0.0, 2.0),  # idle
        (2, 1.0, 1.0, 2.0),  # only we were busy (importing torch): still two free cores
        (2, 2.0, 1.0, 1.0),  # a one-thread job beside us
        (2, 3.0, 1.0, 0.0),  # a two-thread job beside us
        (4, 2.5, 0.5, 2.0),
    ],
)
def test_free_cores_count_only_other_processes(monkeypatch, cores, busy, own, expected):
    start = _fake_machine(monkeypatch, cores, busy, own, wall_s=1.0)
    assert free_cores(start, min_window=0.0) == pytest.approx(expected)


def test_without_proc_stat_every_usable_core_is_free(monkeypatch):
    monkeypatch.setattr(threads, "usable_cores", lambda: 3)
    monkeypatch.setattr(threads, "_busy_and_total", lambda: None)
    assert free_cores(LoadSample.now(), min_window=0.0) == 3.0


def test_proc_stat_is_read_for_the_usable_cores(tmp_path, monkeypatch):
    stat = tmp_path / "stat"
    stat.write_text(
        "cpu  30 0 10 160 0 0 0 0 0 0\n"
        "cpu0 10 0 5 80 0 0 0 0 0 0\n"
        "cpu1 20 0 5 80 0 0 0 0 0 0\n"
        "intr 12345\n"
    )
    monkeypatch.setattr(threads, "_cpu_ids", lambda: {1})
    monkeypatch.setattr(threads.os, "sysconf", lambda name: 100)
    busy, total = threads._busy_and_total(str(stat))
    assert (busy, total) == pytest.approx((0.25, 1.05))


def test_an_explicit_count_is_used_as_given(monkeypatch):
    before = torch.get_num_threads()
    monkeypatch.setattr(threads, "free_cores", lambda *a, **k: pytest.fail("measured anyway"))
    try:
        assert set_threads(3) == 3 and torch.get_num_threads() == 3
        monkeypatch.setenv("OMP_NUM_THREADS", "2")
        assert set_threads(None) == 2 and torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)
    with pytest.raises(ValueError, match="at least 1"):
        set_threads(0)


def test_the_default_uses_the_measured_free_cores(monkeypatch):
    before = torch.get_num_threads()
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    monkeypatch.setattr(threads, "free_cores", lambda since: 1.0)
    monkeypatch.setattr(threads, "usable_cores", lambda: 2)
    try:
        assert set_threads(None) == 1 and torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)


@pytest.mark.parametrize(
    "flags, expected",
    [
        ("fpu sse avx2 avx512f avx512bw", False),
        ("fpu avx512f avx512_bf16 avx512_vnni", True),
        ("fpu amx_tile amx_bf16 amx_int8", True),
    ],
)
def test_native_bfloat16_reads_the_cpu_flags(tmp_path, flags, expected):
    info = tmp_path / "cpuinfo"
    info.write_text(f"processor\t: 0\nmodel name\t: Some CPU\nflags\t\t: {flags}\n\n")
    assert threads.native_bfloat16(str(info)) is expected
    assert threads.native_bfloat16(str(tmp_path / "missing")) is False
