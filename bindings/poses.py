"""Pose kernels on Warp (inputs validated by :mod:`miretr_fast.ops.poses`); one launch per op, no host sync.

``transform_points`` is differentiable (its backward is two batched matmuls in torch); the other ops return
integer counts, masks or metrics and carry no gradient.
"""
from __future__ import annotations

import torch
import warp as wp

from miretr_fast.kernels import add_axis as kaa, add_tiled as kat, inliers_mma as km
from miretr_fast.kernels import inliers_staged as kst, inliers_streamed as ks
from miretr_fast.kernels import pairwise_add as kpa
from miretr_fast.kernels import poses as k
from . import runtime
from .runtime import scalar
from .batching import offsets as segment_offsets
from . import procrustes as _procrustes
from .procrustes import lanes_for, mat33_array, scalar_array, vec3_array

# Module switch: True runs the previous kernels (bench label "warp-legacy"); validation then happens in ops.
LEGACY = False
# ADD runs one thread per pair on the CPU (a serial loop) and split over the points on CUDA; True takes the CUDA
# path on the CPU too (tests).
SPLIT_ADD_ON_CPU = False
# Upper-triangle pairs per thread of the split pairwise ADD: 4 (pose_add_split4, the default) or 1 (pose_add_split).
ADD_PAIRS_PER_THREAD = 4
# Threads per block of the split ADD kernels on CUDA (bench label "warp-add-b128": 128, not measured yet; at
# 96 registers pose_add_split4 fits 2 blocks of 256 (16 warps) or 5 of 128 (20 warps) per SM).
ADD_BLOCK_DIM = 256
# Pairwise ADD in one launch (kernels.pairwise_add: a warp per 4 pairs, the points over its lanes, a warp
# shuffle sum; no partial sums, no mean kernel) on CUDA, and 4 upper-triangle pairs per thread on the CPU.
# None (auto): on the CPU (2-core Xeon, 256 poses x 2048 points: 278 ms in bench_poses, against ~543 ms for
# the thread-per-pair kernel over all C^2 pairs), not on CUDA until a GPU measures it (bench label "warp-add-fused"); True / False:
# on every device / never.
ADD_FUSED = None
# The one-launch ADD with each pair's squared distance expanded in the point (float32: True, the default,
# takes it on every device in place of the other pairwise ADD kernels; False never): the rotation-axis form
# below, or with ADD_AXIS False the general quadratic form (kernels.pairwise_add.pose_add_quad4, 9 FMAs per
# pair and point instead of 12 ops, each lane forming one pair's form and the warp shuffling it; bench label
# "warp-add-quad"). H200, 256 poses x 2048 points, GPU time: the quadratic form 0.0499 ms in runs 23-24
# against 0.0741 for the split kernels, CUDA's path before run 21; 2-core EPYC 99-104 ms against 286-304 for
# the 4-pair kernel. The quadratic form's other builds lost and are gone (kernels.pairwise_add.pose_add_quad4).
ADD_QUAD = True
# Pairwise ADD with each pair's squared distance in its rotation-axis form where the pair's rotations allow it
# (float32: kernels.add_axis.pose_add_axis4, 8 FMAs per pair and point on |x|^2 instead of 9 on 9 monomials; a
# warp whose four pairs are too close to identity for the form falls back to the quadratic form): True (the
# default since run 24) on every device, False never (bench label "warp-add-axis"). H200, 256 poses x 2048
# points, GPU time: 0.0481 / 0.0481 ms in runs 23-24 against 0.0499 / 0.0499 for the shuffled quadratic form;
# with each point's lengths added to the sums in the next step (the kernel's loop since run 26), 0.0448 in run
# 26 against 0.0477 without, 0.0498 for the shuffled form and 0.0576 for the unshuffled one. 2-core EPYC: 75-83
# ms against 99-104 for the shuffled form.
ADD_AXIS = True
# Pairwise ADD from posed points in 32 x 32 pose tiles (kernels.add_tiled: q_a(p) - q_b(p), 3 subtractions per
# pair and point instead of 9 FMAs), float32: True on every device, False never (bench label "warp-add-tiled";
# run 17, H200, 256 poses x 2048 points: 0.090 ms of GPU time against 0.068 for "warp-add-fused-b128", so off);
# model-point chunks for about ADD_TILED_TARGET_BLOCKS blocks of 256 threads.
ADD_TILED = False
ADD_TILED_TARGET_BLOCKS = 528
# The tiled ADD's partial sums as the (C, C) matrix (True: both (a, b) and (b, a) written, read back coalesced
# by kernels.poses.mean_columns) or the upper triangle (False: kernels.poses.mean_columns_mirrored, half its
# reads strided); bench label "warp-add-tiled-tri" for False.
ADD_TILED_FULL = True
# Threads per block on CUDA for the strided per-block loops, and correspondences per inlier-counting block.
INLIER_LANES = 256
INLIER_CHUNK = 4096
# Register-blocked counting: correspondence quads per block chunk (one chunk = all of P up to 64k points, so
# counts are plain stores; beyond that, one integer atomic per pose and chunk).
BLOCKED_LANES = 256
BLOCKED_CHUNK_QUADS = 16384
# Wide counting (8 poses per thread, the default for float32; float64 would spill): one warp per block on CUDA; a thread's mask words double as
# byte counters, so it may walk at most 255 quads of a chunk (chunk = 255 * lanes quads at most).
# On CUDA it pays only with many poses (H100 run 9, 4096 correspondences, GPU time: 0.65 vs 0.74 ms at 100k
# poses, but 0.116 vs 0.081 ms at 10k and 0.042 vs 0.011 ms at 1k, where C / 8 one-warp blocks leave the GPU
# idle), so CUDA takes it from WIDE_MIN_POSES_CUDA poses; on the CPU it is 5-10 % faster at every size.
WIDE = True
WIDE_LANES = 32
WIDE_MAX_QUADS_PER_THREAD = 255
WIDE_MIN_POSES_CUDA = 50_000
# Streamed counting (kernels.inliers_streamed: correspondences in registers, poses streamed past them), float32:
# None (auto) takes it on CUDA from STREAM_MIN_POSES_CUDA poses; True on every device and size (bench label
# "warp-stream"), False never ("warp-wide"). H100 run 14, GPU time at 100k / 10k / 1k poses x 4096: one quad
# per thread 0.405 / 0.057 / 0.024 ms, two quads 0.443 / 0.074 / 0.025, wide 0.646 / 0.079 / 0.011, 4-pose
# 0.724 / 0.079 / 0.011 (at 1k the groups are too few to fill the GPU). A group of threads holds all
# correspondences (STREAM_QUADS quads per thread: 1 holds 63 registers, 32 warps per SM; 2 amortises each
# pose's loads over 8 tests at 95 registers) and walks poses_per_group poses, chosen so that about
# STREAM_TARGET_THREADS threads run (at most STREAM_MAX_POSES per group). On the CPU a thread is its own warp.
STREAMED = None
STREAM_MIN_POSES_CUDA = 10_000
STREAM_QUADS = 1
# Load the next pose's rows during this pose's tests (one quad per thread; False: load at use, 12 fewer
# registers; "pingpong": unrolled by two poses, no per-pose register copy; "staged": kernels.inliers_staged,
# the group's poses copied into shared memory per warp and a lean per-pose loop; byte-wise masks, P % 4 != 0,
# then take the plain read-ahead kernel). "staged" is the default since run 22 (H200; its CUDA parity passed):
# runs 20-22, 100k poses x 4096, GPU time 0.335 ms against 0.397 for the read-ahead kernel, 0.050 against
# 0.056 at 10k (below STREAM_MIN_POSES_CUDA poses the wide / blocked kernels run).
STREAM_READ_AHEAD = "staged"
# Register cap of the one-quad kernel without read-ahead: None (56 registers) or 48 (spills a little); the
# built combinations: kernels.inliers_streamed.STREAMED_KERNELS.
STREAM_MAX_REGISTERS = None
# Threads per block of the staged kernel (runs 20-21, H200, 100k poses x 4096: 128 0.335 ms, 256 0.339, 64
# 0.360; at most 32 * kernels.inliers_staged.STAGE_WARPS).
STAGED_LANES = 128
# Whether the staged kernel sums a pose's lane counts per chunk of 32 poses from a shared-memory tally (a byte
# store per pose; the default since run 30) or by a warp reduction per pose (False: runs 22-28).
STAGED_TALLY = True
STREAM_LANES = 256
STREAM_TARGET_THREADS = 1 << 20
STREAM_MAX_POSES = 64
# Counting on the tensor cores (kernels.inliers_mma: the residuals as 3xTF32 MMAs), float32: None (auto)
# takes it on CUDA from MMA_MIN_POSES_CUDA poses; True on every device and size (the CPU runs the emulated
# build: the MMA elements computed from the arrays with the same TF32 split); False never. MMA_M_TILES 16-pose
# tiles per warp (2: 85 registers (ptxas sm_90), each correspondence fragment serves 32 poses; 1: 64);
# MMA_EMULATE takes the emulated build on CUDA too (isolates the MMA fragments from the rest). Enough
# correspondence chunks for about MMA_TARGET_WARPS warps (one integer atomic per pose row and chunk): at 85
# registers an H100 SM holds 5 blocks of 128 threads (20 warps), so 100k poses in one chunk (3125 warps) would
# leave a ragged second wave; 6 chunks make ~7 waves. Run 17 (H200, 100k poses x 4096): 0.788 ms of GPU time
# against 0.391 for the streamed FMA kernel (10k: 0.082 vs 0.054), so off; its CUDA tests pass.
MMA = False
MMA_MIN_POSES_CUDA = 10_000
MMA_M_TILES = 2
MMA_EMULATE = False
MMA_TARGET_WARPS = 16384
MMA_LANES = 128
DISTANCE_LANES = 64
REFINE_LANES = 32


