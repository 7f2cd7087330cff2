"""Batched weighted Procrustes kernels: one thread block per candidate (a segment of correspondences).

Launch layout (see :mod:`miretr_fast.bindings.procrustes`): ``dim = (C, lanes)``, ``block_dim = lanes``, so
block ``c`` is candidate ``c`` and its lanes stride over the segment (coalesced loads); per-lane partial sums
are combined with ``wp.tile_sum`` (a fixed-order block reduction: deterministic, no float atomics). On CPU
``lanes`` is 1 and one thread walks the whole segment.

Per candidate, with weights w_i over its segment, W = sum w_i:

* two passes over the segment: weighted centroids x_bar, y_bar, then the centred cross-covariance
  ``M = sum w_i (y_i - y_bar)(x_i - x_bar)^T`` (the second pass re-reads the segment from cache and avoids the
  cancellation of the one-pass ``sum w y x^T - W y_bar x_bar^T`` far from the origin);
* ``wp.svd3(M) = U diag(s) V^T`` with det U = det V = +1 and ``s[2]`` carrying the sign of det M, so
  ``R = U V^T`` is already the reflection-fixed maximiser of tr(R^T M); ``t = y_bar - R x_bar``;
* W = 0 gives R = I, t = 0, valid = False.

Backward (``procrustes_backward``): with G = dL/dR - dL/dt x_bar^T and Gt = U^T G V, the polar-factor
derivative is ``dL/dM = U K V^T`` with K skew, ``K_ij = (Gt_ij - Gt_ji) / (s_i + s_j)`` (signed s); these
denominators only vanish when the rotation itself is undetermined (rank <= 1, or s_2 = -s_3 after the
reflection fix), where the component is set to zero instead. Then per point (the centroid terms of M cancel):
``dL/dy_i = w_i Gamma x_c + w_i/W g_t``, ``dL/dx_i = w_i Gamma^T y_c - w_i/W R^T g_t``,
``dL/dw_i = y_c . Gamma x_c + (y_c - R x_c) . g_t / W``.
"""
from typing import Any

import warp as wp

wp.set_module_options({"enable_backward": False})  # gradients are the bindings' torch autograd Functions


@wp.func
def rotation_from_covariance(m: Any):
    """(R, U, s, V) for the 3x3 cross-covariance ``m``: the proper rotation maximising tr(R^T m).

    ``wp.svd3`` runs a fixed number of Jacobi sweeps, which leaves fp32 rotations ~1e-6 off; R is polished by
    one Newton-Schulz orthonormalisation and one Newton step of tr(R^T m) over R exp([w]x) (Hessian
    tr(P) I - sym(P), P = R^T m, whose eigenvalues are s_i + s_j), skipped where that Hessian is near singular
    (the rotation is then not unique anyway).
    """
    # wp.svd3's Jacobi rotations use absolute thresholds: run it on m scaled to unit magnitude (the polar
    # factor is scale-invariant) so tiny covariances (cm-sized parts, small weights) stay accurate in fp32
    big = wp.abs(m[0, 0])
    for i in range(3):
        for j in range(3):
            big = wp.max(big, wp.abs(m[i, j]))
    unit = big * type(big)(0.0) + type(big)(1.0)
    if big > type(big)(0.0):
        unit = unit / big
    u, s, v = wp.svd3(m * unit)
    s = s / unit
    one = s[0] * type(s[0])(0.0) + type(s[0])(1.0)
    eye = wp.identity(n=3, dtype=type(s[0]))
    r = u * wp.transpose(v)
    r = r * (type(s[0])(3.0) * eye - wp.transpose(r) * r) * type(s[0])(0.5)
    if s[0] > type(s[0])(0.0):
        p = wp.transpose(r) * m * (one / s[0])
        b = wp.vector(p[2, 1] - p[1, 2], p[0, 2] - p[2, 0], p[1, 0] - p[0, 1])
        h = wp.trace(p) * eye - type(s[0])(0.5) * (p + wp.transpose(p))
        if wp.determinant(h) > type(s[0])(1.0e-3):
            w = wp.inverse(h) * b
            kx = wp.skew(w)
            r = r * (eye + kx + type(s[0])(0.5) * kx * kx)
    return r, u, s, v


