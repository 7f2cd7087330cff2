"""Pose kernels: inlier counting of C poses over 4,096 shared correspondences (with the mask), the ADD / ADD-S
matrix of 256 poses, and refinement x5 of C candidates of 30-256 correspondences; torch reference vs Warp.

Beside inlier counting and ADD, ``extra_info["bandwidth_bound_ms"]`` is the time the bytes that must move
(inputs read once, outputs written once) take at H100 HBM3 bandwidth (3.35 TB/s), and
``extra_info["roofline_bound_ms"]`` = max(bytes / 3.35 TB/s, flops / 67 TFLOP/s fp32) also counts the arithmetic
(for ADD / ADD-S the C^2 P (P) point evaluations dominate). On CUDA the previous Warp kernels run as
"warp-legacy" beside the new ones (and the 4-poses-per-thread inlier counting as "warp-x4", the streamed one
(``kernels.inliers_streamed``) as "warp-stream", the split ADD
with one pose pair per thread as "warp-x1"), and
``extra_info["device_ms"]`` is the GPU time per call (profiler kernel durations, no host reads): the number to
set beside the bounds, while the median latency also pays Python, launch and the one validation read.
"""

import os

import pytest
import torch
from scipy.spatial.transform import Rotation

from bench.bench_procrustes import HBM_BYTES_PER_S, SIZES, backend_call, candidates, roofline_ms
from bench.harness import device_params, measure, switches
from miretr_fast import ops

SHARED = 4096
MODEL_POINTS = 2048
ADD_S_POINTS = 512


def poses(c: int, device: str, dtype=torch.float32):
    rot = torch.tensor(Rotation.random(c, random_state=c).as_matrix(), dtype=dtype)
    trans = torch.randn(c, 3, generator=torch.Generator().manual_seed(c), dtype=dtype)
    return rot.to(device), trans.to(device)


def _bound_ms(nbytes: int) -> float:
    return nbytes / HBM_BYTES_PER_S * 1e3


def _backends(device):
    return ("torch", "warp", "warp-legacy") if device == "cuda" else ("torch", "warp")


def _inlier_backends(device):
    # the default (from 10k poses on CUDA the staged kernel, kernels.inliers_staged, since run 22; its tally of
    # the lanes' counts since run 30) beside the staged kernel's warp reduction per pose (runs 22-28:
    # "warp-staged-redux") and the default before it (the one-quad streamed kernel with its read-ahead,
    # "warp-stream1"), and on CUDA the labels of MIRETR_BENCH_EXTRA (comma-separated); the tensor-core
    # kernels ("warp-mma*", run 17), the other streamed variants, "warp-wide", "warp-x4" and "warp-legacy" lost
    # at every size of runs 12-27 and are left out (their labels still work)
    extra = tuple(label for label in os.environ.get("MIRETR_BENCH_EXTRA", "").split(",") if label)
    cuda = ("torch", "warp", "warp-staged-redux", "warp-stream1") + extra
    return cuda if device == "cuda" else ("torch", "warp")


