"""Where a stage spends its time (a ``register`` call of the bin benchmark scene by default): the torch
profiler over a few warm calls, GPU kernel time per kernel name and host (CPU) time per op, plus wall time
and launch counts.

    python tools/profile_stages.py [--device cuda] [--backend warp] [--stage STAGE] [--rows 30]

``--stage forward`` profiles the model's forward alone, ``train`` one training step (forward, losses,
backward, Adam) on the same scene (``--compile``: the transformer compiled, as ``train --compile``;
``--graphs``: the backbone and the transformer replayed as CUDA graphs, as ``train --graph-backbone
--graph-transformer``, whose kernels the profiler records without the host ops that recorded them);
``knn`` / ``radius`` one kNN (k = 32) / radius search (limit 16) on the neighbour benchmark's cloud pair of
``--points`` points, ``hashgrid`` the radius benchmark's HashGrid peer on the same pair (CUDA); ``add`` the
pose benchmark's pairwise ADD (256 poses x 2048 model points), ``inliers`` its inlier counting with the mask
(``--points`` poses x 4096 correspondences; ``--streamed`` takes the streamed kernel). Wall time well above
the summed kernel time means the stage is bound by Python and launch overhead, not by the kernels.
"""
from __future__ import annotations

import argparse
import bisect
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # the repo root: bench/

import torch  # noqa: E402
from torch.autograd import DeviceType  # noqa: E402
from torch.profiler import ProfilerActivity, profile  # noqa: E402

import miretr_fast  # noqa: E402
from bench import bench_pipeline  # noqa: E402


def _pose_callable(stage: str, device: str, backend: str, points: int):
    from bench.bench_poses import MODEL_POINTS, SHARED, poses  # noqa: PLC0415
    from miretr_fast import ops  # noqa: PLC0415

    g = torch.Generator().manual_seed(1)
    if stage == "add":
        rot, trans = poses(256, device)
        pts = torch.randn(MODEL_POINTS, 3, generator=g).to(device)
        return lambda: ops.pairwise_add(rot, trans, pts, backend=backend)
    rot, trans = poses(points, device)
    src = torch.randn(SHARED, 3, generator=g).to(device)
    ref = src + 0.05 * torch.randn(SHARED, 3, generator=g).to(device)
    return lambda: ops.count_inliers(rot, trans, src, ref, 0.1, return_mask=True, backend=backend)


def _callable(stage: str, device: str, backend: str, points: int, limit: int = 16, compiled: bool = False,
              graphs: bool = False):
    if stage in ("add", "inliers"):
        return _pose_callable(stage, device, backend, points)
    if stage in ("knn", "radius", "hashgrid"):
        from bench.bench_neighbors import VOXEL, cloud_pair  # noqa: PLC0415
        from miretr_fast import ops  # noqa: PLC0415

        pts, lengths = cloud_pair(points, device)
        if stage == "hashgrid":
            from bench.peer_hashgrid import HashGridRadius  # noqa: PLC0415

            peer, host_lengths = HashGridRadius(pts.device), lengths.tolist()
            return lambda: peer(pts, host_lengths, 2.5 * VOXEL, limit)
        if stage == "knn":
            return lambda: ops.knn(pts, pts, 32, lengths, lengths, backend=backend)
        return lambda: ops.radius_search(pts, pts, lengths, lengths, 2.5 * VOXEL, limit, backend=backend)
    st = bench_pipeline._state(device)
    if stage in ("register", "forward"):
        fn = bench_pipeline._stage_fn(stage, st)

        def run():
            with miretr_fast.use_backend(backend), torch.no_grad():
                return fn()
        return run
    from bench.bench_train import CONFIG, _batch  # noqa: PLC0415
    from miretr_fast.model import get_config  # noqa: PLC0415
    from miretr_fast.train import Trainer  # noqa: PLC0415

    batch, _ = _batch(device)
    cfg = get_config(CONFIG)
    cfg.train.compile = compiled
    cfg.train.graph_backbone = cfg.train.graph_transformer = graphs
    trainer = Trainer(cfg, [], device=device, backend=backend, progress=False)
    if compiled or graphs:  # torch.compile's graphs / the CUDA-graph recordings, before the timed and profiled calls
        for _ in range(2):
            trainer.train_step(batch)
    return lambda: trainer.train_step(batch)


SYNC_CALLS = ("cudaStreamSynchronize", "cudaDeviceSynchronize", "cudaMemcpyAsync", "cudaMemcpy")
REPO_DIRS = ("miretr_fast/", "bindings/", "kernels/", "bench/")


def _is_repo(frame: str) -> bool:
    return any(frame.startswith(d) or "/" + d in frame for d in REPO_DIRS) and ".py(" in frame


def _repo_frame(event) -> str:
    """The two innermost repository functions above ``event`` in the profiler's tree (its Python function
    events, or a frame stack where the torch version records one), e.g. ``selection.py(86): _indices <
    (173): _select``; "" if the event has no such ancestor."""
    found = []
    e = event
    while e is not None and len(found) < 2:
        frames = list(e.stack or ()) or [e.name]
        for frame in frames:
            if _is_repo(frame) and len(found) < 2:
                found.append(frame.rsplit("main/", 1)[-1])
        e = e.cpu_parent
    return " < ".join(found)


