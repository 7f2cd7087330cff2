"""Log-domain Sinkhorn kernels with a dustbin row/column: fused forward and the exact unrolled backward.

Layout for one problem b with M + 1 rows and N + 1 columns (row M and column N are the dustbin, value
alpha): ``scores`` (B, M, N) is read directly, the dustbin is never materialised. ``counts[b] = (m, n)``
are the numbers of valid rows and columns; a matrix is active when both are > 0.

Several kernel families compute the same thing (``bindings.sinkhorn.FAMILY`` picks one; default "auto" =
the "staged" family of :mod:`kernels.sinkhorn_staged` while its shared tiles hold the lines, else the
shift-smem forward and the sliced backward below, from the H100 tables in the bindings):

* shift / shift512 / shift-smem / shift-smem512 (section at the end): the sliced layout with a max-free
  inner loop (shift = the line's previous LSE, ex2.approx, exact per-line fallback), 1024 or 512 threads,
  optionally the first fp32 rows staged in shared memory; their backward is the sliced one.
* lines (:func:`sinkhorn_forward_lines`, :func:`sinkhorn_backward_duals_lines`; 512 threads per
  matrix on CUDA, see the section at the end): a warp per row/column, warp-shuffle reductions, two block
  barriers per iteration. Rows are read from the scores, columns from a transposed copy.
* sliced (the forward of "auto"; also "sliced512"; :func:`sinkhorn_forward_sliced`, :func:`sinkhorn_backward_duals_sliced`; 1024 threads per
  matrix on CUDA): each row's/column's reduction is split over K = block_dim // lines threads (strided
  slices of the line; 3 per line at 257 x 257, 15 at 65 x 65), whose partial (max, sum) or sums meet in a
  shared scratch and are merged by the line's first thread after a barrier. ~86 instead of 257 dependent
  steps per thread and half-step, 27 of 32 warps busy, coalesced loads.
* serial (below): a thread per row/column (288 threads per matrix); kept as fallback and for A/B timing.

* :func:`sinkhorn_forward` (``wp.launch_tiled``, one thread block per matrix): every iteration in one launch.
  A thread owns rows (then columns) in a block-stride loop and reduces them sequentially with a one-pass
  max-shifted log-sum-exp, so no cross-thread reduction is needed; a block barrier separates the u and v
  half-steps. The matrix (264 KB at 257 x 257 fp32) does not fit in shared memory; it is streamed from
  L1/L2 twice per iteration (all 128 matrices of a typical batch, 34 MB, stay L2-resident on an H100).
  The duals of iteration t are written to ``U[b, t]`` / ``V[b, t]``, the buffers the backward needs anyway
  (with ``store_all = 0`` one slot is reused); their reads are block-uniform, i.e. broadcasts from L1.
  Invalid rows/columns hold dual -inf, which removes them from every log-sum-exp without a mask test in the
  inner loops (the dustbin entry, always valid in an active matrix, seeds each reduction so the running
  maximum is finite).
* :func:`sinkhorn_backward_duals` (one block per matrix): the reverse sweep over the iterations. With
  P_t = exp(Z + v_{t-1} + u_t - log mu) (row softmax of u_t's update) and Q_t = exp(Z + u_t + v_t - log nu)
  (column softmax of v_t's update), the adjoints obey gv_T = colsum(G), gu_T = rowsum(G) - rowsum(gv_T Q_T),
  gv_{t-1} = -colsum(gu_t P_t), gu_{t-1} = -rowsum(gv_{t-1} Q_{t-1}). It stores gu_t, gv_t only.
* :func:`sinkhorn_backward_scores` (one thread per entry, fully parallel): dZ = G - sum_t (gv_t Q_t + gu_t P_t),
  recomputing the softmax weights from scores and the stored duals; never a per-iteration matrix. The
  dustbin entries' gradients go to ``dust`` (B, M + 1 + N) for the alpha gradient (summed by torch).

No float atomics anywhere: every value is owned by one thread, so results are deterministic.
"""
from typing import Any

import warp as wp

# Compile without adjoints: the backward is written by hand (faster builds, smaller modules).
wp.set_module_options({"enable_backward": False})

FILL = wp.constant(-1.0e12)  # value of padded entries; equals miretr_fast.reference.sinkhorn.FILL
BLOCK_DIM = 288  # serial kernels: 9 warps, one row/column per thread for the 257 x 257 problems of MIRETR
SLICED_BLOCK_DIM = 1024  # sliced kernels (CUDA default): threads per matrix, also their shared scratch size


@wp.func_native("""
WP_TILE_SYNC();
""")
def sync_block():
    """A real block barrier (``__syncthreads`` on CUDA, the fiber barrier of cooperative CPU blocks, else a
    no-op). Block-uniform control flow only."""
    ...


@wp.func
def block_barrier():
    # Warp has no bare __syncthreads builtin; a multi-warp tile reduction synchronises the whole block
    # (and with it makes the block's global writes visible). On CPU a block is one thread: a no-op.
    wp.tile_sum(wp.tile(wp.int32(0)))


@wp.func
def lse_push(x: Any, mx: Any, s: Any):
    """One step of a running log-sum-exp (mx, s) -> returns the updated (mx, s)."""
    if x > mx:
        return x, s * wp.exp(mx - x) + type(s)(1.0)
    return mx, s + wp.exp(x - mx)


@wp.func
def lse_line(z: wp.array3d(dtype=Any), b: int, fixed: int, count: int, along_first: int,
             dual: wp.array3d(dtype=Any), slot: int, mx: Any, s: Any):
    """Running log-sum-exp (mx, s) extended by z[b, k, fixed] (``along_first``) or z[b, fixed, k],
    plus dual[b, slot, k], for k < count. Two independent chains (even/odd k) give the GPU more
    instruction-level parallelism; ``mx`` must be finite on entry."""
    mx2 = mx
    s2 = s - s
    last = count - 1
    if along_first != 0:
        for k in range(0, last, 2):
            mx, s = lse_push(z[b, k, fixed] + dual[b, slot, k], mx, s)
            mx2, s2 = lse_push(z[b, k + 1, fixed] + dual[b, slot, k + 1], mx2, s2)
        if count % 2 == 1:
            mx, s = lse_push(z[b, last, fixed] + dual[b, slot, last], mx, s)
    else:
        for k in range(0, last, 2):
            mx, s = lse_push(z[b, fixed, k] + dual[b, slot, k], mx, s)
            mx2, s2 = lse_push(z[b, fixed, k + 1] + dual[b, slot, k + 1], mx2, s2)
        if count % 2 == 1:
            mx, s = lse_push(z[b, fixed, last] + dual[b, slot, last], mx, s)
    top = wp.max(mx, mx2)
    return top, s * wp.exp(mx - top) + s2 * wp.exp(mx2 - top)


@wp.func
def lse_dustbin(a: Any, count: int, dual: wp.array3d(dtype=Any), b: int, slot: int, mx: Any, s: Any):
    """Running log-sum-exp extended by a + dual[b, slot, k] for k < count (the dustbin row/column)."""
    for k in range(count):
        mx, s = lse_push(a + dual[b, slot, k], mx, s)
    return mx, s


