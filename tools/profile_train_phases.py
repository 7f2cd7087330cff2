"""Where the host time of one training step goes, phase by phase (the bin benchmark scene of bench_train).

A training step that is bound by launches, not kernels, is as slow as its host side: this times, without any
synchronisation inside the step, how long the host spends issuing each phase (the model's top-level modules
in the forward, the losses, the backward, gradient clipping, Adam), next to the time the GPU's stream takes
between the same marks (CUDA events: the phase's kernels plus any idle gap while the GPU waits for the host,
so a phase whose GPU time equals its host time is host-bound) and the number of aten ops each phase
dispatched (a TorchDispatchMode count, one extra step).

    python tools/profile_train_phases.py [--device cuda] [--backend warp] [--repeats 10]
    python tools/profile_train_phases.py --device cpu --repeats 1 --ops 12 --kernel-paths   # op names, on the CPU
    python tools/profile_train_phases.py --compile   # the transformer through torch.compile (the trainer's --compile)
    python tools/profile_train_phases.py --graphs    # backbone and transformer as CUDA graphs (--graph-backbone
                                                     # --graph-transformer); recorded before the hooks go in

``--ops N`` adds, per phase, its N most dispatched aten ops. The op counts differ between devices mostly
where the CPU has its own paths (KPConv as chunked BLAS, the scaling-form Sinkhorn): ``--kernel-paths`` turns
those off, so a CPU run dispatches nearly the CUDA step's ops (a bin step: 5,074 on the CPU in session 22,
4,527 on the H200 in run 35).

With ``--compile`` the warm-up steps compile the transformer, and the op count is of what the compiled code
still dispatches (inductor's own kernels are not aten ops; its calls of extern kernels such as matmuls, and the
custom attention op with the ops inside it, are).

Host time in the backward is the autograd engine's (its own thread on CUDA); "wall" is the step's time
with one synchronisation at its end, as bench_train times it.
"""
from __future__ import annotations

import argparse
import collections
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # the repo root: bench/

import torch  # noqa: E402
from torch.utils._python_dispatch import TorchDispatchMode  # noqa: E402


class _Phases:
    """Host clock and CUDA events at phase boundaries; the aten-op counter reads ``current``."""

    def __init__(self, cuda: bool):
        self.cuda = cuda
        self.current = "setup"
        self.marks: list[tuple[str, float, object]] = []

    def enter(self, name: str) -> None:
        event = None
        if self.cuda:
            event = torch.cuda.Event(enable_timing=True)
            event.record()
        self.marks.append((name, time.perf_counter(), event))
        self.current = name

    def table(self) -> dict[str, tuple[float, float]]:
        """phase -> (host ms, GPU ms) summed over the marks recorded so far."""
        if self.cuda:
            torch.cuda.synchronize()
        out: dict[str, list[float]] = collections.defaultdict(lambda: [0.0, 0.0])
        for (name, t0, e0), (_, t1, e1) in zip(self.marks, self.marks[1:]):
            if name == "end":
                continue
            out[name][0] += (t1 - t0) * 1e3
            if e0 is not None:
                out[name][1] += e0.elapsed_time(e1)
        return {k: (v[0], v[1]) for k, v in out.items()}


class _CountOps(TorchDispatchMode):
    def __init__(self, phases: _Phases):
        super().__init__()
        self.phases = phases
        self.by_op: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)

    @classmethod
    def ignore_compile_internals(cls) -> bool:
        # dynamo runs compiled code under such a mode only (under any other it runs the frames eagerly): the count
        # is then of the ops the compiled code dispatches
        return True

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        self.by_op[self.phases.current][func.overloadpacket] += 1
        return func(*args, **(kwargs or {}))

    def count(self, phase: str) -> int:
        return sum(self.by_op[phase].values()) if phase in self.by_op else 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--backend", default="warp")
    p.add_argument("--config", default="bin")
    p.add_argument("--repeats", type=int, default=10)
    p.add_argument("--ops", type=int, default=0, metavar="N", help="also list each phase's N most dispatched aten ops")
    p.add_argument("--kernel-paths", action="store_true",
                   help="on the CPU, the Warp kernels instead of the CPU-only KPConv / Sinkhorn paths (CUDA's ops)")
    p.add_argument("--compile", action="store_true", help="torch.compile the transformer (TrainConfig.compile)")
    p.add_argument("--compile-backend", default="inductor", help="torch.compile backend with --compile")
    p.add_argument("--graphs", action="store_true",
                   help="the backbone and the transformer replayed as CUDA graphs (TrainConfig.graph_backbone and "
                        "graph_transformer)")
    args = p.parse_args(argv)
    if args.graphs and args.compile:
        raise ValueError("--graphs replays the eager transformer: it excludes --compile")
    if args.ops < 0:
        raise ValueError(f"--ops must be >= 0, got {args.ops}")
    from miretr_fast.bindings import kpconv, sinkhorn  # noqa: PLC0415

    cpu_paths = kpconv.CPU_BLAS, sinkhorn.CPU_SCALED
    if args.kernel_paths:
        kpconv.CPU_BLAS, sinkhorn.CPU_SCALED = False, False
    try:
        return _profile(args)
    finally:
        kpconv.CPU_BLAS, sinkhorn.CPU_SCALED = cpu_paths