class _Enclosing:
    """The innermost repository function event whose time range holds a given instant, on one thread: the
    fallback for runtime events (``cudaStreamSynchronize``, ...) that the profiler records outside the tree of
    Python function events."""

    def __init__(self, events):
        self.frames = {}
        for e in events:
            if _is_repo(e.name):
                self.frames.setdefault(e.thread, []).append((e.time_range.start, e.time_range.end, e))
        for spans in self.frames.values():
            spans.sort(key=lambda s: s[0])
        self.starts = {t: [s[0] for s in spans] for t, spans in self.frames.items()}

    def __call__(self, event) -> str:
        spans, starts = self.frames.get(event.thread), self.starts.get(event.thread)
        if not spans:
            return "?"
        t = event.time_range.start
        i = bisect.bisect_right(starts, t) - 1
        while i >= 0:  # nested ranges: the latest start before t that still runs at t is the innermost
            if spans[i][1] >= event.time_range.end:
                return _repo_frame(spans[i][2]) or "?"
            i -= 1
        return "?"


def sync_sites(events, rows: int) -> str:
    """Markdown table: per (runtime call, source line), the count and the host milliseconds inside."""
    events = list(events)
    enclosing = None
    acc = {}
    for e in events:
        if e.name in SYNC_CALLS:
            frame = _repo_frame(e)
            if not frame:
                enclosing = enclosing or _Enclosing(events)
                frame = enclosing(e)
            key = (e.name, frame)
            n, ms = acc.get(key, (0, 0.0))
            acc[key] = (n + 1, ms + e.time_range.elapsed_us() / 1e3)
    lines = ["| call | source | count | host ms |", "|---|---|---:|---:|"]
    for (name, frame), (n, ms) in sorted(acc.items(), key=lambda kv: -kv[1][1])[:rows]:
        lines.append(f"| {name} | {frame} | {n} | {ms:.2f} |")
    total = sum(ms for _, ms in acc.values())
    lines.append(f"| all | | {sum(n for n, _ in acc.values())} | {total:.2f} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--backend", default="warp")
    p.add_argument("--stage", default="register", choices=["register", "forward", "train", "knn", "radius", "hashgrid", "add", "inliers"])
    p.add_argument("--streamed", action="store_true", help="inliers: the streamed counting kernel")
    p.add_argument("--points", type=int, default=50_000, help="cloud size of the knn / radius stages")
    p.add_argument("--limit", type=int, default=16, help="neighbour limit of the radius / hashgrid stages")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--rows", type=int, default=30)
    p.add_argument("--compile", action="store_true",
                   help="train: the transformer through torch.compile (the trainer's --compile)")
    p.add_argument("--graphs", action="store_true",
                   help="train: the backbone and transformer as CUDA graphs (--graph-backbone --graph-transformer)")
    p.add_argument("--python", action="store_true",
                   help="also cProfile the calls: Python functions by own time (where host time goes)")
    p.add_argument("--syncs", action="store_true",
                   help="also the host synchronisations and copies by the repository line that caused them, "
                        "with the time the host spent in them (CUDA)")
    args = p.parse_args(argv)
    if args.streamed:
        from miretr_fast.bindings import poses as bpo  # noqa: PLC0415

        bpo.STREAMED = True
    if (args.compile or args.graphs) and args.stage != "train":
        raise ValueError("--compile and --graphs apply to --stage train only")
    if args.compile and args.graphs:
        raise ValueError("--graphs replays the eager transformer: it excludes --compile")
    run = _callable(args.stage, args.device, args.backend, args.points, args.limit, args.compile, args.graphs)
    cuda = args.device.startswith("cuda")
    sync = torch.cuda.synchronize if cuda else (lambda: None)
    run()
    sync()
    start = time.perf_counter()
    for _ in range(args.repeats):
        run()
    sync()
    wall = (time.perf_counter() - start) / args.repeats
    activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if cuda else [])
    with profile(activities=activities) as prof:
        for _ in range(args.repeats):
            run()
        sync()
    if args.python:
        import cProfile  # noqa: PLC0415
        import pstats  # noqa: PLC0415

        py = cProfile.Profile()
        py.enable()
        for _ in range(args.repeats):
            run()
        sync()
        py.disable()
        print(f"\n## Python functions by own time ({args.repeats} calls, cProfile)\n")
        pstats.Stats(py, stream=sys.stdout).sort_stats("tottime").print_stats(args.rows)
    if args.syncs and cuda:
        with profile(activities=activities, with_stack=True) as sprof:
            for _ in range(args.repeats):
                run()
            sync()
        print(f"\n## host synchronisations and copies by source line (totals over {args.repeats} calls)\n")
        print(sync_sites(sprof.events(), args.rows))
    events = prof.events()
    kernels = [e for e in events if e.device_type == DeviceType.CUDA]
    gpu_ms = sum(e.time_range.elapsed_us() for e in kernels) / 1e3 / args.repeats
    name = torch.cuda.get_device_name() if cuda else "CPU"
    label = args.stage + (" (transformer compiled)" if args.compile else "") + (" (CUDA graphs)" if args.graphs else "")
    print(f"{label}, backend {args.backend}, {name}: wall {wall * 1e3:.2f} ms per call (unprofiled), "
          f"GPU busy {gpu_ms:.2f} ms, {len(kernels) / args.repeats:.0f} device activities per call")
    table = prof.key_averages()
    if cuda:
        print(f"\n## top {args.rows} by GPU time (totals over {args.repeats} calls)\n")
        print(table.table(sort_by="self_device_time_total", row_limit=args.rows, max_name_column_width=60))
    print(f"\n## top {args.rows} by host self time\n")
    print(table.table(sort_by="self_cpu_time_total", row_limit=args.rows, max_name_column_width=60))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
