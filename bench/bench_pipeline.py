"""End-to-end MIRETR registration of a bin scene, stage by stage: pyramid, backbone, transformer (rest of the
forward), candidates, OT (scores + Sinkhorn + mutual top-k), selection; torch reference vs Warp, CPU and CUDA,
with peak memory. Plus the whole ``register`` call.

pytest-benchmark cases (``pytest bench/bench_pipeline.py --benchmark-json bench.json``), one per stage and
backend: each stage runs on inputs that the previous stages produced once (with warp), so only that stage is
timed. ``python -m bench.bench_pipeline [--device cuda] [--config bin]`` prints the per-stage table of one
``register`` call per backend instead (the numbers for bench/RESULTS.md; they name the device).

The model carries the shipped weights of the config (``miretr_fast/weights/bin.pt`` since session 16; runs
up to 17 timed a randomly initialised model, and the bin pipeline defaults then had N_c 128 instead of 256): the
stage costs do not depend on the weights, except the selection's, which depends on how many candidates
survive.
"""
from __future__ import annotations

import contextlib
import functools
import importlib

import pytest
import torch

import miretr_fast
from bench.harness import DEVICES, QUICK, measure, switches
from miretr_fast import ops
from miretr_fast.pipeline import PipelineConfig, instance_candidates, load_model, predicted_masks
from miretr_fast.pipeline.matching import candidate_scores, optimal_transport, point_correspondences
from miretr_fast.pipeline.register import DEFAULT_NEIGHBOR_LIMITS, register, superpoint_matching_settings
from miretr_fast.pipeline.selection import select_instances

CONFIG = "tiny" if QUICK else "bin"
CASE = "bin scene (test split, seed 0, 8 instances), config " + CONFIG


@functools.lru_cache(maxsize=None)
def _scene(device: str):
    """The bin scene, ray-cast on the benchmark's device type (a CUDA-only Warp build has no CPU kernels)."""
    from miretr_fast.data.dataset import make_scene

    return make_scene("bin", "test", 0, num_instances=8, device="cuda" if device.startswith("cuda") else "cpu")


@functools.lru_cache(maxsize=None)
def _state(device: str):
    """Model, clouds, and every stage's inputs, computed once with warp."""
    s = _scene(device)
    model, _ = load_model(CONFIG, device=device, warn=False)
    cfg = PipelineConfig.for_model(model.config)
    ref = torch.from_numpy(s.points).to(device)
    src = torch.from_numpy(s.model_points).to(device)
    pts, lens = torch.cat([ref, src]), torch.tensor([len(ref), len(src)], device=device)
    v = model.config.voxel_size
    pyr_fn = lambda: ops.precompute_pyramid(pts, lens, 4, v, 2.5 * v, list(DEFAULT_NEIGHBOR_LIMITS))  # noqa: E731
    with miretr_fast.use_backend("warp"), torch.no_grad():
        pyr = pyr_fn()
        feats0 = pyr.points[0].new_ones((pyr.points[0].shape[0], 1))
        out = model({"pyramid": pyr, "matching": superpoint_matching_settings(cfg, model.config)})
        masks = predicted_masks(out, cfg.mask_threshold)
        cand = instance_candidates(out, out["corr_ref"], out["corr_src"], masks,
                                   model.config.matching.max_candidate_points, cfg.seed)
        scores = candidate_scores(out["ref_feats"], out["src_feats"], cand)
        la = optimal_transport(model.optimal_transport, scores, cand)
        corr = point_correspondences(la, cand, out["ref_points"], out["src_points"], cfg.topk, cfg.confidence)
    return dict(model=model, cfg=cfg, pyr_fn=pyr_fn, pyr=pyr, feats0=feats0, out=out, masks=masks, cand=cand,
                corr=corr, src=src, ref=ref, diameter=float(s.diameter))


