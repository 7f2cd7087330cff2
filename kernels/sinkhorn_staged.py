"""Staged Sinkhorn kernels (``bindings.sinkhorn.FAMILY = "staged"``): the scores and the current duals in
shared memory, a thread per line, a max-free inner loop. Same contracts as the other families of
:mod:`kernels.sinkhorn` (same U/V slots, so every backward reads every forward's duals).

Why this layout: in the other families every entry of a half-step costs a global dual load with its address
arithmetic, a staged/global branch and a share of the cross-thread merges; here the dual is a shared-memory
broadcast and a thread owns a whole line, so the inner loop is two shared loads, two adds and one
``ex2.approx`` (MUFU) per entry, four independent accumulators, no branch, and no merge.

* The first ``srows`` rows of the fp32 scores are staged once, multiplied by log2(e), in a float32 tile with
  row stride ``ns = N | 1`` (odd): a warp's 32 threads reading 32 rows at one column, or 32 columns of one
  row, hit 32 different banks. 208 KB hold 207 of the 256 rows of a 257 x 257 problem; the other rows are
  read from L1/L2 (rows from the transposed copy on CUDA, columns from the scores: coalesced either way).
* Those global rows are latency-bound (an L2 round trip per four entries), so in a row half-step each one is
  split over K <= 4 threads (consecutive lanes: consecutive rows) whose partial sums meet in a shared tile;
  a thread per staged row and one for the dustbin row run beside them in the same round. The column
  half-step is a thread per column (its staged entries from the tile, the rest coalesced from L2).
* The duals live in shared tiles in log2 units (``us`` = u log2 e, ``vs`` = v log2 e; invalid lines -inf,
  so they drop out of every sum without a mask test); lines up to STAGED_LINES long.
* Shift: a line's sum is taken relative to its previous log-sum-exp (read back from its stored dual), as in
  the shift kernels of :mod:`kernels.sinkhorn`; a sum outside [2^-40, 2^40] (duals that moved by more than
  40 bits, the first iterations of extreme inputs) makes the line's thread redo it exactly with a running
  maximum. The first iteration is always exact.
* Every shared write is a block barrier in Warp, so writes sit in block-uniform control flow: idle lanes
  write a spare slot. Two or three barriers per half-step.

:func:`sinkhorn_backward_duals_staged` is the reverse sweep of :func:`kernels.sinkhorn.sinkhorn_backward_duals`
on the same layout (adjoints and shifted duals in shared memory; the softmax weights are <= 1, so no shift
is needed). Deterministic: no atomics, every value has one owner.
"""
from typing import Any

import warp as wp

from .sinkhorn import FILL, LOG2E, SHIFT_HI, SHIFT_LO, ex2, log_mu, row_valid, sync_block

wp.set_module_options({"enable_backward": False})

STAGED_BLOCK_DIM = 416  # 13 warps: at 257 x 257, 207 staged rows + the dustbin + 4 slices of the 49 others
STAGED_LINES = wp.constant(320)  # longest line (M + 1 or N + 1) the dual tiles hold; longer: other families
STAGED_FLOATS = wp.constant(52 * 1024)  # fp32 staging tile, 208 KB: with the dual and partial-sum tiles the
# fp64 backward needs 227,416 bytes of the 232,448 an H100/H200 block may have (Warp's module metadata)
STAGED_MAX_SLICES = wp.constant(4)  # threads per global row in a row half-step
# tile shapes (+ the spare slot that idle lanes write)
STAGED_TILE = wp.constant(52 * 1024 + 1)
STAGED_DUALS = wp.constant(320 + 1)
STAGED_PARTS = wp.constant(512 + 1)  # partial sums of the sliced rows; block_dim <= 512
LN2 = wp.constant(0.6931471805599453)


# --- fast line sums: sum_k [w_k] ex2(x_k + d_k + shift) over one line's entries x_k (log2 units) ----------