# bench labels of kernel variants: inlier counting with 4 poses per thread ("warp-x4"), 8 ("warp-wide", from
# 50k poses) or streamed poses over correspondences held in registers at every size, two quads per thread
# ("warp-stream") or one ("warp-stream1", the default from 10k poses; "-b128": 128-thread blocks; "-direct":
# without the read-ahead of the next pose, 56 registers, 128-thread blocks; "-r48": capped at 48; "-pingpong":
# the read-ahead unrolled by two poses), and the
# split ADD with one pose pair per thread ("warp-x1") or in 128-thread blocks ("warp-add-b128"), and the one-launch
# ADD (kernels.pairwise_add: "warp-add-fused", "-b128"); inlier counting on the tensor cores
# (kernels.inliers_mma: "warp-mma", two 16-pose tiles per warp; "-m1": one; "-t4k": about 4096 warps, fewer
# chunks; "-emulated": the same layout, the MMA elements computed from the arrays), and the tiled ADD from posed points
# (kernels.add_tiled: "warp-add-tiled", about 528 blocks; "-t1k": 1056; "-t264": 264; "-tri": the upper-triangle
# partial sums and the mirrored mean; they lost in run 17), the staged counting kernel (kernels.inliers_staged:
# "warp-staged-b128", "-b64": blocks of 128 / 64 threads, the default since run 22 is "-b128"; "-redux": a warp
# reduction per pose instead of the tally, the default of runs 22-28; the A/B builds
# of runs 23-27 are gone, their numbers are in RESULTS.md) and
# the quadratic-form ADD ("warp-add-quad"; its other builds lost in runs 20-24 and are gone, their labels with
# them), the rotation-axis form, kernels.add_axis, the default since run 24: "warp-add-axis", "-b128", "-b512";
# the split kernels, CUDA's path before: "warp-add-split"); "warp-x1" and
# "warp-add-b128" lost in runs 15-16 and are left out (their labels still work)
VARIANTS = {"warp-x4": {"WIDE": False, "STREAMED": False},
            "warp-stream": {"STREAMED": True, "STREAM_QUADS": 2, "STREAM_READ_AHEAD": True},
            "warp-stream1": {"STREAMED": True, "STREAM_QUADS": 1, "STREAM_READ_AHEAD": True},
            "warp-stream1-b128": {"STREAMED": True, "STREAM_QUADS": 1, "STREAM_READ_AHEAD": True, "STREAM_LANES": 128},
            "warp-stream1-direct": {"STREAMED": True, "STREAM_QUADS": 1, "STREAM_READ_AHEAD": False,
                                    "STREAM_LANES": 128},
            "warp-stream1-pingpong": {"STREAMED": True, "STREAM_QUADS": 1, "STREAM_READ_AHEAD": "pingpong"},
            "warp-stream1-r48": {"STREAMED": True, "STREAM_QUADS": 1, "STREAM_READ_AHEAD": False,
                                 "STREAM_LANES": 128, "STREAM_MAX_REGISTERS": 48},
            "warp-wide": {"STREAMED": False},
            "warp-mma": {"MMA": True}, "warp-mma-m1": {"MMA": True, "MMA_M_TILES": 1},
            "warp-mma-t4k": {"MMA": True, "MMA_TARGET_WARPS": 4096},
            "warp-mma-emulated": {"MMA": True, "MMA_EMULATE": True},
            "warp-x1": {"ADD_QUAD": False, "ADD_PAIRS_PER_THREAD": 1},
            "warp-add-b128": {"ADD_QUAD": False, "ADD_BLOCK_DIM": 128},
            "warp-add-fused": {"ADD_QUAD": False, "ADD_FUSED": True},
            "warp-add-fused-b128": {"ADD_QUAD": False, "ADD_FUSED": True, "ADD_BLOCK_DIM": 128},
            "warp-add-tiled": {"ADD_QUAD": False, "ADD_TILED": True},
            "warp-add-tiled-t1k": {"ADD_QUAD": False, "ADD_TILED": True, "ADD_TILED_TARGET_BLOCKS": 1056},
            "warp-add-tiled-t264": {"ADD_QUAD": False, "ADD_TILED": True, "ADD_TILED_TARGET_BLOCKS": 264},
            "warp-add-tiled-tri": {"ADD_QUAD": False, "ADD_TILED": True, "ADD_TILED_FULL": False},
            "warp-staged-b128": {"STREAMED": True, "STREAM_QUADS": 1, "STREAM_READ_AHEAD": "staged",
                                 "STAGED_LANES": 128},
            "warp-staged-b64": {"STREAMED": True, "STREAM_QUADS": 1, "STREAM_READ_AHEAD": "staged",
                                "STAGED_LANES": 64},
            "warp-staged-redux": {"STREAMED": True, "STREAM_QUADS": 1, "STREAM_READ_AHEAD": "staged",
                                  "STAGED_TALLY": False},
            "warp-add-quad": {"ADD_QUAD": True, "ADD_AXIS": False},
            "warp-add-axis": {"ADD_QUAD": True, "ADD_AXIS": True},
            "warp-add-axis-b128": {"ADD_QUAD": True, "ADD_AXIS": True, "ADD_BLOCK_DIM": 128},
            "warp-add-axis-b512": {"ADD_QUAD": True, "ADD_AXIS": True, "ADD_BLOCK_DIM": 512},
            "warp-add-split": {"ADD_QUAD": False}}


