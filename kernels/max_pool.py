"""Max-pool over neighbour lists (the strided blocks' shortcut), forward with argmax and a gather backward.

* ``max_pool_forward``: thread (m, c) walks the H slots of query m: ``out[m, c]`` = the max of
  ``features[idx, c]`` over the valid slots and 0 over padding slots (index S, a zero row), ``argmax[m, c]``
  the support index that gave it (S when the padding's zero did). Ties: the first slot in list order wins
  (strict ``>``); a NaN wins over any number, the first NaN over later ones (as torch's max propagates it).
  Channels are the fastest launch dimension: a warp reads contiguous feature rows.
* ``max_pool_backward``: thread (s, c) walks support s's segment of the transposed neighbour list (its
  referencing queries, ascending, a query once per slot naming s) and sums ``grad_out[q, c]`` over the
  queries whose ``argmax[q, c] == s``, counting a query that lists s twice once. Every gradient element is
  owned by one thread and summed in query order: deterministic, no float atomics.

Generic over float32 / float64 features; both overloads are declared at import (see ``kernels/__init__``).
"""
from typing import Any

import warp as wp

wp.set_module_options({"enable_backward": False})  # the gradient is the binding's autograd Function


@wp.kernel
def max_pool_forward(
    features: wp.array2d(dtype=Any),
    neighbor_idx: wp.array2d(dtype=wp.int64),
    write_argmax: int,
    out: wp.array2d(dtype=Any),
    argmax: wp.array2d(dtype=wp.int32),
):
    """(M, H) neighbours of (S, C) features -> out (M, C) and, when ``write_argmax``, argmax (M, C) int32 in
    [0, S]; dim = (M, C)."""
    m, c = wp.tid()
    s = features.shape[0]
    h = neighbor_idx.shape[1]
    zero = out.dtype(0.0)
    best = zero
    arg = s
    for j in range(h):
        i = int(neighbor_idx[m, j])
        v = zero
        if i < s:
            v = features[i, c]
        if j == 0 or v > best or (wp.isnan(v) and not wp.isnan(best)):
            best = v
            arg = i
    out[m, c] = best
    if write_argmax != 0:
        argmax[m, c] = wp.int32(arg)


@wp.kernel
def max_pool_backward(
    offsets: wp.array(dtype=wp.int64),
    queries: wp.array(dtype=wp.int32),
    argmax: wp.array2d(dtype=wp.int32),
    grad_out: wp.array2d(dtype=Any),
    grad_features: wp.array2d(dtype=Any),
):
    """grad_features[s, c] = sum of grad_out[q, c] over the queries q naming s with argmax[q, c] == s;
    offsets (S + 1) and queries: the transposed neighbour list; dim = (S, C)."""
    s, c = wp.tid()
    e0 = int(offsets[s])
    e1 = int(offsets[s + 1])
    acc = grad_features.dtype(0.0)
    prev = int(-1)
    for e in range(e0, e1):
        q = int(queries[e])
        # a query's slots naming s sort next to each other: count the query once
        if q != prev and int(argmax[q, c]) == s:
            acc += grad_out[q, c]
        prev = q
    grad_features[s, c] = acc


for _t in (wp.float32, wp.float64):
    wp.overload(max_pool_forward, {"features": wp.array2d(dtype=_t), "out": wp.array2d(dtype=_t)})
    wp.overload(max_pool_backward, {"grad_out": wp.array2d(dtype=_t), "grad_features": wp.array2d(dtype=_t)})