@wp.func
def tile_line_sum(zs: Any, base: int, stride: int, count: int, d: Any, shift: Any):
    """sum_{k < count} ex2(zs[base + k stride] + d[k] + shift)."""
    s0 = shift - shift
    s1 = s0
    s2 = s0
    s3 = s0
    n4 = count - count % 4
    for k in range(0, n4, 4):
        p = base + k * stride
        s0 += ex2(type(shift)(zs[p]) + d[k] + shift)
        s1 += ex2(type(shift)(zs[p + stride]) + d[k + 1] + shift)
        s2 += ex2(type(shift)(zs[p + 2 * stride]) + d[k + 2] + shift)
        s3 += ex2(type(shift)(zs[p + 3 * stride]) + d[k + 3] + shift)
    for k in range(n4, count):
        s0 += ex2(type(shift)(zs[base + k * stride]) + d[k] + shift)
    return (s0 + s1) + (s2 + s3)


@wp.func
def tile_line_wsum(zs: Any, base: int, stride: int, count: int, w: Any, d: Any, shift: Any):
    """sum_{k < count} w[k] ex2(zs[base + k stride] + d[k] + shift)."""
    s0 = shift - shift
    s1 = s0
    s2 = s0
    s3 = s0
    n4 = count - count % 4
    for k in range(0, n4, 4):
        p = base + k * stride
        s0 += w[k] * ex2(type(shift)(zs[p]) + d[k] + shift)
        s1 += w[k + 1] * ex2(type(shift)(zs[p + stride]) + d[k + 1] + shift)
        s2 += w[k + 2] * ex2(type(shift)(zs[p + 2 * stride]) + d[k + 2] + shift)
        s3 += w[k + 3] * ex2(type(shift)(zs[p + 3 * stride]) + d[k + 3] + shift)
    for k in range(n4, count):
        s0 += w[k] * ex2(type(shift)(zs[base + k * stride]) + d[k] + shift)
    return (s0 + s1) + (s2 + s3)


@wp.func
def global_value(z: wp.array3d(dtype=Any), b: int, fixed: int, k: int, along_first: int):
    if along_first != 0:
        return z[b, k, fixed]
    return z[b, fixed, k]


@wp.func
def global_line_sum(z: wp.array3d(dtype=Any), b: int, fixed: int, start: int, step: int, count: int,
                    along_first: int, d: Any, shift: Any):
    """sum over k = start, start + step, ... < count of ex2(z_k log2 e + d[k] + shift), z_k = z[b, k, fixed]
    (``along_first``) or z[b, fixed, k]. Four loads in flight per step: these entries come from L2, so
    latency, not bandwidth, bounds a thread's share of a line."""
    l2e = type(shift)(LOG2E)
    s0 = shift - shift
    s1 = s0
    s2 = s0
    s3 = s0
    k = start
    while k + 3 * step < count:
        x0 = global_value(z, b, fixed, k, along_first)
        x1 = global_value(z, b, fixed, k + step, along_first)
        x2 = global_value(z, b, fixed, k + 2 * step, along_first)
        x3 = global_value(z, b, fixed, k + 3 * step, along_first)
        s0 += ex2(x0 * l2e + d[k] + shift)
        s1 += ex2(x1 * l2e + d[k + step] + shift)
        s2 += ex2(x2 * l2e + d[k + 2 * step] + shift)
        s3 += ex2(x3 * l2e + d[k + 3 * step] + shift)
        k += 4 * step
    while k < count:
        s0 += ex2(global_value(z, b, fixed, k, along_first) * l2e + d[k] + shift)
        k += step
    return (s0 + s1) + (s2 + s3)


