"""GroupNorm (+ LeakyReLU) over point features (N, C), C = G groups of Cg channels, in three launches.

* ``group_partials``: thread (chunk, g) sums the group's Cg channels over the chunk's few rows (~64 elements) into
  float64 (count, sum, sum of squares) (the lanes of a warp, consecutive groups, read one row's consecutive
  channels: coalesced); the binding adds the chunks up with one torch column sum (deterministic, parallel);
* ``group_stats``: thread g: the group's mean, 1 / sqrt(var + eps) and element count, var biased (GroupNorm's)
  as E[x^2] - mean^2 in float64 (for float32 input exact to its precision unless |mean| / std > ~1e4);
* ``group_apply``: thread (i, c): y = (x - mean_g) rstd_g w_c + b_c, then LeakyReLU(slope) when ``act``.

The backward: ``channel_grad_partials`` (per chunk of ~64 rows and channel: the sums of d y through the
activation, and of it times xhat), one torch column sum over the chunks, ``group_grad_sums`` (per group) and
``group_input_grad`` (per element). Tens of thousands of threads per launch at the bin model's sizes: the first
design merged at most 256 chunks serially per group / channel and left the GPU waiting on a few thousand
threads (127 us per backward partials launch, run 46, H100).

Every kernel also takes a row mask (``valid``, uint8, read only when ``masked`` is 1): the statistics then run
over the valid rows alone (empty chunks merge as nothing), an invalid row comes out as ``b_c`` (then the
activation) whatever it holds, and the backward gives it no input gradient (its ``d b`` still counts: its
output is ``b``). That is the padded layout of the backbone's CUDA graphs (:mod:`miretr_fast.model.backbone_graphs`),
where the number of valid rows lives on the device.

torch's GroupNorm on this layout runs a batch norm with one block per group (32 blocks for the whole GPU);
here the statistics spread over chunks x groups threads. Generic over float32 / float64.
"""
from typing import Any

import warp as wp

wp.set_module_options({"enable_backward": False})


@wp.func
def is_valid(valid: wp.array(dtype=wp.uint8), masked: int, r: int):
    """Row r takes part (no mask, or its mask byte set)."""
    return masked == 0 or valid[r] != wp.uint8(0)


@wp.kernel
def group_partials(x: wp.array2d(dtype=Any), valid: wp.array(dtype=wp.uint8), masked: int, group_size: int,
                   rows_per_chunk: int, partial: wp.array3d(dtype=wp.float64)):
    """partial[chunk, g] = (count, sum, sum of squares) of x[valid rows of chunk, g * Cg : (g + 1) * Cg], in
    float64 whatever the dtype of x; dim = (chunks, G)."""
    chunk, g = wp.tid()
    r0 = chunk * rows_per_chunk
    r1 = wp.min(r0 + rows_per_chunk, x.shape[0])
    c0 = g * group_size
    s1 = wp.float64(0.0)
    s2 = wp.float64(0.0)
    rows = int(0)
    for r in range(r0, r1):
        if is_valid(valid, masked, r):
            rows += 1
            for c in range(c0, c0 + group_size):
                v = wp.float64(x[r, c])
                s1 += v
                s2 += v * v
    partial[chunk, g, 0] = wp.float64(rows * group_size)
    partial[chunk, g, 1] = s1
    partial[chunk, g, 2] = s2


@wp.kernel
def group_stats(totals: wp.array2d(dtype=wp.float64), eps: Any, stats: wp.array2d(dtype=Any)):
    """stats[g] = (mean, 1 / sqrt(var + eps), count) from the group's float64 (count, sum, sum of squares)
    (no element: mean 0, var 0, count 0); dim = G."""
    g = wp.tid()
    n = totals[g, 0]
    scale = wp.float64(1.0) / wp.max(n, wp.float64(1.0))
    mean = totals[g, 1] * scale
    var = wp.max(totals[g, 2] * scale - mean * mean, wp.float64(0.0))
    stats[g, 0] = type(eps)(mean)
    stats[g, 1] = type(eps)(wp.float64(1.0) / wp.sqrt(var + wp.float64(eps)))
    stats[g, 2] = type(eps)(n)


@wp.func
def normalized(x: Any, stats: wp.array2d(dtype=Any), g: int):
    """xhat = (x - mean_g) rstd_g."""
    return (x - stats[g, 0]) * stats[g, 1]


