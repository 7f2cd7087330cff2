"""Instance-aware geometric transformer (paper section 4.1 and appendix; released-code-notes section 4).

``num_modules`` (N_t = 3) modules of

1. **Geometric encoding block**: self-attention of each superpoint over its k nearest superpoints of the same
   cloud (self included), ``score = q_i . (k_j + r_ij W^R) / sqrt(D)`` with the geometric structure embedding
   ``r_ij``, via :func:`miretr_fast.ops.masked_local_attention`. On the scene (ref) side the current instance
   mask removes neighbours of other instances; the model (src) side is never masked.
2. **Cross-attention block**: dense global attention without masks; ref is updated first, then src attends to
   the *updated* ref (the authors' order).
3. **Instance masking block** (scene only): an RPE self-attention layer over the scene kNN whose relative term
   is the distance embedding plus the geodesic embedding, ``rde_ij + g_ij`` (the authors'
   ``cross_position_embeddings``; its output ``y`` is not written back into the features), then the
   head shared by all masking blocks: ``u_ij = sigmoid(MLP([y'_j - y'_i ; g_ij]))`` with ``y' = LN(W y)`` and
   ``MLP = Linear(2d, d)-LN-ReLU-Linear(d, 1)``. The new mask keeps ``u_ij >= threshold``; a row with every
   valid neighbour masked is unmasked; the mask is detached and used by all later blocks.

Every attention layer is post-LayerNorm: ``x = LN(x + Dropout(W_o Attn(x)))``, then the feed-forward
``x = LN(x + Dropout(W_2 ReLU(W_1 x)))`` (d -> 2d -> d). 4 heads, dropout 0.1, d = 256.

The layers are ~600 small aten ops in the forward (more in the backward), so a CUDA training step spends more
host time issuing them than the GPU spends running them. :meth:`InstanceAwareGeometricTransformer.compile_forward`
(``TrainConfig.compile``, ``miretr-fast train --compile``) runs them through ``torch.compile``: with the warp
backend the local attention is a custom op (:mod:`miretr_fast.bindings.attention`), so the whole transformer is
one graph, forward and backward, for inductor to fuse.
"""
from __future__ import annotations

import warnings

import torch
import torch.nn.functional as F
from torch import nn

from miretr_fast import ops
from miretr_fast.reference.gather import gather_rows

from .config import TransformerConfig
from .superpoint_padding import pad_superpoints, unpad_outputs


class FeedForward(nn.Module):
    def __init__(self, d: int, ffn_dim: int, dropout: float):
        super().__init__()
        self.expand = nn.Linear(d, ffn_dim)
        self.squeeze = nn.Linear(ffn_dim, d)
        self.dropout = nn.Dropout(dropout)
        self.norm = nn.LayerNorm(d)

    def forward(self, x):
        return self.norm(x + self.dropout(self.squeeze(F.relu(self.expand(x)))))


class LocalRPEAttention(nn.Module):
    """Self-attention over a kNN graph with a relative embedding added to the keys, post-LN, no FFN.

    Forward: ``(x (N, d), neighbor_idx (N, k) padded with N, embedding (N, k, d), mask (N, k) bool or None,
    backend: op backend name or None = the current default) -> (N, d)``.
    """

    def __init__(self, d: int, num_heads: int, dropout: float):
        super().__init__()
        if d % num_heads:
            raise ValueError(f"hidden_dim={d} must be divisible by num_heads={num_heads}")
        self.h, self.dh = num_heads, d // num_heads
        self.proj_q, self.proj_k, self.proj_v = nn.Linear(d, d), nn.Linear(d, d), nn.Linear(d, d)
        self.proj_p = nn.Linear(d, d)
        self.linear = nn.Linear(d, d)
        self.dropout = nn.Dropout(dropout)
        self.norm = nn.LayerNorm(d)

    def forward(self, x, neighbor_idx, embedding, mask=None, backend: str | None = None):
        n, k = neighbor_idx.shape
        q = self.proj_q(x).view(n, self.h, self.dh)
        kk = self.proj_k(x).view(n, self.h, self.dh)
        v = self.proj_v(x).view(n, self.h, self.dh)
        rel = self.proj_p(embedding).view(n, k, self.h, self.dh)
        # the ops take float32/float64 only: under autocast the projections may come back in half precision
        dt = embedding.dtype
        out = ops.masked_local_attention(q.to(dt), kk.to(dt), v.to(dt), neighbor_idx, rel=rel.to(dt), mask=mask,
                                         backend=backend)
        return self.norm(x + self.dropout(self.linear(out.reshape(n, self.h * self.dh))))


