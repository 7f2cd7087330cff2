"""CUDA-graph replay of the transformer's training forward and backward: its eager kernels, no compiler.

The alternative to ``compile_forward(mode="reduce-overhead")``: the same padded superpoint layout
(:mod:`.superpoint_padding`: N and M rounded up to multiples of ``pad_multiple``, exact for the real rows),
recorded per padded (N, M) by :class:`~.graph_recordings.GraphRecordings` from the eager layers (the Warp
attention's autograd.Function, torch's own kernels), so the replayed gradients are the eager ones. On the CPU
the padded layout runs eagerly. Dropout stays random on every replay (torch's graph-safe RNG); its draws
differ from an unpadded call's, which has other shapes.
"""
from __future__ import annotations

import torch
from torch import nn

from miretr_fast import ops

from .graph_recordings import GraphRecordings
from .superpoint_padding import pad_superpoints, unpad_outputs


class _PaddedLayers(nn.Module):
    """``forward(feats, knn, embedding, mask_embedding, geo_embedding, ref_keys, src_keys)`` = the layers on one
    padded layout (``n`` scene rows, op ``backend``): what one recording records."""

    def __init__(self, transformer: nn.Module, n: int, backend: str):
        super().__init__()
        self.transformer = transformer
        self.n, self.backend = n, backend

    def forward(self, feats, knn, embedding, mask_embedding, geo_embedding, ref_keys, src_keys):
        return self.transformer.layers(feats, self.n, knn, embedding, mask_embedding, geo_embedding, self.backend,
                                       ref_keys, src_keys)


class TransformerGraphs:
    """``(feats, n, knn, embedding, mask_embedding, geo_embedding) -> outputs`` as the transformer's forward
    (same arguments and dict), through the padded layout, replayed from CUDA graphs on CUDA."""

    def __init__(self, transformer: nn.Module, pad_multiple: int = 64, warmup_iters: int = 3):
        if isinstance(pad_multiple, bool) or not isinstance(pad_multiple, int) or pad_multiple < 1:
            raise ValueError(f"pad_multiple must be an int >= 1, got {pad_multiple!r}")
        self.transformer = transformer
        self.pad_multiple = pad_multiple
        self._recordings = GraphRecordings(warmup_iters)

    @property
    def num_graphs(self) -> int:
        """Padded (N, M) recorded so far."""
        return len(self._recordings)

    def __call__(self, feats, n: int, knn, embedding, mask_embedding, geo_embedding) -> dict:
        return self._run(feats, n, knn, embedding, mask_embedding, geo_embedding, record=feats.device.type == "cuda")

    def padded_forward(self, feats, n: int, knn, embedding, mask_embedding, geo_embedding) -> dict:
        """The padded layout run eagerly (what a recording records; the CPU's path): same outputs."""
        return self._run(feats, n, knn, embedding, mask_embedding, geo_embedding, record=False)

    def _run(self, feats, n, knn, embedding, mask_embedding, geo_embedding, record: bool) -> dict:
        total = feats.shape[0]
        m = total - n
        backend = ops.resolve_backend(None, feats.device)
        if n == 0 or m == 0:  # an empty side: no key masks, nothing to pad
            return self.transformer.layers(feats, n, knn, embedding, mask_embedding, geo_embedding, backend)
        feats, np_, knn, embedding, mask_embedding, geo_embedding, ref_keys, src_keys = pad_superpoints(
            feats, n, knn, embedding, mask_embedding, geo_embedding, self.pad_multiple)
        args = (feats, knn, embedding, mask_embedding, geo_embedding, ref_keys, src_keys)
        if record:
            key = (feats.device.index, np_, backend) + tuple((tuple(t.shape), t.dtype, t.requires_grad)
                                                             for t in args)
            out = self._recordings.call(key, lambda: _PaddedLayers(self.transformer, np_, backend), args)
        else:
            out = _PaddedLayers(self.transformer, np_, backend)(*args)
        return unpad_outputs(out, n, m)
