"""``miretr-fast info [--warmup]``: versions, devices, kernel cache; optionally precompile all kernels."""
from __future__ import annotations

import argparse


def register(sub) -> None:
    p = sub.add_parser("info", help="versions, devices Warp and torch see, kernel cache location")
    p.add_argument("--warmup", action="store_true", help="precompile every Warp kernel module (CPU, and CUDA if present)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import platform
    import time

    import numpy
    import torch
    import warp as wp

    import miretr_fast
    from miretr_fast.bindings import runtime

    runtime.ensure_init()
    print(f"miretr-fast {miretr_fast.__version__}  (default backend: {miretr_fast.get_backend()})")
    print(f"python {platform.python_version()}  torch {torch.__version__}  warp {wp.__version__}  numpy {numpy.__version__}")
    cuda = [torch.cuda.get_device_name(i) for i in range(torch.cuda.device_count())] if torch.cuda.is_available() else []
    print("torch devices: cpu" + "".join(f", cuda:{i} ({n})" for i, n in enumerate(cuda)))
    print("warp devices: " + ", ".join(f"{d.alias} ({d.name})" for d in wp.get_devices()))
    print(f"warp kernel cache: {runtime.kernel_cache_dir()}  (set MIRETR_FAST_KERNEL_CACHE to move it)")
    if args.warmup:
        devices = ["cpu"] + (["cuda:0"] if runtime.cuda_available() else [])
        for device in devices:
            t = time.perf_counter()
            try:
                names = runtime.precompile(device)
            except Exception as e:  # noqa: BLE001 - e.g. a Warp build without its CPU compiler
                print(f"could not precompile for {device}: {type(e).__name__}: {e}")
                continue
            print(f"precompiled {len(names)} kernel modules for {device} in {time.perf_counter() - t:.1f} s")
    return 0