@wp.func
def global_line_wsum(z: wp.array3d(dtype=Any), b: int, fixed: int, start: int, step: int, count: int,
                     along_first: int, w: Any, d: Any, shift: Any):
    """sum over k = start, start + step, ... < count of w[k] ex2(z_k log2 e + d[k] + shift), z_k as in
    :func:`global_line_sum`."""
    l2e = type(shift)(LOG2E)
    s0 = shift - shift
    s1 = s0
    k = start
    while k + step < count:
        x0 = global_value(z, b, fixed, k, along_first)
        x1 = global_value(z, b, fixed, k + step, along_first)
        s0 += w[k] * ex2(x0 * l2e + d[k] + shift)
        s1 += w[k + step] * ex2(x1 * l2e + d[k + step] + shift)
        k += 2 * step
    if k < count:
        s0 += w[k] * ex2(global_value(z, b, fixed, k, along_first) * l2e + d[k] + shift)
    return s0 + s1


@wp.func
def const_line_sum(x: Any, count: int, d: Any, shift: Any):
    """sum_{k < count} ex2(x + d[k] + shift): the dustbin row or column."""
    s0 = shift - shift
    s1 = s0
    for k in range(0, count - 1, 2):
        s0 += ex2(x + d[k] + shift)
        s1 += ex2(x + d[k + 1] + shift)
    if count % 2 == 1:
        s0 += ex2(x + d[count - 1] + shift)
    return s0 + s1


@wp.func
def const_line_wsum(x: Any, count: int, w: Any, d: Any, shift: Any):
    """sum_{k < count} w[k] ex2(x + d[k] + shift)."""
    s0 = shift - shift
    for k in range(count):
        s0 += w[k] * ex2(x + d[k] + shift)
    return s0


@wp.func
def row_sum(zs: Any, ns: int, srows: int, rows_src: wp.array3d(dtype=Any), rows_transposed: int, b: int, i: int,
            M: int, N: int, a2: Any, d: Any, shift: Any):
    """sum over j <= N of ex2(Z'_ij + d[j] + shift) for row i (Z' = Z log2 e, dustbin entries a2)."""
    s = ex2(a2 + d[N] + shift)
    if i == M:
        s += const_line_sum(a2, N, d, shift)
    elif i < srows:
        s += tile_line_sum(zs, i * ns, 1, N, d, shift)
    else:
        s += global_line_sum(rows_src, b, i, 0, 1, N, rows_transposed, d, shift)
    return s


@wp.func
def col_sum(zs: Any, ns: int, srows: int, scores: wp.array3d(dtype=Any), b: int, j: int, M: int, N: int, a2: Any,
            d: Any, shift: Any):
    """sum over i <= M of ex2(Z'_ij + d[i] + shift) for column j."""
    s = ex2(a2 + d[M] + shift)
    if j == N:
        s += const_line_sum(a2, M, d, shift)
    else:
        s += tile_line_sum(zs, j, ns, srows, d, shift)
        s += global_line_sum(scores, b, j, srows, 1, M, 1, d, shift)
    return s


@wp.func
def row_wsum(zs: Any, ns: int, srows: int, rows_src: wp.array3d(dtype=Any), rows_transposed: int, b: int, i: int,
             M: int, N: int, a2: Any, w: Any, d: Any, shift: Any):
    """sum over j <= N of w[j] ex2(Z'_ij + d[j] + shift) for row i."""
    s = w[N] * ex2(a2 + d[N] + shift)
    if i == M:
        s += const_line_wsum(a2, N, w, d, shift)
    elif i < srows:
        s += tile_line_wsum(zs, i * ns, 1, N, w, d, shift)
    else:
        s += global_line_wsum(rows_src, b, i, 0, 1, N, rows_transposed, w, d, shift)
    return s


@wp.func
def col_wsum(zs: Any, ns: int, srows: int, scores: wp.array3d(dtype=Any), b: int, j: int, M: int, N: int, a2: Any,
             w: Any, d: Any, shift: Any):
    """sum over i <= M of w[i] ex2(Z'_ij + d[i] + shift) for column j."""
    s = w[M] * ex2(a2 + d[M] + shift)
    if j == N:
        s += const_line_wsum(a2, M, w, d, shift)
    else:
        s += tile_line_wsum(zs, j, ns, srows, w, d, shift)
        s += global_line_wsum(scores, b, j, srows, 1, M, 1, w, d, shift)
    return s