@wp.func
def skew_gradient(g: Any, u: Any, s: Any, v: Any, eps: Any):
    """dL/dM for R = polar(M) given dL/dR = ``g`` (see the module docstring); ``eps`` is relative to s_0."""
    gt = wp.transpose(u) * g * v
    floor = eps * s[0]
    k = g * type(eps)(0.0)
    for i in range(3):
        for j in range(i + 1, 3):
            den = s[i] + s[j]
            if den > floor:
                kij = (gt[i, j] - gt[j, i]) / den
                k[i, j] = kij
                k[j, i] = -kij
    return u * k * wp.transpose(v)


@wp.kernel
def procrustes_forward(
    src: wp.array(dtype=Any),
    ref: wp.array(dtype=Any),
    weights: wp.array(dtype=Any),
    offsets: wp.array(dtype=wp.int64),
    rot: wp.array(dtype=Any),
    trans: wp.array(dtype=Any),
    valid: wp.array(dtype=wp.bool),
    u_out: wp.array(dtype=Any),
    s_out: wp.array(dtype=Any),
    v_out: wp.array(dtype=Any),
    src_mean: wp.array(dtype=Any),
    ref_mean: wp.array(dtype=Any),
    wsum: wp.array(dtype=Any),
):
    c, lane = wp.tid()
    lanes = wp.block_dim()
    begin = int(offsets[c])
    end = int(offsets[c + 1])
    zero = type(wsum[c])(0.0)
    # pass 1: total weight and weighted sums
    sw = zero
    sx = wp.vector(zero, zero, zero)
    sy = wp.vector(zero, zero, zero)
    for j in range(begin + lane, end, lanes):
        w = weights[j]
        sw += w
        sx += w * src[j]
        sy += w * ref[j]
    tw = wp.tile_sum(wp.tile(sw))[0]
    tx = wp.tile_sum(wp.tile(sx, preserve_type=True))[0]
    ty = wp.tile_sum(wp.tile(sy, preserve_type=True))[0]
    inv = zero
    if tw > zero:
        inv = type(zero)(1.0) / tw
    xm = tx * inv
    ym = ty * inv
    # pass 2: centred cross-covariance sum w (y - y_bar)(x - x_bar)^T
    m = wp.outer(sx, sy) * zero
    for j in range(begin + lane, end, lanes):
        m += weights[j] * wp.outer(ref[j] - ym, src[j] - xm)
    tm = wp.tile_sum(wp.tile(m, preserve_type=True))[0]
    r, u, s, v = rotation_from_covariance(tm)
    if lane == 0:
        if tw > zero:
            rot[c] = r
            trans[c] = ym - r * xm
            valid[c] = True
        else:
            rot[c] = wp.identity(n=3, dtype=type(zero))
            trans[c] = xm * zero
            valid[c] = False
        u_out[c] = u
        s_out[c] = s
        v_out[c] = v
        src_mean[c] = xm
        ref_mean[c] = ym
        wsum[c] = tw


@wp.kernel
def procrustes_backward(
    src: wp.array(dtype=Any),
    ref: wp.array(dtype=Any),
    weights: wp.array(dtype=Any),
    offsets: wp.array(dtype=wp.int64),
    rot: wp.array(dtype=Any),
    u_in: wp.array(dtype=Any),
    s_in: wp.array(dtype=Any),
    v_in: wp.array(dtype=Any),
    src_mean: wp.array(dtype=Any),
    ref_mean: wp.array(dtype=Any),
    wsum: wp.array(dtype=Any),
    grad_rot: wp.array(dtype=Any),
    grad_trans: wp.array(dtype=Any),
    eps: Any,
    grad_src: wp.array(dtype=Any),
    grad_ref: wp.array(dtype=Any),
    grad_weights: wp.array(dtype=Any),
):
    c, lane = wp.tid()
    lanes = wp.block_dim()
    begin = int(offsets[c])
    end = int(offsets[c + 1])
    zero = type(eps)(0.0)
    tw = wsum[c]
    if tw > zero:
        r = rot[c]
        xm = src_mean[c]
        ym = ref_mean[c]
        gt = grad_trans[c]
        g = grad_rot[c] - wp.outer(gt, xm)
        gam = skew_gradient(g, u_in[c], s_in[c], v_in[c], eps)
        inv = type(eps)(1.0) / tw
        rgt = wp.transpose(r) * gt
        for j in range(begin + lane, end, lanes):
            w = weights[j]
            xc = src[j] - xm
            yc = ref[j] - ym
            grad_ref[j] = w * (gam * xc) + (w * inv) * gt
            grad_src[j] = w * (wp.transpose(gam) * yc) - (w * inv) * rgt
            grad_weights[j] = wp.dot(yc, gam * xc) + wp.dot(yc - r * xc, gt) * inv
    else:
        for j in range(begin + lane, end, lanes):
            grad_ref[j] = ref[j] * zero
            grad_src[j] = src[j] * zero
            grad_weights[j] = zero


