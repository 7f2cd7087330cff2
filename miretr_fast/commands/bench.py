"""``miretr-fast bench [--quick]``: every op, torch reference vs Warp, side by side (see :mod:`miretr_fast.quickbench`)."""
from __future__ import annotations

import argparse


def register(sub) -> None:
    p = sub.add_parser("bench", help="time every op, torch reference vs Warp, side by side")
    p.add_argument("--quick", action="store_true", help="small sizes only (seconds)")
    p.add_argument("--device", default=None, choices=["cpu", "cuda"], help="default: all available")
    p.add_argument("--op", action="append", default=None, help="only this op (repeatable)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from miretr_fast.quickbench import run as run_bench

    return run_bench(quick=args.quick, device=args.device, ops=args.op)