# --- the exact fallback: a running-maximum log-sum-exp in log2 units ---------------------------------------

@wp.func
def lse2_push(x: Any, mx: Any, s: Any):
    if x > mx:
        return x, s * ex2(mx - x) + type(s)(1.0)
    return mx, s + ex2(x - mx)


@wp.func
def entry2(zs: Any, ns: int, srows: int, scores: wp.array3d(dtype=Any), b: int, i: int, j: int, M: int, N: int,
           a2: Any):
    """Z'_ij: entry (i, j) of the (M + 1) x (N + 1) problem in log2 units."""
    if i == M or j == N:
        return a2
    if i < srows:
        return type(a2)(zs[i * ns + j])
    return scores[b, i, j] * type(a2)(LOG2E)


@wp.func
def exact_lse2(zs: Any, ns: int, srows: int, scores: wp.array3d(dtype=Any), b: int, line: int, row_pass: int,
               M: int, N: int, a2: Any, d: Any):
    """log2 sum_k 2^(Z'_{line,k} + d[k]) over a row (``row_pass``) or column, seeded with its dustbin entry
    (valid, so the maximum stays finite while invalid entries, d = -inf, add exactly 0)."""
    one = a2 - a2 + type(a2)(1.0)
    if row_pass != 0:
        mx = entry2(zs, ns, srows, scores, b, line, N, M, N, a2) + d[N]
        s = one
        for k in range(N):
            mx, s = lse2_push(entry2(zs, ns, srows, scores, b, line, k, M, N, a2) + d[k], mx, s)
        return mx + wp.log2(s)
    mx = entry2(zs, ns, srows, scores, b, M, line, M, N, a2) + d[M]
    s = one
    for k in range(M):
        mx, s = lse2_push(entry2(zs, ns, srows, scores, b, k, line, M, N, a2) + d[k], mx, s)
    return mx + wp.log2(s)


@wp.func
def shifted_lse2(s: Any, c2: Any, zs: Any, ns: int, srows: int, scores: wp.array3d(dtype=Any), b: int, line: int,
                 row_pass: int, M: int, N: int, a2: Any, d: Any):
    """c2 + log2(s) for a shifted sum s inside [2^-40, 2^40], else the exact log-sum-exp of the line."""
    if s >= type(s)(SHIFT_LO) and s <= type(s)(SHIFT_HI):
        return c2 + wp.log2(s)
    return exact_lse2(zs, ns, srows, scores, b, line, row_pass, M, N, a2, d)


