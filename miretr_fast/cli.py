"""The ``miretr-fast`` command line: ``info``, ``bench`` (more subcommands arrive with the model/pipeline)."""
from __future__ import annotations

import argparse
import sys


def _info(args: argparse.Namespace) -> int:
    import platform

    import numpy
    import torch

    import miretr_fast
    from miretr_fast.bindings import runtime

    runtime.ensure_init()
    import warp as wp

    print(f"miretr-fast {miretr_fast.__version__}  (default backend: {miretr_fast.get_backend()})")
    print(f"python {platform.python_version()}  torch {torch.__version__}  warp {wp.__version__}  numpy {numpy.__version__}")
    cuda = [torch.cuda.get_device_name(i) for i in range(torch.cuda.device_count())] if torch.cuda.is_available() else []
    print(f"torch devices: cpu" + "".join(f", cuda:{i} ({n})" for i, n in enumerate(cuda)))
    print("warp devices: " + ", ".join(f"{d.alias} ({d.name})" for d in wp.get_devices()))
    print(f"warp kernel cache: {runtime.kernel_cache_dir()}  (set MIRETR_FAST_KERNEL_CACHE to move it)")
    if args.warmup:
        import time

        devices = ["cpu"] + (["cuda:0"] if runtime.cuda_available() else [])
        for device in devices:
            t = time.perf_counter()
            names = runtime.precompile(device)
            print(f"precompiled {len(names)} kernel modules for {device} in {time.perf_counter() - t:.1f} s")
    return 0


def _bench(args: argparse.Namespace) -> int:
    from miretr_fast.quickbench import run

    return run(quick=args.quick, device=args.device, ops=args.op)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="miretr-fast", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("info", help="versions, devices, kernel cache location")
    p.add_argument("--warmup", action="store_true", help="precompile every Warp kernel module")
    p.set_defaults(func=_info)

    p = sub.add_parser("bench", help="time every op, torch reference vs Warp, side by side")
    p.add_argument("--quick", action="store_true", help="small sizes only (seconds)")
    p.add_argument("--device", default=None, help="cpu or cuda (default: all available)")
    p.add_argument("--op", action="append", default=None, help="only this op (repeatable)")
    p.set_defaults(func=_bench)

    args = parser.parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