@wp.kernel
def group_apply(x: wp.array2d(dtype=Any), valid: wp.array(dtype=wp.uint8), masked: int, stats: wp.array2d(dtype=Any),
                weight: wp.array(dtype=Any), bias: wp.array(dtype=Any), group_size: int, act: int, slope: Any,
                y: wp.array2d(dtype=Any)):
    """y = (x - mean_g) rstd_g w_c + b_c (b_c for an invalid row), LeakyReLU(slope) when act; dim = (N, C)."""
    i, c = wp.tid()
    v = bias[c]
    if is_valid(valid, masked, i):
        v = normalized(x[i, c], stats, c // group_size) * weight[c] + v
    if act != 0 and v < type(v)(0.0):
        v = v * slope
    y[i, c] = v


@wp.func
def activation_grad(dy: Any, xhat: Any, w: Any, b: Any, act: int, slope: Any):
    """dy through LeakyReLU(slope) at the pre-activation xhat w + b (when act)."""
    if act != 0 and xhat * w + b <= type(dy)(0.0):
        return dy * slope
    return dy


@wp.kernel
def channel_grad_partials(x: wp.array2d(dtype=Any), valid: wp.array(dtype=wp.uint8), masked: int,
                          dy: wp.array2d(dtype=Any), stats: wp.array2d(dtype=Any), weight: wp.array(dtype=Any),
                          bias: wp.array(dtype=Any), group_size: int, act: int, slope: Any, rows_per_chunk: int,
                          partial: wp.array3d(dtype=Any)):
    """Backward, part 1: partial[:, chunk, c] = (sum of g, sum of g xhat) over the chunk's valid rows, and the
    sum of g over its invalid rows (their output is b: xhat 0), g = dy through the activation; dim = (chunks, C)."""
    chunk, c = wp.tid()
    r0 = chunk * rows_per_chunk
    r1 = wp.min(r0 + rows_per_chunk, x.shape[0])
    grp = c // group_size
    w = weight[c]
    b = bias[c]
    zero = w - w
    s_dy = zero
    s_dy_xhat = zero
    s_dy_invalid = zero
    for r in range(r0, r1):
        if is_valid(valid, masked, r):
            xhat = normalized(x[r, c], stats, grp)
            gr = activation_grad(dy[r, c], xhat, w, b, act, slope)
            s_dy += gr
            s_dy_xhat += gr * xhat
        else:
            s_dy_invalid += activation_grad(dy[r, c], zero, w, b, act, slope)
    partial[0, chunk, c] = s_dy
    partial[1, chunk, c] = s_dy_xhat
    partial[2, chunk, c] = s_dy_invalid


@wp.kernel
def group_grad_sums(sums: wp.array2d(dtype=Any), weight: wp.array(dtype=Any), stats: wp.array2d(dtype=Any),
                    group_size: int, d_bias: wp.array(dtype=Any), d_weight: wp.array(dtype=Any),
                    coefs: wp.array2d(dtype=Any)):
    """Backward, part 2 (after the chunk sums, ``sums`` (3, C): the valid rows' sum of g, of g xhat, the invalid
    rows' sum of g): per group its channels' d bias (all rows) and d weight, and the means over its valid
    N * Cg elements (the count in stats[g, 2]) of d xhat = g w and of d xhat * xhat
    (sum_c w_c valid g_c, sum_c w_c d weight_c); dim = G."""
    g = wp.tid()
    c0 = g * group_size
    s1 = weight[c0] - weight[c0]
    s2 = s1
    for c in range(c0, c0 + group_size):
        d_bias[c] = sums[0, c] + sums[2, c]
        d_weight[c] = sums[1, c]
        s1 += weight[c] * sums[0, c]
        s2 += weight[c] * sums[1, c]
    count = stats[g, 2]
    if count > s1 - s1:
        coefs[g, 0] = s1 / count
        coefs[g, 1] = s2 / count
    else:
        coefs[g, 0] = s1 - s1
        coefs[g, 1] = s1 - s1


@wp.kernel
def group_input_grad(x: wp.array2d(dtype=Any), valid: wp.array(dtype=wp.uint8), masked: int,
                     dy: wp.array2d(dtype=Any), stats: wp.array2d(dtype=Any), weight: wp.array(dtype=Any),
                     bias: wp.array(dtype=Any), coefs: wp.array2d(dtype=Any), group_size: int, act: int,
                     slope: Any, dx: wp.array2d(dtype=Any)):
    """Backward, part 4: dx = rstd (g w - mean(g w) - xhat mean(g w xhat)) (0 for an invalid row);
    dim = (N, C)."""
    i, c = wp.tid()
    w = weight[c]
    if is_valid(valid, masked, i):
        grp = c // group_size
        xhat = normalized(x[i, c], stats, grp)
        gr = activation_grad(dy[i, c], xhat, w, bias[c], act, slope)
        dx[i, c] = (gr * w - coefs[grp, 0] - xhat * coefs[grp, 1]) * stats[grp, 1]
    else:
        dx[i, c] = w - w
