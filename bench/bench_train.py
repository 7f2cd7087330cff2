"""One MIRETR training step (forward, losses, backward, Adam update) on a bin scene: torch reference vs Warp.

The scene (train split, seed 0) and its collated batch (pyramid + ground truth, built with the Warp backend)
are made once outside the timed call; the step is :meth:`miretr_fast.train.Trainer.train_step` (gradient
clipping and the loss read-back included), which runs every op of the model through the backend under test
(KPConv, pooling/upsampling, masked local attention, geodesic distances, Sinkhorn). Randomly initialised
weights with the config's seed: step cost does not depend on them. ``config`` = bin (the shipped
config) or tiny under MIRETR_BENCH_QUICK=1. Peak memory is the step's growth over the model + batch.
"""
from __future__ import annotations

import functools

import pytest

import miretr_fast
from bench.harness import DEVICES, QUICK, measure, warp_kernels_on_cpu

CONFIG = "tiny" if QUICK else "bin"


@functools.lru_cache(maxsize=None)
def _batch(device: str):
    from miretr_fast.data.collate import collate
    from miretr_fast.data.dataset import make_scene, scene_to_item

    scene = make_scene("bin", "train", 0, device=device)
    with miretr_fast.use_backend("warp"):
        return collate([scene_to_item(scene)], device=device), len(scene.points)


def _params():
    """(backend, device) cases; ``warp+bf16`` (the trainer's ``--amp``, bf16 autocast of the dense layers) is
    CUDA-only, as are ``torch+compile`` and ``warp+compile`` (the trainer's ``--compile``: the transformer's
    layers through ``torch.compile``, inductor; compiled in warm-up steps before the timing) and ``torch+graphs``
    / ``warp+graphs`` (``--compile --compile-mode reduce-overhead --compile-pad 64``: the same, replayed as CUDA
    graphs, the superpoint counts padded to multiples of 64), ``warp+backbone-graphs`` (``--graph-backbone``: the
    backbone's forward and backward replayed as CUDA graphs over bucketed padded pyramids), ``torch+eager-graphs`` /
    ``warp+eager-graphs`` (``--graph-backbone --graph-transformer``: the backbone and the transformer's eager
    layers replayed as CUDA graphs, no compiler; the session-25 cases ``*+graphs+backbone``, inductor's graph
    trees beside the backbone's, are gone: the trainer refuses that pair since run 44); ``warp-kernels``
    (CPU only) is the warp backend with its Warp kernels instead of the BLAS CPU paths of Sinkhorn and KPConv
    (``bindings.sinkhorn.CPU_SCALED``, ``bindings.kpconv.CPU_BLAS``);
    ``warp-gn-kernels`` (CUDA) runs ops.group_norm's Warp kernels for the differentiated calls instead of its
    torch reference (``bindings.group_norm.KERNELS = None``)."""
    compiled_or_graphed = ("torch+compile", "warp+compile", "torch+graphs", "warp+graphs", "warp+backbone-graphs",
                           "torch+eager-graphs", "warp+eager-graphs")
    extra = {"cuda": ("warp+bf16", "warp-gn-kernels") + compiled_or_graphed, "cpu": ("warp-kernels",)}
    cases = [(b, d) for d in DEVICES for b in ("torch", "warp") + extra.get(d, ())]
    # the torch reference's full-size step takes ~50 s on a 2-core CPU, too long for this suite; under
    # MIRETR_BENCH_QUICK=1 (config tiny) it runs
    return [(b, d) for b, d in cases if QUICK or (b, d) != ("torch", "cpu")]


@pytest.mark.parametrize("backend,device", _params())
def test_train_step(benchmark, backend, device, monkeypatch):
    from miretr_fast.model import get_config
    from miretr_fast.train import Trainer

    if backend == "warp-gn-kernels":
        from miretr_fast.bindings import group_norm

        monkeypatch.setattr(group_norm, "KERNELS", None)
    batch, n_scene = _batch(device)
    cfg = get_config(CONFIG)
    cfg.train.amp = backend == "warp+bf16"
    cfg.train.compile = "+compile" in backend or "+graphs" in backend
    if "+graphs" in backend:
        cfg.train.compile_mode, cfg.train.compile_pad = "reduce-overhead", 64
    cfg.train.graph_backbone = "backbone-graphs" in backend or "eager-graphs" in backend
    cfg.train.graph_transformer = "eager-graphs" in backend
    trainer = Trainer(cfg, [], device=device, backend="warp" if backend.startswith("warp") else "torch",
                      progress=False)
    if cfg.train.compile or cfg.train.graph_backbone:  # compiling / recording outside measure's warm-up and timing
        for _ in range(2):
            trainer.train_step(batch)
    with warp_kernels_on_cpu(backend == "warp-kernels"):
        measure(benchmark, lambda: trainer.train_step(batch), op="training step (fwd+bwd+Adam)",
                case=f"bin scene {n_scene:,} points, config {CONFIG}", backend=backend, device=device,
                rounds=2 if device == "cpu" and not QUICK else 5)
