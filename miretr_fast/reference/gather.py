"""Row gathers with a fast backward."""
from __future__ import annotations

import torch


def gather_rows(table: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """``table[index]`` for a ``table`` (R, *F) and an int64 ``index`` of any shape S: returns S + F.

    Same values as advanced indexing, but through ``index_select``, whose backward is an ``index_add_``. The
    backward of ``table[index]`` is a sort-based ``index_put_`` that sums the duplicates of one row serially:
    with padded neighbour lists, thousands of slots point at the one zero padding row, and on an H100 (run 9)
    those backward kernels took 198 of the 235 ms of GPU time of a bin-scene training step.
    """
    return table.index_select(0, index.reshape(-1)).view(*index.shape, *table.shape[1:])
