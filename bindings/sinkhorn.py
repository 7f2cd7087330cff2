"""``log_sinkhorn`` on Warp: one fused forward launch, and a two-launch exact backward from stored duals.

``FAMILY`` (module flag) selects the kernels: ``"auto"`` (default: the staged kernels of
:mod:`kernels.sinkhorn_staged` for lines up to ``STAGED_LINES`` long, above the shift-smem forward and the
sliced backward; the H100 numbers behind it are at FAMILY below) or one family of
``FAMILIES``: ``"staged"`` (a thread per row/column, scores and duals in shared memory), ``"lines"`` (a
warp per row/column), ``"sliced"`` / ``"sliced512"`` (several threads per row/column merged through shared
memory, 1024 / 512 threads), ``"serial"`` (a thread per row/column, 288
threads), ``"shift"`` / ``"shift512"`` / ``"shift-smem"`` / ``"shift-smem512"`` (the sliced layout with a
max-free shifted inner loop, optionally fp32 rows staged in shared memory; sliced backward).
``SLICED`` picks between sliced and serial when FAMILY is ``"legacy"``.

Inputs are validated by :func:`miretr_fast.ops.log_sinkhorn` (masks given, alpha a 0-d tensor of the
scores' dtype on their device). Buffers are torch tensors viewed by Warp without copies, on torch's current
stream; no host synchronisation.

Memory: the forward keeps the duals of every iteration only when a gradient is needed,
``num_iters * (M + N + 2)`` values per matrix (26 MB for 128 x 257 x 257 x 100 iterations in fp32),
never the per-iteration matrices.
"""
from __future__ import annotations

import torch
from torch.autograd.function import once_differentiable

from miretr_fast.kernels import sinkhorn as k
from miretr_fast.kernels import sinkhorn_staged as ks
from . import runtime
from . import sinkhorn_scaled as scaled


# Kernel family (module flag, for A/B runs and fallback); see FAMILIES. "auto" (default) picks by size, from the
# H100 sweep of run 8 (bench/results/h100-run8/sinkhorn-sweep.md; B = 128, 100 iterations, fp32, median ms):
# staged wherever its dual tiles hold the lines (fwd 65 / 129 / 257: 0.82 / 1.04 / 2.70 ms against the
# previous selection's 1.49 / 2.43 / 7.74; fwd+bwd 2.15 / 2.57 / 8.00 against 2.43 / 4.14 / 20.21), above
# that the shift-smem forward + sliced backward (run 4: 257: 7.94 / 20.77 vs sliced 10.31 / 23.15). One
# forward family per size, so the no-grad and grad forwards of a problem are bit identical; every family
# shares the stored-duals contract of the backward.
FAMILY = "auto"
SLICED = True  # for FAMILY = "legacy" (the pre-"lines" selection): sliced if True, else serial
# family -> (forward kernel, backward-duals kernel, CUDA threads per matrix, fp32 staging floats).
# The shift families reuse the sliced backward (same U/V contract).
FAMILIES = {
    "lines": (k.sinkhorn_forward_lines, k.sinkhorn_backward_duals_lines, k.LINE_BLOCK_DIM, 0),
    "sliced": (k.sinkhorn_forward_sliced, k.sinkhorn_backward_duals_sliced, k.SLICED_BLOCK_DIM, 0),
    "sliced512": (k.sinkhorn_forward_sliced, k.sinkhorn_backward_duals_sliced, 512, 0),
    "serial": (k.sinkhorn_forward, k.sinkhorn_backward_duals, k.BLOCK_DIM, 0),
    "shift": (k.sinkhorn_forward_shift, k.sinkhorn_backward_duals_sliced, k.SLICED_BLOCK_DIM, 0),
    "shift512": (k.sinkhorn_forward_shift, k.sinkhorn_backward_duals_sliced, 512, 0),
    "shift-smem": (k.sinkhorn_forward_shift, k.sinkhorn_backward_duals_sliced, k.SLICED_BLOCK_DIM,
                   int(k.SHIFT_STAGE_FLOATS)),
    "shift-smem512": (k.sinkhorn_forward_shift, k.sinkhorn_backward_duals_sliced, 512, int(k.SHIFT_STAGE_FLOATS)),
    "staged": (ks.sinkhorn_forward_staged, ks.sinkhorn_backward_duals_staged, ks.STAGED_BLOCK_DIM,
               int(ks.STAGED_FLOATS)),
}
# Families whose kernels take the staging budget (the "staged" backward too; the shift backward is sliced).
STAGING_FORWARD = {"shift", "shift512", "shift-smem", "shift-smem512", "staged"}
STAGING_BACKWARD = {"staged"}
# Threads per block on CPU. Warp runs CPU blocks on one thread unless ``wp.config.enable_cpu_blocks`` is set
# (cooperative fibers, then up to 1024); tests set both to run the CUDA block structure on CPU.
CPU_BLOCK_DIM = 1


