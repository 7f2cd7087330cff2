"""GroupNorm (+ LeakyReLU) over point features (N, C), C = G groups of Cg channels, in three launches.

* ``group_partials``: thread (chunk, g) sums the group's Cg channels over the chunk's rows, shifted by the
  chunk's first value (so the squares do not cancel), into (count, mean, M2) (the lanes of a warp, 32
  consecutive groups, read one row's consecutive channels: coalesced).
* ``group_stats``: thread g merges the chunks in order (Chan et al.'s pairwise update: deterministic) into the
  group's mean and 1 / sqrt(var + eps), var biased (GroupNorm's).
* ``group_apply``: thread (i, c): y = (x - mean_g) rstd_g w_c + b_c, then LeakyReLU(slope) when ``act``.

torch's GroupNorm on this layout runs a batch norm with one block per group (32 blocks for the whole GPU);
here the statistics spread over chunks x groups threads. Generic over float32 / float64.
"""
from typing import Any

import warp as wp

wp.set_module_options({"enable_backward": False})


@wp.kernel
def group_partials(x: wp.array2d(dtype=Any), group_size: int, rows_per_chunk: int, partial: wp.array3d(dtype=Any)):
    """partial[chunk, g] = (count, mean, M2) of x[rows of chunk, g * Cg : (g + 1) * Cg]; dim = (chunks, G)."""
    chunk, g = wp.tid()
    n = x.shape[0]
    r0 = chunk * rows_per_chunk
    r1 = wp.min(r0 + rows_per_chunk, n)
    c0 = g * group_size
    shift = x[r0, c0]
    zero = shift - shift
    s1 = zero
    s2 = zero
    for r in range(r0, r1):
        for c in range(c0, c0 + group_size):
            d = x[r, c] - shift
            s1 += d
            s2 += d * d
    count = type(zero)(float((r1 - r0) * group_size))
    m = s1 / count
    partial[chunk, g, 0] = count
    partial[chunk, g, 1] = shift + m
    partial[chunk, g, 2] = wp.max(s2 - s1 * m, zero)


@wp.kernel
def group_stats(partial: wp.array3d(dtype=Any), eps: Any, stats: wp.array2d(dtype=Any)):
    """stats[g] = (mean, 1 / sqrt(var + eps)) from the chunks' (count, mean, M2), merged in chunk order."""
    g = wp.tid()
    n = partial[0, g, 0]
    mean = partial[0, g, 1]
    m2 = partial[0, g, 2]
    for chunk in range(1, partial.shape[0]):
        nb = partial[chunk, g, 0]
        delta = partial[chunk, g, 1] - mean
        total = n + nb
        mean += delta * (nb / total)
        m2 += partial[chunk, g, 2] + delta * delta * (n * nb / total)
        n = total
    stats[g, 0] = mean
    stats[g, 1] = type(eps)(1.0) / wp.sqrt(m2 / n + eps)


@wp.func
def normalized(x: Any, stats: wp.array2d(dtype=Any), g: int):
    """xhat = (x - mean_g) rstd_g."""
    return (x - stats[g, 0]) * stats[g, 1]


@wp.kernel
def group_apply(x: wp.array2d(dtype=Any), stats: wp.array2d(dtype=Any), weight: wp.array(dtype=Any),
                bias: wp.array(dtype=Any), group_size: int, act: int, slope: Any, y: wp.array2d(dtype=Any)):
    """y = (x - mean_g) rstd_g w_c + b_c (LeakyReLU(slope) when act); dim = (N, C)."""
    i, c = wp.tid()
    v = normalized(x[i, c], stats, c // group_size) * weight[c] + bias[c]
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
def channel_grad_partials(x: wp.array2d(dtype=Any), dy: wp.array2d(dtype=Any), stats: wp.array2d(dtype=Any),
                          weight: wp.array(dtype=Any), bias: wp.array(dtype=Any), group_size: int, act: int,
                          slope: Any, rows_per_chunk: int, partial: wp.array3d(dtype=Any)):
    """Backward, part 1: partial[chunk, c] = (sum of g, sum of g xhat) over the chunk's rows, g = dy through
    the activation; dim = (chunks, C)."""
    chunk, c = wp.tid()
    r0 = chunk * rows_per_chunk
    r1 = wp.min(r0 + rows_per_chunk, x.shape[0])
    grp = c // group_size
    w = weight[c]
    b = bias[c]
    zero = w - w
    s_dy = zero
    s_dy_xhat = zero
    for r in range(r0, r1):
        xhat = normalized(x[r, c], stats, grp)
        gr = activation_grad(dy[r, c], xhat, w, b, act, slope)
        s_dy += gr
        s_dy_xhat += gr * xhat
    partial[chunk, c, 0] = s_dy
    partial[chunk, c, 1] = s_dy_xhat


@wp.kernel
def channel_grads(partial: wp.array3d(dtype=Any), d_bias: wp.array(dtype=Any), d_weight: wp.array(dtype=Any)):
    """Backward, part 2: d bias_c, d weight_c = the chunks' partial sums, added in chunk order; dim = C."""
    c = wp.tid()
    s0 = partial[0, c, 0]
    s1 = partial[0, c, 1]
    for chunk in range(1, partial.shape[0]):
        s0 += partial[chunk, c, 0]
        s1 += partial[chunk, c, 1]
    d_bias[c] = s0
    d_weight[c] = s1


@wp.kernel
def group_grad_sums(d_bias: wp.array(dtype=Any), d_weight: wp.array(dtype=Any), weight: wp.array(dtype=Any),
                    group_size: int, count: Any, coefs: wp.array2d(dtype=Any)):
    """Backward, part 3: per group the means over its N * Cg elements of d xhat = g w and of d xhat * xhat,
    from the channel sums (sum_c w_c d bias_c, sum_c w_c d weight_c); dim = G."""
    g = wp.tid()
    c0 = g * group_size
    s1 = weight[c0] * d_bias[c0]
    s2 = weight[c0] * d_weight[c0]
    for c in range(c0 + 1, c0 + group_size):
        s1 += weight[c] * d_bias[c]
        s2 += weight[c] * d_weight[c]
    coefs[g, 0] = s1 / count
    coefs[g, 1] = s2 / count


@wp.kernel
def group_input_grad(x: wp.array2d(dtype=Any), dy: wp.array2d(dtype=Any), stats: wp.array2d(dtype=Any),
                     weight: wp.array(dtype=Any), bias: wp.array(dtype=Any), coefs: wp.array2d(dtype=Any),
                     group_size: int, act: int, slope: Any, dx: wp.array2d(dtype=Any)):
    """Backward, part 4: dx = rstd (g w - mean(g w) - xhat mean(g w xhat)); dim = (N, C)."""
    i, c = wp.tid()
    grp = c // group_size
    w = weight[c]
    xhat = normalized(x[i, c], stats, grp)
    gr = activation_grad(dy[i, c], xhat, w, bias[c], act, slope)
    dx[i, c] = (gr * w - coefs[grp, 0] - xhat * coefs[grp, 1]) * stats[grp, 1]
