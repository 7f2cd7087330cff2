"""One MIRETR training step (forward, losses, backward, Adam update) on a bin scene: torch reference vs Warp.

The scene (train split, seed 0) and its collated batch (pyramid + ground truth, built with the Warp backend)
are made once outside the timed call; the step itself runs every op of the model through the backend under
test (KPConv, pooling/upsampling, masked local attention, geodesic distances, Sinkhorn). Randomly
initialised weights with a fixed seed: step cost does not depend on them. ``config`` = bin (the shipped
config) or tiny under MIRETR_BENCH_QUICK=1. Peak memory is the step's growth over the model + batch.
"""
from __future__ import annotations

import functools

import pytest
import torch

import miretr_fast
from bench.harness import DEVICES, QUICK, measure

CONFIG = "tiny" if QUICK else "bin"


@functools.lru_cache(maxsize=None)
def _batch(device: str):
    from miretr_fast.data.collate import collate
    from miretr_fast.data.dataset import make_scene, scene_to_item

    scene = make_scene("bin", "train", 0, device=device)
    with miretr_fast.use_backend("warp"):
        return collate([scene_to_item(scene)], device=device), len(scene.points)


def _trainer_parts(device: str):
    from miretr_fast.model import MIRETR, get_config
    from miretr_fast.model.losses import MIRETRLoss

    cfg = get_config(CONFIG)
    torch.manual_seed(0)
    model = MIRETR(cfg).to(device).train()
    return model, MIRETRLoss(cfg.loss), torch.optim.Adam(model.parameters(), lr=1e-4)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("backend", ["torch", "warp"])
def test_train_step(benchmark, backend, device):
    if device == "cpu" and not QUICK:
        pytest.skip("a full-size training step on the CPU takes minutes (MIRETR_BENCH_QUICK=1 runs config tiny)")
    batch, n_scene = _batch(device)
    model, loss_fn, opt = _trainer_parts(device)

    def step():
        with miretr_fast.use_backend(backend):
            terms = loss_fn(model(batch, generator=torch.Generator().manual_seed(0)))
        opt.zero_grad(set_to_none=True)
        terms["loss"].backward()
        opt.step()
        return terms["loss"].detach()

    measure(benchmark, step, op="training step (fwd+bwd+Adam)",
            case=f"bin scene {n_scene:,} points, config {CONFIG}", backend=backend, device=device, rounds=5)
