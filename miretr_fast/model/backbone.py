"""KPConv-FPN backbone (released-code-notes section 3, paper table "architecture").

Encoder (``d = init_dim``, 64 in the paper):
    stage 0: simple 1 -> d, resnetb d -> 2d
    stage 1: resnetb_strided 2d -> 2d, resnetb 2d -> 4d, resnetb 4d -> 4d
    stage 2: resnetb_strided 4d -> 4d, resnetb 4d -> 8d, resnetb 8d -> 8d
    stage 3: resnetb_strided 8d -> 8d, resnetb 8d -> 16d, resnetb 16d -> 16d    (1024-d superpoint features)
Decoder: nearest-upsample stage 3 -> 2, concat the stage-2 skip, unary 24d -> 8d (GroupNorm + LeakyReLU);
nearest-upsample 2 -> 1, concat the stage-1 skip, last unary 12d -> ``output_dim`` (a plain linear layer, no
norm, no activation): the 256-d fine features of the stage-1 points. No biases (the authors' choice).

Strided blocks use the finer stage's radius and sigma over the pyramid's ``subsampling[l]`` neighbours; plain
blocks use ``neighbors[l]``; upsampling uses column 0 of ``upsampling[l]`` (the nearest coarse point).

:meth:`KPConvFPN.replay_cuda_graphs` (opt-in, training) runs the forward and backward as CUDA graphs over a
padded pyramid (:mod:`.backbone_graphs`); ``forward(..., row_masks=...)`` is that padded layout's eager form.
"""
from __future__ import annotations

import torch
from torch import nn

from miretr_fast.nn import NearestUpsampleBlock, ResnetBottleneckBlock, SimpleBlock, UnaryBlock

from .config import MIRETRConfig


class KPConvFPN(nn.Module):
    """Forward: ``(features (N0, input_dim), pyramid) -> (feats_s3 (N3, 16d), feats_s1 (N1, output_dim))``.

    ``pyramid`` exposes lists ``points``, ``neighbors``, ``subsampling``, ``upsampling`` (attributes or keys),
    as :func:`miretr_fast.ops.precompute_pyramid` builds them. ``row_masks`` (4 (N_l,) bool tensors, or None)
    marks the real rows of a padded pyramid: GroupNorm statistics then skip the others.
    """

    def __init__(self, config: MIRETRConfig):
        super().__init__()
        bc = config.backbone
        if bc.num_stages != 4:
            raise ValueError(f"the KPConv-FPN of MIRETR has 4 stages, got num_stages={bc.num_stages}")
        d, g, ks = bc.init_dim, bc.group_norm, bc.kernel_size
        r = [config.stage_radius(l) for l in range(4)]
        s = [config.stage_sigma(l) for l in range(4)]
        seed = iter(range(1000))  # one kernel-point seed per KPConv layer

        def res(cin, cout, l, strided=False):
            return ResnetBottleneckBlock(cin, cout, r[l], s[l], g, strided=strided, kernel_size=ks, seed=next(seed))

        self.stage0 = nn.ModuleList([SimpleBlock(bc.input_dim, d, r[0], s[0], g, ks, seed=next(seed)),
                                     res(d, 2 * d, 0)])
        self.stage1 = nn.ModuleList([res(2 * d, 2 * d, 0, True), res(2 * d, 4 * d, 1), res(4 * d, 4 * d, 1)])
        self.stage2 = nn.ModuleList([res(4 * d, 4 * d, 1, True), res(4 * d, 8 * d, 2), res(8 * d, 8 * d, 2)])
        self.stage3 = nn.ModuleList([res(8 * d, 8 * d, 2, True), res(8 * d, 16 * d, 3), res(16 * d, 16 * d, 3)])
        self.upsample = NearestUpsampleBlock()
        self.decoder2 = UnaryBlock(24 * d, 8 * d, g)
        self.decoder1 = UnaryBlock(12 * d, bc.output_dim, group_norm=None, has_relu=False)
        self.output_dim = bc.output_dim
        self.superpoint_dim = 16 * d
        self._graphs = None  # BackboneGraphs once replay_cuda_graphs() is called (not a submodule)

    def replay_cuda_graphs(self, enabled: bool = True, granule_bits: int = 3) -> "KPConvFPN":
        """Run the training forward and backward as CUDA graphs (:class:`.backbone_graphs.BackboneGraphs`):
        each stage padded to a bucketed size (at most ``1 / 2**granule_bits`` more rows), one recorded graph
        pair per bucket, replayed for every scene that falls in it. Only in training mode with gradients
        enabled; evaluation runs eagerly. On the CPU the padded layout runs eagerly (no graphs), which is what
        the tests check it with. The parameters and the state_dict are unchanged. Returns ``self``."""
        from .backbone_graphs import BackboneGraphs

        self._graphs = BackboneGraphs(self, granule_bits) if enabled else None
        return self

    @staticmethod
    def _field(pyramid, name):
        return pyramid[name] if isinstance(pyramid, dict) else getattr(pyramid, name)

    def forward(self, features: torch.Tensor, pyramid, row_masks=None):
        if row_masks is None and self._graphs is not None and self.training and torch.is_grad_enabled():
            return self._graphs(features, pyramid)
        pts = self._field(pyramid, "points")
        nbr = self._field(pyramid, "neighbors")
        sub = self._field(pyramid, "subsampling")
        up = self._field(pyramid, "upsampling")
        v = list(row_masks) if row_masks is not None else [None] * 4
        simple, bottleneck = self.stage0
        x = simple(features, pts[0], pts[0], nbr[0], v[0])
        x = bottleneck(x, pts[0], pts[0], nbr[0], v[0], v[0])
        skips = []
        for l, stage in ((1, self.stage1), (2, self.stage2), (3, self.stage3)):
            x = stage[0](x, pts[l], pts[l - 1], sub[l - 1], v[l - 1], v[l])
            for blk in stage[1:]:
                x = blk(x, pts[l], pts[l], nbr[l], v[l], v[l])
            skips.append(x)
        feats_s1, feats_s2, feats_s3 = skips
        y = self.decoder2(torch.cat([self.upsample(feats_s3, up[2]), feats_s2], dim=1), v[2])
        y = self.decoder1(torch.cat([self.upsample(y, up[1]), feats_s1], dim=1))
        return feats_s3, y