# ------------------------------------------------------------------------------------------------------------
# Grouped layout (the default; ``procrustes_forward`` above is the legacy one-block-per-candidate kernel).
#
# ``dim = (ceil(C / group), lanes)``, ``block_dim = lanes`` (32 = one warp on CUDA, so every tile_sum is a
# shuffle reduction inside one warp). Block ``b`` handles candidates ``b * group + k``, k < group <= lanes, one
# after the other: the lanes stride over the segment (coalesced) and accumulate, in ONE pass, the 4x4 moment
# matrix ``A = sum_i w_i [y_i'; 1][x_i'; 1]^T`` of the coordinates shifted by the segment's first point
# (x' = x - x_0, y' = y - y_0: no cancellation far from the origin), reduced by ONE tile_sum; lane k keeps
# candidate k's A. Then every lane k < group does the 3x3 SVD of its own candidate (group SVDs in parallel
# instead of one redundant SVD per 32-lane block):
#     W = A[3,3], x_bar' = A[3,:3] / W, y_bar' = A[:3,3] / W, M = A[:3,:3] - W y_bar' x_bar'^T.
# Input validation is fused into the same pass (``check``): non-finite src/ref/weights, negative weights,
# negative lengths and lengths not summing to P set flags[...] = 1 (plain stores of 1: race-free in effect);
# segment bounds are clamped so bad lengths never read out of bounds.
# Flag slots: 0 src non-finite, 1 ref non-finite, 2 weights non-finite, 3 weights negative,
# 4 lengths negative, 5 lengths do not sum to P.

FLAG_SRC, FLAG_REF, FLAG_W_FINITE, FLAG_W_NEG, FLAG_LEN_NEG, FLAG_LEN_SUM = 0, 1, 2, 3, 4, 5
NUM_FLAGS = 8


@wp.func
def segment_bounds(cum: wp.array(dtype=wp.int64), stride: int, c: int, n: int):
    """[begin, end) of candidate ``c``: ``c * stride`` (padded form, stride > 0) or from the inclusive prefix
    sum ``cum`` of the lengths; clamped to [0, n] and end >= begin, whatever the lengths hold."""
    lo = wp.int64(0)
    hi = wp.int64(0)
    if stride > 0:
        lo = wp.int64(c) * wp.int64(stride)
        hi = lo + wp.int64(stride)
    else:
        if c > 0:
            lo = cum[c - 1]
        hi = cum[c]
    nn = wp.int64(n)
    lo = wp.max(wp.min(lo, nn), wp.int64(0))
    hi = wp.max(wp.min(hi, nn), lo)
    return int(lo), int(hi)


@wp.func
def check_lengths(cum: wp.array(dtype=wp.int64), stride: int, c: int, num_cands: int, n: int,
                  flags: wp.array(dtype=wp.int32)):
    """Per candidate (one thread): negative length / wrong total -> flags (segment form only)."""
    if stride <= 0:
        prev = wp.int64(0)
        if c > 0:
            prev = cum[c - 1]
        if cum[c] < prev:
            flags[4] = 1
        if c == num_cands - 1:
            if cum[c] != wp.int64(n):
                flags[5] = 1


@wp.func
def check_correspondence(x: Any, y: Any, w: Any, flags: wp.array(dtype=wp.int32)):
    if not wp.isfinite(x):
        flags[0] = 1
    if not wp.isfinite(y):
        flags[1] = 1
    if not wp.isfinite(w):
        flags[2] = 1
    if w < w * type(w)(0.0):
        flags[3] = 1


