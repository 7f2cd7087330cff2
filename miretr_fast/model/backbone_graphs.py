"""CUDA-graph replay of the KPConv-FPN backbone's training forward and backward, over padded pyramids.

Why: on CUDA a bin-scene training step is bound by the host's kernel launches (~2,800 per step, ~10-25 us
each), and the backbone's forward and backward are about half of them. A CUDA graph replays them all in a
few launches, but only for fixed shapes and buffers, while every scene has other point counts. So each
stage's rows are padded to a bucketed size (:func:`bucket_size`: at most 1/8 more rows by default), and one
graph pair (forward, backward; :func:`torch.cuda.make_graphed_callables`) is recorded per bucket and replayed
for every scene that falls in it.

The padded layout (:func:`pad_pyramid`): stage l's ``N_l`` rows become ``P_l``; the extra rows come last,
hold zero points and features, and list only padding neighbours; every neighbour list's padding index
``N_l`` becomes ``P_l``. A real row never reads an extra row (its neighbours are real points or padding), so
the extra rows could only change the GroupNorm statistics, which skip them
(:func:`miretr_fast.ops.group_norm` with ``valid``, the row masks the layout carries; Warp kernels on CUDA). The real
rows' outputs and all gradients therefore equal the unpadded backbone's up to float rounding
(``tests/test_backbone_graphs.py``).

On the CPU (no graphs there) :class:`BackboneGraphs` runs the padded layout eagerly: the tests' view of it.
"""
from __future__ import annotations

import torch
from torch import nn

from .graph_recordings import GraphRecordings

#: The pyramid lists in the order of the flat argument tuple (after the input features, before the row masks).
FIELDS = ("points", "neighbors", "subsampling", "upsampling")


def bucket_size(n: int, granule_bits: int = 3, min_granule: int = 64) -> int:
    """``n`` rounded up to a multiple of ``2 ** (floor(log2 n) - granule_bits)`` (at least ``min_granule``):
    at most ``1 / 2 ** granule_bits`` more rows, ``2 ** granule_bits`` buckets per doubling of ``n``."""
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    granule = max(int(min_granule), 1 << max(0, n.bit_length() - 1 - int(granule_bits)))
    return max(granule, -(-n // granule) * granule)


def _pad_rows(x: torch.Tensor, rows: int, value) -> torch.Tensor:
    extra = rows - x.shape[0]
    return x if extra == 0 else torch.cat([x, x.new_full((extra, *x.shape[1:]), value)])


def _pad_index(idx: torch.Tensor, supports: int, padded_supports: int, rows: int) -> torch.Tensor:
    """A neighbour list over ``supports`` points (padding index ``supports``) -> ``rows`` rows over
    ``padded_supports`` (padding index ``padded_supports``; the extra rows hold only padding)."""
    if padded_supports != supports:
        idx = torch.where(idx >= supports, padded_supports, idx)
    return _pad_rows(idx, rows, padded_supports)


def pad_pyramid(features: torch.Tensor, pyramid, granule_bits: int = 3):
    """The backbone's inputs in the padded layout (module docstring).

    Args:
        features: (N_0, C_in) input features.
        pyramid: the pyramid lists (dict keys or attributes) ``points``, ``neighbors`` (4 each),
            ``subsampling``, ``upsampling`` (3 each).
    Returns:
        ``(flat, counts)``: ``flat`` = (features (P_0, C_in), points (P_l, 3) x 4, neighbors (P_l, H) x 4,
        subsampling (P_{l+1}, H) x 3, upsampling (P_l, H) x 3, row masks (P_l,) bool x 4); ``counts`` the real
        row counts ``N_l`` (host ints, from the shapes).
    """
    get = (lambda k: pyramid[k]) if isinstance(pyramid, dict) else (lambda k: getattr(pyramid, k))
    pts, nbr, sub, up = (list(get(k)) for k in FIELDS)
    counts = [int(p.shape[0]) for p in pts]
    sizes = [bucket_size(n, granule_bits) for n in counts]
    device = features.device
    flat = [_pad_rows(features, sizes[0], 0)]
    flat += [_pad_rows(p, sizes[l], 0) for l, p in enumerate(pts)]
    flat += [_pad_index(x, counts[l], sizes[l], sizes[l]) for l, x in enumerate(nbr)]
    flat += [_pad_index(x, counts[l], sizes[l], sizes[l + 1]) for l, x in enumerate(sub)]
    flat += [_pad_index(x, counts[l + 1], sizes[l + 1], sizes[l]) for l, x in enumerate(up)]
    flat += [torch.arange(p, device=device) < n for p, n in zip(sizes, counts)]
    return tuple(flat), counts


class _PaddedForward(nn.Module):
    """``forward(*flat)`` = the backbone on :func:`pad_pyramid`'s tuple, with its row masks: what one bucket's
    graphs record. Holds the backbone as a submodule so ``parameters()`` are its parameters."""

    def __init__(self, backbone: nn.Module, num_stages: int):
        super().__init__()
        self.backbone = backbone
        self.num_stages = num_stages

    def forward(self, features, *flat):
        s = self.num_stages
        pts, nbr = flat[:s], flat[s:2 * s]
        sub, up = flat[2 * s:3 * s - 1], flat[3 * s - 1:4 * s - 2]
        masks = flat[4 * s - 2:]
        pyramid = {"points": pts, "neighbors": nbr, "subsampling": sub, "upsampling": up}
        return self.backbone(features, pyramid, row_masks=masks)


class BackboneGraphs:
    """``(features, pyramid) -> (feats_s3 (N_3, C3), feats_s1 (N_1, C1))`` as the backbone's forward, through
    the padded layout: on CUDA one recorded graph pair per bucket of stage sizes
    (:class:`~.graph_recordings.GraphRecordings`: recorded on the first scene of that bucket, replayed after;
    each call's backward before the next forward, no gradient accumulation over several forwards); on the CPU
    eagerly.
    """

    def __init__(self, backbone: nn.Module, granule_bits: int = 3, warmup_iters: int = 3):
        if isinstance(granule_bits, bool) or not isinstance(granule_bits, int) or not 0 <= granule_bits <= 10:
            raise ValueError(f"granule_bits must be an int in [0, 10], got {granule_bits!r}")
        self.backbone = backbone
        self.granule_bits = granule_bits
        self._forward = _PaddedForward(backbone, 4)
        self._recordings = GraphRecordings(warmup_iters)

    @property
    def num_graphs(self) -> int:
        """Buckets recorded so far."""
        return len(self._recordings)

    def __call__(self, features: torch.Tensor, pyramid):
        if features.device.type != "cuda":
            return self.padded_forward(features, pyramid)
        flat, counts = pad_pyramid(features, pyramid, self.granule_bits)
        key = (features.device.index,) + tuple((tuple(t.shape), t.dtype, t.requires_grad) for t in flat)
        # a fresh wrapper per recording: make_graphed_callables replaces its forward
        feats_s3, feats_s1 = self._recordings.call(key, lambda: _PaddedForward(self.backbone, 4), flat)
        return feats_s3[: counts[3]], feats_s1[: counts[1]]

    def padded_forward(self, features: torch.Tensor, pyramid):
        """The padded layout run eagerly (what a recording records; the CPU's path): same outputs."""
        flat, counts = pad_pyramid(features, pyramid, self.granule_bits)
        feats_s3, feats_s1 = self._forward(*flat)
        return feats_s3[: counts[3]], feats_s1[: counts[1]]