def _family(backward: bool = False, m: int = 0, n: int = 0) -> str:
    """The concrete family for the forward (or, ``backward``, the backward) of a problem of m x n scores."""
    if FAMILY == "legacy":
        return "sliced" if SLICED else "serial"
    if FAMILY == "auto":
        if max(m, n) + 1 <= int(ks.STAGED_LINES):
            return "staged"
        return "sliced" if backward else "shift-smem"
    if FAMILY not in FAMILIES:
        raise ValueError(f"bindings.sinkhorn.FAMILY must be 'auto', 'legacy' or one of {sorted(FAMILIES)}, "
                         f"not {FAMILY!r}")
    if FAMILY == "staged" and max(m, n) + 1 > int(ks.STAGED_LINES):  # longer lines than its dual tiles
        return "sliced" if backward else "shift-smem"
    return FAMILY


def _block_dim(device: torch.device, fam: str) -> int:
    if device.type != "cuda":
        if fam == "staged":  # its row slices keep a partial sum per lane in a tile of STAGED_PARTS slots
            return min(CPU_BLOCK_DIM, int(ks.STAGED_PARTS) - 1)
        return CPU_BLOCK_DIM
    return FAMILIES[fam][2]


def _scores_block_dim(device: torch.device, fam: str) -> int:
    """Block size of the per-entry backward kernel: that of the family's tiled kernels when they live in
    :mod:`kernels.sinkhorn` too, so the module is built once; the "staged" kernels have a module of their
    own, and its 416 threads would make a second build of this one, so it takes the sliced size."""
    if fam == "staged" and device.type == "cuda":
        return k.SLICED_BLOCK_DIM
    return _block_dim(device, fam)


def _warp_width(device: torch.device) -> int:
    """Lanes per line of the "lines" kernels: a CUDA warp, or 1 on CPU (no shuffles there)."""
    return 32 if device.type == "cuda" else 1


def _kernels(fam: str | None = None):
    """(forward, backward over the duals) of the family (default: the selected one for small problems)."""
    fwd, bwd, _, _ = FAMILIES[fam or _family()]
    return fwd, bwd


def _launch_tiled(kernel, batch: int, inputs: list, device: torch.device, fam: str) -> None:
    """One thread block per matrix (what ``wp.launch_tiled`` does), on torch's current stream."""
    bd = _block_dim(device, fam)
    runtime.launch(kernel, (batch, bd), inputs, device, block_dim=bd)


def _counts(row_mask: torch.Tensor, col_mask: torch.Tensor) -> torch.Tensor:
    """(B, 2) int32: numbers of valid rows and columns per matrix."""
    return torch.stack([row_mask.sum(1), col_mask.sum(1)], 1).to(torch.int32).contiguous()


# Device types whose row half-steps read a transposed copy (tests switch CPU on to cover that path).
TRANSPOSED_ROWS = {"cuda"}


def _rows_source(scores: torch.Tensor) -> tuple[torch.Tensor, int]:
    """What the row half-steps read. On CUDA a (B, N, M) transposed copy, so that the threads of a warp,
    one row each, read consecutive addresses (reading rows of the scores directly, every load of a warp
    touches 32 cache lines); on CPU (one thread per block) the scores themselves, read along rows."""
    if scores.device.type in TRANSPOSED_ROWS:
        return scores.transpose(1, 2).contiguous(), 1
    return scores, 0


def _width_arg(device: torch.device, fam: str) -> list:
    return [_warp_width(device)] if fam == "lines" else []


def _stage_arg(scores: torch.Tensor, fam: str, backward: bool = False) -> list:
    """The staging budget of the shift and staged kernels: fp32 on CUDA only (the shared tile is float32)."""
    if fam not in (STAGING_BACKWARD if backward else STAGING_FORWARD):
        return []
    ok = scores.dtype == torch.float32 and (scores.device.type == "cuda" or STAGE_ON_CPU)
    budget = FAMILIES[fam][3] if STAGE_FLOATS is None or FAMILIES[fam][3] == 0 else STAGE_FLOATS
    return [budget if ok else 0]


# Tests switch this on to run the staged path of "shift-smem" on CPU, and shrink the staging budget
# (STAGE_FLOATS, floats, <= kernels.sinkhorn.SHIFT_STAGE_FLOATS) to cover partly staged matrices.
STAGE_ON_CPU = False
STAGE_FLOATS = None


def _views(scores, alpha, row_mask, col_mask, counts, fam):
    rows_src, transposed = _rows_source(scores)
    if fam == "lines":
        # the lines kernels read rows from the scores and columns from the transposed copy when there is one
        return [runtime.wp_array(scores), runtime.wp_array(rows_src), 1 - transposed,
                runtime.wp_array(alpha.reshape(1)), runtime.wp_array(row_mask), runtime.wp_array(col_mask),
                runtime.wp_array(counts)]
    return [runtime.wp_array(scores), runtime.wp_array(rows_src), transposed, runtime.wp_array(alpha.reshape(1)),
            runtime.wp_array(row_mask), runtime.wp_array(col_mask), runtime.wp_array(counts)]


