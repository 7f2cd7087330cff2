"""Masked local attention kernels: scores, softmax + weighted sum, and the backward pass.

Launched by :mod:`miretr_fast.bindings.attention`. Shapes: queries q (N, H, D); keys/values k, v (M, H, D);
neighbour lists nbr (N, K) int64 padded with M; optional rel (N, K, H, D), bias (N, K, H).

Forward (four launches, all gathers; nothing of size (N, K, H, D) is written):

1. ``row_keep``: per query row, which neighbours take part (valid and kept by the mask; a row whose valid
   neighbours are all masked falls back to all its valid neighbours);
2. ``attention_scores``: one thread per (query, neighbour, head) gathers k[j] (+ rel) on the fly and writes the
   score (N, H, K), the only intermediate of the forward: gathered keys/values are never materialised;
3. ``row_softmax``: one thread per (query, head) turns its K scores into weights in place (max-subtracted
   exponentials) and stores the row's logsumexp, the only statistic the backward keeps;
4. ``weighted_sum``: one thread per (query, head, channel); the D threads of a (query, head) read the same K
   weights (a broadcast from cache), so reads of v[j, h, :] and writes of out are coalesced.

Backward (three launches): ``attention_backward_rows`` recomputes each probability from q, k, rel, bias and the
logsumexp, and forms dS = P * (dP - delta) with delta[i, h] = sum(dout * out) (+ sum(weights * dweights) when
the weights are used), computed once per row by the binding;
``attention_grad_q`` gathers dq; ``attention_grad_kv`` gives dk, dv by walking a key -> (query, slot) list
sorted by key (built by a stable sort in the binding), so the scatter into keys is a deterministic gather with
no float atomics.
"""
from typing import Any

import warp as wp

wp.set_module_options({"enable_backward": False})


@wp.kernel
def row_keep(
    nbr: wp.array2d(dtype=wp.int64),
    mask: wp.array2d(dtype=wp.bool),
    has_mask: int,
    num_keys: wp.int64,
    keep: wp.array2d(dtype=wp.int32),
):
    """keep[i, c] = 1 when neighbour slot c of query i takes part in the softmax."""
    i = wp.tid()
    kk = nbr.shape[1]
    kept = int(0)
    for c in range(kk):
        ok = int(0)
        if nbr[i, c] < num_keys:
            ok = 1
            if has_mask != 0:
                if not mask[i, c]:
                    ok = 0
        keep[i, c] = ok
        kept += ok
    if kept == 0 and has_mask != 0:
        # every valid neighbour is masked: attend to all valid neighbours (the authors' rule)
        for c in range(kk):
            if nbr[i, c] < num_keys:
                keep[i, c] = 1


@wp.func
def score(
    q: wp.array3d(dtype=Any),
    k: wp.array3d(dtype=Any),
    rel: wp.array4d(dtype=Any),
    bias: wp.array3d(dtype=Any),
    i: int,
    c: int,
    h: int,
    j: int,
    has_rel: int,
    has_bias: int,
    scale: Any,
):
    """q_i . (k_j + rel_ic) * scale + bias_ic for head h."""
    s = q.dtype(0.0)
    if has_rel != 0:
        for d in range(q.shape[2]):
            s += q[i, h, d] * (k[j, h, d] + rel[i, c, h, d])
    else:
        for d in range(q.shape[2]):
            s += q[i, h, d] * k[j, h, d]
    s = s * scale
    if has_bias != 0:
        s += bias[i, c, h]
    return s


@wp.kernel
def attention_scores(
    q: wp.array3d(dtype=Any),
    k: wp.array3d(dtype=Any),
    rel: wp.array4d(dtype=Any),
    bias: wp.array3d(dtype=Any),
    nbr: wp.array2d(dtype=wp.int64),
    keep: wp.array2d(dtype=wp.int32),
    has_rel: int,
    has_bias: int,
    scale: Any,
    scores: wp.array3d(dtype=Any),
):
    """scores[i, h, c] for the kept slots (others are never read). Launch dim (N, K, H)."""
    i, c, h = wp.tid()
    if keep[i, c] != 0:
        j = int(nbr[i, c])
        scores[i, h, c] = score(q, k, rel, bias, i, c, h, j, has_rel, has_bias, scale)


@wp.kernel
def row_softmax(
    scores: wp.array3d(dtype=Any),
    keep: wp.array2d(dtype=wp.int32),
    lse: wp.array2d(dtype=Any),
):
    """In place: scores[i, h] -> softmax weights over the kept slots (0 elsewhere); lse[i, h] = logsumexp
    (0 for a row without kept slots, whose weights are all 0). Launch dim (N, H)."""
    i, h = wp.tid()
    kk = keep.shape[1]
    zero = scores.dtype(0.0)
    mx = zero
    found = int(0)
    for c in range(kk):
        if keep[i, c] != 0:
            s = scores[i, h, c]
            if found == 0 or s > mx:
                mx = s
            found = 1
    total = zero
    for c in range(kk):
        e = zero
        if keep[i, c] != 0:
            e = wp.exp(scores[i, h, c] - mx)
        scores[i, h, c] = e
        total += e
    if found == 0:
        lse[i, h] = zero
        return
    inv = scores.dtype(1.0) / total
    for c in range(kk):
        scores[i, h, c] = scores[i, h, c] * inv
    lse[i, h] = mx + wp.log(total)


