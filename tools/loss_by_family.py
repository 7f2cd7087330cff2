"""Loss terms of a training checkpoint per part family on bin train scenes (symmetric parts vs the others), CPU.

    python tools/loss_by_family.py CHECKPOINT [--scenes 24] [--base-seed 10000]

One line per scene (family, symmetry, the loss terms), then the mean terms of each family.
"""
from __future__ import annotations

import argparse
import collections
import time

import torch

import miretr_fast
from miretr_fast.data.collate import collate
from miretr_fast.data.dataset import make_scene, scene_to_item
from miretr_fast.model import get_config
from miretr_fast.train import Trainer


def _rounded(terms: dict) -> dict:
    return {k: round(v, 3) for k, v in terms.items()}


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("checkpoint", help="a miretr-fast train checkpoint of the bin config")
    p.add_argument("--scenes", type=int, default=24)
    p.add_argument("--base-seed", type=int, default=10_000, help="first bin train scene seed")
    args = p.parse_args(argv)
    trainer = Trainer(get_config("bin"), [], device="cpu", backend="warp", progress=False)
    trainer.load_checkpoint(args.checkpoint)
    trainer.net.eval()
    per_family = collections.defaultdict(list)
    symmetric = {}
    start = time.time()
    for seed in range(args.base_seed, args.base_seed + args.scenes):
        scene = make_scene("bin", "train", seed)
        with miretr_fast.use_backend("warp"), torch.no_grad():
            terms = trainer.loss_fn(trainer.net(collate([scene_to_item(scene)])))
        terms = {k: float(v) for k, v in terms.items()}
        per_family[scene.family].append(terms)
        symmetric[scene.family] = bool(scene.symmetric)
        print(seed, scene.family, symmetric[scene.family], _rounded(terms), f"{time.time() - start:.0f}s", flush=True)
    for family, rows in per_family.items():
        mean = {k: sum(r[k] for r in rows) / len(rows) for k in rows[0]}
        print("MEAN", family, "symmetric" if symmetric[family] else "plain", len(rows), _rounded(mean))


if __name__ == "__main__":
    main()