def forward_duals(scores: torch.Tensor, alpha: torch.Tensor, num_iters: int, row_mask: torch.Tensor,
                  col_mask: torch.Tensor, store_all: bool):
    """Run the fused forward. Returns ``(out (B, M+1, N+1), U, V, counts)``; with ``store_all`` U is
    (B, T, M+1) (u_t in slot t-1) and V (B, T+1, N+1) (v_t in slot t), otherwise one slot each."""
    runtime.ensure_init()
    b, m, n = scores.shape
    device = scores.device
    slots = num_iters if store_all else 1
    counts = _counts(row_mask, col_mask)
    fam = _family(False, m, n)
    U = torch.empty((b, slots, m + 1), dtype=scores.dtype, device=device)
    V = torch.empty((b, slots + 1 if store_all else 1, n + 1), dtype=scores.dtype, device=device)
    out = torch.empty((b, m + 1, n + 1), dtype=scores.dtype, device=device)
    _launch_tiled(_kernels(fam)[0], b,
                  _views(scores, alpha, row_mask, col_mask, counts, fam)
                  + [num_iters, int(store_all)] + _width_arg(device, fam) + _stage_arg(scores, fam)
                  + [runtime.wp_array(U), runtime.wp_array(V), runtime.wp_array(out)], device, fam)
    return out, U, V, counts


def backward(scores, alpha, num_iters, row_mask, col_mask, counts, U, V, grad_out):
    """Gradients (grad_scores (B, M, N), grad_alpha 0-d) of the unrolled iterations."""
    runtime.ensure_init()
    b, m, n = scores.shape
    device = scores.device
    grad_out = grad_out.contiguous()
    fam = _family(True, m, n)
    GU = torch.empty((b, num_iters, m + 1), dtype=scores.dtype, device=device)
    GV = torch.empty((b, num_iters, n + 1), dtype=scores.dtype, device=device)
    tail = [num_iters, runtime.wp_array(U), runtime.wp_array(V), runtime.wp_array(grad_out)]
    _launch_tiled(_kernels(fam)[1], b,
                  _views(scores, alpha, row_mask, col_mask, counts, fam) + [num_iters] + _width_arg(device, fam)
                  + _stage_arg(scores, fam, backward=True) + tail[1:] + [runtime.wp_array(GU), runtime.wp_array(GV)],
                  device, fam)
    common = [runtime.wp_array(scores), runtime.wp_array(alpha.reshape(1)), runtime.wp_array(row_mask),
              runtime.wp_array(col_mask), runtime.wp_array(counts)] + tail
    grad_scores = torch.empty_like(scores)
    dust = torch.empty((b, m + n + 1), dtype=scores.dtype, device=device)
    runtime.launch(k.sinkhorn_backward_scores, (b, m + 1, n + 1),
                   common + [GU, GV, grad_scores, dust], device, block_dim=_scores_block_dim(device, fam))
    return grad_scores, dust.sum()


class LogSinkhornFunction(torch.autograd.Function):
    """Autograd wrapper: fused Warp forward; backward through the unrolled iterations from stored duals."""

    @staticmethod
    def forward(ctx, scores, alpha, num_iters, row_mask, col_mask):
        store = ctx.needs_input_grad[0] or ctx.needs_input_grad[1]  # grad mode is off inside forward
        out, U, V, counts = forward_duals(scores, alpha, num_iters, row_mask, col_mask, store)
        if store:
            ctx.save_for_backward(scores, alpha, row_mask, col_mask, counts, U, V)
        ctx.num_iters = num_iters
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out):
        scores, alpha, row_mask, col_mask, counts, U, V = ctx.saved_tensors
        grad_scores, grad_alpha = backward(scores, alpha, ctx.num_iters, row_mask, col_mask, counts, U, V, grad_out)
        return (grad_scores if ctx.needs_input_grad[0] else None,
                grad_alpha.reshape(alpha.shape) if ctx.needs_input_grad[1] else None,
                None, None, None)


#: CPU tensors take the scaling form of :mod:`bindings.sinkhorn_scaled` (BLAS matrix-vector products on all
#: cores) unless a matrix's score range is too wide for it; False runs the Warp kernels on the CPU too.
CPU_SCALED = True


def log_sinkhorn(scores: torch.Tensor, alpha: torch.Tensor, num_iters: int, row_mask: torch.Tensor,
                 col_mask: torch.Tensor) -> torch.Tensor:
    """Warp implementation of :func:`miretr_fast.ops.log_sinkhorn` (validated inputs)."""
    if CPU_SCALED and scores.device.type == "cpu" and scaled.applicable(scores, alpha, row_mask, col_mask):
        return scaled.log_sinkhorn(scores, alpha, num_iters, row_mask.contiguous(), col_mask.contiguous())
    return LogSinkhornFunction.apply(scores.contiguous(), alpha, num_iters, row_mask.contiguous(),
                                     col_mask.contiguous())
