"""``miretr-fast bench``: a quick, installed benchmark of every op (torch reference vs Warp).

Each module here defines ``CASES``: a list of :class:`Case`. A case builds its inputs once for a device and
returns a callable per backend. The full suite with peak memory and pytest-benchmark lives in ``bench/``.
"""
from __future__ import annotations

import importlib
import pkgutil
import statistics
import time
from dataclasses import dataclass
from typing import Callable

import torch


@dataclass
class Case:
    op: str
    name: str
    # make(device, backend) -> a zero-argument callable running the op once
    make: Callable[[str, str], Callable[[], object]]
    quick: bool = True


def _cases() -> list[Case]:
    out: list[Case] = []
    for m in sorted(pkgutil.iter_modules(__path__), key=lambda m: m.name):
        out.extend(importlib.import_module(f"{__name__}.{m.name}").CASES)
    return out


def _time(fn: Callable[[], object], device: str, repeats: int) -> float:
    def once():
        fn()
        if device == "cuda":
            torch.cuda.synchronize()

    once()
    samples = []
    for _ in range(repeats):
        t = time.perf_counter()
        once()
        samples.append(time.perf_counter() - t)
    return statistics.median(samples)


def run(quick: bool = False, device: str | None = None, ops: list[str] | None = None) -> int:
    from miretr_fast.bindings import runtime

    devices = [device] if device else ["cpu"] + (["cuda"] if torch.cuda.is_available() and runtime.cuda_available() else [])
    print(f"{'op':<24} {'case':<28} {'device':<6} {'torch ms':>10} {'warp ms':>10} {'speed-up':>9}")
    for case in _cases():
        if (quick and not case.quick) or (ops and case.op not in ops):
            continue
        for dev in devices:
            times = {b: _time(case.make(dev, b), dev, 3 if quick else 10) for b in ("torch", "warp")}
            print(f"{case.op:<24} {case.name:<28} {dev:<6} {times['torch'] * 1e3:>10.3f} {times['warp'] * 1e3:>10.3f}"
                  f" {times['torch'] / times['warp']:>8.1f}x")
    return 0