def _stage_fn(stage: str, st: dict):
    m, cfg, out = st["model"], st["cfg"], st["out"]
    if stage == "pyramid":
        return st["pyr_fn"]
    if stage == "backbone":
        return lambda: m.backbone(st["feats0"], m_pyr(st["pyr"]))
    if stage == "forward":  # backbone + transformer (and the pipeline's superpoint matching)
        return lambda: m({"pyramid": st["pyr"], "matching": superpoint_matching_settings(cfg, m.config)})
    if stage == "candidates":
        return lambda: instance_candidates(out, out["corr_ref"], out["corr_src"], st["masks"],
                                           m.config.matching.max_candidate_points, cfg.seed)
    if stage == "ot":
        def ot():
            sc = candidate_scores(out["ref_feats"], out["src_feats"], st["cand"])
            la = optimal_transport(m.optimal_transport, sc, st["cand"])
            return point_correspondences(la, st["cand"], out["ref_points"], out["src_points"], cfg.topk,
                                         cfg.confidence)
        return ot
    if stage == "selection":
        c = st["corr"]
        keys = c.ref_index * out["src_points"].shape[0] + c.src_index
        return lambda: select_instances(c.src, c.ref, c.scores, c.lengths, out["src_points"], out["ref_points"],
                                        st["diameter"], cfg, keys=keys)
    if stage == "register":
        return lambda: register(m, st["src"], st["ref"], cfg, backend=None, voxelize=False,
                                diameter=st["diameter"])
    raise ValueError(stage)


def m_pyr(pyr):
    from miretr_fast.model.miretr import pyramid_fields

    return pyramid_fields({"pyramid": pyr})


STAGES = ["pyramid", "backbone", "forward", "candidates", "ot", "selection", "register"]
STAGE_COLUMNS = ("pyramid", "backbone", "transformer", "candidates", "ot", "selection")


#: code variants (same math), timed on CUDA beside the defaults where they matter, as (module, switch, value,
#: backends, stages): ``-gn-channels`` computes the GroupNorm statistics per channel
#: (miretr_fast.reference.group_norm.STATS); ``-gn-kernels`` runs ops.group_norm's Warp kernels (statistics,
#: fused normalise + LeakyReLU); ``-no-grad``: ``register`` under torch.no_grad instead of torch.inference_mode
#: (the default since session 17); ``-mutual-kernels``: ops.mutual_topk's Warp kernels on CUDA
#: (miretr_fast.bindings.matching.KERNEL_DEVICES, CUDA only by default since run 23).
MODEL_STAGES = ("backbone", "forward")  # run 17 timed the GroupNorm variants in register too: no gain
VARIANTS = {"gn-channels": ("miretr_fast.reference.group_norm", "STATS", "channels", ("torch", "warp"), MODEL_STAGES),
            "gn-kernels": ("miretr_fast.bindings.group_norm", "KERNELS", True, ("warp",), MODEL_STAGES),
            "no-grad": ("miretr_fast.pipeline.register", "INFERENCE_MODE", False, ("torch", "warp"), ("register",)),
            "mutual-kernels": ("miretr_fast.bindings.matching", "KERNEL_DEVICES", {"cpu", "cuda"}, ("warp",),
                               ("ot", "register"))}


def _params():
    """(stage, backend, device): the defaults everywhere; the model-code variants on CUDA, for the model's
    stages."""
    out = []
    for device in DEVICES:
        for stage in STAGES:
            backends = ["torch", "warp"]
            if device != "cpu":
                backends += [f"{b}-{v}" for v, spec in VARIANTS.items() for b in spec[3] if stage in spec[4]]
            out += [pytest.param(stage, b, device, id=f"{stage}-{b}-{device}") for b in backends]
    return out


@pytest.mark.parametrize("stage,backend,device", _params())
def test_pipeline_stage(benchmark, stage, backend, device, monkeypatch):
    base, _, variant = backend.partition("-")
    if variant:
        module, switch, value, _, _ = VARIANTS[variant]
        monkeypatch.setattr(importlib.import_module(module), switch, value)
    if device == "cpu" and base == "torch" and stage in ("pyramid", "register"):
        pytest.skip("the CPU brute-force torch pyramid of a 22k-point scene takes minutes")
    if device == "cpu" and not QUICK and stage in ("forward", "register", "ot"):
        pytest.skip("minutes per round on the CPU at the bin config: run with MIRETR_BENCH_QUICK=1 or on CUDA")
    st = _state(device)
    fn = _stage_fn(stage, st)

    def run():
        with miretr_fast.use_backend(base), torch.no_grad():
            return fn()

    measure(benchmark, run, op="pipeline", case=f"{stage}: {CASE}", backend=backend, device=device,
            rounds=3 if device == "cpu" else None)


