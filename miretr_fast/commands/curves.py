"""``miretr-fast curves METRICS.jsonl [--out curves.png] [--title TITLE]``: a training run's loss terms,
epoch losses and validation MR/MP/MF as a PNG (see :mod:`miretr_fast.train.curves`)."""
from __future__ import annotations

import argparse
from pathlib import Path


def register(sub) -> None:
    p = sub.add_parser("curves", help="plot a training run's metrics.jsonl (loss terms, val loss, MR/MP/MF) as PNG")
    p.add_argument("metrics", metavar="METRICS.jsonl", help="metrics.jsonl written by miretr-fast train")
    p.add_argument("--out", default="curves.png", help="PNG output (default curves.png)")
    p.add_argument("--title", default=None, help="title on top of the picture (default: the metrics file name)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from miretr_fast.train.curves import load_metrics, render_curves

    records = load_metrics(args.metrics)
    title = Path(args.metrics).name if args.title is None else args.title
    render_curves(records, args.out, title=title)
    kinds = [r.get("kind") for r in records]
    print(f"wrote {args.out} ({kinds.count('train')} train and {kinds.count('epoch')} epoch records "
          f"of {args.metrics})")
    return 0