m3, v3, a = mat33_array, vec3_array, scalar_array


class TransformPointsFunction(torch.autograd.Function):
    @staticmethod
    def forward(ctx, rot, trans, points):
        c = rot.shape[0]
        p = points.shape[-2]
        out = torch.empty((c, p, 3), dtype=points.dtype, device=points.device)
        runtime.launch(
            k.transform_points, (c, p),
            [m3(rot), v3(trans), v3(points.reshape(-1, 3)), int(points.dim() == 2), p, v3(out.view(-1, 3))],
            points.device,
        )
        ctx.save_for_backward(rot, points)
        return out

    @staticmethod
    def backward(ctx, grad_out):
        rot, points = ctx.saved_tensors
        g_rot = g_trans = g_points = None
        if ctx.needs_input_grad[0]:
            spec = "cpi,pj->cij" if points.dim() == 2 else "cpi,cpj->cij"
            g_rot = torch.einsum(spec, grad_out, points)
        if ctx.needs_input_grad[1]:
            g_trans = grad_out.sum(1)
        if ctx.needs_input_grad[2]:
            g_points = torch.einsum("cpi,cij->pj" if points.dim() == 2 else "cpi,cij->cpj", grad_out, rot)
        return g_rot, g_trans, g_points


def transform_points(rot, trans, points):
    """(C, P, 3) = R_c @ p + t_c; ``points`` (P, 3) shared or (C, P, 3)."""
    return TransformPointsFunction.apply(rot.contiguous(), trans.contiguous(), points.contiguous())


