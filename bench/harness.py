"""Shared benchmark plumbing: devices, synchronised timing, peak memory, metadata for the report.

Every benchmark calls :func:`measure`, which
1. runs the callable once (warm-up: kernel compilation, caches),
2. measures its peak memory (CUDA: ``torch.cuda.max_memory_allocated`` above the baseline; CPU: the growth
   of the process's peak resident set, reset through ``/proc/self/clear_refs``),
3. times it with pytest-benchmark, synchronising CUDA inside the timed call,
and stores op/case/backend/device/peak memory in ``benchmark.extra_info`` for :mod:`bench.report`.
"""
from __future__ import annotations

import contextlib
import os
from typing import Callable

import pytest
import torch


def _warp_cuda() -> bool:
    if not torch.cuda.is_available():
        return False
    try:
        from miretr_fast.bindings import runtime

        return runtime.cuda_available()
    except Exception:  # noqa: BLE001
        return False


DEVICES = ["cpu"] + (["cuda"] if _warp_cuda() else [])
if os.environ.get("MIRETR_BENCH_DEVICES"):  # e.g. "cuda" on the GPU machine: skip the host-CPU cases
    DEVICES = [d for d in DEVICES if d in os.environ["MIRETR_BENCH_DEVICES"].split(",")]
QUICK = os.environ.get("MIRETR_BENCH_QUICK") == "1"


def device_params(cpu_ok: bool = True):
    """pytest params for the devices present; CPU can be excluded for sizes too large for it."""
    return [d for d in DEVICES if cpu_ok or d != "cpu"]


@contextlib.contextmanager
def warp_kernels_on_cpu(on: bool = True):
    """While active (``on``), the warp backend runs its Warp kernels on CPU tensors instead of the BLAS CPU paths
    of Sinkhorn and KPConv (``bindings.sinkhorn.CPU_SCALED``, ``bindings.kpconv.CPU_BLAS``): the benches'
    ``warp-kernels`` rows."""
    from miretr_fast.bindings import kpconv, sinkhorn

    old = sinkhorn.CPU_SCALED, kpconv.CPU_BLAS
    if on:
        sinkhorn.CPU_SCALED = kpconv.CPU_BLAS = False
    try:
        yield
    finally:
        sinkhorn.CPU_SCALED, kpconv.CPU_BLAS = old


def sync(device: str) -> None:
    if device == "cuda":
        torch.cuda.synchronize()


def _rss_peak_kb() -> int | None:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


def _rss_kb() -> int | None:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


def _release_kept_buffers() -> None:
    """Free the buffers ops keep between calls (the grid workspaces of checked neighbour searches), so that
    the peak of the measured call counts them."""
    try:
        from miretr_fast.bindings import grid_build
    except Exception:  # noqa: BLE001 - no Warp: nothing kept
        return
    grid_build.release_workspaces()


def peak_memory_mb(fn: Callable[[], object], device: str) -> float | None:
    """Peak extra memory (MiB) one call of ``fn`` needs, above what was allocated before it (buffers kept
    between calls included: they are released first)."""
    _release_kept_buffers()
    if device == "cuda":
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
        base = torch.cuda.memory_allocated()
        fn()
        torch.cuda.synchronize()
        return (torch.cuda.max_memory_allocated() - base) / 2**20
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")  # resets VmHWM to the current RSS
    except OSError:
        return None
    base = _rss_kb()
    fn()
    peak = _rss_peak_kb()
    if base is None or peak is None:
        return None
    return max(0, peak - base) / 1024


def device_time_ms(fn: Callable[[], object], reps: int = 20) -> float | None:
    """CUDA: milliseconds of GPU work per call of ``fn``, the summed durations of the kernels (and memsets /
    copies) the profiler records over ``reps`` calls, divided by ``reps``. ``fn`` runs inside
    ``ops.trusted_inputs`` (no host reads), so this is what a bandwidth or roofline bound speaks of; the
    median per-call latency beside it adds the Python and launch overhead. None if the profiler records no
    device activity (no CUPTI)."""
    from torch.autograd import DeviceType
    from torch.profiler import ProfilerActivity, profile

    from miretr_fast import ops

    with ops.trusted_inputs():
        fn()
        torch.cuda.synchronize()
        with profile(activities=[ProfilerActivity.CUDA]) as prof:
            for _ in range(reps):
                fn()
            torch.cuda.synchronize()
    total_us = sum(e.time_range.elapsed_us() for e in prof.events() if e.device_type == DeviceType.CUDA)
    return total_us / reps / 1e3 if total_us > 0 else None


@contextlib.contextmanager
def switches(module, settings: dict):
    """Set module-level switches (``module``: a module or its dotted name; ``settings``: name -> value) for the
    block and restore them after: how an A/B bench label selects a code variant."""
    import importlib  # noqa: PLC0415

    mod = importlib.import_module(module) if isinstance(module, str) else module
    saved = {name: getattr(mod, name) for name in settings}
    for name, value in settings.items():
        setattr(mod, name, value)
    try:
        yield
    finally:
        for name, value in saved.items():
            setattr(mod, name, value)


def measure(benchmark, fn: Callable[[], object], *, op: str, case: str, backend: str, device: str,
            rounds: int | None = None, device_time: bool = False, **extra) -> None:
    """Warm up, record peak memory, then time ``fn`` (synchronised) with pytest-benchmark. ``device_time``:
    on CUDA also record :func:`device_time_ms` as ``extra_info["device_ms"]``."""
    import time

    start = time.perf_counter()
    fn()
    sync(device)
    first = time.perf_counter() - start
    mem = peak_memory_mb(fn, device)
    if device_time and device == "cuda":
        try:
            extra["device_ms"] = device_time_ms(fn)
        except Exception as exc:  # noqa: BLE001 - a profiler problem must not lose the latency timing
            extra["device_ms_error"] = repr(exc)[:200]

    def timed():
        fn()
        sync(device)

    benchmark.extra_info.update(op=op, case=case, backend=backend, device=device, peak_mem_mb=mem, **extra)
    if device == "cuda":
        benchmark.extra_info["device_name"] = torch.cuda.get_device_name()
    if rounds is None:
        # CPU: about a second of rounds (5 to 30; this 2-core VM's speed drifts, medians of 5 were noisy)
        rounds = 3 if QUICK else (min(30, max(5, int(1.0 / max(first, 1e-6)))) if device == "cpu" else 20)
    benchmark.pedantic(timed, rounds=rounds, iterations=1, warmup_rounds=1 if device == "cuda" else 0)


skip_unless_cuda = pytest.mark.skipif("cuda" not in DEVICES, reason="needs CUDA")