@wp.func
def shifted_moments(
    src: wp.array(dtype=Any),
    ref: wp.array(dtype=Any),
    weights: wp.array(dtype=Any),
    begin: int,
    end: int,
    lane: int,
    lanes: int,
    x0: Any,
    y0: Any,
    check: int,
    flags: wp.array(dtype=wp.int32),
):
    """This lane's part of A = sum w [y - y0; 1][x - x0; 1]^T over j = begin + lane, begin + lane + lanes, ..."""
    zero = x0[0] * type(x0[0])(0.0)
    one = zero + type(zero)(1.0)
    h = wp.vector(zero, zero, zero, zero)
    acc = wp.outer(h, h)
    for j in range(begin + lane, end, lanes):
        w = weights[j]
        x = src[j]
        y = ref[j]
        if check != 0:
            check_correspondence(x, y, w, flags)
        dx = x - x0
        dy = y - y0
        acc += wp.outer(wp.vector(w * dy[0], w * dy[1], w * dy[2], w), wp.vector(dx[0], dx[1], dx[2], one))
    return acc


@wp.func
def fit_from_moments(a: Any, x0: Any, y0: Any):
    """(R, t, U, s, V, x_bar, y_bar, W) of one candidate from its shifted moment matrix A (see above)."""
    zero = x0[0] * type(x0[0])(0.0)
    tw = a[3, 3]
    sx = wp.vector(a[3, 0], a[3, 1], a[3, 2])
    sy = wp.vector(a[0, 3], a[1, 3], a[2, 3])
    inv = zero
    if tw > zero:
        inv = type(zero)(1.0) / tw
    xs = sx * inv
    ys = sy * inv
    m = wp.outer(sy, sx) * (-inv)
    for i in range(3):
        for j in range(3):
            m[i, j] = m[i, j] + a[i, j]
    r, u, s, v = rotation_from_covariance(m)
    xm = x0 + xs
    ym = y0 + ys
    t = ym - r * xm
    if not (tw > zero):
        r = wp.identity(n=3, dtype=type(zero))
        t = xm * zero
        xm = xm * zero
        ym = ym * zero
    return r, t, u, s, v, xm, ym, tw


@wp.kernel
def procrustes_forward_grouped(
    src: wp.array(dtype=Any),
    ref: wp.array(dtype=Any),
    weights: wp.array(dtype=Any),
    cum: wp.array(dtype=wp.int64),
    stride: int,
    num_cands: int,
    group: int,
    check: int,
    rot: wp.array(dtype=Any),
    trans: wp.array(dtype=Any),
    valid: wp.array(dtype=wp.bool),
    u_out: wp.array(dtype=Any),
    s_out: wp.array(dtype=Any),
    v_out: wp.array(dtype=Any),
    src_mean: wp.array(dtype=Any),
    ref_mean: wp.array(dtype=Any),
    wsum: wp.array(dtype=Any),
    flags: wp.array(dtype=wp.int32),
):
    blk, lane = wp.tid()
    lanes = wp.block_dim()
    n = src.shape[0]
    zero = type(wsum[0])(0.0)
    base = blk * group
    count = wp.min(group, num_cands - base)
    o = wp.vector(zero, zero, zero)
    h = wp.vector(zero, zero, zero, zero)
    keep = wp.outer(h, h)
    keep_x0 = o
    keep_y0 = o
    for k in range(count):  # block-uniform trip count: every lane reaches every tile_sum
        c = base + k
        begin, end = segment_bounds(cum, stride, c, n)
        x0 = o
        y0 = o
        if end > begin:
            x0 = src[begin]  # same address in every lane: one broadcast load
            y0 = ref[begin]
        acc = shifted_moments(src, ref, weights, begin, end, lane, lanes, x0, y0, check, flags)
        total = wp.tile_sum(wp.tile(acc, preserve_type=True))[0]
        if lane == k:
            keep = total
            keep_x0 = x0
            keep_y0 = y0
    if lane < count:
        c = base + lane
        if check != 0:
            check_lengths(cum, stride, c, num_cands, n, flags)
        r, t, u, s, v, xm, ym, tw = fit_from_moments(keep, keep_x0, keep_y0)
        rot[c] = r
        trans[c] = t
        valid[c] = tw > zero
        u_out[c] = u
        s_out[c] = s
        v_out[c] = v
        src_mean[c] = xm
        ref_mean[c] = ym
        wsum[c] = tw


