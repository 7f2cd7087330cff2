"""Learnable log-domain optimal transport layer (SuperGlue / GeoTransformer style) on :func:`ops.log_sinkhorn`."""
from __future__ import annotations

import torch
from torch import nn

from miretr_fast import ops


class LearnableLogOptimalTransport(nn.Module):
    """Sinkhorn with a learnable dustbin score ``alpha`` (an ``nn.Parameter``, initialised to ``alpha_init``).

    ``forward(scores (B, M, N), row_mask=None (B, M) bool, col_mask=None (B, N) bool)`` returns the
    (B, M+1, N+1) log assignment of :func:`miretr_fast.ops.log_sinkhorn` with ``num_iters`` iterations,
    on the current default backend. ``alpha`` follows the module's dtype and device (``.to``/``.double``).
    """

    def __init__(self, num_iters: int = 100, alpha_init: float = 1.0):
        super().__init__()
        if isinstance(num_iters, bool) or not isinstance(num_iters, int) or num_iters < 1:
            raise ValueError(f"num_iters must be an integer >= 1, got {num_iters!r}")
        self.num_iters = num_iters
        self.alpha = nn.Parameter(torch.tensor(float(alpha_init)))

    def forward(self, scores: torch.Tensor, row_mask: torch.Tensor | None = None,
                col_mask: torch.Tensor | None = None) -> torch.Tensor:
        return ops.log_sinkhorn(scores, self.alpha, self.num_iters, row_mask, col_mask)

    def extra_repr(self) -> str:
        return f"num_iters={self.num_iters}"
