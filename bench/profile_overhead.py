"""Where does a small op call spend its time? cProfile of repeated tiny calls per op (CUDA if present).

    python -m bench.profile_overhead [cuda|cpu]

Prints, per op, the wall time per call and the top functions by own time: Python overhead, host syncs
(time inside tensor.item / .cpu), and Warp launch cost show up directly.
"""
from __future__ import annotations

import cProfile
import io
import pstats
import sys
import time

import torch
import warp as wp

from miretr_fast import ops
from miretr_fast.bindings import runtime


def cases(device: str):
    g = torch.Generator().manual_seed(0)
    pts = torch.rand((10_000, 3), generator=g).to(device)
    lengths = torch.tensor([6_000, 4_000], device=device)
    src = torch.rand((1000, 64, 3), generator=g).to(device)
    w = torch.rand((1000, 64), generator=g).to(device)
    scores = torch.randn((16, 64, 64), generator=g).to(device)
    yield "grid_subsample", lambda: ops.grid_subsample(pts, lengths, 0.05, backend="warp")
    yield "radius_search", lambda: ops.radius_search(pts, pts, lengths, lengths, 0.05, 32, backend="warp")
    yield "weighted_procrustes", lambda: ops.weighted_procrustes(src, src + 1, w, backend="warp")
    yield "log_sinkhorn", lambda: ops.log_sinkhorn(scores, 1.0, 10, backend="warp")
    yield "knn", lambda: ops.knn(pts, pts, 16, lengths, lengths, backend="warp")
    yield "count_inliers", lambda: ops.count_inliers(torch.eye(3, device=device).expand(100, 3, 3),
                                                     torch.zeros(100, 3, device=device), pts, pts, 0.01,
                                                     backend="warp")
    yield "precompute_pyramid", lambda: ops.precompute_pyramid(pts, lengths, 4, 0.01, 0.025, [32, 32, 32, 32],
                                                               backend="warp")


@wp.kernel
def _empty(a: wp.array(dtype=wp.float32)):
    i = wp.tid()


def main(device: str) -> None:
    runtime.ensure_init()
    x = torch.zeros(16, device=device)
    runtime.launch(_empty, 1, [x], torch.device(device))
    for label, fn in [
        ("raw wp.launch (wp.array made once)", lambda a=wp.from_torch(x): wp.launch(_empty, 1, [a], device=device)),
        ("runtime.launch(tensor)", lambda: runtime.launch(_empty, 1, [x], torch.device(device))),
        ("wp.from_torch", lambda: wp.from_torch(x)),
        ("wp.from_torch(return_ctype)", lambda: wp.from_torch(x, return_ctype=True)),
        ("torch sync (item)", lambda: x.sum().item()),
    ]:
        fn()
        t = time.perf_counter()
        for _ in range(200):
            fn()
        if device == "cuda":
            torch.cuda.synchronize()
        print(f"{label:<40} {(time.perf_counter() - t) / 200 * 1e6:8.1f} us")
    for name, fn in cases(device):
        times = {}
        for replay in (False, True, False, True):  # launch replay off / on, interleaved
            runtime._LAUNCH_CACHE = replay
            fn()
            if device == "cuda":
                torch.cuda.synchronize()
            t = time.perf_counter()
            for _ in range(50):
                fn()
            if device == "cuda":
                torch.cuda.synchronize()
            times.setdefault(replay, []).append((time.perf_counter() - t) / 50 * 1e3)
        per_call = min(times[True])
        print(f"\n{name}: launch replay off {min(times[False]):.3f} ms, on {per_call:.3f} ms per call")
        prof = cProfile.Profile()
        prof.enable()
        for _ in range(50):
            fn()
        prof.disable()
        s = io.StringIO()
        pstats.Stats(prof, stream=s).sort_stats("tottime").print_stats(22)
        print(f"\n===== {name}: {per_call:.3f} ms per call on {device}")
        print("\n".join(s.getvalue().splitlines()[6:32]))


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else ("cuda" if torch.cuda.is_available() else "cpu"))