def _count_legacy(rot, trans, src, ref, tau: float, return_mask: bool = False):
    device, c, p = src.device, rot.shape[0], src.shape[0]
    counts = torch.zeros(c, dtype=torch.int64, device=device)
    mask = torch.empty((c, p) if return_mask else (1,), dtype=torch.bool, device=device)
    lanes = lanes_for(device, INLIER_LANES)
    chunks = max(1, -(-p // INLIER_CHUNK))
    if p > 0:
        runtime.launch(
            k.count_inliers, (c * chunks, lanes),
            [m3(rot.detach()), v3(trans.detach()), v3(src.detach()), v3(ref.detach()),
             scalar(tau * tau, src.dtype), p, INLIER_CHUNK, chunks, int(return_mask),
             a(mask.view(-1)), a(counts)],
            device, block_dim=lanes,
        )
    return (counts, mask) if return_mask else counts


def _placeholder(device: torch.device, dtype: torch.dtype) -> torch.Tensor:
    return runtime.placeholder(device, dtype, (4,))


def _count_blocked(rot, trans, src, ref, tau: float, return_mask: bool, check: bool):
    device, c, p = src.device, rot.shape[0], src.shape[0]
    if c == 0 or p == 0:
        if check:
            checks = Checks(device, src.dtype)
            checks.poses(rot, trans, "R", "t", rotation=False)
            checks.points(src, "src")
            checks.points(ref, "ref")
            checks.raise_if_bad()
        counts = torch.zeros(c, dtype=torch.int64, device=device)
        return (counts, torch.zeros((c, p), dtype=torch.bool, device=device)) if return_mask else counts
    if src.dtype == torch.float32 and (MMA or (MMA is None and device.type == "cuda" and c >= MMA_MIN_POSES_CUDA)):
        return _count_mma(rot, trans, src, ref, tau, return_mask, check)
    if src.dtype == torch.float32 and (STREAMED or (STREAMED is None and device.type == "cuda"
                                                    and c >= STREAM_MIN_POSES_CUDA)):
        return _count_streamed(rot, trans, src, ref, tau, return_mask, check)
    quads = -(-p // 4)
    if WIDE and src.dtype == torch.float32 and (device.type != "cuda" or c >= WIDE_MIN_POSES_CUDA):
        kernel, poses_per_block = k.count_inliers_wide, 8
        lanes = lanes_for(device, WIDE_LANES)
        chunk_quads = min(quads, WIDE_MAX_QUADS_PER_THREAD * lanes)
    else:
        kernel, poses_per_block = k.count_inliers_blocked, 4
        lanes = lanes_for(device, BLOCKED_LANES)
        chunk_quads = BLOCKED_CHUNK_QUADS if device.type == "cuda" else quads
    chunks = -(-quads // chunk_quads)
    counts = (torch.zeros if chunks > 1 else torch.empty)(c, dtype=torch.int64, device=device)
    words, bytes_, mask, packed = _mask_views(c, p, return_mask, device)
    if STREAM_READ_AHEAD == "pingpong" and return_mask and not packed:
        kernel = ks.STREAMED_KERNELS[(1, True, None)]  # the ping-pong kernel stores packed words only
    flags = torch.zeros(8, dtype=torch.int32, device=device) if check else _placeholder(device, torch.int32)
    runtime.launch(
        kernel, (-(-c // poses_per_block) * chunks, lanes),
        [m3(rot.detach()), v3(trans.detach()), v3(src.detach()), v3(ref.detach()), scalar(tau * tau, src.dtype),
         c, p, chunk_quads, chunks, int(return_mask), packed, int(check), words, bytes_, counts, flags],
        device, block_dim=lanes,
    )
    if check:
        _raise_count_flags(flags)
    return (counts, mask) if return_mask else counts


def _mask_views(c: int, p: int, return_mask: bool, device: torch.device):
    """(mask words, mask bytes, mask, packed) for the counting kernels: the (C, P) bool mask viewed as int32
    words when P % 4 == 0 (packed = 1: 32-bit stores), else as bytes; placeholders for the unused view (and
    without a mask)."""
    if not return_mask:
        return _placeholder(device, torch.int32), _placeholder(device, torch.bool), None, 0
    mask = torch.empty((c, p), dtype=torch.bool, device=device)
    if p % 4 == 0:
        return mask.view(torch.int32).view(-1), _placeholder(device, torch.bool), mask, 1
    return _placeholder(device, torch.int32), mask.view(-1), mask, 0


def _raise_count_flags(flags: torch.Tensor) -> None:
    values = flags.tolist()  # the call's one device-to-host read
    for slot, name in enumerate(("R", "t", "src", "ref")):
        if values[slot]:
            raise ValueError(f"{name} contains NaN or inf")


def stream_layout(c: int, p: int, device: torch.device) -> tuple[int, int, int]:
    """(threads per group, poses per group, warp width) of the streamed counting kernel for C poses over P
    correspondences: ``STREAM_QUADS`` quads per thread, groups a whole number of warps, and enough groups for
    about ``STREAM_TARGET_THREADS`` threads."""
    warp_width = 32 if device.type == "cuda" else 1
    per_group = -(-(-(-p // 4)) // STREAM_QUADS)
    per_group = -(-per_group // warp_width) * warp_width
    poses = -(-c * per_group // STREAM_TARGET_THREADS)
    return per_group, max(1, min(STREAM_MAX_POSES, poses)), warp_width


def _streamed_kernel(read_ahead, return_mask: bool, device: torch.device):
    """(kernel, threads per block, staged) of the streamed counting kernel the switches name, or, for
    ``read_ahead`` "staged" with one quad per thread, of the staged one."""
    if read_ahead == "staged" and STREAM_QUADS == 1:
        lanes = lanes_for(device, STAGED_LANES)
        if device.type == "cuda" and lanes > 32 * kst.STAGE_WARPS:
            raise ValueError(f"the staged counting kernel takes blocks of at most {32 * kst.STAGE_WARPS} threads "
                             f"(STAGED_LANES={STAGED_LANES})")
        return kst.STAGED_KERNELS[(bool(return_mask), bool(STAGED_TALLY))], lanes, True
    kernel = ks.STREAMED_KERNELS.get((STREAM_QUADS, read_ahead, STREAM_MAX_REGISTERS))
    if kernel is None:
        raise ValueError(f"no streamed counting kernel for STREAM_QUADS={STREAM_QUADS}, STREAM_READ_AHEAD="
                         f"{read_ahead}, STREAM_MAX_REGISTERS={STREAM_MAX_REGISTERS} "
                         f"(built: {sorted(ks.STREAMED_KERNELS, key=str)})")
    return kernel, lanes_for(device, STREAM_LANES), False


def _count_streamed(rot, trans, src, ref, tau: float, return_mask: bool, check: bool):
    device, c, p = src.device, rot.shape[0], src.shape[0]
    per_group, poses, warp_width = stream_layout(c, p, device)
    counts = torch.zeros(c, dtype=torch.int64, device=device)
    words, bytes_, mask, packed = _mask_views(c, p, return_mask, device)
    read_ahead = STREAM_READ_AHEAD
    if read_ahead in ("pingpong", "staged") and return_mask and not packed:
        read_ahead = True  # the ping-pong and staged kernels store packed words only
    if read_ahead == "staged" and STREAM_QUADS != 1:
        read_ahead = True  # the staged kernel holds one quad per thread
    kernel, lanes, staged = _streamed_kernel(read_ahead, return_mask, device)
    if staged:
        poses = min(poses, kst.STAGE_POSES)  # the poses a warp's slice of shared memory holds
    flags = torch.zeros(8, dtype=torch.int32, device=device) if check else _placeholder(device, torch.int32)
    rot, trans = rot.detach(), trans.detach()
    rows = torch.cat((rot, trans.unsqueeze(-1)), dim=-1)  # (C, 3, 4): pose rows (R_k., t_k), 16-byte aligned
    far = wp.vec3f(float("inf"), float("inf"), float("inf"))  # ref of the slots past the cloud
    inputs = [m3(rot), v3(trans), runtime.typed(rows.view(-1, 4), wp.vec4f), v3(src.detach()), v3(ref.detach()),
              wp.float32(-tau * tau), far, c, p, per_group, poses, warp_width]
    outputs = ([int(check), p, words, counts, flags] if staged
               else [int(return_mask), packed, int(check), words, bytes_, counts, flags])
    runtime.launch(kernel, -(-c // poses) * per_group, inputs + outputs, device, block_dim=lanes)
    if check:
        _raise_count_flags(flags)
    return (counts, mask) if return_mask else counts


def mma_layout(c: int, p: int) -> tuple[int, int, int]:
    """(pose blocks, correspondence groups per chunk, chunks) of the tensor-core counting kernel for C poses
    over P correspondences: blocks of 16 * MMA_M_TILES poses, groups of 32 correspondences, and enough chunks
    (at most one per group) for about MMA_TARGET_WARPS warps."""
    pose_blocks = -(-c // (16 * MMA_M_TILES))
    groups = -(-p // km.GROUP)
    wanted = max(1, min(groups, -(-MMA_TARGET_WARPS // pose_blocks)))
    per_chunk = -(-groups // wanted)
    return pose_blocks, per_chunk, -(-groups // per_chunk)


def _count_mma(rot, trans, src, ref, tau: float, return_mask: bool, check: bool):
    device, c, p = src.device, rot.shape[0], src.shape[0]
    kernel = km.MMA_KERNELS.get((MMA_M_TILES, MMA_EMULATE or device.type != "cuda"))
    if kernel is None:
        raise ValueError(f"no tensor-core counting kernel for MMA_M_TILES={MMA_M_TILES} (built: 1, 2)")
    pose_blocks, per_chunk, chunks = mma_layout(c, p)
    counts = torch.zeros(c, dtype=torch.int64, device=device)
    words, bytes_, mask, mode = _placeholder(device, torch.int64), _placeholder(device, torch.bool), None, 0
    if return_mask:
        mask = torch.empty((c, p), dtype=torch.bool, device=device)
        if p % 8 == 0:  # rows of whole 64-bit words: one store per lane, row and group
            words, mode = mask.view(torch.int64).view(-1), 1
        else:
            bytes_, mode = mask.view(-1), 2
    flags = torch.zeros(8, dtype=torch.int32, device=device) if check else _placeholder(device, torch.int32)
    runtime.launch(
        kernel, chunks * pose_blocks * 32,
        [m3(rot.detach()), v3(trans.detach()), a(src.detach().reshape(-1)), a(ref.detach().reshape(-1)),
         wp.float32(-tau * tau), c, p, pose_blocks, per_chunk, 32 if device.type == "cuda" else 1,
         mode, int(check), words, bytes_, counts, flags],
        device, block_dim=lanes_for(device, MMA_LANES),
    )
    if check:
        _raise_count_flags(flags)
    return (counts, mask) if return_mask else counts


def count_inliers(rot, trans, src, ref, tau: float, return_mask: bool = False):
    """(C,) int64 inlier counts (residual^2 < tau^2) over shared correspondences, optionally the (C, P) mask."""
    if LEGACY:
        return _count_legacy(rot, trans, src, ref, tau, return_mask)
    return _count_blocked(rot, trans, src, ref, tau, return_mask, check=False)


def count_inliers_unchecked(rot, trans, src, ref, tau: float, return_mask: bool = False):
    """As :func:`count_inliers`, with the finiteness checks of R, t, src, ref fused into the kernel (one
    device-to-host read); the public op calls this after its data-free checks."""
    if LEGACY:
        checks = Checks(src.device, src.dtype)
        checks.poses(rot, trans, "R", "t", rotation=False)
        checks.points(src, "src")
        checks.points(ref, "ref")
        checks.raise_if_bad()
        return _count_legacy(rot, trans, src, ref, tau, return_mask)
    return _count_blocked(rot, trans, src, ref, tau, return_mask, check=True)


count_inliers.unchecked = count_inliers_unchecked


class Checks:
    """Device-side input validation with ONE device-to-host read: every check launches a small kernel that
    sets a flag slot; :meth:`raise_if_bad` reads all slots at once and raises the first failure's ValueError
    (slots in registration order, the order the host checks had)."""

    def __init__(self, device: torch.device, dtype: torch.dtype, correspondences: bool = False):
        self.device, self.dtype = device, dtype
        self.flags = torch.zeros(32, dtype=torch.int32, device=device)
        self.err = torch.zeros(1, dtype=dtype, device=device)
        self.messages: list = []  # (slot, message or callable)
        self.next = 0
        self.corr = None

    def _slots(self, n: int) -> int:
        slot = self.next
        self.next += n
        return slot

    def correspondences(self, src, ref, weights, lengths, stride: int) -> None:
        slot = self._slots(8)
        assert slot == 0, "correspondence checks come first (the kernel's fixed flag slots 0..7)"
        cum, stride = _procrustes.segments(lengths, stride, self.device)
        c = lengths.numel() if lengths is not None else (src.shape[0] // stride if stride > 0 else 0)
        n = max(src.shape[0], c)
        if n > 0:
            runtime.launch(_procrustes.k.check_correspondences, n,
                           [v3(src), v3(ref), a(weights), cum, stride, c, self.flags], self.device)
        self.corr = (src.shape[0], lengths)

    def poses(self, rot, trans, rot_name: str, trans_name: str, rotation: bool) -> None:
        slot = self._slots(3)
        if rot.shape[0] > 0:
            from miretr_fast.ops.poses import ROTATION_TOL  # noqa: PLC0415

            runtime.launch(k.validate_poses, rot.shape[0],
                           [m3(rot.detach()), v3(trans.detach()), int(rotation), scalar(ROTATION_TOL, self.dtype),
                            slot, self.flags, a(self.err)], self.device)
        self.messages += [(slot, f"{rot_name} contains NaN or inf"), (slot + 1, f"{trans_name} contains NaN or inf")]
        self.messages.append((slot + 2, lambda: f"{rot_name} must hold rotation matrices (R^T R = I, det R = +1), "
                                                f"max |R^T R - I| = {float(self.err):.3g}"))

    def points(self, pts, name: str) -> None:
        slot = self._slots(1)
        if pts.shape[0] > 0:
            runtime.launch(k.validate_points, pts.shape[0], [v3(pts.detach().reshape(-1, 3)), slot, self.flags],
                           self.device)
        self.messages.append((slot, f"{name} contains NaN or inf"))

    def raise_if_bad(self) -> None:
        values = self.flags.tolist()
        if not any(values):
            return
        if self.corr is not None and any(values[:8]):
            _procrustes.raise_flags(self.flags[:8], *self.corr)
        for slot, message in sorted(self.messages, key=lambda m: m[0]):
            if values[slot]:
                raise ValueError(message() if callable(message) else message)


def _distance(rot_a, trans_a, rot_b, trans_b, points, symmetric: bool, pairwise: bool):
    if LEGACY:
        return _distance_legacy(rot_a, trans_a, rot_b, trans_b, points, symmetric, pairwise)
    c, p = rot_a.shape[0], points.shape[0]
    n = c * c if pairwise else c
    device = points.device
    out = torch.empty(n, dtype=points.dtype, device=device)
    poses = [m3(rot_a.detach()), v3(trans_a.detach()), m3(rot_b.detach()), v3(trans_b.detach()),
             v3(points.detach()), int(pairwise), c]
    quad = ADD_QUAD and points.dtype == torch.float32
    fused = quad or (ADD_FUSED if ADD_FUSED is not None else device.type == "cpu")
    if not symmetric and pairwise and ADD_TILED and points.dtype == torch.float32 and not quad:
        _pairwise_add_tiled(rot_a, trans_a, points, out)
    elif not symmetric and pairwise and fused:
        width = 32 if device.type == "cuda" else 1
        tri = c * (c - 1) // 2
        warps = max(-(-tri // kpa.PAIRS_PER_WARP), -(-c // width))  # every diagonal entry has a thread
        kernel = (kaa.pose_add_axis4 if ADD_AXIS else kpa.pose_add_quad4) if quad else kpa.pose_add_warp4
        runtime.launch(kernel, warps * width, [poses[0], poses[1], poses[4], c, tri, width, a(out)], device,
                       block_dim=ADD_BLOCK_DIM)
    elif not symmetric and device.type == "cpu" and not SPLIT_ADD_ON_CPU:
        runtime.launch(k.pose_add, n, poses + [a(out)], device)  # a serial CPU launch: one pass per pair
    elif not symmetric and pairwise:
        # ADD is symmetric in (a, b): the split kernel sums the c (c - 1) / 2 upper-triangle pairs only and
        # the mirrored mean fills both halves and the zero diagonal
        groups = -(-p // int(k.ADD_POINTS_PER_THREAD))
        tri = c * (c - 1) // 2
        partial = torch.empty((groups, max(tri, 1)), dtype=points.dtype, device=device)  # 4 MB at 256 x 2048
        if tri > 0 and ADD_PAIRS_PER_THREAD == 4:
            runtime.launch(k.pose_add_split4, (groups, -(-tri // 4)),
                           [poses[0], poses[1], poses[4], c, tri, a(partial)], device, block_dim=ADD_BLOCK_DIM)
        elif tri > 0:
            runtime.launch(k.pose_add_split, (groups, tri), poses[:5] + [2, c, a(partial)], device,
                           block_dim=ADD_BLOCK_DIM)
        zero = scalar(0.0, points.dtype)
        runtime.launch(k.mean_columns_mirrored, n, [a(partial), p, c, zero, a(out)], device)
    elif not symmetric:
        groups = -(-p // int(k.ADD_POINTS_PER_THREAD))
        partial = torch.empty((groups, n), dtype=points.dtype, device=device)  # (P / 64, C): paired poses
        runtime.launch(k.pose_add_split, (groups, n), poses + [a(partial)], device)
        runtime.launch(k.mean_columns, n, [a(partial), p, a(out)], device)
    else:
        groups = -(-p // int(k.ADDS_POINTS_PER_THREAD))
        partial = torch.empty((n, groups), dtype=points.dtype, device=device)  # (C^2, P / 16): 8 MB at 256 x 512
        runtime.launch(k.pose_add_s, (n, groups), poses + [groups, a(partial)], device)
        runtime.launch(k.mean_rows, n, [a(partial), p, a(out)], device)
    return out.view(c, c) if pairwise else out


def add_tiled_layout(c: int, p: int) -> tuple[int, int, int]:
    """(tile rows, model points per chunk, chunks) of the tiled pairwise ADD for C poses and P model points:
    32-pose tiles, and enough chunks (each at least 32 points) for about ADD_TILED_TARGET_BLOCKS blocks."""
    tiles = -(-c // kat.TILE)
    wanted = max(1, min(-(-p // 32), -(-ADD_TILED_TARGET_BLOCKS // (tiles * (tiles + 1) // 2))))
    per_chunk = -(-p // wanted)
    return tiles, per_chunk, -(-p // per_chunk)


def _pairwise_add_tiled(rot, trans, points, out):
    c, p, device = rot.shape[0], points.shape[0], points.device
    tiles, per_chunk, chunks = add_tiled_layout(c, p)
    tri = c * (c - 1) // 2
    full = ADD_TILED_FULL and tri > 0
    partial = torch.empty((chunks, c * c if full else max(tri, 1)), dtype=torch.float32, device=device)
    if tri > 0:
        posed = torch.empty((p * c, 4), dtype=torch.float32, device=device)  # (P, C) vec4: 8 MB at 256 x 2048
        wposed = runtime.typed(posed, wp.vec4f)
        runtime.launch(kat.posed_points_by_point, p * c, [m3(rot.detach()), v3(trans.detach()),
                                                          v3(points.detach()), c, wposed], device)
        runtime.launch(kat.pose_add_tiles, chunks * (tiles * (tiles + 1) // 2) * kat.TILE_THREADS,
                       [wposed, c, p, tiles, per_chunk, int(full), a(partial)], device, block_dim=kat.TILE_THREADS)
    if full:
        runtime.launch(k.mean_columns, c * c, [a(partial), p, a(out)], device)
    else:
        runtime.launch(k.mean_columns_mirrored, c * c, [a(partial), p, c, wp.float32(0.0), a(out)], device)


def _distance_legacy(rot_a, trans_a, rot_b, trans_b, points, symmetric: bool, pairwise: bool):
    c = rot_a.shape[0]
    n = c * c if pairwise else c
    out = torch.empty(n, dtype=points.dtype, device=points.device)
    lanes = lanes_for(points.device, DISTANCE_LANES)
    runtime.launch(
        k.pose_distance, (n, lanes),
        [m3(rot_a.detach()), v3(trans_a.detach()), m3(rot_b.detach()), v3(trans_b.detach()),
         v3(points.detach()), int(pairwise), c, int(symmetric), a(out)],
        points.device, block_dim=lanes,
    )
    return out.view(c, c) if pairwise else out


def pairwise_add(rot, trans, model_points, symmetric: bool = False):
    """(C, C) ADD (or ADD-S) matrix; entry (a, b) poses the outer points by a, the inner ones by b."""
    return _distance(rot, trans, rot, trans, model_points, symmetric, pairwise=True)


def add_metric(rot_est, trans_est, rot_gt, trans_gt, model_points, symmetric: bool = False):
    """(C,) ADD / ADD-S between paired poses (ADD-S: mean over the GT-posed points of the nearest est-posed)."""
    return _distance(rot_gt, trans_gt, rot_est, trans_est, model_points, symmetric, pairwise=False)


def refine_poses(rot, trans, src, ref, weights, lengths, tau: float, num_iters: int = 5, min_inliers: int = 3):
    """All ``num_iters`` inlier refits of every candidate in one launch; returns R, t, (C,) int64 counts."""
    device, c = src.device, lengths.numel()
    rot_out = torch.empty((c, 3, 3), dtype=src.dtype, device=device)
    trans_out = torch.empty((c, 3), dtype=src.dtype, device=device)
    counts = torch.zeros(c, dtype=torch.int64, device=device)
    lanes = lanes_for(device, REFINE_LANES)
    runtime.launch(
        k.refine_poses, (c, lanes),
        [m3(rot.detach()), v3(trans.detach()), v3(src.detach()), v3(ref.detach()),
         a(weights.detach()), a(segment_offsets(lengths)),
         scalar(tau * tau, src.dtype), num_iters, min_inliers, m3(rot_out), v3(trans_out), a(counts)],
        device, block_dim=lanes,
    )
    return rot_out, trans_out, counts


def _transform_unchecked(rot, trans, points):
    checks = Checks(points.device, points.dtype)
    checks.poses(rot, trans, "R", "t", rotation=False)
    checks.points(points, "points")
    checks.raise_if_bad()
    return transform_points(rot, trans, points)


def _pairwise_unchecked(rot, trans, model_points, symmetric: bool = False):
    checks = Checks(rot.device, rot.dtype)
    checks.poses(rot, trans, "R", "t", rotation=True)
    checks.points(model_points, "model_points")
    checks.raise_if_bad()
    return pairwise_add(rot, trans, model_points, symmetric)


def _add_metric_unchecked(rot_est, trans_est, rot_gt, trans_gt, model_points, symmetric: bool = False):
    checks = Checks(rot_est.device, rot_est.dtype)
    checks.poses(rot_est, trans_est, "R_est", "t_est", rotation=True)
    checks.poses(rot_gt, trans_gt, "R_gt", "t_gt", rotation=True)
    checks.points(model_points, "model_points")
    checks.raise_if_bad()
    return add_metric(rot_est, trans_est, rot_gt, trans_gt, model_points, symmetric)


def _refine_unchecked(rot, trans, src, ref, weights, lengths, stride: int, tau: float, num_iters: int = 5,
                      min_inliers: int = 3):
    checks = Checks(src.device, src.dtype)
    checks.correspondences(src, ref, weights, lengths, stride)
    checks.poses(rot, trans, "R", "t", rotation=False)
    checks.raise_if_bad()
    if lengths is None:
        lengths = torch.full((rot.shape[0],), stride, dtype=torch.int64, device=src.device)
    return refine_poses(rot, trans, src, ref, weights, lengths, tau, num_iters, min_inliers)


transform_points.unchecked = _transform_unchecked
pairwise_add.unchecked = _pairwise_unchecked
add_metric.unchecked = _add_metric_unchecked
refine_poses.unchecked = _refine_unchecked