@wp.kernel
def procrustes_backward_segments(
    src: wp.array(dtype=Any),
    ref: wp.array(dtype=Any),
    weights: wp.array(dtype=Any),
    cum: wp.array(dtype=wp.int64),
    stride: int,
    rot: wp.array(dtype=Any),
    u_in: wp.array(dtype=Any),
    s_in: wp.array(dtype=Any),
    v_in: wp.array(dtype=Any),
    src_mean: wp.array(dtype=Any),
    ref_mean: wp.array(dtype=Any),
    wsum: wp.array(dtype=Any),
    grad_rot: wp.array(dtype=Any),
    grad_trans: wp.array(dtype=Any),
    eps: Any,
    grad_src: wp.array(dtype=Any),
    grad_ref: wp.array(dtype=Any),
    grad_weights: wp.array(dtype=Any),
):
    """``procrustes_backward`` on the grouped kernel's segment description (inclusive prefix sum or stride)."""
    c, lane = wp.tid()
    lanes = wp.block_dim()
    begin, end = segment_bounds(cum, stride, c, src.shape[0])
    zero = type(eps)(0.0)
    tw = wsum[c]
    if tw > zero:
        r = rot[c]
        xm = src_mean[c]
        ym = ref_mean[c]
        gt = grad_trans[c]
        g = grad_rot[c] - wp.outer(gt, xm)
        gam = skew_gradient(g, u_in[c], s_in[c], v_in[c], eps)
        inv = type(eps)(1.0) / tw
        rgt = wp.transpose(r) * gt
        gamt = wp.transpose(gam)
        for j in range(begin + lane, end, lanes):
            w = weights[j]
            xc = src[j] - xm
            yc = ref[j] - ym
            gx = gam * xc
            grad_ref[j] = w * gx + (w * inv) * gt
            grad_src[j] = w * (gamt * yc) - (w * inv) * rgt
            grad_weights[j] = wp.dot(yc, gx) + wp.dot(yc - r * xc, gt) * inv
    else:
        for j in range(begin + lane, end, lanes):
            grad_ref[j] = ref[j] * zero
            grad_src[j] = src[j] * zero
            grad_weights[j] = zero


@wp.kernel
def check_correspondences(
    src: wp.array(dtype=Any),
    ref: wp.array(dtype=Any),
    weights: wp.array(dtype=Any),
    cum: wp.array(dtype=wp.int64),
    stride: int,
    num_cands: int,
    flags: wp.array(dtype=wp.int32),
):
    """Stand-alone validation pass (for ops that do not fuse it): thread i checks correspondence i (i < P) and
    candidate i's length (i < C)."""
    i = wp.tid()
    n = src.shape[0]
    if i < n:
        check_correspondence(src[i], ref[i], weights[i], flags)
    if i < num_cands:
        check_lengths(cum, stride, i, num_cands, n, flags)


for _s, _v, _m in ((wp.float32, wp.vec3f, wp.mat33f), (wp.float64, wp.vec3d, wp.mat33d)):
    _va, _ma, _sa = wp.array(dtype=_v), wp.array(dtype=_m), wp.array(dtype=_s)
    wp.overload(
        procrustes_forward,
        {"src": _va, "ref": _va, "weights": _sa, "rot": _ma, "trans": _va, "u_out": _ma, "s_out": _va,
         "v_out": _ma, "src_mean": _va, "ref_mean": _va, "wsum": _sa},
    )
    wp.overload(
        procrustes_backward,
        {"src": _va, "ref": _va, "weights": _sa, "rot": _ma, "u_in": _ma, "s_in": _va, "v_in": _ma,
         "src_mean": _va, "ref_mean": _va, "wsum": _sa, "grad_rot": _ma, "grad_trans": _va, "eps": _s,
         "grad_src": _va, "grad_ref": _va, "grad_weights": _sa},
    )
    wp.overload(
        procrustes_forward_grouped,
        {"src": _va, "ref": _va, "weights": _sa, "rot": _ma, "trans": _va, "u_out": _ma, "s_out": _va,
         "v_out": _ma, "src_mean": _va, "ref_mean": _va, "wsum": _sa},
    )
    wp.overload(
        procrustes_backward_segments,
        {"src": _va, "ref": _va, "weights": _sa, "rot": _ma, "u_in": _ma, "s_in": _va, "v_in": _ma,
         "src_mean": _va, "ref_mean": _va, "wsum": _sa, "grad_rot": _ma, "grad_trans": _va, "eps": _s,
         "grad_src": _va, "grad_ref": _va, "grad_weights": _sa},
    )
    wp.overload(check_correspondences, {"src": _va, "ref": _va, "weights": _sa})
