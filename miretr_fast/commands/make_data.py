"""``miretr-fast make-data``: write synthetic multi-instance scenes as .npz files (and a picture)."""
from __future__ import annotations

import argparse
import sys
import time


def register(sub) -> None:
    p = sub.add_parser("make-data", help="generate synthetic scenes (complete or bin protocol) as .npz files")
    p.add_argument("--protocol", choices=["bin", "complete"], required=True)
    p.add_argument("--split", choices=["train", "val", "test"], required=True)
    p.add_argument("--num", type=int, required=True, help="number of scenes")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--seed", type=int, default=0, help="seed of the first scene (scene i uses seed + i)")
    p.add_argument("--device", choices=["cpu", "cuda"], default="cpu", help="where bins are ray-cast")
    p.add_argument("--png", action="store_true", help="also write a picture of the first scene")
    p.set_defaults(func=run)


def _bar(done: int, total: int, start: float) -> str:
    width = 30
    fill = int(width * done / max(total, 1))
    rate = done / max(time.perf_counter() - start, 1e-9)
    return f"\r[{'#' * fill}{'.' * (width - fill)}] {done}/{total}  {rate:.2f} scenes/s"


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from miretr_fast.data.dataset import make_scene
    from miretr_fast.data.render_png import save_scene_png

    if args.num < 1:
        raise ValueError(f"--num must be >= 1, got {args.num}")
    if args.seed < 0:
        raise ValueError(f"--seed must be >= 0, got {args.seed}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    for i in range(args.num):
        seed = args.seed + i
        scene = make_scene(args.protocol, args.split, seed, device=args.device)
        scene.save(out / f"{args.protocol}_{args.split}_{seed:06d}.npz")
        if i == 0 and args.png:
            save_scene_png(scene, out / f"{args.protocol}_{args.split}_{seed:06d}.png")
        print(_bar(i + 1, args.num, start), end="", file=sys.stderr, flush=True)
    print(file=sys.stderr)
    print(f"wrote {args.num} {args.protocol} scenes to {out} in {time.perf_counter() - start:.1f} s")
    return 0
