"""``log_sinkhorn`` on Warp: one fused forward launch, and a two-launch exact backward from stored duals.

``FAMILY`` (module flag) selects the kernels: ``"lines"`` (default: a warp per row/column, warp shuffles, two
block barriers per iteration, 512 threads per matrix on CUDA), or the previous ones, ``"sliced"`` (several
threads per row/column merged through shared memory, 1024 threads per matrix) and ``"serial"`` (a thread per
row/column, 288 threads per matrix). ``SLICED`` picks between the latter two when FAMILY is ``"legacy"``.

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
from . import runtime


# Kernel family: the sliced kernels (a group of threads per row/column, 1024 threads per matrix on CUDA) or
# the serial ones (a thread per row/column, 288 threads per matrix). Module flag, for A/B runs and fallback.
SLICED = True
# "lines" (default), "sliced", "serial", or "legacy" (the pre-"lines" selection by SLICED).
FAMILY = "lines"
# Threads per block on CPU. Warp runs CPU blocks on one thread unless ``wp.config.enable_cpu_blocks`` is set
# (cooperative fibers, then up to 1024); tests set both to run the CUDA block structure on CPU.
CPU_BLOCK_DIM = 1


def _family() -> str:
    if FAMILY == "legacy":
        return "sliced" if SLICED else "serial"
    if FAMILY not in ("lines", "sliced", "serial"):
        raise ValueError(f"bindings.sinkhorn.FAMILY must be 'lines', 'sliced', 'serial' or 'legacy', not {FAMILY!r}")
    return FAMILY


def _block_dim(device: torch.device) -> int:
    if device.type != "cuda":
        return CPU_BLOCK_DIM
    return {"lines": k.LINE_BLOCK_DIM, "sliced": k.SLICED_BLOCK_DIM, "serial": k.BLOCK_DIM}[_family()]


def _warp_width(device: torch.device) -> int:
    """Lanes per line of the "lines" kernels: a CUDA warp, or 1 on CPU (no shuffles there)."""
    return 32 if device.type == "cuda" else 1


def _kernels():
    """(forward, backward over the duals) of the selected family."""
    fam = _family()
    if fam == "lines":
        return k.sinkhorn_forward_lines, k.sinkhorn_backward_duals_lines
    if fam == "sliced":
        return k.sinkhorn_forward_sliced, k.sinkhorn_backward_duals_sliced
    return k.sinkhorn_forward, k.sinkhorn_backward_duals


def _launch_tiled(kernel, batch: int, inputs: list, device: torch.device) -> None:
    """One thread block per matrix (what ``wp.launch_tiled`` does), on torch's current stream."""
    bd = _block_dim(device)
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


def _width_arg(device: torch.device) -> list:
    return [_warp_width(device)] if _family() == "lines" else []


def _views(scores, alpha, row_mask, col_mask, counts):
    rows_src, transposed = _rows_source(scores)
    if _family() == "lines":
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
    U = torch.empty((b, slots, m + 1), dtype=scores.dtype, device=device)
    V = torch.empty((b, slots + 1 if store_all else 1, n + 1), dtype=scores.dtype, device=device)
    out = torch.empty((b, m + 1, n + 1), dtype=scores.dtype, device=device)
    _launch_tiled(_kernels()[0], b,
                  _views(scores, alpha, row_mask, col_mask, counts)
                  + [num_iters, int(store_all)] + _width_arg(device) + [runtime.wp_array(U), runtime.wp_array(V),
                     runtime.wp_array(out)], device)
    return out, U, V, counts


def backward(scores, alpha, num_iters, row_mask, col_mask, counts, U, V, grad_out):
    """Gradients (grad_scores (B, M, N), grad_alpha 0-d) of the unrolled iterations."""
    runtime.ensure_init()
    b, m, n = scores.shape
    device = scores.device
    grad_out = grad_out.contiguous()
    GU = torch.empty((b, num_iters, m + 1), dtype=scores.dtype, device=device)
    GV = torch.empty((b, num_iters, n + 1), dtype=scores.dtype, device=device)
    tail = [num_iters, runtime.wp_array(U), runtime.wp_array(V), runtime.wp_array(grad_out)]
    _launch_tiled(_kernels()[1], b,
                  _views(scores, alpha, row_mask, col_mask, counts) + [num_iters] + _width_arg(device) + tail[1:]
                  + [runtime.wp_array(GU), runtime.wp_array(GV)], device)
    common = [runtime.wp_array(scores), runtime.wp_array(alpha.reshape(1)), runtime.wp_array(row_mask),
              runtime.wp_array(col_mask), runtime.wp_array(counts)] + tail
    grad_scores = torch.empty_like(scores)
    dust = torch.empty((b, m + n + 1), dtype=scores.dtype, device=device)
    runtime.launch(k.sinkhorn_backward_scores, (b, m + 1, n + 1),
                   common + [GU, GV, grad_scores,
                             dust], device,
                   block_dim=_block_dim(device))  # same block size as the tiled kernels: one module build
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


def log_sinkhorn(scores: torch.Tensor, alpha: torch.Tensor, num_iters: int, row_mask: torch.Tensor,
                 col_mask: torch.Tensor) -> torch.Tensor:
    """Warp implementation of :func:`miretr_fast.ops.log_sinkhorn` (validated inputs)."""
    return LogSinkhornFunction.apply(scores.contiguous(), alpha, num_iters, row_mask.contiguous(),
                                     col_mask.contiguous())
