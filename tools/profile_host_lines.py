"""Per-line host time of a radius search / kNN call (line_profiler), and the unit host costs of the torch
and Warp operations such a call is made of, on one device (CUDA on the GPU machine):

    python tools/profile_host_lines.py [--device cuda] [--points 100000] [--stage radius|knn]
    python tools/profile_host_lines.py --stage forward   # the model forward of the pipeline benchmark's scene:
                                                         # the KPConv / attention bindings and the transformer

Needs ``line_profiler`` (the GPU machine: ``pip install --no-deps .whl/line_profiler*``); without it only
the unit costs and the throughput are printed. Throughput = calls issued back to back, one sync at the end
(host-bound when it exceeds the GPU time); latency = one sync per call.
"""
from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # the repo root: bench/

import torch  # noqa: E402


def _per_call_us(fn, sync, n: int = 300, latency: bool = False) -> float:
    for _ in range(20):
        fn()
    sync()
    start = time.perf_counter()
    for _ in range(n):
        fn()
        if latency:
            sync()
    sync()
    return (time.perf_counter() - start) / n * 1e6


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--points", type=int, default=100_000)
    p.add_argument("--stage", default="radius", choices=["radius", "knn", "forward"])
    args = p.parse_args(argv)
    if args.stage == "forward":
        return _forward_lines(args.device)
    from bench.bench_neighbors import VOXEL, cloud_pair  # noqa: PLC0415
    from miretr_fast import ops  # noqa: PLC0415
    from miretr_fast.bindings import grid_build, neighbors, runtime  # noqa: PLC0415
    from miretr_fast.kernels import cell_grid  # noqa: PLC0415

    dev = torch.device(args.device)
    sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)
    pts, lengths = cloud_pair(args.points, args.device)
    print(f"{args.stage} {args.points:,} points on {torch.cuda.get_device_name() if dev.type == 'cuda' else 'cpu'}")
    if args.stage == "radius":
        call = lambda: ops.radius_search(pts, pts, lengths, lengths, 2.5 * VOXEL, 16, backend="warp")  # noqa: E731
    else:
        call = lambda: ops.knn(pts, pts, 32, lengths, lengths, backend="warp")  # noqa: E731
    if dev.type == "cuda" and args.stage == "radius":
        from bench.peer_hashgrid import HashGridRadius  # noqa: PLC0415

        peer, host_lengths = HashGridRadius(dev), lengths.tolist()
        peer_call = lambda: peer(pts, host_lengths, 2.5 * VOXEL, 16)  # noqa: E731
        print(f"  HashGrid peer: throughput {_per_call_us(peer_call, sync):.1f} us/call, latency "
              f"{_per_call_us(peer_call, sync, latency=True):.1f} us/call")
    print(f"  throughput {_per_call_us(call, sync):.1f} us/call, latency {_per_call_us(call, sync, latency=True):.1f}"
          " us/call")
    with ops.trusted_inputs():
        print(f"  trusted: throughput {_per_call_us(call, sync):.1f} us/call")

    small = torch.zeros(64, dtype=torch.int32, device=dev)
    big = torch.zeros(8 * args.points + 1025, dtype=torch.int32, device=dev)
    b = lengths.numel()
    slots = torch.full((16 * 6 * b,), 2147483647, dtype=torch.int32, device=dev)
    status = torch.full((2,), 2147483647, dtype=torch.int32, device=dev)
    origin, cell = torch.empty((b, 3), dtype=torch.float64, device=dev), torch.empty((b, 1), dtype=torch.float64,
                                                                                        device=dev)
    dims, base = torch.empty((b, 3), dtype=torch.int64, device=dev), torch.empty(b, dtype=torch.int64, device=dev)
    report = torch.empty(3 + b, dtype=torch.int64, device=dev)
    units = {
        "torch.empty(64)": lambda: torch.empty(64, dtype=torch.int32, device=dev),
        "torch.full(64)": lambda: torch.full((64,), 7, dtype=torch.int32, device=dev),
        "torch.zeros(8n)": lambda: torch.zeros(8 * args.points, dtype=torch.int32, device=dev),
        "slice t[1:9]": lambda: small[1:9],
        "view t.view(2, 32)": lambda: small.view(2, 32),
        "torch.cumsum(8n, out=)": lambda: torch.cumsum(big, 0, out=big),
        "small.zero_()": lambda: small.zero_(),
        "warp launch (1 thread, 14 args)": lambda: runtime.launch(
            cell_grid.grid_layout, 1,
            [slots, lengths, lengths[:0], status, 0.05, 0, 1000, 100, origin, cell, dims, base, small[:1], report],
            dev),
    }
    print("  unit host costs (throughput, us):")
    for name, fn in units.items():
        print(f"    {name:34s} {_per_call_us(fn, sync, n=2000):7.2f}")

    from miretr_fast.ops import neighbors as op_neighbors  # noqa: PLC0415

    _print_lines(call, sync, 300, grid_build.build_grid, grid_build.PendingChecks.__init__,
                 grid_build.PendingChecks.finish, neighbors.radius_search, neighbors.knn, neighbors._searched,
                 neighbors._grid_and_queries, op_neighbors.radius_search, op_neighbors.knn, op_neighbors._checked,
                 runtime.launch)


def _print_lines(call, sync, calls: int, *functions) -> None:
    """Per-line host time of ``functions`` over ``calls`` calls of ``call`` (line_profiler, if installed)."""
    try:
        from line_profiler import LineProfiler  # noqa: PLC0415
    except ImportError:
        print("line_profiler not installed: no per-line view")
        return
    lp = LineProfiler(*functions)
    lp.enable()
    for _ in range(calls):
        call()
    sync()
    lp.disable()
    lp.print_stats(output_unit=1e-6, stripzeros=True)


def _forward_lines(device: str) -> None:
    """Wall time of the warp-backend model forward, then its per-line host time in the Warp bindings and the
    transformer (where a host-bound forward spends its time)."""
    import miretr_fast  # noqa: PLC0415
    from bench import bench_pipeline  # noqa: PLC0415
    from miretr_fast.bindings import attention, kpconv, runtime  # noqa: PLC0415
    from miretr_fast.model import transformer  # noqa: PLC0415
    from miretr_fast.nn import blocks  # noqa: PLC0415

    dev = torch.device(device)
    sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)
    st = bench_pipeline._state(device)
    fn = bench_pipeline._stage_fn("forward", st)

    def call():
        with miretr_fast.use_backend("warp"), torch.no_grad():
            fn()
    print(f"forward (bin scene) on {torch.cuda.get_device_name() if dev.type == 'cuda' else 'cpu'}: "
          f"throughput {_per_call_us(call, sync, n=20):.1f} us/call")
    _print_lines(call, sync, 10, kpconv.KPConvFunction.forward, kpconv._neighbor_scale, kpconv._aggregate_chunk,
                 attention.MaskedLocalAttentionFunction.forward, attention.keep_flags, runtime.launch,
                 runtime._pack_one, transformer.LocalRPEAttention.forward, transformer.CrossAttention.forward,
                 transformer.InstanceAwareGeometricTransformer.forward, blocks.ResnetBottleneckBlock.forward)


if __name__ == "__main__":
    main()
