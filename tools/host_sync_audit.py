"""Where do the model's forward / a training step read device data back to the host?

On CUDA every such read (``.item()``, ``.tolist()``, ``bool(t)``, ``nonzero``, boolean indexing, ...) is a
synchronisation that drains the launch queue; at the scene sizes of MIRETR the forward is bound by launches,
so each one costs GPU idle time. This counts them on the CPU (same code paths, no GPU needed), grouped by the
repository line that caused them, plus the number of dispatched aten ops (a proxy for launch overhead).

    python tools/host_sync_audit.py                 # forward of the bin config on the bin test scene
    python tools/host_sync_audit.py --mode train    # one training step (forward, losses, backward, Adam)
    python tools/host_sync_audit.py --mode register # the whole registration of the bin test scene

Adam's per-parameter ``.item()`` calls read CPU step counters (no synchronisation on CUDA); they are
reported separately.
"""
from __future__ import annotations

import argparse
import collections
import sys
import traceback
from pathlib import Path

import torch
from torch.utils._python_dispatch import TorchDispatchMode

REPO = str(Path(__file__).resolve().parent.parent) + "/"
SYNC_OPS = {"nonzero", "masked_select", "unique", "_unique2", "unique_dim", "unique_consecutive",
            "repeat_interleave", "equal", "masked_scatter", "bincount", "histc", "argwhere"}
HOST_METHODS = ("tolist", "item", "__bool__", "__int__", "__float__", "__index__", "cpu", "numpy")


def _caller() -> str:
    frames = [f for f in traceback.extract_stack()[:-2]
              if f.filename.startswith(REPO) and not f.filename.endswith("host_sync_audit.py")]
    if not frames:
        return "?"
    f = frames[-1]
    return f"{f.filename[len(REPO):]}:{f.lineno} {f.name}"


class Audit(TorchDispatchMode):
    """Counts dispatched ops and records the host reads (syncing ops and host-conversion methods)."""

    def __init__(self):
        super().__init__()
        self.ops = 0
        self.by_line: collections.Counter = collections.Counter()  # aten ops per source line (with --ops)
        self.count_lines = False
        self.reads: collections.Counter = collections.Counter()
        self._originals = {}

    def __enter__(self):
        for name in HOST_METHODS:
            original = getattr(torch.Tensor, name)
            self._originals[name] = original

            def wrapper(t, *a, _name=name, _original=original, **k):
                if t.numel() > 0:
                    self.reads[(_name, _caller())] += 1
                return _original(t, *a, **k)

            setattr(torch.Tensor, name, wrapper)
        return super().__enter__()

    def __exit__(self, *exc):
        for name, original in self._originals.items():
            setattr(torch.Tensor, name, original)
        return super().__exit__(*exc)

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        self.ops += 1
        name = func.__name__.split(".")[0]
        if self.count_lines:
            self.by_line[_caller()] += 1
        bool_index = name == "index" and any(t is not None and t.dtype == torch.bool for t in args[1])
        if name in SYNC_OPS or bool_index:
            self.reads[(name + ("[bool]" if bool_index else ""), _caller())] += 1
        return func(*args, **(kwargs or {}))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--mode", choices=["forward", "train", "register"], default="forward")
    p.add_argument("--config", default="bin")
    p.add_argument("--backend", default="warp")
    p.add_argument("--ops", type=int, default=0, metavar="N",
                   help="also list the N source lines that dispatch the most aten ops (each a launch on CUDA)")
    args = p.parse_args(argv)

    import miretr_fast
    from miretr_fast import ops
    from miretr_fast.data.collate import Collate
    from miretr_fast.data.config import DataConfig
    from miretr_fast.data.dataset import SyntheticSceneDataset, make_scene
    from miretr_fast.pipeline import load_model, register
    from miretr_fast.pipeline.register import DEFAULT_NEIGHBOR_LIMITS
    from miretr_fast.train import Trainer

    model, _ = load_model(args.config, device="cpu", warn=False)
    audit = Audit()
    audit.count_lines = args.ops > 0
    with miretr_fast.use_backend(args.backend):
        if args.mode == "forward":
            s = make_scene("bin", "test", 0, num_instances=8, device="cpu")
            pts = torch.cat([torch.from_numpy(s.points), torch.from_numpy(s.model_points)])
            lens = torch.tensor([len(s.points), len(s.model_points)])
            v = model.config.voxel_size
            with torch.no_grad():
                pyr = ops.precompute_pyramid(pts, lens, 4, v, 2.5 * v, list(DEFAULT_NEIGHBOR_LIMITS))
                model({"pyramid": pyr})  # warm-up (kernel loading)
                with audit:
                    model({"pyramid": pyr})
        elif args.mode == "register":
            s = make_scene("bin", "test", 0, num_instances=8, device="cpu")
            model_pts, scene_pts = torch.from_numpy(s.model_points), torch.from_numpy(s.points)
            register(model, model_pts, scene_pts)  # warm-up (kernel loading)
            with audit:
                register(model, model_pts, scene_pts)
        else:
            data = DataConfig()
            ds = SyntheticSceneDataset("bin", "train", 1, base_seed=5, config=data, device="cpu")
            batch = Collate(data, device="cpu")([ds[0]])
            trainer = Trainer(model.config, [batch], device="cpu", backend=args.backend, progress=False, model=model)
            trainer.train_step(batch)  # warm-up
            with audit:
                trainer.train_step(batch)
    adam = sum(c for (n, w), c in audit.reads.items() if n == "item" and "train_step" in w)
    print(f"{args.mode}, config {args.config}, backend {args.backend}: {audit.ops} aten ops, "
          f"{sum(audit.reads.values()) - adam} host reads (+ {adam} CPU-side optimizer .item() calls)")
    for (name, where), count in sorted(audit.reads.items(), key=lambda x: -x[1]):
        if not (name == "item" and "train_step" in where):
            print(f"{count:6d}  {name:18s} {where}")
    if args.ops:
        print(f"\naten ops by source line (top {args.ops}):")
        for where, count in audit.by_line.most_common(args.ops):
            print(f"{count:6d}  {where}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