def _variant_call(backend, fn):
    if backend in VARIANTS:
        def call():
            with switches("miretr_fast.bindings.poses", VARIANTS[backend]):
                return fn("warp")
        return call
    return backend_call(backend, fn)


def _params(sizes):
    return [(b, c, d) for c in sizes for d in device_params(cpu_ok=c <= 10_000) for b in _backends(d)]


@pytest.mark.parametrize("backend,c,device", [(b, c, d) for c in SIZES for d in device_params(cpu_ok=c <= 10_000)
                                              for b in _inlier_backends(d)])
def test_count_inliers(benchmark, backend, c, device):
    rot, trans = poses(c, device)
    g = torch.Generator().manual_seed(1)
    src = torch.randn(SHARED, 3, generator=g).to(device)
    ref = (src + 0.05 * torch.randn(SHARED, 3, generator=g).to(device))
    nbytes = c * (9 + 3) * 4 + 2 * SHARED * 12 + c * 8 + c * SHARED  # poses, correspondences, counts, bool mask
    flops = c * SHARED * 27  # R x (9 mul + 6 add) + t - y (6), squared norm (3 mul + 2 add), compare
    measure(benchmark, _variant_call(backend, lambda b: ops.count_inliers(rot, trans, src, ref, 0.1, return_mask=True,
                                                                          backend=b)),
            op="count_inliers (+mask)", case=f"C={c:,} P={SHARED:,}", backend=backend, device=device,
            bandwidth_bound_ms=_bound_ms(nbytes), roofline_bound_ms=roofline_ms(nbytes, flops), device_time=True)


def _add_params():
    # ADD-S is O(C^2 P^2): CUDA only (on CPU it would take minutes per call)
    return [(b, d, s) for s in (False, True) for d in device_params(cpu_ok=not s)
            for b in _backends(d) + (("warp-add-split", "warp-add-quad", "warp-add-axis-b512")
                                     if d == "cuda" and not s else ())]


@pytest.mark.parametrize("backend,device,symmetric", _add_params())
def test_pairwise_add(benchmark, backend, device, symmetric):
    c, p = 256, ADD_S_POINTS if symmetric else MODEL_POINTS
    rot, trans = poses(c, device)
    pts = torch.randn(p, 3, generator=torch.Generator().manual_seed(2)).to(device)
    nbytes = c * (9 + 3) * 4 + p * 12 + c * c * 4
    # ADD: per pair and point |dR p + dt|: dR p 15 flops (9 mul, 6 add), + dt 3, squared norm 5, the running
    # sum 1 (the sqrt runs on the SFU pipe, whose bound is lower), over the c (c - 1) / 2 distinct pairs (ADD
    # is symmetric with a zero diagonal, so that is all the work there is; the count was 20 until run 15);
    # ADD-S (not symmetric): per ordered pair, point and model point a squared distance + min (~9), plus the
    # P transforms per pair (~20)
    flops = c * (c - 1) // 2 * p * 24 if not symmetric else c * c * (p * p * 9 + p * 20)
    measure(benchmark, _variant_call(backend, lambda b: ops.pairwise_add(rot, trans, pts, symmetric=symmetric,
                                                                         backend=b)),
            op="pairwise_add (ADD-S)" if symmetric else "pairwise_add (ADD)", case=f"C=256 P={p:,}",
            backend=backend, device=device, bandwidth_bound_ms=_bound_ms(nbytes),
            roofline_bound_ms=roofline_ms(nbytes, flops), device_time=True)


@pytest.mark.parametrize("backend,c,device", _params(SIZES))
def test_refine_poses(benchmark, backend, c, device):
    src, ref, w, lengths = candidates(c, device)
    rot0, t0 = ops.weighted_procrustes(src, ref, w, lengths, backend="warp" if device == "cuda" else "torch")
    nbytes = src.shape[0] * 28
    flops = 5 * (src.shape[0] * 60 + c * 2000) + src.shape[0] * 24  # 5 x (inlier test + moments, SVD), final count
    measure(benchmark, backend_call(backend, lambda b: ops.refine_poses(rot0, t0, src, ref, w, lengths, 0.05, 5,
                                                                         backend=b)),
            op="refine_poses x5", case=f"C={c:,}", backend=backend, device=device,
            bandwidth_bound_ms=_bound_ms(nbytes), roofline_bound_ms=roofline_ms(nbytes, flops))