@contextlib.contextmanager
def _variant(backend: str):
    """The base backend of a label (``warp-no-grad`` -> ``warp``) with its :data:`VARIANTS` switch set."""
    base, _, variant = backend.partition("-")
    if not variant:
        yield base
        return
    module, switch, value, _, _ = VARIANTS[variant]
    with switches(module, {switch: value}):
        yield base


def main(argv=None) -> int:
    """Per-stage table of ``register`` per backend, the backends interleaved round by round (a drifting host
    or GPU clock then shifts every backend alike): median stage times (``time_stages=True``), the median wall
    time of those timed calls and of default calls (no per-stage synchronisation), and the ratio of the
    first backend's default wall time to each one's."""
    import argparse
    import statistics
    import time

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--device", default="cuda" if "cuda" in DEVICES else "cpu")
    p.add_argument("--config", default="bin")
    p.add_argument("--backends", default="torch,warp", help="labels: torch, warp, or a VARIANTS label "
                                                           "such as warp-no-grad")
    p.add_argument("--repeats", type=int, default=3, help="rounds (each runs every backend once)")
    args = p.parse_args(argv)
    global CONFIG
    CONFIG = args.config
    s = _scene(args.device)
    model, _ = load_model(args.config, device=args.device, warn=False)
    cfg = PipelineConfig.for_model(model.config)
    ref = torch.from_numpy(s.points).to(args.device)
    src = torch.from_numpy(s.model_points).to(args.device)
    cuda = args.device.startswith("cuda")
    sync = torch.cuda.synchronize if cuda else (lambda: None)
    name = torch.cuda.get_device_name() if cuda else "CPU"
    labels = args.backends.split(",")
    walls = {(b, timed): [] for b in labels for timed in (False, True)}
    stages = {b: [] for b in labels}
    peaks = {}
    for rnd in range(max(1, args.repeats) + 1):  # round 0 warms up (kernel compilation, allocator)
        for be in labels:
            for timed in (False, True):  # the default call, then with per-stage timing (a sync per stage)
                with _variant(be) as base:
                    sync()
                    if cuda:
                        torch.cuda.reset_peak_memory_stats()
                    t = time.perf_counter()
                    r = register(model, src, ref, cfg, device=args.device, backend=base, voxelize=False,
                                 diameter=float(s.diameter), time_stages=timed)
                    sync()
                    wall = time.perf_counter() - t
                if rnd:
                    walls[be, timed].append(wall)
                    if timed:
                        stages[be].append(r.timings)
                    else:
                        peaks[be] = torch.cuda.max_memory_allocated() / 2**20 if cuda else float("nan")
    case = f"bin scene (test split, seed 0, 8 instances), config {args.config}"
    print(f"| {case} on {name}, median of {args.repeats} interleaved rounds | " + " | ".join(
        list(STAGE_COLUMNS) + ["wall, stages timed", "wall", f"vs {labels[0]}", "peak MiB"]) + " |")
    print("|---" * (len(STAGE_COLUMNS) + 5) + "|")
    ref_wall = statistics.median(walls[labels[0], False])
    for be in labels:
        med = {k: statistics.median(t[k] for t in stages[be]) for k in STAGE_COLUMNS}
        wall = statistics.median(walls[be, False])
        print(f"| {be} | " + " | ".join(f"{med[k] * 1000:.1f} ms" for k in STAGE_COLUMNS)
              + f" | {statistics.median(walls[be, True]) * 1000:.1f} ms | {wall * 1000:.1f} ms"
              + f" | {ref_wall / wall:.2f}x | {peaks[be]:.0f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
