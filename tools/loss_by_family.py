"""Loss terms of a training checkpoint per part family on bin train scenes (symmetric vs not), CPU.

    python tools/loss_by_family.py CHECKPOINT NUM_SCENES
"""
import collections
import sys
import time

import torch
import miretr_fast
from miretr_fast.data.dataset import make_scene, scene_to_item
from miretr_fast.data.collate import collate
from miretr_fast.data.parts import FAMILIES
from miretr_fast.model import get_config
from miretr_fast.train import Trainer

ckpt = sys.argv[1]; n = int(sys.argv[2])
cfg = get_config("bin")
tr = Trainer(cfg, [], device="cpu", backend="warp", progress=False)
tr.load_checkpoint(ckpt)
tr.net.eval()
per = collections.defaultdict(list)
t0 = time.time()
for seed in range(n):
    scene = make_scene("bin", "train", 10_000 + seed)
    fam = scene.family
    with miretr_fast.use_backend("warp"):
        batch = collate([scene_to_item(scene)])
    with torch.no_grad():
        terms = tr._forward(batch)
    per[fam].append({k: float(v) for k, v in terms.items()})
    print(seed, fam, FAMILIES.get(fam, (None, None))[1], {k: round(float(v), 3) for k, v in terms.items()}, f"{time.time()-t0:.0f}s", flush=True)
for fam, rows in per.items():
    print("MEAN", fam, "symmetric" if FAMILIES[fam][1] else "plain", len(rows), {k: round(sum(r[k] for r in rows) / len(rows), 3) for k in rows[0]})
