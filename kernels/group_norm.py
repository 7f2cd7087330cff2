"""GroupNorm (+ LeakyReLU) over point features (N, C), C = G groups of Cg channels, in three launches.

* ``group_partials``: thread (chunk, g) sums the group's Cg channels over the chunk's rows, shifted by the
  chunk's first value (so the squares do not cancel), into (count, mean, M2) (the lanes of a warp, 32
  consecutive groups, read one row's consecutive channels: coalesced).
* ``group_stats``: thread g merges the chunks in order (Chan et al.'s pairwise update: deterministic) into the
  group's mean, 1 / sqrt(var + eps) and element count, var biased (GroupNorm's).
* ``group_apply``: thread (i, c): y = (x - mean_g) rstd_g w_c + b_c, then LeakyReLU(slope) when ``act``.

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
                   rows_per_chunk: int, partial: wp.array3d(dtype=Any)):
    """partial[chunk, g] = (count, mean, M2) of x[valid rows of chunk, g * Cg : (g + 1) * Cg] ((0, 0, 0) for a
    chunk without one); dim = (chunks, G)."""
    chunk, g = wp.tid()
    n = x.shape[0]
    r0 = chunk * rows_per_chunk
    r1 = wp.min(r0 + rows_per_chunk, n)
    c0 = g * group_size
    zero = x[r0, c0] - x[r0, c0]
    if masked != 0:
        zero = type(zero)(0.0)  # an invalid row may hold NaN
    shift = zero
    s1 = zero
    s2 = zero
    rows = int(0)
    for r in range(r0, r1):
        if is_valid(valid, masked, r):
            if rows == 0:
                shift = x[r, c0]
            rows += 1
            for c in range(c0, c0 + group_size):
                d = x[r, c] - shift
                s1 += d
                s2 += d * d
    if rows == 0:
        partial[chunk, g, 0] = zero
        partial[chunk, g, 1] = zero
        partial[chunk, g, 2] = zero
    else:
        count = type(zero)(float(rows * group_size))
        m = s1 / count
        partial[chunk, g, 0] = count
        partial[chunk, g, 1] = shift + m
        partial[chunk, g, 2] = wp.max(s2 - s1 * m, zero)


@wp.kernel
def group_stats(partial: wp.array3d(dtype=Any), eps: Any, stats: wp.array2d(dtype=Any)):
    """stats[g] = (mean, 1 / sqrt(var + eps), count) from the chunks' (count, mean, M2), merged in chunk order
    (empty chunks skipped; no element at all: mean 0, var 0, count 0)."""
    g = wp.tid()
    zero = eps - eps
    n = zero
    mean = zero
    m2 = zero
    for chunk in range(partial.shape[0]):
        nb = partial[chunk, g, 0]
        if nb > zero:
            delta = partial[chunk, g, 1] - mean
            total = n + nb
            mean += delta * (nb / total)
            m2 += partial[chunk, g, 2] + delta * delta * (n * nb / total)
            n = total
    stats[g, 0] = mean
    stats[g, 1] = type(eps)(1.0) / wp.sqrt(m2 / wp.max(n, type(eps)(1.0)) + eps)
    stats[g, 2] = n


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
    """Backward, part 1: partial[chunk, c] = (sum of g, sum of g xhat) over the chunk's valid rows, and the sum
    of g over its invalid rows (their output is b: xhat 0), g = dy through the activation; dim = (chunks, C)."""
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
    partial[chunk, c, 0] = s_dy
    partial[chunk, c, 1] = s_dy_xhat
    partial[chunk, c, 2] = s_dy_invalid


@wp.kernel
def channel_grads(partial: wp.array3d(dtype=Any), valid_dy: wp.array(dtype=Any), d_bias: wp.array(dtype=Any),
                  d_weight: wp.array(dtype=Any)):
    """Backward, part 2: the chunks' partial sums added in chunk order: valid_dy_c (sum of g over the valid
    rows), d bias_c (over all rows), d weight_c; dim = C."""
    c = wp.tid()
    s0 = partial[0, c, 0]
    s1 = partial[0, c, 1]
    s2 = partial[0, c, 2]
    for chunk in range(1, partial.shape[0]):
        s0 += partial[chunk, c, 0]
        s1 += partial[chunk, c, 1]
        s2 += partial[chunk, c, 2]
    valid_dy[c] = s0
    d_bias[c] = s0 + s2
    d_weight[c] = s1


@wp.kernel
def group_grad_sums(valid_dy: wp.array(dtype=Any), d_weight: wp.array(dtype=Any), weight: wp.array(dtype=Any),
                    stats: wp.array2d(dtype=Any), group_size: int, coefs: wp.array2d(dtype=Any)):
    """Backward, part 3: per group the means over its valid N * Cg elements (the count in stats[g, 2]) of
    d xhat = g w and of d xhat * xhat, from the channel sums (sum_c w_c valid_dy_c, sum_c w_c d weight_c);
    dim = G."""
    g = wp.tid()
    c0 = g * group_size
    s1 = weight[c0] * valid_dy[c0]
    s2 = weight[c0] * d_weight[c0]
    for c in range(c0 + 1, c0 + group_size):
        s1 += weight[c] * valid_dy[c]
        s2 += weight[c] * d_weight[c]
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
