"""Host and device cost of the key sorts a grid build can use (CUDA): Warp's radix_sort_pairs (CUB) with all
62 key bits or only the bits in use, against torch.sort(stable=True) on int64 and int32 keys.

    python -m bench.profile_sort [--sizes 100000 1000000]

"host us" is the time to issue one call (100 back-to-back calls, no synchronisation inside); "wall us" adds
the synchronisation, per call. A build is host-bound at 100k points, so host time is what matters there.
"""
from __future__ import annotations

import argparse
import time

import torch

from miretr_fast.bindings import runtime
from miretr_fast.bindings.batching import sort_pairs


def _time(fn, reps: int = 100) -> tuple[float, float]:
    for _ in range(5):
        fn()
    torch.cuda.synchronize()
    start = time.perf_counter()
    for _ in range(reps):
        fn()
    issued = time.perf_counter()
    torch.cuda.synchronize()
    done = time.perf_counter()
    return (issued - start) / reps * 1e6, (done - start) / reps * 1e6


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", type=int, nargs="+", default=[100_000, 1_000_000])
    args = p.parse_args(argv)
    if not torch.cuda.is_available():
        print("bench.profile_sort measures CUDA sorts: no CUDA device here")
        return 0
    runtime.ensure_init()
    print(f"{torch.cuda.get_device_name()}\n\n| n | sort | host us | wall us |\n|---|---|---:|---:|")
    for n in args.sizes:
        g = torch.Generator(device="cuda").manual_seed(0)
        src = torch.randint(0, 1 << 18, (n,), device="cuda", generator=g)
        keys = torch.empty(2 * n, dtype=torch.int64, device="cuda")
        order = torch.empty(2 * n, dtype=torch.int32, device="cuda")

        def warp_sort(bits):
            def run():
                keys[:n].copy_(src)
                sort_pairs(keys, order, n, (1 << bits) - 1)
            return run

        def torch_sort(dtype):
            k = src.to(dtype)

            def run():
                torch.sort(k, stable=True)
            return run

        for name, fn in (("warp radix, 62 bits", warp_sort(62)), ("warp radix, 18 bits", warp_sort(18)),
                         ("torch.sort int64", torch_sort(torch.int64)), ("torch.sort int32", torch_sort(torch.int32)),
                         ("copy only (baseline)", lambda: keys[:n].copy_(src))):
            host, wall = _time(fn)
            print(f"| {n:,} | {name} | {host:.1f} | {wall:.1f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