@wp.func
def log_mu(i: int, rows: int, valid: bool, m: int, n: int, zero: Any):
    """Log row marginal: -log(m + n) for a valid row, log(n) - log(m + n) for the dustbin row (i == rows)."""
    if not valid:
        return zero - type(zero)(wp.inf)
    lt = wp.log(type(zero)(m + n))
    if i == rows:
        return wp.log(type(zero)(n)) - lt
    return zero - lt


@wp.func
def row_valid(mask: wp.array2d(dtype=wp.bool), b: int, i: int, rows: int):
    if i == rows:
        return True
    return mask[b, i]


@wp.kernel
def sinkhorn_forward(
    scores: wp.array3d(dtype=Any),
    rows_src: wp.array3d(dtype=Any),
    rows_transposed: int,
    alpha: wp.array(dtype=Any),
    row_mask: wp.array2d(dtype=wp.bool),
    col_mask: wp.array2d(dtype=wp.bool),
    counts: wp.array2d(dtype=wp.int32),
    num_iters: int,
    store_all: int,
    U: wp.array3d(dtype=Any),
    V: wp.array3d(dtype=Any),
    out: wp.array3d(dtype=Any),
):
    """U (B, S, M+1) holds u_t in slot (t-1)*store_all; V (B, S+1, N+1) holds v_t in slot t*store_all.

    The row half-step reads ``rows_src``: the scores transposed to (B, N, M) when ``rows_transposed``
    (CUDA: a thread per row then reads consecutive addresses across the warp), else the scores themselves.
    """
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
    one = zero + type(zero)(1.0)
    neg_inf = zero - type(zero)(wp.inf)
    fill = zero + type(zero)(FILL)
    if m == 0 or n == 0:
        for e in range(lane, R * C, bd):
            out[b, e // C, e % C] = fill
        return

    for j in range(lane, C, bd):
        if row_valid(col_mask, b, j, N):
            V[b, 0, j] = zero
        else:
            V[b, 0, j] = neg_inf
    block_barrier()

    for t in range(num_iters):
        su = t * store_all
        sv1 = (t + 1) * store_all
        # u_t = log mu - LSE_j(Z_ij + v_{t-1, j}); invalid columns have v = -inf
        for i in range(lane, R, bd):
            u = neg_inf
            if row_valid(row_mask, b, i, M):
                mx = a + V[b, su, N]  # dustbin column: finite seed
                s = one
                if i < M:
                    if rows_transposed != 0:
                        mx, s = lse_line(rows_src, b, i, N, 1, V, su, mx, s)
                    else:
                        mx, s = lse_line(rows_src, b, i, N, 0, V, su, mx, s)
                else:
                    mx, s = lse_dustbin(a, N, V, b, su, mx, s)
                u = log_mu(i, M, True, m, n, zero) - (mx + wp.log(s))
            U[b, su, i] = u
        block_barrier()
        # v_t = log nu - LSE_i(Z_ij + u_t, i); invalid rows have u = -inf
        for j in range(lane, C, bd):
            v = neg_inf
            if row_valid(col_mask, b, j, N):
                mx = a + U[b, su, M]  # dustbin row: finite seed
                s = one
                if j < N:
                    mx, s = lse_line(scores, b, j, M, 1, U, su, mx, s)
                else:
                    mx, s = lse_dustbin(a, M, U, b, su, mx, s)
                v = log_mu(j, N, True, n, m, zero) - (mx + wp.log(s))
            V[b, sv1, j] = v
        block_barrier()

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


@wp.func
def weighted_line(z: wp.array3d(dtype=Any), b: int, fixed: int, count: int, along_first: int,
                  w: wp.array3d(dtype=Any), d: wp.array3d(dtype=Any), slot_w: int, slot_d: int,
                  shift: Any, acc: Any):
    """acc + sum_k w[b, slot_w, k] * exp(z_k + d[b, slot_d, k] + shift), z_k as in :func:`lse_line`."""
    if along_first != 0:
        for k in range(count):
            acc += w[b, slot_w, k] * wp.exp(z[b, k, fixed] + d[b, slot_d, k] + shift)
    else:
        for k in range(count):
            acc += w[b, slot_w, k] * wp.exp(z[b, fixed, k] + d[b, slot_d, k] + shift)
    return acc


@wp.func
def weighted_dustbin(a: Any, count: int, w: wp.array3d(dtype=Any), d: wp.array3d(dtype=Any), b: int,
                     slot_w: int, slot_d: int, shift: Any, acc: Any):
    for k in range(count):
        acc += w[b, slot_w, k] * wp.exp(a + d[b, slot_d, k] + shift)
    return acc


@wp.kernel
def sinkhorn_backward_duals(
    scores: wp.array3d(dtype=Any),
    rows_src: wp.array3d(dtype=Any),
    rows_transposed: int,
    alpha: wp.array(dtype=Any),
    row_mask: wp.array2d(dtype=wp.bool),
    col_mask: wp.array2d(dtype=wp.bool),
    counts: wp.array2d(dtype=wp.int32),
    num_iters: int,
    U: wp.array3d(dtype=Any),
    V: wp.array3d(dtype=Any),
    grad_out: wp.array3d(dtype=Any),
    GU: wp.array3d(dtype=Any),
    GV: wp.array3d(dtype=Any),
):
    """GU (B, T, M+1): adjoint of u_t in slot t-1; GV (B, T, N+1): adjoint of v_t in slot t-1 (t = 1..T).

    Invalid rows/columns have dual -inf and adjoint 0, so the softmax weights exp(Z + u + v - log marginal)
    vanish for them with the valid rows'/columns' marginal used throughout (no mask test in inner loops).
    """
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
    if m == 0 or n == 0:
        return
    lt = wp.log(type(zero)(m + n))
    lmu_dust = wp.log(type(zero)(n)) - lt
    lnu_dust = wp.log(type(zero)(m)) - lt
    T = num_iters
    # gv_T = column sums of G over valid rows
    for j in range(lane, C, bd):
        g = zero
        if row_valid(col_mask, b, j, N):
            for i in range(R):
                if row_valid(row_mask, b, i, M):
                    g += grad_out[b, i, j]
        GV[b, T - 1, j] = g
    block_barrier()
    for k in range(T):
        t = T - k  # iteration being reversed (1-based); u_t is in U slot t-1, v_t in V slot t
        # gu_t = [t == T] rowsum(G) - sum_j gv_t,j Q_t(ij),  Q_t = exp(Z + u_t + v_t - log nu)
        for i in range(lane, R, bd):
            g = zero
            if row_valid(row_mask, b, i, M):
                ui = U[b, t - 1, i]
                if t == T:
                    for j in range(C):
                        if row_valid(col_mask, b, j, N):
                            g += grad_out[b, i, j]
                # the dustbin column
                acc = GV[b, t - 1, N] * wp.exp(a + ui + V[b, t, N] - lnu_dust)
                if i < M:
                    if rows_transposed != 0:
                        acc = weighted_line(rows_src, b, i, N, 1, GV, V, t - 1, t, ui + lt, acc)
                    else:
                        acc = weighted_line(rows_src, b, i, N, 0, GV, V, t - 1, t, ui + lt, acc)
                else:
                    acc = weighted_dustbin(a, N, GV, V, b, t - 1, t, ui + lt, acc)
                g -= acc
            GU[b, t - 1, i] = g
        block_barrier()
        if t > 1:
            # gv_{t-1} = -sum_i gu_t,i P_t(ij),  P_t = exp(Z + v_{t-1} + u_t - log mu)
            for j in range(lane, C, bd):
                g = zero
                if row_valid(col_mask, b, j, N):
                    vj = V[b, t - 1, j]
                    acc = GU[b, t - 1, M] * wp.exp(a + vj + U[b, t - 1, M] - lmu_dust)
                    if j < N:
                        acc = weighted_line(scores, b, j, M, 1, GU, U, t - 1, t - 1, vj + lt, acc)
                    else:
                        acc = weighted_dustbin(a, M, GU, U, b, t - 1, t - 1, vj + lt, acc)
                    g = zero - acc
                GV[b, t - 2, j] = g
            block_barrier()


@wp.kernel(launch_bounds=SLICED_BLOCK_DIM)  # launched with the block size of the duals kernels
def sinkhorn_backward_scores(
    scores: wp.array3d(dtype=Any),
    alpha: wp.array(dtype=Any),
    row_mask: wp.array2d(dtype=wp.bool),
    col_mask: wp.array2d(dtype=wp.bool),
    counts: wp.array2d(dtype=wp.int32),
    num_iters: int,
    U: wp.array3d(dtype=Any),
    V: wp.array3d(dtype=Any),
    grad_out: wp.array3d(dtype=Any),
    GU: wp.array3d(dtype=Any),
    GV: wp.array3d(dtype=Any),
    grad_scores: wp.array3d(dtype=Any),
    dust: wp.array2d(dtype=Any),
):
    """One thread per (b, i, j) of the (M+1) x (N+1) problem. dust[b, i] (i <= M) gets column N's entries,
    dust[b, M + 1 + j] (j < N) row M's."""
    b, i, j = wp.tid()
    M = scores.shape[1]
    N = scores.shape[2]
    m = counts[b, 0]
    n = counts[b, 1]
    a = alpha[0]
    zero = a - a
    g = zero
    if m > 0 and n > 0 and row_valid(row_mask, b, i, M) and row_valid(col_mask, b, j, N):
        z = a
        if i < M and j < N:
            z = scores[b, i, j]
        lmu = log_mu(i, M, True, m, n, zero)
        lnu = log_mu(j, N, True, n, m, zero)
        g = grad_out[b, i, j]
        acc = zero
        v_prev = V[b, 0, j]
        for t in range(1, num_iters + 1):
            ui = U[b, t - 1, i]
            vt = V[b, t, j]
            acc += GV[b, t - 1, j] * wp.exp(z + ui + vt - lnu) + GU[b, t - 1, i] * wp.exp(z + v_prev + ui - lmu)
            v_prev = vt
        g -= acc
    if i < M and j < N:
        grad_scores[b, i, j] = g
    elif j == N:
        dust[b, i] = g
    else:
        dust[b, M + 1 + j] = g


# ---------------------------------------------------------------------------------------------------------
# Sliced kernels (the CUDA default): every line's reduction is split over a group of threads.
# ---------------------------------------------------------------------------------------------------------

@wp.func
def lse_merge(mx: Any, s: Any, mx2: Any, s2: Any):
    """Merge two running log-sum-exps; both maxima finite."""
    top = wp.max(mx, mx2)
    return top, s * wp.exp(mx - top) + s2 * wp.exp(mx2 - top)


@wp.func
def slice_lse(z: wp.array3d(dtype=Any), b: int, fixed: int, start: int, step: int, count: int, along_first: int,
              dust: int, a: Any, dual: wp.array3d(dtype=Any), slot: int, seed: Any):
    """Partial log-sum-exp (mx, s) of the entries k = start, start + step, ... < count of one line: value
    z[b, k, fixed] (``along_first``) or z[b, fixed, k] (or ``a`` when ``dust``) plus dual[b, slot, k].
    Starts from (seed, 0): ``seed`` must be finite so -inf entries (invalid lines, dual -inf) add exactly 0.
    Two independent chains for instruction-level parallelism."""
    mx = seed
    s = seed - seed
    mx2 = seed
    s2 = s
    step2 = step + step
    if dust != 0:
        for k in range(start, count, step2):
            mx, s = lse_push(a + dual[b, slot, k], mx, s)
            k1 = k + step
            if k1 < count:
                mx2, s2 = lse_push(a + dual[b, slot, k1], mx2, s2)
    elif along_first != 0:
        for k in range(start, count, step2):
            mx, s = lse_push(z[b, k, fixed] + dual[b, slot, k], mx, s)
            k1 = k + step
            if k1 < count:
                mx2, s2 = lse_push(z[b, k1, fixed] + dual[b, slot, k1], mx2, s2)
    else:
        for k in range(start, count, step2):
            mx, s = lse_push(z[b, fixed, k] + dual[b, slot, k], mx, s)
            k1 = k + step
            if k1 < count:
                mx2, s2 = lse_push(z[b, fixed, k1] + dual[b, slot, k1], mx2, s2)
    return lse_merge(mx, s, mx2, s2)


@wp.func
def slice_wsum(z: wp.array3d(dtype=Any), b: int, fixed: int, start: int, step: int, count: int, along_first: int,
               dust: int, a: Any, w: wp.array3d(dtype=Any), d: wp.array3d(dtype=Any), slot_w: int, slot_d: int,
               shift: Any):
    """Partial sum over k = start, start + step, ... < count of w[b, slot_w, k] * exp(z_k + d[b, slot_d, k] +
    shift), z_k as in :func:`slice_lse`. Two independent chains."""
    acc = shift - shift
    acc2 = acc
    step2 = step + step
    if dust != 0:
        for k in range(start, count, step2):
            acc += w[b, slot_w, k] * wp.exp(a + d[b, slot_d, k] + shift)
            k1 = k + step
            if k1 < count:
                acc2 += w[b, slot_w, k1] * wp.exp(a + d[b, slot_d, k1] + shift)
    elif along_first != 0:
        for k in range(start, count, step2):
            acc += w[b, slot_w, k] * wp.exp(z[b, k, fixed] + d[b, slot_d, k] + shift)
            k1 = k + step
            if k1 < count:
                acc2 += w[b, slot_w, k1] * wp.exp(z[b, k1, fixed] + d[b, slot_d, k1] + shift)
    else:
        for k in range(start, count, step2):
            acc += w[b, slot_w, k] * wp.exp(z[b, fixed, k] + d[b, slot_d, k] + shift)
            k1 = k + step
            if k1 < count:
                acc2 += w[b, slot_w, k1] * wp.exp(z[b, fixed, k1] + d[b, slot_d, k1] + shift)
    return acc + acc2


@wp.func
def slices_per_line(bd: int, lines: int):
    """Threads per line K: as many as fit with every line of the pass handled at once (1 if lines > bd)."""
    return wp.max(1, bd // lines)


@wp.func
def slice_stride(bd: int, lines: int, k: int):
    """Lane stride G between a line's slices: bd // K, rounded down to whole warps when that still covers
    every line (slices then start warp-aligned, so a warp reads one slice of consecutive lines)."""
    g = bd // k
    g32 = (g // 32) * 32
    if g32 >= lines:
        return g32
    return g


@wp.kernel(launch_bounds=SLICED_BLOCK_DIM)
def sinkhorn_forward_sliced(
    scores: wp.array3d(dtype=Any),
    rows_src: wp.array3d(dtype=Any),
    rows_transposed: int,
    alpha: wp.array(dtype=Any),
    row_mask: wp.array2d(dtype=wp.bool),
    col_mask: wp.array2d(dtype=wp.bool),
    counts: wp.array2d(dtype=wp.int32),
    num_iters: int,
    store_all: int,
    U: wp.array3d(dtype=Any),
    V: wp.array3d(dtype=Any),
    out: wp.array3d(dtype=Any),
):
    """Same contract as :func:`sinkhorn_forward` (block_dim <= SLICED_BLOCK_DIM).

    A half-step over L lines (R rows or C columns) of length n splits each line into K = max(1, bd // L)
    strided slices: thread ``lane`` takes slice lane // G of line lane % G (G = bd // K >= L when L <= bd,
    else the lines go in chunks of G). Consecutive lanes of a warp take consecutive lines at the same
    position, so the loads are coalesced (rows: the transposed copy; columns: the scores) and the dual read
    is a broadcast. Each thread keeps a partial (max, sum) seeded with the line's dustbin entry (finite),
    writes it to a shared scratch, and after a barrier the slice-0 thread of each line merges the K partials
    and writes the dual. Every shared write (``scratch[.] = x``) is followed by a block barrier in Warp, so
    all of them sit in block-uniform control flow; ``bar[0] = 0`` is a bare barrier.
    """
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
    one = zero + type(zero)(1.0)
    neg_inf = zero - type(zero)(wp.inf)
    fill = zero + type(zero)(FILL)
    if m == 0 or n == 0:
        for e in range(lane, R * C, bd):
            out[b, e // C, e % C] = fill
        return
    scratch = wp.tile_zeros(shape=(2, SLICED_BLOCK_DIM), dtype=alpha.dtype, storage="shared")
    bar = wp.tile_zeros(shape=(1,), dtype=wp.int32, storage="shared")

    rk = slices_per_line(bd, R)
    rg = slice_stride(bd, R, rk)
    rq = lane // rg
    rr = lane % rg
    ck = slices_per_line(bd, C)
    cg = slice_stride(bd, C, ck)
    cq = lane // cg
    cr = lane % cg

    for j in range(lane, C, bd):
        if row_valid(col_mask, b, j, N):
            V[b, 0, j] = zero
        else:
            V[b, 0, j] = neg_inf
    sync_block()  # bar[0] = 0 is no barrier in Warp 1.19

    for t in range(num_iters):
        su = t * store_all
        sv1 = (t + 1) * store_all
        # u_t = log mu - LSE_j(Z_ij + v_{t-1, j}); invalid columns have v = -inf
        seed = a + V[b, su, N]  # the dustbin column's entry, finite
        for r0 in range(0, R, rg):
            i = r0 + rr
            pm = seed
            ps = zero
            if rq < rk and i < R:
                if row_valid(row_mask, b, i, M):
                    if i < M:
                        pm, ps = slice_lse(rows_src, b, i, rq, rk, N, rows_transposed, 0, a, V, su, seed)
                    else:
                        pm, ps = slice_lse(rows_src, b, i, rq, rk, N, 0, 1, a, V, su, seed)
            scratch[0, lane] = pm
            scratch[1, lane] = ps
            sync_block()
            if rq == 0 and i < R:
                u = neg_inf
                if row_valid(row_mask, b, i, M):
                    mx = seed
                    s = one
                    for q in range(rk):
                        mx, s = lse_merge(mx, s, scratch[0, q * rg + rr], scratch[1, q * rg + rr])
                    u = log_mu(i, M, True, m, n, zero) - (mx + wp.log(s))
                U[b, su, i] = u
            sync_block()  # bar[0] = 0 is no barrier in Warp 1.19
        # v_t = log nu - LSE_i(Z_ij + u_t, i); invalid rows have u = -inf
        seed = a + U[b, su, M]  # the dustbin row's entry, finite
        for c0 in range(0, C, cg):
            j = c0 + cr
            pm = seed
            ps = zero
            if cq < ck and j < C:
                if row_valid(col_mask, b, j, N):
                    if j < N:
                        pm, ps = slice_lse(scores, b, j, cq, ck, M, 1, 0, a, U, su, seed)
                    else:
                        pm, ps = slice_lse(scores, b, j, cq, ck, M, 1, 1, a, U, su, seed)
            scratch[0, lane] = pm
            scratch[1, lane] = ps
            sync_block()
            if cq == 0 and j < C:
                v = neg_inf
                if row_valid(col_mask, b, j, N):
                    mx = seed
                    s = one
                    for q in range(ck):
                        mx, s = lse_merge(mx, s, scratch[0, q * cg + cr], scratch[1, q * cg + cr])
                    v = log_mu(j, N, True, n, m, zero) - (mx + wp.log(s))
                V[b, sv1, j] = v
            sync_block()  # bar[0] = 0 is no barrier in Warp 1.19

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


@wp.kernel(launch_bounds=SLICED_BLOCK_DIM)
def sinkhorn_backward_duals_sliced(
    scores: wp.array3d(dtype=Any),
    rows_src: wp.array3d(dtype=Any),
    rows_transposed: int,
    alpha: wp.array(dtype=Any),
    row_mask: wp.array2d(dtype=wp.bool),
    col_mask: wp.array2d(dtype=wp.bool),
    counts: wp.array2d(dtype=wp.int32),
    num_iters: int,
    U: wp.array3d(dtype=Any),
    V: wp.array3d(dtype=Any),
    grad_out: wp.array3d(dtype=Any),
    GU: wp.array3d(dtype=Any),
    GV: wp.array3d(dtype=Any),
):
    """Same contract as :func:`sinkhorn_backward_duals`, with the line sums split into slices as in
    :func:`sinkhorn_forward_sliced` (partial sums merged by the slice-0 thread of each line)."""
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
    if m == 0 or n == 0:
        return
    scratch = wp.tile_zeros(shape=(1, SLICED_BLOCK_DIM), dtype=alpha.dtype, storage="shared")
    bar = wp.tile_zeros(shape=(1,), dtype=wp.int32, storage="shared")
    lt = wp.log(type(zero)(m + n))
    lmu_dust = wp.log(type(zero)(n)) - lt
    lnu_dust = wp.log(type(zero)(m)) - lt
    T = num_iters
    rk = slices_per_line(bd, R)
    rg = slice_stride(bd, R, rk)
    rq = lane // rg
    rr = lane % rg
    ck = slices_per_line(bd, C)
    cg = slice_stride(bd, C, ck)
    cq = lane // cg
    cr = lane % cg

    # gv_T = column sums of G over valid rows; GU[T-1] first holds the row sums of G over valid columns
    for j in range(lane, C, bd):
        g = zero
        if row_valid(col_mask, b, j, N):
            for i in range(R):
                if row_valid(row_mask, b, i, M):
                    g += grad_out[b, i, j]
        GV[b, T - 1, j] = g
    for i in range(lane, R, bd):
        g = zero
        if row_valid(row_mask, b, i, M):
            for j in range(C):
                if row_valid(col_mask, b, j, N):
                    g += grad_out[b, i, j]
        GU[b, T - 1, i] = g
    sync_block()  # bar[0] = 0 is no barrier in Warp 1.19
    for k in range(T):
        t = T - k  # iteration being reversed (1-based); u_t is in U slot t-1, v_t in V slot t
        # gu_t = [t == T] rowsum(G) - sum_j gv_t,j Q_t(ij),  Q_t = exp(Z + u_t + v_t - log nu)
        for r0 in range(0, R, rg):
            i = r0 + rr
            p = zero
            if rq < rk and i < R:
                if row_valid(row_mask, b, i, M):
                    shift = U[b, t - 1, i] + lt
                    if i < M:
                        p = slice_wsum(rows_src, b, i, rq, rk, N, rows_transposed, 0, a, GV, V, t - 1, t, shift)
                    else:
                        p = slice_wsum(rows_src, b, i, rq, rk, N, 0, 1, a, GV, V, t - 1, t, shift)
            scratch[0, lane] = p
            sync_block()
            if rq == 0 and i < R:
                g = zero
                if row_valid(row_mask, b, i, M):
                    ui = U[b, t - 1, i]
                    acc = GV[b, t - 1, N] * wp.exp(a + ui + V[b, t, N] - lnu_dust)  # the dustbin column
                    for q in range(rk):
                        acc += scratch[0, q * rg + rr]
                    if t == T:
                        g = GU[b, T - 1, i]
                    g -= acc
                GU[b, t - 1, i] = g
            sync_block()  # bar[0] = 0 is no barrier in Warp 1.19
        if t > 1:
            # gv_{t-1} = -sum_i gu_t,i P_t(ij),  P_t = exp(Z + v_{t-1} + u_t - log mu)
            for c0 in range(0, C, cg):
                j = c0 + cr
                p = zero
                if cq < ck and j < C:
                    if row_valid(col_mask, b, j, N):
                        shift = V[b, t - 1, j] + lt
                        if j < N:
                            p = slice_wsum(scores, b, j, cq, ck, M, 1, 0, a, GU, U, t - 1, t - 1, shift)
                        else:
                            p = slice_wsum(scores, b, j, cq, ck, M, 1, 1, a, GU, U, t - 1, t - 1, shift)
                scratch[0, lane] = p
                sync_block()
                if cq == 0 and j < C:
                    g = zero
                    if row_valid(col_mask, b, j, N):
                        vj = V[b, t - 1, j]
                        acc = GU[b, t - 1, M] * wp.exp(a + vj + U[b, t - 1, M] - lmu_dust)  # the dustbin row
                        for q in range(ck):
                            acc += scratch[0, q * cg + cr]
                        g = zero - acc
                    GV[b, t - 2, j] = g
                sync_block()  # bar[0] = 0 is no barrier in Warp 1.19


for _t in (wp.float32, wp.float64):
    _a3 = wp.array3d(dtype=_t)
    _a1 = wp.array(dtype=_t)
    wp.overload(sinkhorn_forward, {"scores": _a3, "rows_src": _a3, "alpha": _a1, "U": _a3, "V": _a3, "out": _a3})
    wp.overload(sinkhorn_backward_duals, {"scores": _a3, "rows_src": _a3, "alpha": _a1, "U": _a3, "V": _a3, "grad_out": _a3,
                                          "GU": _a3, "GV": _a3})
    wp.overload(sinkhorn_forward_sliced, {"scores": _a3, "rows_src": _a3, "alpha": _a1, "U": _a3, "V": _a3,
                                          "out": _a3})
    wp.overload(sinkhorn_backward_duals_sliced, {"scores": _a3, "rows_src": _a3, "alpha": _a1, "U": _a3, "V": _a3,
                                                 "grad_out": _a3, "GU": _a3, "GV": _a3})
    wp.overload(sinkhorn_backward_scores, {"scores": _a3, "alpha": _a1, "U": _a3, "V": _a3, "grad_out": _a3,
                                           "GU": _a3, "GV": _a3, "grad_scores": _a3,
                                           "dust": wp.array2d(dtype=_t)})


# ---------------------------------------------------------------------------------------------------------
# Line kernels (the CUDA default, ``bindings.sinkhorn.FAMILY = "lines"``): a warp per row/column.
# ---------------------------------------------------------------------------------------------------------
#
# Every half-step is a set of independent line reductions; a line (row or column, length ``count``) goes
# to one warp of W lanes (W = 32 on CUDA, 1 on CPU). Lane ``sub`` reads the entries k = sub + q W, q < LINE_Q,
# per chunk of W * LINE_Q entries: LINE_Q independent coalesced loads in flight per lane (one 256-entry line
# is one chunk at W = 32), a lane-local max-shifted sum over them (one rescale exp per chunk), then a
# butterfly over the warp's lanes (``__shfl_xor_sync``, no shared memory, no barrier) whose result every
# lane holds bit-identically (merges are commutative). Rows are read from the scores, columns from the
# transposed copy (both contiguous along the line). Only two block barriers per iteration (after the row
# and after the column half-step), real ``__syncthreads`` (``WP_TILE_SYNC``) through a native snippet.

LINE_Q = wp.constant(8)  # entries per lane and chunk (line_lse spells out 8)
LINE_BLOCK_DIM = 512  # threads per matrix on CUDA (32 warps)


@wp.func_native("""
#if defined(__CUDA_ARCH__)
return __shfl_xor_sync(0xffffffffu, x, m);
#else
return x;
#endif
""")
def shfl_xor_f32(x: wp.float32, m: int) -> wp.float32: ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
return __shfl_xor_sync(0xffffffffu, x, m);
#else
return x;
#endif
""")
def shfl_xor_f64(x: wp.float64, m: int) -> wp.float64: ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
if (W > 1) __syncwarp();
#endif
""")
def sync_warp_lanes(W: int): ...


@wp.func
def shfl_xor(x: wp.float32, m: int):
    return shfl_xor_f32(x, m)


@wp.func
def shfl_xor(x: wp.float64, m: int):  # noqa: F811 (overload)
    return shfl_xor_f64(x, m)


@wp.func
def line_value(src: wp.array3d(dtype=Any), b: int, line: int, k: int, count: int, along_first: int, dust: int,
               a: Any, dual: wp.array3d(dtype=Any), slot: int):
    """Entry k of the line plus its dual (-inf past the end): src[b, line, k] (or src[b, k, line] when
    ``along_first``, or ``a`` when ``dust``) + dual[b, slot, k]."""
    x = a - a - type(a)(wp.inf)
    if k < count:
        if dust != 0:
            x = a + dual[b, slot, k]
        elif along_first != 0:
            x = src[b, k, line] + dual[b, slot, k]
        else:
            x = src[b, line, k] + dual[b, slot, k]
    return x


@wp.func
def line_lse(src: wp.array3d(dtype=Any), b: int, line: int, count: int, along_first: int, dust: int, a: Any,
             dual: wp.array3d(dtype=Any), slot: int, seed: Any, sub: int, W: int):
    """Log-sum-exp (mx, s) of the line's entries plus duals and of ``seed`` (the line's entry in the dustbin
    column/row, finite; counted once, by lane 0). Every lane starts from max ``seed``, so its running max is
    finite and -inf entries add exactly 0. Warp-uniform."""
    mx = seed
    s = seed - seed
    if sub == 0:
        s = s + type(seed)(1.0)
    step = W * LINE_Q
    for k0 in range(sub, count, step):
        x0 = line_value(src, b, line, k0, count, along_first, dust, a, dual, slot)
        x1 = line_value(src, b, line, k0 + W, count, along_first, dust, a, dual, slot)
        x2 = line_value(src, b, line, k0 + 2 * W, count, along_first, dust, a, dual, slot)
        x3 = line_value(src, b, line, k0 + 3 * W, count, along_first, dust, a, dual, slot)
        x4 = line_value(src, b, line, k0 + 4 * W, count, along_first, dust, a, dual, slot)
        x5 = line_value(src, b, line, k0 + 5 * W, count, along_first, dust, a, dual, slot)
        x6 = line_value(src, b, line, k0 + 6 * W, count, along_first, dust, a, dual, slot)
        x7 = line_value(src, b, line, k0 + 7 * W, count, along_first, dust, a, dual, slot)
        top = wp.max(wp.max(wp.max(x0, x1), wp.max(x2, x3)), wp.max(wp.max(x4, x5), wp.max(x6, x7)))
        top = wp.max(top, mx)
        e = (wp.exp(x0 - top) + wp.exp(x1 - top)) + (wp.exp(x2 - top) + wp.exp(x3 - top))
        e += (wp.exp(x4 - top) + wp.exp(x5 - top)) + (wp.exp(x6 - top) + wp.exp(x7 - top))
        s = s * wp.exp(mx - top) + e
        mx = top
    off = W // 2
    while off > 0:
        omx = shfl_xor(mx, off)
        os = shfl_xor(s, off)
        top = wp.max(mx, omx)
        s = s * wp.exp(mx - top) + os * wp.exp(omx - top)
        mx = top
        off = off // 2
    return mx, s


@wp.func
def line_wsum(src: wp.array3d(dtype=Any), b: int, line: int, count: int, along_first: int, dust: int, a: Any,
              w: wp.array3d(dtype=Any), slot_w: int, d: wp.array3d(dtype=Any), slot_d: int, shift: Any,
              sub: int, W: int):
    """sum_k w[b, slot_w, k] * exp(z_k + d[b, slot_d, k] + shift) over the line (z_k as in
    :func:`line_value`), reduced over the warp; every lane gets the same value. Warp-uniform."""
    acc = shift - shift
    step = W * LINE_Q
    for k0 in range(sub, count, step):
        p = acc - acc
        for q in range(LINE_Q):
            k = k0 + q * W
            if k < count:
                p += w[b, slot_w, k] * wp.exp(line_value(src, b, line, k, count, along_first, dust, a, d, slot_d)
                                              + shift)
        acc += p
    off = W // 2
    while off > 0:
        acc = acc + shfl_xor(acc, off)
        off = off // 2
    return acc


@wp.kernel(launch_bounds=LINE_BLOCK_DIM)
def sinkhorn_forward_lines(
    scores: wp.array3d(dtype=Any),
    cols_src: wp.array3d(dtype=Any),
    cols_along_first: int,
    alpha: wp.array(dtype=Any),
    row_mask: wp.array2d(dtype=wp.bool),
    col_mask: wp.array2d(dtype=wp.bool),
    counts: wp.array2d(dtype=wp.int32),
    num_iters: int,
    store_all: int,
    W: int,
    U: wp.array3d(dtype=Any),
    V: wp.array3d(dtype=Any),
    out: wp.array3d(dtype=Any),
):
    """Same contract as :func:`sinkhorn_forward`; a warp of W lanes per line (block_dim a multiple of W).

    ``cols_src`` is what the column half-step reads: the (B, N, M) transposed scores (``cols_along_first``
    0, CUDA) or the scores themselves (1)."""
    b, lane = wp.tid()
    bd = wp.block_dim()
    nw = bd // W
    warp = lane // W
    sub = lane % W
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
    if m == 0 or n == 0:
        for e in range(lane, R * C, bd):
            out[b, e // C, e % C] = fill
        return
    lt = wp.log(type(zero)(m + n))
    lmu_dust = wp.log(type(zero)(n)) - lt
    lnu_dust = wp.log(type(zero)(m)) - lt

    for j in range(lane, C, bd):
        if row_valid(col_mask, b, j, N):
            V[b, 0, j] = zero
        else:
            V[b, 0, j] = neg_inf
    sync_block()

    for t in range(num_iters):
        su = t * store_all
        sv1 = (t + 1) * store_all
        # u_t = log mu - LSE_j(Z_ij + v_{t-1, j}); invalid columns have v = -inf
        seed = a + V[b, su, N]  # the dustbin column's entry, finite
        for i in range(warp, R, nw):
            if row_valid(row_mask, b, i, M):
                dust = 0
                lmu = zero - lt
                if i == M:
                    dust = 1
                    lmu = lmu_dust
                mx, s = line_lse(scores, b, i, N, 0, dust, a, V, su, seed, sub, W)
                if sub == 0:
                    U[b, su, i] = lmu - (mx + wp.log(s))
            elif sub == 0:
                U[b, su, i] = neg_inf
        sync_block()
        # v_t = log nu - LSE_i(Z_ij + u_t, i); invalid rows have u = -inf
        seed = a + U[b, su, M]  # the dustbin row's entry, finite
        for j in range(warp, C, nw):
            if row_valid(col_mask, b, j, N):
                dust = 0
                lnu = zero - lt
                if j == N:
                    dust = 1
                    lnu = lnu_dust
                mx, s = line_lse(cols_src, b, j, M, cols_along_first, dust, a, U, su, seed, sub, W)
                if sub == 0:
                    V[b, sv1, j] = lnu - (mx + wp.log(s))
            elif sub == 0:
                V[b, sv1, j] = neg_inf
        sync_block()

    su = (num_iters - 1) * store_all
    sv = num_iters * store_all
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


@wp.kernel(launch_bounds=LINE_BLOCK_DIM)
def sinkhorn_backward_duals_lines(
    scores: wp.array3d(dtype=Any),
    cols_src: wp.array3d(dtype=Any),
    cols_along_first: int,
    alpha: wp.array(dtype=Any),
    row_mask: wp.array2d(dtype=wp.bool),
    col_mask: wp.array2d(dtype=wp.bool),
    counts: wp.array2d(dtype=wp.int32),
    num_iters: int,
    W: int,
    U: wp.array3d(dtype=Any),
    V: wp.array3d(dtype=Any),
    grad_out: wp.array3d(dtype=Any),
    GU: wp.array3d(dtype=Any),
    GV: wp.array3d(dtype=Any),
):
    """Same contract as :func:`sinkhorn_backward_duals`, a warp per line as in :func:`sinkhorn_forward_lines`."""
    b, lane = wp.tid()
    bd = wp.block_dim()
    nw = bd // W
    warp = lane // W
    sub = lane % W
    M = scores.shape[1]
    N = scores.shape[2]
    R = M + 1
    C = N + 1
    m = counts[b, 0]
    n = counts[b, 1]
    a = alpha[0]
    zero = a - a
    if m == 0 or n == 0:
        return
    lt = wp.log(type(zero)(m + n))
    lmu_dust = wp.log(type(zero)(n)) - lt
    lnu_dust = wp.log(type(zero)(m)) - lt
    T = num_iters
    # gv_T = column sums of G over valid rows; GU[T-1] first holds the row sums of G over valid columns
    for j in range(lane, C, bd):
        g = zero
        if row_valid(col_mask, b, j, N):
            for i in range(R):
                if row_valid(row_mask, b, i, M):
                    g += grad_out[b, i, j]
        GV[b, T - 1, j] = g
    for i in range(lane, R, bd):
        g = zero
        if row_valid(row_mask, b, i, M):
            for j in range(C):
                if row_valid(col_mask, b, j, N):
                    g += grad_out[b, i, j]
        GU[b, T - 1, i] = g
    sync_block()
    for k in range(T):
        t = T - k  # iteration being reversed (1-based); u_t is in U slot t-1, v_t in V slot t
        # gu_t = [t == T] rowsum(G) - sum_j gv_t,j Q_t(ij),  Q_t = exp(Z + u_t + v_t - log nu)
        for i in range(warp, R, nw):
            g = zero
            if row_valid(row_mask, b, i, M):
                ui = U[b, t - 1, i]
                dust = 0
                if i == M:
                    dust = 1
                acc = line_wsum(scores, b, i, N, 0, dust, a, GV, t - 1, V, t, ui + lt, sub, W)
                acc += GV[b, t - 1, N] * wp.exp(a + ui + V[b, t, N] - lnu_dust)  # the dustbin column
                if t == T:
                    g = GU[b, T - 1, i]
                g -= acc
            sync_warp_lanes(W)  # every lane has read GU[b, T - 1, i] before lane 0 overwrites it
            if sub == 0:
                GU[b, t - 1, i] = g
        sync_block()
        if t > 1:
            # gv_{t-1} = -sum_i gu_t,i P_t(ij),  P_t = exp(Z + v_{t-1} + u_t - log mu)
            for j in range(warp, C, nw):
                g = zero
                if row_valid(col_mask, b, j, N):
                    vj = V[b, t - 1, j]
                    dust = 0
                    if j == N:
                        dust = 1
                    acc = line_wsum(cols_src, b, j, M, cols_along_first, dust, a, GU, t - 1, U, t - 1, vj + lt,
                                    sub, W)
                    acc += GU[b, t - 1, M] * wp.exp(a + vj + U[b, t - 1, M] - lmu_dust)  # the dustbin row
                    g = zero - acc
                if sub == 0:
                    GV[b, t - 2, j] = g
            sync_block()


for _t in (wp.float32, wp.float64):
    _a3 = wp.array3d(dtype=_t)
    _a1 = wp.array(dtype=_t)
    wp.overload(sinkhorn_forward_lines, {"scores": _a3, "cols_src": _a3, "alpha": _a1, "U": _a3, "V": _a3,
                                         "out": _a3})
    wp.overload(sinkhorn_backward_duals_lines, {"scores": _a3, "cols_src": _a3, "alpha": _a1, "U": _a3, "V": _a3,
                                                "grad_out": _a3, "GU": _a3, "GV": _a3})


# ---------------------------------------------------------------------------------------------------------
# Shift kernels (``bindings.sinkhorn.FAMILY`` = "shift", "shift512", "shift-smem"): the sliced thread layout
# with a max-free inner loop.
# ---------------------------------------------------------------------------------------------------------
#
# The running maximum of a log-sum-exp only keeps the sum in range; any finite shift c with the sum in range
# gives the same value up to rounding. Line i's previous log-sum-exp, c_i = log mu_i - u_i^{t-1} (read back
# from the stored dual; a guess log(n + 1) for the first row pass, log nu_j - v_j^0 = log nu_j for the first
# column pass), is such a shift once the duals move by less than ~27 per iteration. The inner loop is then
# ``s += exp2((z + dual) * log2(e) - c * log2(e))``: one FFMA, one MUFU.EX2 (``ex2.approx.ftz`` for fp32 on
# CUDA, rel. error ~2^-22; exact exp2 on CPU and for fp64) and one FADD per entry, no compare, no branch, no
# rescale; slice partials are merged by plain addition (one shared write and two barriers per chunk instead
# of two writes and four barriers). The merging thread checks the sum: inside [2^-40, 2^40] no term can
# overflow and flushed terms are below 2^-76 of it; otherwise (the first iterations of extreme inputs) it
# recomputes its line exactly with the running-maximum LSE of the serial kernels, alone. Deterministic.
#
# "shift-smem" also stages the first rows of the fp32 scores in shared memory (a float32 tile of
# SHIFT_STAGE_FLOATS, row stride N | 1 so that row and column reads are both bank-conflict free: 211 of
# 256 rows at 257 x 257, all of them up to 227 x 227); the other rows are read from L1/L2 as before.

SHIFT_STAGE_FLOATS = wp.constant(53 * 1024)  # 212 KB
SHIFT_TILE_FLOATS = wp.constant(53 * 1024 + 1)  # + a spare slot for idle lanes; of fp32 staging (+ 4/8 KB scratch < 227 KB on H100/H200)
SHIFT_LO = wp.constant(9.094947017729282e-13)  # 2^-40
SHIFT_HI = wp.constant(1099511627776.0)  # 2^40
LOG2E = wp.constant(1.4426950408889634)


@wp.func_native("""
#if defined(__CUDA_ARCH__)
float y;
asm("ex2.approx.ftz.f32 %0, %1;" : "=f"(y) : "f"(x));
return y;
#else
return exp2f(x);
#endif
""")
def ex2_f32(x: wp.float32) -> wp.float32: ...


@wp.func_native("""
return exp2(x);
""")
def ex2_f64(x: wp.float64) -> wp.float64: ...


@wp.func
def ex2(x: wp.float32):
    return ex2_f32(x)


@wp.func
def ex2(x: wp.float64):  # noqa: F811 (overload)
    return ex2_f64(x)


@wp.func
def shift_entry(z: wp.array3d(dtype=Any), zs: Any, ns: int, staged: int, b: int, line: int, k: int, row_pass: int,
                along_first: int, dust: int, a: Any, dual: wp.array3d(dtype=Any), slot: int, c2: Any):
    """exp2((z_k + dual_k) log2 e - c2) for entry k of the line: the staged copy zs[row * ns + col] when
    ``staged``, else z[b, k, line] (``along_first``) or z[b, line, k], or ``a`` when ``dust``."""
    x = a
    if dust == 0:
        if staged != 0:
            if row_pass != 0:
                x = type(a)(zs[line * ns + k])
            else:
                x = type(a)(zs[k * ns + line])
        elif along_first != 0:
            x = z[b, k, line]
        else:
            x = z[b, line, k]
    return ex2((x + dual[b, slot, k]) * type(a)(LOG2E) - c2)


@wp.func
def shift_slice(z: wp.array3d(dtype=Any), zs: Any, ns: int, srows: int, b: int, line: int, start: int, step: int,
                count: int, row_pass: int, along_first: int, dust: int, a: Any, dual: wp.array3d(dtype=Any),
                slot: int, c2: Any):
    """Partial sum over k = start, start + step, ... < count of the line's shifted exponentials; staged
    entries (row < srows) come from shared memory. Two independent accumulators."""
    acc = c2 - c2
    acc2 = acc
    step2 = step + step
    for k in range(start, count, step2):
        st = 0
        if dust == 0:
            if row_pass != 0:
                if line < srows:
                    st = 1
            elif k < srows:
                st = 1
        acc += shift_entry(z, zs, ns, st, b, line, k, row_pass, along_first, dust, a, dual, slot, c2)
        k1 = k + step
        if k1 < count:
            st1 = st
            if row_pass == 0 and dust == 0:
                st1 = 0
                if k1 < srows:
                    st1 = 1
            acc2 += shift_entry(z, zs, ns, st1, b, line, k1, row_pass, along_first, dust, a, dual, slot, c2)
    return acc + acc2


@wp.kernel(launch_bounds=SLICED_BLOCK_DIM)
def sinkhorn_forward_shift(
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
    """Same contract as :func:`sinkhorn_forward` and thread layout as :func:`sinkhorn_forward_sliced`;
    ``stage_floats`` (<= SHIFT_STAGE_FLOATS, 0: none) is how much of the shared tile the staged rows of the
    scores may use (fp32 only: the tile is float32)."""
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
    one = zero + type(zero)(1.0)
    neg_inf = zero - type(zero)(wp.inf)
    fill = zero + type(zero)(FILL)
    l2e = type(zero)(LOG2E)
    if m == 0 or n == 0:
        for e in range(lane, R * C, bd):
            out[b, e // C, e % C] = fill
        return
    scratch = wp.tile_zeros(shape=(1, SLICED_BLOCK_DIM), dtype=alpha.dtype, storage="shared")
    zs = wp.tile_zeros(shape=(SHIFT_TILE_FLOATS,), dtype=wp.float32, storage="shared")
    lt = wp.log(type(zero)(m + n))

    # stage rows 0 .. srows - 1 of the scores (row stride ns = N | 1); block-uniform loop, one barrier per
    # bd entries (each tile write is one); out-of-range lanes write the spare last slot
    ns = N + 1 - N % 2
    srows = wp.min(M, stage_floats // ns)
    total = srows * ns
    for e0 in range(0, total, bd):
        e = e0 + lane
        dst = SHIFT_STAGE_FLOATS
        val = float(0.0)
        if e < total:
            i = e // ns
            j = e % ns
            if j < N:
                dst = e
                val = float(scores[b, i, j])
        zs[dst] = val

    rk = slices_per_line(bd, R)
    rg = slice_stride(bd, R, rk)
    rq = lane // rg
    rr = lane % rg
    ck = slices_per_line(bd, C)
    cg = slice_stride(bd, C, ck)
    cq = lane // cg
    cr = lane % cg

    for j in range(lane, C, bd):
        if row_valid(col_mask, b, j, N):
            V[b, 0, j] = zero
        else:
            V[b, 0, j] = neg_inf
    sync_block()

    for t in range(num_iters):
        su = t * store_all
        su_prev = (t - 1) * store_all
        sv = t * store_all
        sv1 = (t + 1) * store_all
        # u_t = log mu - LSE_j(Z_ij + v_{t-1, j}); invalid columns have v = -inf
        for r0 in range(0, R, rg):
            i = r0 + rr
            p = zero
            c = zero
            if i < R:
                if row_valid(row_mask, b, i, M):
                    if t == 0:
                        c = wp.log(type(zero)(n + 1))
                    else:
                        c = log_mu(i, M, True, m, n, zero) - U[b, su_prev, i]
                    if rq < rk:
                        if i < M:
                            p = shift_slice(rows_src, zs, ns, srows, b, i, rq, rk, N, 1, rows_transposed, 0, a, V,
                                            su, c * l2e)
                        else:
                            p = shift_slice(rows_src, zs, ns, 0, b, i, rq, rk, N, 1, 0, 1, a, V, su, c * l2e)
            scratch[0, lane] = p  # (a barrier)
            if rq == 0 and i < R:
                u = neg_inf
                if row_valid(row_mask, b, i, M):
                    s = ex2((a + V[b, su, N]) * l2e - c * l2e)  # the dustbin column
                    for q in range(rk):
                        s += scratch[0, q * rg + rr]
                    lse = c + wp.log(s)
                    if not (s >= type(zero)(SHIFT_LO) and s <= type(zero)(SHIFT_HI)):
                        mx = a + V[b, su, N]
                        s = one
                        if i < M:
                            mx, s = lse_line(scores, b, i, N, 0, V, su, mx, s)
                        else:
                            mx, s = lse_dustbin(a, N, V, b, su, mx, s)
                        lse = mx + wp.log(s)
                    u = log_mu(i, M, True, m, n, zero) - lse
                U[b, su, i] = u
            sync_block()
        # v_t = log nu - LSE_i(Z_ij + u_t, i); invalid rows have u = -inf
        for c0 in range(0, C, cg):
            j = c0 + cr
            p = zero
            c = zero
            if j < C:
                if row_valid(col_mask, b, j, N):
                    c = log_mu(j, N, True, n, m, zero) - V[b, sv, j]
                    if cq < ck:
                        if j < N:
                            p = shift_slice(scores, zs, ns, srows, b, j, cq, ck, M, 0, 1, 0, a, U, su, c * l2e)
                        else:
                            p = shift_slice(scores, zs, ns, 0, b, j, cq, ck, M, 0, 1, 1, a, U, su, c * l2e)
            scratch[0, lane] = p  # (a barrier)
            if cq == 0 and j < C:
                v = neg_inf
                if row_valid(col_mask, b, j, N):
                    s = ex2((a + U[b, su, M]) * l2e - c * l2e)  # the dustbin row
                    for q in range(ck):
                        s += scratch[0, q * cg + cr]
                    lse = c + wp.log(s)
                    if not (s >= type(zero)(SHIFT_LO) and s <= type(zero)(SHIFT_HI)):
                        mx = a + U[b, su, M]
                        s = one
                        if j < N:
                            mx, s = lse_line(scores, b, j, M, 1, U, su, mx, s)
                        else:
                            mx, s = lse_dustbin(a, M, U, b, su, mx, s)
                        lse = mx + wp.log(s)
                    v = log_mu(j, N, True, n, m, zero) - lse
                V[b, sv1, j] = v
            sync_block()

    su = (num_iters - 1) * store_all
    sv = num_iters * store_all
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


for _t in (wp.float32, wp.float64):
    _a3 = wp.array3d(dtype=_t)
    wp.overload(sinkhorn_forward_shift, {"scores": _a3, "rows_src": _a3, "alpha": wp.array(dtype=_t), "U": _a3,
                                         "V": _a3, "out": _a3})
