"""Compile every Warp kernel module for a CUDA architecture on a machine without a GPU.

    python tools/check_cuda_compile.py [--arch 90] [pytest args, default: tests]

Warp only builds CUDA code for a device it can see, so a kernel that compiles on the CPU can still fail to
compile (or spill registers) on the GPU. This script first runs the given CPU tests in-process, which
resolves the overloads of every generic kernel the library launches, then asks Warp for an ahead-of-time PTX
build of each module for ``--arch`` (NVRTC ships inside Warp) and assembles it with ``ptxas`` when one is on
PATH, reporting kernels that spill. Kernels in their own Warp module (``module="unique"``) are compiled when
the tests loaded them. Exit status 1 if any module fails.
"""
from __future__ import annotations

import argparse
import importlib
import os
import re
import shutil
import subprocess
import sys
import tempfile


def _defined_here(mod) -> bool:
    """Whether a Warp module holds kernels written in this package (a ``module="unique"`` kernel's Warp module
    is named after the kernel, e.g. ``_make_radius__locals__radius_select_<hash>``)."""
    return any(getattr(kernel.func, "__module__", "").startswith("miretr_fast.kernels.")
               for kernel in getattr(mod, "kernels", {}).values())


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--arch", type=int, default=90, help="SM architecture, e.g. 80 (A100), 90 (H100/H200)")
    args, pytest_args = parser.parse_known_args(argv)
    import pytest

    if pytest.main(["-q", "-p", "no:cacheprovider", *(pytest_args or ["tests"])]) not in (0, 5):
        print("CPU tests failed: fix them first", file=sys.stderr)
        return 1
    import warp as wp

    from miretr_fast.bindings import runtime

    runtime.ensure_init()
    ptxas = shutil.which("ptxas")
    out_dir = tempfile.mkdtemp(prefix="miretr-cuda-check-")
    failures = 0
    targets = [(name, importlib.import_module(name)) for name in runtime.kernel_modules()]
    # kernels built in their own Warp module (``module="unique"``, e.g. one per top-k capacity in
    # kernels/neighbors.py) are not Python modules: take those the CPU tests loaded
    from warp._src.context import user_modules

    known = {name for name, _ in targets}
    for name, mod in sorted(user_modules.items()):
        if name not in known and getattr(mod, "execs", None) and _defined_here(mod):
            targets.append((name, mod))
    for name, module in targets:
        try:
            paths = wp.compile_aot_module(module, arch=args.arch, use_ptx=True, module_dir=os.path.join(out_dir, name))
        except Exception as exc:  # noqa: BLE001 - report every module
            if "No compilable kernels" in str(exc):  # functions only (kernels/intrinsics.py): built into its users
                print(f"skip  {name}: no kernels of its own")
                continue
            print(f"FAIL  {name}: {exc}")
            failures += 1
            continue
        note = "PTX built"
        for path in map(str, paths):
            if not path.endswith(".ptx") or ptxas is None:
                continue
            text = open(path).read().replace("\x00", "")
            # Warp's NVRTC may emit a newer PTX ISA than the local ptxas knows; the kernels use nothing newer than ISA 9.0
            text = re.sub(r"^\.version \d+\.\d+", ".version 9.0", text, flags=re.M)
            with open(path, "w") as f:
                f.write(text)
            r = subprocess.run([ptxas, f"-arch=sm_{args.arch}", "-v", path, "-o", os.devnull],
                               capture_output=True, text=True)
            if r.returncode != 0:
                print(f"FAIL  {name}: ptxas\n{r.stderr[-2000:]}")
                failures += 1
                note = None
                break
            spills, current = [], "?"
            for ln in r.stderr.splitlines():
                found = re.search(r"Function properties for (\S+)", ln)
                if found:
                    current = found.group(1)
                elif "spill" in ln and " 0 bytes spill stores" not in ln:
                    spills.append(f"{current}: {ln.strip()}")
            note = f"assembled, {len(spills)} kernel(s) spill registers" + "".join(f"\n      {x}" for x in spills)
        if note:
            print(f"ok    {name}: {note}")
    shutil.rmtree(out_dir, ignore_errors=True)
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