@wp.func
def row_slices(bd: int, srows: int, M: int):
    """Threads K per global (not staged) row in a row half-step: up to STAGED_MAX_SLICES when the block
    has a thread per staged row, one for the dustbin and K per global row; else 1 (a thread per row,
    block-stride rounds). Block-uniform."""
    g = M - srows
    if g == 0:
        return 1
    k = wp.min(int(STAGED_MAX_SLICES), (bd - srows - 1) // g)
    return wp.max(k, 1)


@wp.func
def row_role(v: int, srows: int, M: int, k: int):
    """(row, slice) of virtual lane v in a row half-step: v < srows the staged row v, v = srows the dustbin
    row M, then slice (v - srows - 1) // G of global row srows + (v - srows - 1) % G (G = M - srows, so
    consecutive lanes read consecutive rows of the transposed copy); (-1, 0) past the end."""
    if v < srows:
        return v, 0
    if v == srows:
        return M, 0
    r = v - srows - 1
    g = M - srows
    if r < k * g:
        return srows + r % g, r // g
    return -1, 0


@wp.func
def stage_scores(zs: Any, scores: wp.array3d(dtype=Any), b: int, lane: int, bd: int, srows: int, ns: int, N: int):
    """zs[i ns + j] = scores[b, i, j] log2 e for i < srows (block-uniform loop; idle lanes write the spare
    last slot)."""
    total = srows * ns
    for e0 in range(0, total, bd):
        e = e0 + lane
        dst = int(STAGED_FLOATS)
        val = float(0.0)
        if e < total:
            j = e % ns
            if j < N:
                dst = e
                val = float(scores[b, e // ns, j]) * float(LOG2E)
        zs[dst] = val


@wp.kernel(launch_bounds=STAGED_BLOCK_DIM)
def sinkhorn_forward_staged(
    scores: wp.array3d(dtype=Any),
    rows_src: wp.array3d(dtype=Any),
    rows_transposed: int,
    alpha: wp.array(dtype=Any),
    row_mask: wp.array2d(dtype=wp.bool),
    col_mask: wp.array2d(dtype=wp.bool),
    counts: wp.array2d(dtype=wp.int32),
    num_iters: int,
    store_all: int,
    stage_floats: int,
    U: wp.array3d(dtype=Any),
    V: wp.array3d(dtype=Any),
    out: wp.array3d(dtype=Any),
):
    """Same contract as :func:`kernels.sinkhorn.sinkhorn_forward` for M + 1, N + 1 <= STAGED_LINES;
    ``stage_floats`` (<= STAGED_FLOATS; 0 = none, always 0 for fp64) bounds the staged fp32 rows."""
    b, lane = wp.tid()
    bd = wp.block_dim()
    M = scores.shape[1]
    N = scores.shape[2]
    R = M + 1
    C = N + 1
    m = counts[b, 0]
    n = counts[b, 1]
    a = alpha[0]
    zero = a - a
    neg_inf = zero - type(zero)(wp.inf)
    fill = zero + type(zero)(FILL)
    l2e = type(zero)(LOG2E)
    ln2 = type(zero)(LN2)
    if m == 0 or n == 0:
        for e in range(lane, R * C, bd):
            out[b, e // C, e % C] = fill
        return
    zs = wp.tile_zeros(shape=(STAGED_TILE,), dtype=wp.float32, storage="shared")
    us = wp.tile_zeros(shape=(STAGED_DUALS,), dtype=alpha.dtype, storage="shared")
    vs = wp.tile_zeros(shape=(STAGED_DUALS,), dtype=alpha.dtype, storage="shared")
    parts = wp.tile_zeros(shape=(STAGED_PARTS,), dtype=alpha.dtype, storage="shared")
    spare = int(STAGED_LINES)
    a2 = a * l2e
    ns = N + 1 - N % 2
    srows = wp.min(M, stage_floats // ns)
    K = row_slices(bd, srows, M)
    stage_scores(zs, scores, b, lane, bd, srows, ns, N)

    for j0 in range(0, C, bd):
        j = j0 + lane
        dst = spare
        v = neg_inf
        if j < C:
            dst = j
            if row_valid(col_mask, b, j, N):
                v = zero
            V[b, 0, j] = v
        vs[dst] = v

    for t in range(num_iters):
        su = t * store_all
        su_prev = (t - 1) * store_all
        sv = t * store_all
        sv1 = (t + 1) * store_all
        # u_t = log mu - LSE_j(Z_ij + v_{t-1, j}); with K > 1 one round, global rows in K slices
        for v0 in range(0, srows + 1 + K * (M - srows), bd):
            i, q = row_role(v0 + lane, srows, M, K)
            sliced = K > 1 and v0 + lane > srows
            valid = False
            s = zero
            c2 = zero
            if i >= 0:
                valid = row_valid(row_mask, b, i, M)
                if valid and t > 0:
                    c2 = (log_mu(i, M, True, m, n, zero) - U[b, su_prev, i]) * l2e
                    if sliced:
                        s = global_line_sum(rows_src, b, i, q, K, N, rows_transposed, vs, zero - c2)
                    else:
                        s = row_sum(zs, ns, srows, rows_src, rows_transposed, b, i, M, N, a2, vs, zero - c2)
            if K > 1:
                parts[lane] = s
            dst = spare
            u = neg_inf
            if i >= 0 and q == 0:
                dst = i
                if valid:
                    lmu = log_mu(i, M, True, m, n, zero)
                    lse2 = zero
                    if t == 0:
                        lse2 = exact_lse2(zs, ns, srows, scores, b, i, 1, M, N, a2, vs)
                    else:
                        if sliced:
                            s += ex2(a2 + vs[N] - c2)
                            for sl in range(1, K):
                                s += parts[lane + sl * (M - srows)]
                        lse2 = shifted_lse2(s, c2, zs, ns, srows, scores, b, i, 1, M, N, a2, vs)
                    u = lmu - lse2 * ln2
                U[b, su, i] = u
            us[dst] = u * l2e
        # v_t = log nu - LSE_i(Z_ij + u_t, i)
        for j0 in range(0, C, bd):
            j = j0 + lane
            dst = spare
            v = neg_inf
            if j < C:
                dst = j
                if row_valid(col_mask, b, j, N):
                    lnu = log_mu(j, N, True, n, m, zero)
                    lse2 = zero
                    if t == 0:
                        lse2 = exact_lse2(zs, ns, srows, scores, b, j, 0, M, N, a2, us)
                    else:
                        c2 = (lnu - V[b, sv, j]) * l2e
                        s = col_sum(zs, ns, srows, scores, b, j, M, N, a2, us, zero - c2)
                        lse2 = shifted_lse2(s, c2, zs, ns, srows, scores, b, j, 0, M, N, a2, us)
                    v = lnu - lse2 * ln2
                V[b, sv1, j] = v
            vs[dst] = v * l2e

    su = (num_iters - 1) * store_all
    sv = num_iters * store_all
    lt = wp.log(type(zero)(m + n))
    for e in range(lane, R * C, bd):
        i = e // C
        j = e % C
        r = fill
        if row_valid(row_mask, b, i, M) and row_valid(col_mask, b, j, N):
            z = a
            if i < M and j < N:
                z = scores[b, i, j]
            r = z + U[b, su, i] + V[b, sv, j] + lt
        out[b, i, j] = r


@wp.kernel(launch_bounds=STAGED_BLOCK_DIM)
def sinkhorn_backward_duals_staged(
    scores: wp.array3d(dtype=Any),
    rows_src: wp.array3d(dtype=Any),
    rows_transposed: int,
    alpha: wp.array(dtype=Any),
    row_mask: wp.array2d(dtype=wp.bool),
    col_mask: wp.array2d(dtype=wp.bool),
    counts: wp.array2d(dtype=wp.int32),
    num_iters: int,
    stage_floats: int,
    U: wp.array3d(dtype=Any),
    V: wp.array3d(dtype=Any),
    grad_out: wp.array3d(dtype=Any),
    GU: wp.array3d(dtype=Any),
    GV: wp.array3d(dtype=Any),
):
    """Same contract as :func:`kernels.sinkhorn.sinkhorn_backward_duals` (GU slot t-1: adjoint of u_t, GV slot
    t-1: adjoint of v_t). Shared tiles: gvs/ws = gv_t and (v_t - log nu) log2 e per column for the row step,
    gus/xs = gu_t and (u_t - log mu) log2 e per row for the column step (-inf / 0 on invalid lines)."""
    b, lane = wp.tid()
    bd = wp.block_dim()
    M = scores.shape[1]
    N = scores.shape[2]
    R = M + 1
    C = N + 1
    m = counts[b, 0]
    n = counts[b, 1]
    a = alpha[0]
    zero = a - a
    neg_inf = zero - type(zero)(wp.inf)
    l2e = type(zero)(LOG2E)
    if m == 0 or n == 0:
        return
    zs = wp.tile_zeros(shape=(STAGED_TILE,), dtype=wp.float32, storage="shared")
    gus = wp.tile_zeros(shape=(STAGED_DUALS,), dtype=alpha.dtype, storage="shared")
    xs = wp.tile_zeros(shape=(STAGED_DUALS,), dtype=alpha.dtype, storage="shared")
    gvs = wp.tile_zeros(shape=(STAGED_DUALS,), dtype=alpha.dtype, storage="shared")
    ws = wp.tile_zeros(shape=(STAGED_DUALS,), dtype=alpha.dtype, storage="shared")
    parts = wp.tile_zeros(shape=(STAGED_PARTS,), dtype=alpha.dtype, storage="shared")
    spare = int(STAGED_LINES)
    a2 = a * l2e
    ns = N + 1 - N % 2
    srows = wp.min(M, stage_floats // ns)
    K = row_slices(bd, srows, M)
    stage_scores(zs, scores, b, lane, bd, srows, ns, N)
    T = num_iters

    # gv_T = column sums of G over valid rows
    for j0 in range(0, C, bd):
        j = j0 + lane
        dst = spare
        g = zero
        w = neg_inf
        if j < C:
            dst = j
            if row_valid(col_mask, b, j, N):
                for i in range(R):
                    if row_valid(row_mask, b, i, M):
                        g += grad_out[b, i, j]
                w = (V[b, T, j] - log_mu(j, N, True, n, m, zero)) * l2e
            GV[b, T - 1, j] = g
        gvs[dst] = g
        ws[dst] = w
    for k in range(T):
        t = T - k  # iteration being reversed (1-based): u_t in U slot t-1, v_t in V slot t
        # gu_t = [t == T] rowsum(G) - sum_j gv_t,j Q_t(ij),  Q_t = exp(Z + u_t + v_t - log nu)
        for v0 in range(0, srows + 1 + K * (M - srows), bd):
            i, q = row_role(v0 + lane, srows, M, K)
            sliced = K > 1 and v0 + lane > srows
            valid = False
            p = zero
            ui = zero
            if i >= 0:
                valid = row_valid(row_mask, b, i, M)
                if valid:
                    ui = U[b, t - 1, i]
                    if sliced:
                        p = global_line_wsum(rows_src, b, i, q, K, N, rows_transposed, gvs, ws, ui * l2e)
                    else:
                        p = row_wsum(zs, ns, srows, rows_src, rows_transposed, b, i, M, N, a2, gvs, ws, ui * l2e)
            if K > 1:
                parts[lane] = p
            dst = spare
            g = zero
            x = neg_inf
            if i >= 0 and q == 0:
                dst = i
                if valid:
                    if t == T:
                        for j in range(C):
                            if row_valid(col_mask, b, j, N):
                                g += grad_out[b, i, j]
                    if sliced:
                        p += gvs[N] * ex2(a2 + ws[N] + ui * l2e)
                        for sl in range(1, K):
                            p += parts[lane + sl * (M - srows)]
                    g -= p
                    x = (ui - log_mu(i, M, True, m, n, zero)) * l2e
                GU[b, t - 1, i] = g
            gus[dst] = g
            xs[dst] = x
        if t > 1:
            # gv_{t-1} = -sum_i gu_t,i P_t(ij),  P_t = exp(Z + v_{t-1} + u_t - log mu)
            for j0 in range(0, C, bd):
                j = j0 + lane
                dst = spare
                g = zero
                w = neg_inf
                if j < C:
                    dst = j
                    if row_valid(col_mask, b, j, N):
                        vj = V[b, t - 1, j]
                        g = zero - col_wsum(zs, ns, srows, scores, b, j, M, N, a2, gus, xs, vj * l2e)
                        w = (vj - log_mu(j, N, True, n, m, zero)) * l2e
                    GV[b, t - 2, j] = g
                gvs[dst] = g
                ws[dst] = w


for _t in (wp.float32, wp.float64):
    _a3 = wp.array3d(dtype=_t)
    wp.overload(sinkhorn_forward_staged, {"scores": _a3, "rows_src": _a3, "alpha": wp.array(dtype=_t), "U": _a3,
                                          "V": _a3, "out": _a3})
    wp.overload(sinkhorn_backward_duals_staged, {"scores": _a3, "rows_src": _a3, "alpha": wp.array(dtype=_t),
                                                 "U": _a3, "V": _a3, "grad_out": _a3, "GU": _a3, "GV": _a3})