def _profile(args) -> int:
    import miretr_fast  # noqa: PLC0415
    from bench.bench_train import _batch  # noqa: PLC0415
    from miretr_fast.model import get_config  # noqa: PLC0415
    from miretr_fast.train import Trainer  # noqa: PLC0415

    cuda = args.device.startswith("cuda")
    batch, n_points = _batch(args.device)
    cfg = get_config(args.config)
    cfg.train.compile, cfg.train.compile_backend = bool(args.compile), args.compile_backend
    cfg.train.graph_backbone = cfg.train.graph_transformer = bool(args.graphs)
    trainer = Trainer(cfg, [], device=args.device, backend=args.backend, progress=False)
    if args.graphs:  # recorded without the hooks: no CUDA event or host mark inside a capture
        for _ in range(2):
            trainer.train_step(batch)
    phases = _Phases(cuda)
    model = trainer.model
    for name, module in model.named_children():
        module.register_forward_pre_hook(lambda m, i, name=name: phases.enter(f"forward.{name}"))
        module.register_forward_hook(lambda m, i, o: phases.enter("forward.miretr (own code)"))
    loss_fn = trainer.loss_fn
    loss_fn.register_forward_pre_hook(lambda m, i: phases.enter("losses"))
    loss_fn.register_forward_hook(lambda m, i, o: phases.enter("loss read-back, zero_grad"))
    original_backward = torch.Tensor.backward
    original_clip = torch.nn.utils.clip_grad_norm_
    original_opt_step = trainer.optimizer.step

    def backward(self, *a, **k):
        phases.enter("backward")
        return original_backward(self, *a, **k)

    def clip(*a, **k):
        phases.enter("clip_grad_norm")
        return original_clip(*a, **k)

    def opt_step(*a, **k):
        phases.enter("adam")
        return original_opt_step(*a, **k)

    torch.Tensor.backward = backward
    torch.nn.utils.clip_grad_norm_ = clip
    trainer.optimizer.step = opt_step
    try:
        sync = torch.cuda.synchronize if cuda else (lambda: None)

        def step():
            phases.enter("step start")
            trainer.train_step(batch)
            phases.enter("end")

        for _ in range(2):  # warm-up: kernel compilation (and torch.compile's), allocator
            step()
        sync()
        phases.marks.clear()
        start = time.perf_counter()
        for _ in range(args.repeats):
            step()
        sync()
        wall = (time.perf_counter() - start) / args.repeats * 1e3
        table = phases.table()
        counter = _CountOps(phases)
        with counter:
            step()
        sync()
        name = torch.cuda.get_device_name() if cuda else "cpu"
        compiled = f" (transformer compiled, {args.compile_backend})" if args.compile else ""
        compiled += " (backbone and transformer as CUDA graphs)" if args.graphs else ""
        print(f"train step, config {args.config}, backend {args.backend}{compiled}, {name}, "
              f"bin scene {n_points:,} points: "
              f"wall {wall:.1f} ms per step ({args.repeats} steps)\n")
        print("| phase | host ms | GPU ms | aten ops |\n|---|---:|---:|---:|")
        host_total = gpu_total = 0.0
        for phase, (host, gpu) in table.items():
            host, gpu = host / args.repeats, gpu / args.repeats
            host_total += host
            gpu_total += gpu
            print(f"| {phase} | {host:.2f} | {gpu:.2f} | {counter.count(phase)} |")
        print(f"| total | {host_total:.2f} | {gpu_total:.2f} | {sum(map(counter.count, counter.by_op))} |")
        if args.ops:
            print(f"\n| phase | its {args.ops} most dispatched ops (count) |\n|---|---|")
            for phase, ops in counter.by_op.items():
                print(f"| {phase} | " + ", ".join(f"{op} {n}" for op, n in ops.most_common(args.ops)) + " |")
    finally:
        torch.Tensor.backward = original_backward
        torch.nn.utils.clip_grad_norm_ = original_clip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