class CrossAttention(nn.Module):
    """Dense multi-head attention of ``x`` (N, d) over ``memory`` (M, d), post-LN, no FFN."""

    def __init__(self, d: int, num_heads: int, dropout: float):
        super().__init__()
        self.h, self.dh = num_heads, d // num_heads
        self.proj_q, self.proj_k, self.proj_v = nn.Linear(d, d), nn.Linear(d, d), nn.Linear(d, d)
        self.linear = nn.Linear(d, d)
        self.dropout = nn.Dropout(dropout)
        self.norm = nn.LayerNorm(d)

    def forward(self, x, memory, key_mask=None):
        """x (N, d), memory (M, d), key_mask (M,) bool or None (True: the memory row takes part) -> (N, d)."""
        n, m = x.shape[0], memory.shape[0]
        q = self.proj_q(x).view(n, self.h, self.dh).transpose(0, 1)
        k = self.proj_k(memory).view(m, self.h, self.dh).transpose(0, 1)
        v = self.proj_v(memory).view(m, self.h, self.dh).transpose(0, 1)
        attn_mask = None if key_mask is None else key_mask.view(1, 1, m)
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask)  # (H, N, D); softmax(q k^T / sqrt(D)) v
        return self.norm(x + self.dropout(self.linear(out.transpose(0, 1).reshape(n, self.h * self.dh))))


class MaskHead(nn.Module):
    """Shared instance-mask head: ``logit_ij = MLP([y'_j - y'_i ; g_ij])`` with ``y' = LN(W y)``.

    The first MLP layer is affine, so on the concatenation it equals ``W_a y'_j - W_a y'_i + (W_g g_ij + b)``
    with ``W_a``, ``W_g`` the two halves of its weight: ``W_a`` is applied to the N rows of ``y'`` before the
    gather instead of to the N x k differences, and no (N, k, 2d) concatenation is built. The geodesic half is
    the same for every masking block (one shared head, one g), so :meth:`geodesic_term` computes it once per
    forward and :meth:`forward` takes it.
    """

    def __init__(self, d: int):
        super().__init__()
        self.d = d
        self.out_proj = nn.Sequential(nn.Linear(d, d), nn.LayerNorm(d))
        self.mlp = nn.Sequential(nn.Linear(2 * d, d), nn.LayerNorm(d), nn.ReLU(), nn.Linear(d, 1))

    def geodesic_term(self, geo_embedding: torch.Tensor) -> torch.Tensor:
        """(N, k, d) -> (N, k, d): ``W_g g + b`` of the first MLP layer."""
        first = self.mlp[0]
        return F.linear(geo_embedding, first.weight[:, self.d:], first.bias)

    def forward(self, y, neighbor_idx, geo_term):
        """y (N, d), neighbor_idx (N, k) padded with N, geo_term (N, k, d) from :meth:`geodesic_term` ->
        logits (N, k)."""
        z = F.linear(self.out_proj(y), self.mlp[0].weight[:, :self.d])  # W_a y', (N, d)
        z_pad = torch.cat([z, z.new_zeros(1, z.shape[1])], 0)  # a padded slot's y'_j is 0 (ignored later)
        hidden = (gather_rows(z_pad, neighbor_idx) - z[:, None, :]) + geo_term
        return self.mlp[3](F.relu(self.mlp[1](hidden))).squeeze(-1)  # LN, ReLU, Linear(d, 1)


def masks_from_logits(logits: torch.Tensor, valid: torch.Tensor, threshold: float) -> torch.Tensor:
    """(N, k) attend-mask from mask logits: ``sigmoid(logit) >= threshold`` on valid slots; rows with every
    valid slot masked are unmasked. Detached, bool."""
    keep = (torch.sigmoid(logits.detach()) >= threshold) & valid
    empty = ~keep.any(dim=1, keepdim=True)
    return torch.where(empty, valid, keep)


#: Why :meth:`InstanceAwareGeometricTransformer.compile_forward` warns for code-generating torch.compile backends.
UNVERIFIED_CODEGEN = (
    "the transformer's gradients through inductor are not verified: on the CPU, 2 of 13 runs of the bin-size "
    "transformer with the Warp attention gave gradients of the first block up to 9% off float64 (eager: ~1e-6; "
    "aot_eager is exact), and on CUDA the input projection's weight gradient came out 4.3e-4 off float64 against "
    "5e-7 eager (run 44, bench/RESULTS.md, session 26). "
    "Use backend='aot_eager' or eager mode for training whose gradients matter.")