@wp.kernel
def weighted_sum(
    weights: wp.array3d(dtype=Any),
    v: wp.array3d(dtype=Any),
    nbr: wp.array2d(dtype=wp.int64),
    keep: wp.array2d(dtype=wp.int32),
    out: wp.array3d(dtype=Any),
):
    """out[i, h, d] = sum_c weights[i, h, c] v[nbr[i, c], h, d]; the D threads of a (query, head) share the
    weight reads and read v rows coalesced. Launch dim (N, H, D)."""
    i, h, d = wp.tid()
    acc = weights.dtype(0.0)
    for c in range(nbr.shape[1]):
        if keep[i, c] != 0:
            acc += weights[i, h, c] * v[int(nbr[i, c]), h, d]
    out[i, h, d] = acc


@wp.kernel
def attention_backward_rows(
    q: wp.array3d(dtype=Any),
    k: wp.array3d(dtype=Any),
    v: wp.array3d(dtype=Any),
    rel: wp.array4d(dtype=Any),
    bias: wp.array3d(dtype=Any),
    nbr: wp.array2d(dtype=wp.int64),
    keep: wp.array2d(dtype=wp.int32),
    lse: wp.array2d(dtype=Any),
    grad_out: wp.array3d(dtype=Any),
    grad_weights: wp.array3d(dtype=Any),
    delta: wp.array2d(dtype=Any),
    has_rel: int,
    has_bias: int,
    has_grad_weights: int,
    want_grad_rel: int,
    want_grad_bias: int,
    scale: Any,
    prob: wp.array3d(dtype=Any),
    dscore: wp.array3d(dtype=Any),
    grad_rel: wp.array4d(dtype=Any),
    grad_bias: wp.array3d(dtype=Any),
):
    """Per (query, slot, head): P, dS = P (dP - delta), d rel, d bias. Launch dim (N, K, H)."""
    i, c, h = wp.tid()
    zero = q.dtype(0.0)
    p = zero
    ds = zero
    if keep[i, c] != 0:
        j = int(nbr[i, c])
        p = wp.exp(score(q, k, rel, bias, i, c, h, j, has_rel, has_bias, scale) - lse[i, h])
        dp = zero
        for d in range(q.shape[2]):
            dp += grad_out[i, h, d] * v[j, h, d]
        if has_grad_weights != 0:
            dp += grad_weights[i, h, c]
        ds = p * (dp - delta[i, h])
    prob[i, h, c] = p
    dscore[i, h, c] = ds
    if want_grad_rel != 0:
        g = ds * scale
        for d in range(q.shape[2]):
            grad_rel[i, c, h, d] = g * q[i, h, d]
    if want_grad_bias != 0:
        grad_bias[i, c, h] = ds


@wp.kernel
def attention_grad_q(
    k: wp.array3d(dtype=Any),
    rel: wp.array4d(dtype=Any),
    nbr: wp.array2d(dtype=wp.int64),
    keep: wp.array2d(dtype=wp.int32),
    dscore: wp.array3d(dtype=Any),
    has_rel: int,
    scale: Any,
    grad_q: wp.array3d(dtype=Any),
):
    """dq[i, h, d] = scale * sum_c dS[i, h, c] (k[j, h, d] + rel[i, c, h, d]). Launch dim (N, H, D)."""
    i, h, d = wp.tid()
    acc = k.dtype(0.0)
    for c in range(nbr.shape[1]):
        if keep[i, c] != 0:
            key = k[int(nbr[i, c]), h, d]
            if has_rel != 0:
                key += rel[i, c, h, d]
            acc += dscore[i, h, c] * key
    grad_q[i, h, d] = acc * scale


@wp.kernel
def attention_grad_kv(
    q: wp.array3d(dtype=Any),
    grad_out: wp.array3d(dtype=Any),
    prob: wp.array3d(dtype=Any),
    dscore: wp.array3d(dtype=Any),
    starts: wp.array(dtype=wp.int64),
    slots: wp.array(dtype=wp.int64),
    num_slots: int,
    scale: Any,
    grad_k: wp.array3d(dtype=Any),
    grad_v: wp.array3d(dtype=Any),
):
    """dk[j] = scale * sum dS q_i, dv[j] = sum P dout_i over the (query i, slot c) pairs listing key j, in
    increasing flat-slot order (deterministic). Launch dim (M, H, D)."""
    j, h, d = wp.tid()
    dk = q.dtype(0.0)
    dv = q.dtype(0.0)
    for t in range(int(starts[j]), int(starts[j + 1])):
        flat = int(slots[t])
        i = flat // num_slots
        c = flat - i * num_slots
        dk += dscore[i, h, c] * q[i, h, d]
        dv += prob[i, h, c] * grad_out[i, h, d]
    grad_k[j, h, d] = dk * scale
    grad_v[j, h, d] = dv


def _overloads():
    for t in (wp.float32, wp.float64):
        a2, a3, a4 = wp.array2d(dtype=t), wp.array3d(dtype=t), wp.array4d(dtype=t)
        wp.overload(attention_scores, {"q": a3, "k": a3, "rel": a4, "bias": a3, "scale": t, "scores": a3})
        wp.overload(row_softmax, {"scores": a3, "lse": a2})
        wp.overload(weighted_sum, {"weights": a3, "v": a3, "out": a3})
        wp.overload(attention_backward_rows, {
            "q": a3, "k": a3, "v": a3, "rel": a4, "bias": a3, "lse": a2, "grad_out": a3,
            "grad_weights": a3, "delta": a2, "scale": t, "prob": a3, "dscore": a3, "grad_rel": a4,
            "grad_bias": a3,
        })
        wp.overload(attention_grad_q, {"k": a3, "rel": a4, "dscore": a3, "scale": t, "grad_q": a3})
        wp.overload(attention_grad_kv, {
            "q": a3, "grad_out": a3, "prob": a3, "dscore": a3, "scale": t, "grad_k": a3, "grad_v": a3,
        })


_overloads()
