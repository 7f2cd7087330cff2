"""One-shot sweep of every log_sinkhorn kernel family (bindings.sinkhorn.FAMILIES + "auto") on CUDA.

    python -m bench.sweep_sinkhorn [--b 128] [--iters 100] [--sizes 64,128,256] [--reps 20] [--families a,b]

B matrices of (S+1) x (S+1) (the inputs of bench/bench_sinkhorn.py: scores ~ N(0, 0.5^2), ~10% padding),
median wall ms per call (CUDA synchronised around each call) for the forward (no grad) and forward+backward,
peak extra MiB, and the largest |warp - torch| of the fwd output over valid entries (a wrong variant shows
up here, not only in tests/test_sinkhorn.py::test_cuda_parity). Prints a Markdown table; the fastest family
per column is starred. Targets at B=128, 257 x 257: fwd <= torch / 10, fwd+bwd <= torch / 5.
"""
from __future__ import annotations

import argparse
import statistics
import time

import torch

from bench.bench_sinkhorn import inputs
from bench.harness import peak_memory_mb
from miretr_fast import ops
from miretr_fast.bindings import sinkhorn as bind


def _time(fn, reps: int) -> float:
    fn()
    torch.cuda.synchronize()
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        torch.cuda.synchronize()
        ts.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(ts)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--b", type=int, default=128)
    ap.add_argument("--iters", type=int, default=100)
    ap.add_argument("--sizes", default="64,128,256")
    ap.add_argument("--reps", type=int, default=20)
    ap.add_argument("--families", default=",".join(["torch", "auto", *bind.FAMILIES]))
    args = ap.parse_args()
    fams = args.families.split(",")
    sizes = [int(s) for s in args.sizes.split(",")]
    rows = {f: {} for f in fams}
    for s in sizes:
        sc, al, rm, cm, _ = inputs(args.b, s, "cuda", grad=False)
        _, _, _, _, weight = inputs(args.b, s, "cuda", grad=True)
        ref = ops.log_sinkhorn(sc, al, args.iters, rm, cm, backend="torch")
        valid = ref > -1e4
        for fam in fams:
            backend = "torch" if fam == "torch" else "warp"
            if backend == "warp":
                bind.FAMILY = fam
            try:
                def fwd():
                    with torch.no_grad():
                        return ops.log_sinkhorn(sc, al, args.iters, rm, cm, backend=backend)

                s_req = sc.clone().requires_grad_()
                a_req = al.clone().requires_grad_()

                def fwd_bwd():
                    out = ops.log_sinkhorn(s_req, a_req, args.iters, rm, cm, backend=backend)
                    return torch.autograd.grad((out * weight * valid).sum(), [s_req, a_req])

                err = float((fwd() - ref)[valid].abs().max())
                rows[fam][s] = (_time(fwd, args.reps), _time(fwd_bwd, max(3, args.reps // 2)), peak_memory_mb(fwd_bwd, "cuda"), err)
            except Exception as exc:  # noqa: BLE001 - report and go on: one run must give the whole table
                rows[fam][s] = exc
                print(f"{fam} S={s}: {type(exc).__name__}: {exc}")
            finally:
                bind.FAMILY = "auto"
    cols = [(s, k) for s in sizes for k in (0, 1)]
    best = {}
    for s, k in cols:
        vals = [(r[s][k], f) for f, r in rows.items() if f != "torch" and isinstance(r.get(s), tuple)]
        best[(s, k)] = min(vals)[1] if vals else None
    head = "| family | " + " | ".join(f"{'fwd' if k == 0 else 'fwd+bwd'} {s + 1}" for s, k in cols)
    print(f"\nB={args.b}, {args.iters} iterations, median ms ({torch.cuda.get_device_name()})\n")
    print(head + " | peak MiB fwd+bwd " + str(sizes[-1] + 1) + " | max |err| fwd " + str(sizes[-1] + 1) + " |")
    print("|" + "---|" * (len(cols) + 3))
    for f, r in rows.items():
        cells = []
        for s, k in cols:
            v = r.get(s)
            cells.append("error" if not isinstance(v, tuple) else f"{v[k]:.2f}" + ("*" if best[(s, k)] == f else ""))
        last = r.get(sizes[-1])
        tail = (f"{last[2]:.0f} | {last[3]:.1e}" if isinstance(last, tuple) else "- | -")
        print(f"| {f} | " + " | ".join(cells) + f" | {tail} |")


if __name__ == "__main__":
    main()