class InstanceAwareGeometricTransformer(nn.Module):
    """in_proj -> N_t x [geometric encoding, cross-attention, instance masking] -> out_proj.

    The two clouds travel stacked (scene rows first), so every layer whose weights both sides share -- the
    input and output projections and each geometric encoding block with its feed-forward -- runs once over
    both: half the launches of running the clouds one after the other, the same math (the kNN graphs never
    join the clouds). Cross-attention and the masking blocks take the scene / model rows as slices.

    Forward (one scene/model pair):
        feats (N + M, in_dim): stage-3 backbone features, scene (ref) rows first, then the model's (src);
        num_ref: N;
        knn (N + M, k): each cloud's superpoint kNN in stacked indices, padded with N + M;
        embedding (N + M, k, d): geometric structure embeddings over those pairs;
        mask_embedding (N, k, d): relative term of the masking blocks' attention (rde + g) of the scene pairs;
        geo_embedding (N, k, d): geodesic distance embedding g of the scene pairs (mask head input).
    Returns a dict: ``ref_feats`` (N, out_dim), ``src_feats`` (M, out_dim), ``mask_logits`` (list of N_t
    (N, k) tensors, differentiable), ``masks`` (list of N_t (N, k) bool, detached, the attend-masks produced by
    each masking block; ``masks[-1]`` is the final instance mask).

    :meth:`compile_forward` compiles the layers with ``torch.compile`` (opt-in, ``TrainConfig.compile``): the
    stacking checks and the backend lookup stay eager in :meth:`forward`, which then calls the compiled
    :meth:`layers` with the backend's name (dynamo guards on it; looking it up inside would break the graph).
    The compiled function is not a submodule: ``state_dict`` is unchanged. With ``pad_multiple`` the scene and
    model blocks are padded to multiples of it first (:mod:`~miretr_fast.model.superpoint_padding`, exact for
    the real rows), so CUDA graph replay (``mode="reduce-overhead"``) meets a few shapes only.
    """

    _compiled = None  # torch.compile(self.layers) once compile_forward is on (a class default: not in state_dict)
    pad_multiple = 0  # > 0: the stacked superpoints are padded to multiples of it (compile_forward)
    _graph_steps = False  # mode "reduce-overhead": each call starts a new step of torch's CUDA graph trees
    _graphs = None  # TransformerGraphs once replay_cuda_graphs() is on (a class default: not in state_dict)

    def __init__(self, cfg: TransformerConfig):
        super().__init__()
        d, h, p = cfg.hidden_dim, cfg.num_heads, cfg.dropout
        self.threshold = cfg.mask_threshold
        self.in_proj = nn.Linear(cfg.input_dim, d)
        self.out_proj = nn.Linear(d, cfg.output_dim)
        self.self_attn = nn.ModuleList([LocalRPEAttention(d, h, p) for _ in range(cfg.num_modules)])
        self.self_ffn = nn.ModuleList([FeedForward(d, cfg.ffn_dim, p) for _ in range(cfg.num_modules)])
        self.cross_attn = nn.ModuleList([CrossAttention(d, h, p) for _ in range(cfg.num_modules)])
        self.cross_ffn = nn.ModuleList([FeedForward(d, cfg.ffn_dim, p) for _ in range(cfg.num_modules)])
        self.mask_attn = nn.ModuleList([LocalRPEAttention(d, h, p) for _ in range(cfg.num_modules)])
        self.mask_ffn = nn.ModuleList([FeedForward(d, cfg.ffn_dim, p) for _ in range(cfg.num_modules)])
        self.mask_head = MaskHead(d)

    def compile_forward(self, enabled: bool = True, *, backend: str = "inductor", mode: str | None = None,
                        dynamic: bool = True, pad_multiple: int = 0) -> "InstanceAwareGeometricTransformer":
        """Run :meth:`layers` through ``torch.compile(backend=backend, mode=mode, dynamic=dynamic)`` from now on
        (``enabled=False``: eager again, unpadded). ``dynamic=True`` traces the superpoint counts N, M
        symbolically, so scenes of other sizes reuse the compiled graphs. ``pad_multiple`` > 0 pads N and M up to
        multiples of it before each call (for ``mode="reduce-overhead"``: one recorded CUDA graph per padded
        shape). With ``mode="reduce-overhead"`` each call marks a new step for torch's CUDA graph trees (the
        replay overwrites the previous call's outputs): run a call's backward before the next call, as a
        training step does. Compilation happens at the first call. Returns self."""
        if isinstance(pad_multiple, bool) or not isinstance(pad_multiple, int) or pad_multiple < 0:
            raise ValueError(f"pad_multiple must be an int >= 0, got {pad_multiple!r}")
        if enabled and self._graphs is not None:
            raise ValueError("compile_forward and replay_cuda_graphs are exclusive: turn one off first")
        if enabled and backend not in ("aot_eager", "eager"):
            warnings.warn(UNVERIFIED_CODEGEN, RuntimeWarning, stacklevel=2)
        self._compiled = (torch.compile(self.layers, backend=backend, mode=mode, dynamic=dynamic)
                          if enabled else None)
        self.pad_multiple = pad_multiple if enabled else 0
        self._graph_steps = enabled and mode == "reduce-overhead"
        return self

    def replay_cuda_graphs(self, enabled: bool = True, pad_multiple: int = 64) -> "InstanceAwareGeometricTransformer":
        """Replay the training forward and backward as CUDA graphs of the eager layers
        (:class:`~miretr_fast.model.transformer_graphs.TransformerGraphs`: N and M padded to multiples of
        ``pad_multiple``, one recording per padded (N, M); no compiler, so the gradients are the eager ones).
        Only in training mode with gradients enabled; on the CPU the padded layout runs eagerly. Each call's
        backward must run before the next call (the recordings share a memory pool). Not with bf16 autocast
        (a recording refuses autocast's cache). Exclusive with :meth:`compile_forward`. Returns self."""
        from .transformer_graphs import TransformerGraphs  # noqa: PLC0415 (imports this module)

        if enabled and self._compiled is not None:
            raise ValueError("compile_forward and replay_cuda_graphs are exclusive: turn one off first")
        self._graphs = TransformerGraphs(self, pad_multiple) if enabled else None
        return self

    @property
    def is_compiled(self) -> bool:
        """Whether :meth:`compile_forward` is on."""
        return self._compiled is not None

    def forward(self, feats, num_ref: int, knn, embedding, mask_embedding, geo_embedding):
        n, total = int(num_ref), feats.shape[0]
        if not 0 <= n <= total or knn.shape[0] != total or embedding.shape[:2] != knn.shape:
            raise ValueError(f"feats ({total} rows), knn {tuple(knn.shape)} and embedding "
                             f"{tuple(embedding.shape)} must stack the same N + M superpoints, num_ref={n}")
        if self._graphs is not None and self.training and torch.is_grad_enabled():
            return self._graphs(feats, n, knn, embedding, mask_embedding, geo_embedding)
        if self._compiled is None:
            return self.layers(feats, n, knn, embedding, mask_embedding, geo_embedding)
        backend = ops.resolve_backend(None, feats.device)
        if self._graph_steps:
            torch.compiler.cudagraph_mark_step_begin()
        m = total - n
        if not self.pad_multiple or n == 0 or m == 0:  # an empty side: nothing to key-mask, no padding
            return self._compiled(feats, n, knn, embedding, mask_embedding, geo_embedding, backend)
        *padded, ref_keys, src_keys = pad_superpoints(feats, n, knn, embedding, mask_embedding, geo_embedding,
                                                      self.pad_multiple)
        out = self._compiled(*padded, backend, ref_keys, src_keys)
        return unpad_outputs(out, n, m)

    def layers(self, feats, n: int, knn, embedding, mask_embedding, geo_embedding, backend: str | None = None,
               ref_keys=None, src_keys=None):
        """The transformer proper (:meth:`forward` without its checks), with every attention op on ``backend``
        (None = the current default); what :meth:`compile_forward` compiles. ``ref_keys`` (N,) / ``src_keys``
        (M,) bool, when given, mask the cross-attention's keys (False: a padded row)."""
        total = feats.shape[0]
        ref_knn = torch.where(knn[:n] < n, knn[:n], n)  # the scene's own indices, padded with N
        ref_valid = ref_knn < n
        model_rows_open = torch.ones((total - n, knn.shape[1]), dtype=torch.bool, device=knn.device)
        x = self.in_proj(feats)
        mask = None  # M_(0): all zeros, i.e. attend to every valid neighbour
        geo_term = self.mask_head.geodesic_term(geo_embedding)
        mask_logits, masks = [], []
        for t in range(len(self.self_attn)):
            # geometric encoding (shared weights for both clouds, mask on the scene side only)
            stacked_mask = None if mask is None else torch.cat([mask, model_rows_open])
            x = self.self_ffn[t](self.self_attn[t](x, knn, embedding, stacked_mask, backend))
            ref, src = x[:n], x[n:]
            # cross-attention: ref first, then src attends to the updated ref
            ref = self.cross_ffn[t](self.cross_attn[t](ref, src, src_keys))
            src = self.cross_ffn[t](self.cross_attn[t](src, ref, ref_keys))
            # instance masking (scene only); y is not written back into ref
            y = self.mask_ffn[t](self.mask_attn[t](ref, ref_knn, mask_embedding, mask, backend))
            logits = self.mask_head(y, ref_knn, geo_term).to(geo_embedding.dtype)  # up from autocast's half
            logits = logits.masked_fill(~ref_valid, 0.0)
            mask = masks_from_logits(logits, ref_valid, self.threshold)
            mask_logits.append(logits)
            masks.append(mask)
            x = torch.cat([ref, src])
        out = self.out_proj(x)
        return {"ref_feats": out[:n], "src_feats": out[n:], "mask_logits": mask_logits, "masks": masks}
