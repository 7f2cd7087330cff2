"""Pose kernels of candidate selection, batched over C candidate poses (R_c, t_c).

* ``transform_points``: one thread per (pose, point); ``points`` shared by all poses or one set per pose.
* ``count_inliers``: blocks of ``lanes`` threads, each block one (pose, chunk of the shared correspondences);
  lanes stride over the chunk (coalesced, the correspondences stay in L2 across poses), a block reduction
  counts, and one integer atomic per block adds the chunk's count (integer atomics: deterministic).
* ``pose_add`` (ADD: a thread per pose pair) and ``pose_add_s`` + ``mean_rows`` (ADD-S: a thread per pose pair and
  16 model points, then a fixed-order mean per pair): every thread of a warp reads the same model point at
  once (a broadcast load). ADD-S works in pose b's model frame: ``|T_a p - T_b q| = |R_b^T (T_a p - t_b) - q|``.
* ``pose_distance`` (``bindings.poses.LEGACY``): the previous ADD / ADD-S, one block per pair; lanes stride over the
  model points, the block reduction (fixed order, deterministic) gives the mean. ADD-S uses
  ``|T_a p - T_b q| = |R_b^T (T_a p - t_b) - q|`` (R_b a rotation), so its O(P^2) inner loop is a plain
  nearest-point search in the model frame; every lane reads the same q at once (a broadcast load).
* ``refine_poses``: the whole refinement in one launch: per candidate block, ``num_iters`` times, the inliers
  of the current pose (residual^2 < tau^2) re-weight the segment and the weighted Procrustes fit is redone
  (same two-pass moments and polished ``svd3`` as :mod:`miretr_fast.kernels.procrustes`); a fit with fewer
  than ``min_inliers`` positive-weight inliers keeps the current pose. Finally the inliers of the returned pose are counted.
"""
from typing import Any

import warp as wp

from miretr_fast.kernels.intrinsics import fast_length
from miretr_fast.kernels.procrustes import rotation_from_covariance

wp.set_module_options({"enable_backward": False})  # gradients are the bindings' torch autograd Functions


@wp.kernel
def transform_points(
    rot: wp.array(dtype=Any),
    trans: wp.array(dtype=Any),
    points: wp.array(dtype=Any),
    shared: int,
    num_points: int,
    out: wp.array(dtype=Any),
):
    c, p = wp.tid()
    i = c * num_points + p
    q = points[p]
    if shared == 0:
        q = points[i]
    out[i] = rot[c] * q + trans[c]


@wp.kernel
def count_inliers(
    rot: wp.array(dtype=Any),
    trans: wp.array(dtype=Any),
    src: wp.array(dtype=Any),
    ref: wp.array(dtype=Any),
    tau_sq: Any,
    num_points: int,
    chunk: int,
    num_chunks: int,
    write_mask: int,
    mask: wp.array(dtype=wp.bool),
    counts: wp.array(dtype=wp.int64),
):
    block, lane = wp.tid()
    lanes = wp.block_dim()
    c = block // num_chunks
    begin = (block - c * num_chunks) * chunk
    end = wp.min(begin + chunk, num_points)
    r = rot[c]
    t = trans[c]
    n = int(0)
    for p in range(begin + lane, end, lanes):
        d = r * src[p] + t - ref[p]
        inlier = wp.dot(d, d) < tau_sq
        if inlier:
            n += 1
        if write_mask != 0:
            mask[c * num_points + p] = inlier
    total = wp.tile_sum(wp.tile(n))[0]
    if lane == 0 and total > 0:
        wp.atomic_add(counts, c, wp.int64(total))


@wp.func
def tri_start(a: int, c: int):
    """First upper-triangle index of row a (pairs a < b of c poses, row-major)."""
    return a * (2 * c - a - 1) // 2


@wp.func
def tri_pair(t: int, c: int):
    """(a, b), a < b, of upper-triangle index t of c poses (inverse of tri_start(a, c) + b - a - 1): a float64
    estimate, then exact integer correction."""
    w = wp.float64(2 * c - 1)
    a = int(wp.floor((w - wp.sqrt(wp.max(w * w - wp.float64(8 * t), wp.float64(0.0)))) * wp.float64(0.5)))
    a = wp.min(wp.max(a, 0), c - 2)
    while a < c - 2 and tri_start(a + 1, c) <= t:
        a += 1
    while a > 0 and tri_start(a, c) > t:
        a -= 1
    return a, t - tri_start(a, c) + a + 1


@wp.func
def pair_of(k: int, pairwise: int, num_poses: int):
    """(a, b) of output k: ``pairwise`` 1: all pairs a * num_poses + b of one pose set; 2: the upper-triangle
    pairs a < b (:func:`tri_pair`); 0: the paired poses k, k."""
    if pairwise == 1:
        a = k // num_poses
        return a, k - a * num_poses
    if pairwise == 2:
        return tri_pair(k, num_poses)
    return k, k


@wp.kernel
def pose_distance(
    rot_a: wp.array(dtype=Any),
    trans_a: wp.array(dtype=Any),
    rot_b: wp.array(dtype=Any),
    trans_b: wp.array(dtype=Any),
    points: wp.array(dtype=Any),
    pairwise: int,
    num_poses: int,
    symmetric: int,
    out: wp.array(dtype=Any),
):
    """out[k] = mean over model points of the ADD (or ADD-S) distance between pose a and pose b; with
    ``pairwise`` k = a * num_poses + b over all pairs of one pose set, else a = b = k (paired sets)."""
    k, lane = wp.tid()
    lanes = wp.block_dim()
    a, b = pair_of(k, pairwise, num_poses)
    ra = rot_a[a]
    ta = trans_a[a]
    rb = rot_b[b]
    tb = trans_b[b]
    n = points.shape[0]
    acc = type(ta[0])(0.0)
    if symmetric == 0:
        dr = ra - rb
        dt = ta - tb
        for p in range(lane, n, lanes):
            acc += wp.length(dr * points[p] + dt)
    else:
        rbt = wp.transpose(rb)
        for p in range(lane, n, lanes):
            y = rbt * (ra * points[p] + ta - tb)
            best = wp.length_sq(y - points[0])
            for q in range(1, n):
                best = wp.min(best, wp.length_sq(y - points[q]))
            acc += wp.sqrt(best)
    total = wp.tile_sum(wp.tile(acc))[0]
    if lane == 0:
        out[k] = total / type(ta[0])(n)


@wp.func
def add_sum(dr: Any, dt: Any, points: wp.array(dtype=Any), p0: int, p1: int):
    """Sum over model points p0 .. p1 - 1 of |dr p + dt| (dr = R_a - R_b, dt = t_a - t_b): four running sums
    hide the sqrt latency and are added in a fixed order (deterministic)."""
    s0 = type(dt[0])(0.0)
    s1 = s0
    s2 = s0
    s3 = s0
    q4 = p1 - (p1 - p0) % 4
    for p in range(p0, q4, 4):
        s0 += fast_length(dr * points[p] + dt)
        s1 += fast_length(dr * points[p + 1] + dt)
        s2 += fast_length(dr * points[p + 2] + dt)
        s3 += fast_length(dr * points[p + 3] + dt)
    for p in range(q4, p1):
        s0 += fast_length(dr * points[p] + dt)
    return (s0 + s1) + (s2 + s3)


@wp.kernel
def pose_add(
    rot_a: wp.array(dtype=Any),
    trans_a: wp.array(dtype=Any),
    rot_b: wp.array(dtype=Any),
    trans_b: wp.array(dtype=Any),
    points: wp.array(dtype=Any),
    pairwise: int,
    num_poses: int,
    out: wp.array(dtype=Any),
):
    """ADD, one thread per output (the CPU path): mean over the model points of |(R_a - R_b) p + (t_a - t_b)|."""
    k = wp.tid()
    a, b = pair_of(k, pairwise, num_poses)
    dr = rot_a[a] - rot_b[b]
    dt = trans_a[a] - trans_b[b]
    n = points.shape[0]
    out[k] = add_sum(dr, dt, points, 0, n) / type(dt[0])(n)


ADD_POINTS_PER_THREAD = wp.constant(64)


@wp.kernel
def pose_add_split(
    rot_a: wp.array(dtype=Any),
    trans_a: wp.array(dtype=Any),
    rot_b: wp.array(dtype=Any),
    trans_b: wp.array(dtype=Any),
    points: wp.array(dtype=Any),
    pairwise: int,
    num_poses: int,
    partial: wp.array2d(dtype=Any),
):
    """ADD for the GPU, part 1: thread (g, k) sums |(R_a - R_b) p + (t_a - t_b)| over model points 64g ..
    64g + 63 of output k into partial[g, k]. One thread per pair leaves too few warps per SM to hide the load
    and sqrt latency; split over the points, the launch has P / 64 times more. Consecutive threads share g,
    so each model-point load is one broadcast per warp, and the partial sums are written coalesced."""
    g, k = wp.tid()
    a, b = pair_of(k, pairwise, num_poses)
    dr = rot_a[a] - rot_b[b]
    dt = trans_a[a] - trans_b[b]
    p0 = g * ADD_POINTS_PER_THREAD
    partial[g, k] = add_sum(dr, dt, points, p0, wp.min(p0 + ADD_POINTS_PER_THREAD, points.shape[0]))


@wp.func
def pair_delta(rot: wp.array(dtype=Any), trans: wp.array(dtype=Any), k: int, num_poses: int):
    """(R_a - R_b, t_a - t_b) of upper-triangle pair k (:func:`tri_pair`)."""
    a, b = tri_pair(k, num_poses)
    return rot[a] - rot[b], trans[a] - trans[b]


@wp.func
def pair_deltas4(rot: wp.array(dtype=Any), trans: wp.array(dtype=Any), k0: int, last: int, num_poses: int):
    """:func:`pair_delta` of the upper-triangle pairs k0 .. k0 + 3, indices past ``last`` clamped to it."""
    dr0, dt0 = pair_delta(rot, trans, wp.min(k0, last), num_poses)
    dr1, dt1 = pair_delta(rot, trans, wp.min(k0 + 1, last), num_poses)
    dr2, dt2 = pair_delta(rot, trans, wp.min(k0 + 2, last), num_poses)
    dr3, dt3 = pair_delta(rot, trans, wp.min(k0 + 3, last), num_poses)
    return dr0, dt0, dr1, dt1, dr2, dt2, dr3, dt3


@wp.func
def affine_length(dr: Any, dt: Any, x: Any):
    """|dr x + dt|, each component as ``dt_i + dr_i0 x_0 + dr_i1 x_1 + dr_i2 x_2`` (three FMAs)."""
    d = type(dt)(dt[0] + dr[0, 0] * x[0] + dr[0, 1] * x[1] + dr[0, 2] * x[2],
                 dt[1] + dr[1, 0] * x[0] + dr[1, 1] * x[1] + dr[1, 2] * x[2],
                 dt[2] + dr[2, 0] * x[0] + dr[2, 1] * x[1] + dr[2, 2] * x[2])
    return fast_length(d)


@wp.func
def add_lengths4(s0: Any, s1: Any, s2: Any, s3: Any, dr0: Any, dt0: Any, dr1: Any, dt1: Any, dr2: Any, dt2: Any,
                 dr3: Any, dt3: Any, x0: Any, x1: Any, x2: Any, x3: Any):
    """Pair i's running sums s_i (a 4-vector: points p = 0, 1, 2, 3 mod 4) plus |dr_i x_j + dt_i| in slot j,
    for the 4 pairs and 4 points (every point serves 4 pairs)."""
    return (s0 + wp.vector(affine_length(dr0, dt0, x0), affine_length(dr0, dt0, x1), affine_length(dr0, dt0, x2),
                           affine_length(dr0, dt0, x3)),
            s1 + wp.vector(affine_length(dr1, dt1, x0), affine_length(dr1, dt1, x1), affine_length(dr1, dt1, x2),
                           affine_length(dr1, dt1, x3)),
            s2 + wp.vector(affine_length(dr2, dt2, x0), affine_length(dr2, dt2, x1), affine_length(dr2, dt2, x2),
                           affine_length(dr2, dt2, x3)),
            s3 + wp.vector(affine_length(dr3, dt3, x0), affine_length(dr3, dt3, x1), affine_length(dr3, dt3, x2),
                           affine_length(dr3, dt3, x3)))


@wp.func
def add_lengths1(s0: Any, s1: Any, s2: Any, s3: Any, dr0: Any, dt0: Any, dr1: Any, dt1: Any, dr2: Any, dt2: Any,
                 dr3: Any, dt3: Any, x: Any):
    """:func:`add_lengths4` for one point (a tail), added to slot 0."""
    z = type(dt0[0])(0.0)
    return (s0 + wp.vector(affine_length(dr0, dt0, x), z, z, z), s1 + wp.vector(affine_length(dr1, dt1, x), z, z, z),
            s2 + wp.vector(affine_length(dr2, dt2, x), z, z, z), s3 + wp.vector(affine_length(dr3, dt3, x), z, z, z))


@wp.kernel
def pose_add_split4(
    rot: wp.array(dtype=Any),
    trans: wp.array(dtype=Any),
    points: wp.array(dtype=Any),
    num_poses: int,
    num_pairs: int,
    partial: wp.array2d(dtype=Any),
):
    """Pairwise ADD for the GPU, part 1, register-blocked: thread (g, j) sums |(R_a - R_b) p + (t_a - t_b)|
    over model points 64g .. 64g + 63 for the 4 upper-triangle pairs 4j .. 4j + 3 (:func:`tri_pair`) into
    partial[g, 4j + i]: every model-point load (a broadcast per warp) serves 4 pairs. Per pair, 4 running
    sums over points p = 0, 1, 2, 3 mod 4, added in a fixed order (deterministic)."""
    g, j = wp.tid()
    k0 = 4 * j
    last = num_pairs - 1
    dr0, dt0, dr1, dt1, dr2, dt2, dr3, dt3 = pair_deltas4(rot, trans, k0, last, num_poses)
    p0 = g * ADD_POINTS_PER_THREAD
    p1 = wp.min(p0 + ADD_POINTS_PER_THREAD, points.shape[0])
    zero = type(dt0[0])(0.0)
    s0 = wp.vector(zero, zero, zero, zero)  # pair 0's running sums over p mod 4, likewise s1 .. s3
    s1 = s0
    s2 = s0
    s3 = s0
    q4 = p1 - (p1 - p0) % 4
    for p in range(p0, q4, 4):
        x0 = points[p]
        x1 = points[p + 1]
        x2 = points[p + 2]
        x3 = points[p + 3]
        s0, s1, s2, s3 = add_lengths4(s0, s1, s2, s3, dr0, dt0, dr1, dt1, dr2, dt2, dr3, dt3, x0, x1, x2, x3)
    for p in range(q4, p1):
        x = points[p]
        s0, s1, s2, s3 = add_lengths1(s0, s1, s2, s3, dr0, dt0, dr1, dt1, dr2, dt2, dr3, dt3, x)
    partial[g, wp.min(k0, last)] = (s0[0] + s0[1]) + (s0[2] + s0[3])
    if k0 + 1 <= last:
        partial[g, k0 + 1] = (s1[0] + s1[1]) + (s1[2] + s1[3])
    if k0 + 2 <= last:
        partial[g, k0 + 2] = (s2[0] + s2[1]) + (s2[2] + s2[3])
    if k0 + 3 <= last:
        partial[g, k0 + 3] = (s3[0] + s3[1]) + (s3[2] + s3[3])


@wp.kernel
def mean_columns(values: wp.array2d(dtype=Any), count: int, out: wp.array(dtype=Any)):
    """ADD, part 2: out[k] = (sum of column k, in row order: deterministic) / count (coalesced reads)."""
    k = wp.tid()
    s = values[0, k]
    for j in range(1, values.shape[0]):
        s += values[j, k]
    out[k] = s / type(s)(count)


@wp.kernel
def mean_columns_mirrored(values: wp.array2d(dtype=Any), count: int, num_poses: int, zero: Any,
                          out: wp.array(dtype=Any)):
    """Pairwise ADD, part 2, from the upper-triangle partial sums (``pose_add_split`` with pairwise = 2):
    thread k = a * C + b writes the mean of column tri(min(a, b), max(a, b)), so (a, b) and (b, a) are
    bitwise equal (ADD is symmetric: |(R_a - R_b) p + t_a - t_b| = |(R_b - R_a) p + t_b - t_a|), and 0 on
    the diagonal."""
    k = wp.tid()
    a = k // num_poses
    b = k - a * num_poses
    s = zero
    if a != b:
        lo = wp.min(a, b)
        col = tri_start(lo, num_poses) + wp.max(a, b) - lo - 1
        s = values[0, col]
        for j in range(1, values.shape[0]):
            s += values[j, col]
        s = s / type(s)(count)
    out[k] = s


ADDS_POINTS_PER_THREAD = wp.constant(16)  # in four register-blocked passes of 4


@wp.kernel
def pose_add_s(
    rot_a: wp.array(dtype=Any),
    trans_a: wp.array(dtype=Any),
    rot_b: wp.array(dtype=Any),
    trans_b: wp.array(dtype=Any),
    points: wp.array(dtype=Any),
    pairwise: int,
    num_poses: int,
    groups: int,
    partial: wp.array2d(dtype=Any),
):
    """ADD-S, part 1: thread (k, g) takes model points 16g .. 16g + 15 of output k, poses them into pose b's
    model frame (y = R_b^T (R_a p + t_a - t_b)) and finds each one's nearest model point, four points per pass
    so that every (broadcast) load of a model point serves four distance tests; partial[k, g] = the sum of
    those 16 nearest distances, in point order."""
    k, g = wp.tid()
    a, b = pair_of(k, pairwise, num_poses)
    rbt = wp.transpose(rot_b[b])
    m = rbt * rot_a[a]
    u = rbt * (trans_a[a] - trans_b[b])
    n = points.shape[0]
    last = n - 1
    total = type(u[0])(0.0)
    for sub in range(4):
        p0 = g * ADDS_POINTS_PER_THREAD + 4 * sub
        if p0 < n:
            y0 = m * points[p0] + u
            y1 = m * points[wp.min(p0 + 1, last)] + u
            y2 = m * points[wp.min(p0 + 2, last)] + u
            y3 = m * points[wp.min(p0 + 3, last)] + u
            q = points[0]
            b0 = wp.length_sq(y0 - q)
            b1 = wp.length_sq(y1 - q)
            b2 = wp.length_sq(y2 - q)
            b3 = wp.length_sq(y3 - q)
            for j in range(1, n):
                q = points[j]
                b0 = wp.min(b0, wp.length_sq(y0 - q))
                b1 = wp.min(b1, wp.length_sq(y1 - q))
                b2 = wp.min(b2, wp.length_sq(y2 - q))
                b3 = wp.min(b3, wp.length_sq(y3 - q))
            total += wp.sqrt(b0)
            if p0 + 1 < n:
                total += wp.sqrt(b1)
            if p0 + 2 < n:
                total += wp.sqrt(b2)
            if p0 + 3 < n:
                total += wp.sqrt(b3)
    partial[k, g] = total


@wp.kernel
def mean_rows(values: wp.array2d(dtype=Any), count: int, out: wp.array(dtype=Any)):
    """ADD-S, part 2: out[k] = (sum of row k, in index order: deterministic) / count."""
    k = wp.tid()
    s = values[k, 0]
    for j in range(1, values.shape[1]):
        s += values[k, j]
    out[k] = s / type(s)(count)


@wp.kernel
def refine_poses(
    rot_in: wp.array(dtype=Any),
    trans_in: wp.array(dtype=Any),
    src: wp.array(dtype=Any),
    ref: wp.array(dtype=Any),
    weights: wp.array(dtype=Any),
    offsets: wp.array(dtype=wp.int64),
    tau_sq: Any,
    num_iters: int,
    min_inliers: int,
    rot_out: wp.array(dtype=Any),
    trans_out: wp.array(dtype=Any),
    counts: wp.array(dtype=wp.int64),
):
    c, lane = wp.tid()
    lanes = wp.block_dim()
    begin = int(offsets[c])
    end = int(offsets[c + 1])
    zero = tau_sq * type(tau_sq)(0.0)
    r = rot_in[c]
    t = trans_in[c]
    for _it in range(num_iters):
        sw = zero
        sx = wp.vector(zero, zero, zero)
        sy = wp.vector(zero, zero, zero)
        used = int(0)
        for j in range(begin + lane, end, lanes):
            x = src[j]
            y = ref[j]
            d = r * x + t - y
            if wp.dot(d, d) < tau_sq:
                w = weights[j]
                sw += w
                sx += w * x
                sy += w * y
                if w > zero:
                    used += 1
        tw = wp.tile_sum(wp.tile(sw))[0]
        tused = wp.tile_sum(wp.tile(used))[0]
        tx = wp.tile_sum(wp.tile(sx, preserve_type=True))[0]
        ty = wp.tile_sum(wp.tile(sy, preserve_type=True))[0]
        inv = zero
        if tw > zero:
            inv = type(zero)(1.0) / tw
        xm = tx * inv
        ym = ty * inv
        m = wp.outer(sx, sy) * zero
        for j in range(begin + lane, end, lanes):
            x = src[j]
            y = ref[j]
            d = r * x + t - y
            if wp.dot(d, d) < tau_sq:
                m += weights[j] * wp.outer(y - ym, x - xm)
        tm = wp.tile_sum(wp.tile(m, preserve_type=True))[0]
        r_new, _u, _s, _v = rotation_from_covariance(tm)
        if tw > zero and tused >= min_inliers:
            r = r_new
            t = ym - r_new * xm
    n = int(0)
    for j in range(begin + lane, end, lanes):
        d = r * src[j] + t - ref[j]
        if wp.dot(d, d) < tau_sq:
            n += 1
    total = wp.tile_sum(wp.tile(n))[0]
    if lane == 0:
        rot_out[c] = r
        trans_out[c] = t
        counts[c] = wp.int64(total)


# ------------------------------------------------------------------------------------------------------------
# Register-blocked inlier counting (the default; ``count_inliers`` above is the legacy kernel).
#
# ``dim = (pose_groups * chunks, lanes)``, ``block_dim = lanes``: a block holds 4 poses in registers and its
# lanes stride over quads of 4 consecutive correspondences of one chunk; each loaded correspondence is reused
# for the 4 poses (1.5 loads per pose-point pair instead of 6) and each pose's 4 mask bytes are written as ONE
# 32-bit word (``mask_words``, a uint32 view of the bool mask; lanes write consecutive words: 128 B per warp
# store) when P % 4 == 0, else byte by byte. Per block, one tile_sum of the 4 counts (vec4i) and one integer
# atomic per pose (a plain store when one chunk covers all correspondences).
# ``check`` fuses validation: non-finite R / t / src / ref set flags[0..3].

@wp.func
def quad_inliers(r: Any, t: Any, x0: Any, x1: Any, x2: Any, x3: Any, y0: Any, y1: Any, y2: Any, y3: Any,
                 tau_sq: Any, nvalid: int):
    """(mask word, count) of 4 correspondences under one pose: byte i of the word is 1 where point i is an
    inlier (little-endian, as the bool mask bytes lie in memory); points i >= nvalid count as outliers."""
    word = int(0)
    cnt = int(0)
    d = r * x0 + t - y0
    if wp.dot(d, d) < tau_sq:
        word = word | 1
        cnt += 1
    d = r * x1 + t - y1
    if wp.dot(d, d) < tau_sq and nvalid > 1:
        word = word | 256
        cnt += 1
    d = r * x2 + t - y2
    if wp.dot(d, d) < tau_sq and nvalid > 2:
        word = word | 65536
        cnt += 1
    d = r * x3 + t - y3
    if wp.dot(d, d) < tau_sq and nvalid > 3:
        word = word | 16777216
        cnt += 1
    return word, cnt


@wp.func
def store_quad(word: int, c: int, quad: int, nvalid: int, num_points: int, packed: int,
               mask_words: wp.array(dtype=wp.int32), mask_bytes: wp.array(dtype=wp.bool)):
    if packed != 0:
        mask_words[c * (num_points // 4) + quad] = word
    else:
        base = c * num_points + quad * 4
        for i in range(4):
            if i < nvalid:
                mask_bytes[base + i] = ((word >> (8 * i)) & 1) != 0


@wp.func
def flag_non_finite_quad(x0: Any, x1: Any, x2: Any, x3: Any, y0: Any, y1: Any, y2: Any, y3: Any,
                         flags: wp.array(dtype=wp.int32)):
    """The fused input check of the counting kernels: a non-finite src point sets flags[2], ref flags[3]."""
    if not (wp.isfinite(x0) and wp.isfinite(x1) and wp.isfinite(x2) and wp.isfinite(x3)):
        flags[2] = 1
    if not (wp.isfinite(y0) and wp.isfinite(y1) and wp.isfinite(y2) and wp.isfinite(y3)):
        flags[3] = 1


@wp.func
def store_pose_counts(tot: Any, c0: int, width: int, last: int, num_chunks: int,
                      counts: wp.array(dtype=wp.int64)):
    """Counts of poses c0 .. c0 + width - 1 (those <= last) from a block's summed counts ``tot``: a plain
    store when one chunk covers all correspondences, else one integer atomic per pose (deterministic)."""
    for i in range(width):
        c = c0 + i
        if c <= last:
            if num_chunks == 1:
                counts[c] = wp.int64(tot[i])
            elif tot[i] > 0:
                wp.atomic_add(counts, c, wp.int64(tot[i]))


@wp.kernel
def count_inliers_blocked(
    rot: wp.array(dtype=Any),
    trans: wp.array(dtype=Any),
    src: wp.array(dtype=Any),
    ref: wp.array(dtype=Any),
    tau_sq: Any,
    num_poses: int,
    num_points: int,
    chunk_quads: int,
    num_chunks: int,
    write_mask: int,
    packed: int,
    check: int,
    mask_words: wp.array(dtype=wp.int32),
    mask_bytes: wp.array(dtype=wp.bool),
    counts: wp.array(dtype=wp.int64),
    flags: wp.array(dtype=wp.int32),
):
    block, lane = wp.tid()
    lanes = wp.block_dim()
    g = block // num_chunks
    chunk = block - g * num_chunks
    c0 = 4 * g
    last = num_poses - 1
    ca = wp.min(c0, last)
    cb = wp.min(c0 + 1, last)
    cc = wp.min(c0 + 2, last)
    cd = wp.min(c0 + 3, last)
    ra = rot[ca]
    rb = rot[cb]
    rc = rot[cc]
    rd = rot[cd]
    ta = trans[ca]
    tb = trans[cb]
    tc = trans[cc]
    td = trans[cd]
    if check != 0 and lane == 0 and chunk == 0:
        if not (wp.isfinite(ra) and wp.isfinite(rb) and wp.isfinite(rc) and wp.isfinite(rd)):
            flags[0] = 1
        if not (wp.isfinite(ta) and wp.isfinite(tb) and wp.isfinite(tc) and wp.isfinite(td)):
            flags[1] = 1
    num_quads = (num_points + 3) // 4
    q_begin = chunk * chunk_quads
    q_end = wp.min(q_begin + chunk_quads, num_quads)
    na = int(0)
    nb = int(0)
    nc = int(0)
    nd = int(0)
    for q in range(q_begin + lane, q_end, lanes):
        p = 4 * q
        nvalid = wp.min(num_points - p, 4)
        p1 = wp.min(p + 1, num_points - 1)
        p2 = wp.min(p + 2, num_points - 1)
        p3 = wp.min(p + 3, num_points - 1)
        x0 = src[p]
        x1 = src[p1]
        x2 = src[p2]
        x3 = src[p3]
        y0 = ref[p]
        y1 = ref[p1]
        y2 = ref[p2]
        y3 = ref[p3]
        if check != 0 and g == 0:
            flag_non_finite_quad(x0, x1, x2, x3, y0, y1, y2, y3, flags)
        word, n = quad_inliers(ra, ta, x0, x1, x2, x3, y0, y1, y2, y3, tau_sq, nvalid)
        na += n
        if write_mask != 0:
            store_quad(word, c0, q, nvalid, num_points, packed, mask_words, mask_bytes)
        word, n = quad_inliers(rb, tb, x0, x1, x2, x3, y0, y1, y2, y3, tau_sq, nvalid)
        nb += n
        if write_mask != 0 and c0 + 1 <= last:
            store_quad(word, c0 + 1, q, nvalid, num_points, packed, mask_words, mask_bytes)
        word, n = quad_inliers(rc, tc, x0, x1, x2, x3, y0, y1, y2, y3, tau_sq, nvalid)
        nc += n
        if write_mask != 0 and c0 + 2 <= last:
            store_quad(word, c0 + 2, q, nvalid, num_points, packed, mask_words, mask_bytes)
        word, n = quad_inliers(rd, td, x0, x1, x2, x3, y0, y1, y2, y3, tau_sq, nvalid)
        nd += n
        if write_mask != 0 and c0 + 3 <= last:
            store_quad(word, c0 + 3, q, nvalid, num_points, packed, mask_words, mask_bytes)
    tot = wp.tile_sum(wp.tile(wp.vec4i(na, nb, nc, nd), preserve_type=True))[0]
    if lane == 0:
        store_pose_counts(tot, c0, 4, last, num_chunks, counts)


# ------------------------------------------------------------------------------------------------------------
# Wide inlier counting (the default for float32): ``dim = (pose_octets * chunks, lanes)``, ``block_dim = lanes``
# (one warp on CUDA). Every thread keeps 8 poses in registers and walks the chunk's correspondence quads with
# stride ``lanes``: each loaded quad serves 32 pose-point tests (0.75 loads per test), the residual is 12 FMA-
# friendly ops (``(t - y) + R x`` evaluated left to right, so no add is left outside an FMA chain), and the
# mask words of the quad double as counters: bytes are summed in a uint32 per pose (at most 255 iterations per
# thread, which the binding guarantees through the chunk size), folded once at the end. Full quads only in
# the loop; the last partial quad (P % 4 != 0, byte stores) is lane 0's after it.

vec8i = wp.types.vector(length=8, dtype=wp.int32)


@wp.func
def residual_sq(r: Any, t: Any, x: Any, y: Any):
    """|R x + t - y|^2, evaluated as ``(t - y) + R x`` so each component is one add and three FMAs."""
    d0 = (t[0] - y[0]) + r[0, 0] * x[0] + r[0, 1] * x[1] + r[0, 2] * x[2]
    d1 = (t[1] - y[1]) + r[1, 0] * x[0] + r[1, 1] * x[1] + r[1, 2] * x[2]
    d2 = (t[2] - y[2]) + r[2, 0] * x[0] + r[2, 1] * x[1] + r[2, 2] * x[2]
    return d0 * d0 + d1 * d1 + d2 * d2


@wp.func
def full_quad_word(r: Any, t: Any, x0: Any, x1: Any, x2: Any, x3: Any, y0: Any, y1: Any, y2: Any, y3: Any,
                   tau_sq: Any):
    """Mask word of 4 correspondences under one pose: byte i is 1 where point i is an inlier."""
    word = wp.uint32(0)
    if residual_sq(r, t, x0, y0) < tau_sq:
        word = word | wp.uint32(1)
    if residual_sq(r, t, x1, y1) < tau_sq:
        word = word | wp.uint32(256)
    if residual_sq(r, t, x2, y2) < tau_sq:
        word = word | wp.uint32(65536)
    if residual_sq(r, t, x3, y3) < tau_sq:
        word = word | wp.uint32(16777216)
    return word


@wp.func
def byte_sum(word: wp.uint32):
    """Sum of the 4 bytes of ``word`` (each <= 255)."""
    m = wp.uint32(255)
    return int((word & m) + ((word >> wp.uint32(8)) & m) + ((word >> wp.uint32(16)) & m) + (word >> wp.uint32(24)))


@wp.func
def emit_word(word: wp.uint32, c: int, last: int, quad: int, num_points: int, write_mask: int, packed: int,
              mask_words: wp.array(dtype=wp.int32), mask_bytes: wp.array(dtype=wp.bool)):
    if write_mask != 0 and c <= last:
        store_quad(int(word), c, quad, 4, num_points, packed, mask_words, mask_bytes)


@wp.kernel
def count_inliers_wide(
    rot: wp.array(dtype=Any),
    trans: wp.array(dtype=Any),
    src: wp.array(dtype=Any),
    ref: wp.array(dtype=Any),
    tau_sq: Any,
    num_poses: int,
    num_points: int,
    chunk_quads: int,
    num_chunks: int,
    write_mask: int,
    packed: int,
    check: int,
    mask_words: wp.array(dtype=wp.int32),
    mask_bytes: wp.array(dtype=wp.bool),
    counts: wp.array(dtype=wp.int64),
    flags: wp.array(dtype=wp.int32),
):
    block, lane = wp.tid()
    lanes = wp.block_dim()
    g = block // num_chunks
    chunk = block - g * num_chunks
    c0 = 8 * g
    last = num_poses - 1
    r0 = rot[wp.min(c0, last)]
    r1 = rot[wp.min(c0 + 1, last)]
    r2 = rot[wp.min(c0 + 2, last)]
    r3 = rot[wp.min(c0 + 3, last)]
    r4 = rot[wp.min(c0 + 4, last)]
    r5 = rot[wp.min(c0 + 5, last)]
    r6 = rot[wp.min(c0 + 6, last)]
    r7 = rot[wp.min(c0 + 7, last)]
    t0 = trans[wp.min(c0, last)]
    t1 = trans[wp.min(c0 + 1, last)]
    t2 = trans[wp.min(c0 + 2, last)]
    t3 = trans[wp.min(c0 + 3, last)]
    t4 = trans[wp.min(c0 + 4, last)]
    t5 = trans[wp.min(c0 + 5, last)]
    t6 = trans[wp.min(c0 + 6, last)]
    t7 = trans[wp.min(c0 + 7, last)]
    if check != 0 and lane == 0 and chunk == 0:
        finite_r = wp.isfinite(r0) and wp.isfinite(r1) and wp.isfinite(r2) and wp.isfinite(r3)
        if not (finite_r and wp.isfinite(r4) and wp.isfinite(r5) and wp.isfinite(r6) and wp.isfinite(r7)):
            flags[0] = 1
        finite_t = wp.isfinite(t0) and wp.isfinite(t1) and wp.isfinite(t2) and wp.isfinite(t3)
        if not (finite_t and wp.isfinite(t4) and wp.isfinite(t5) and wp.isfinite(t6) and wp.isfinite(t7)):
            flags[1] = 1
    full_quads = num_points // 4
    q_begin = chunk * chunk_quads
    q_end = wp.min(q_begin + chunk_quads, full_quads)
    a0 = wp.uint32(0)
    a1 = wp.uint32(0)
    a2 = wp.uint32(0)
    a3 = wp.uint32(0)
    a4 = wp.uint32(0)
    a5 = wp.uint32(0)
    a6 = wp.uint32(0)
    a7 = wp.uint32(0)
    for q in range(q_begin + lane, q_end, lanes):
        p = 4 * q
        x0 = src[p]
        x1 = src[p + 1]
        x2 = src[p + 2]
        x3 = src[p + 3]
        y0 = ref[p]
        y1 = ref[p + 1]
        y2 = ref[p + 2]
        y3 = ref[p + 3]
        if check != 0 and g == 0:
            flag_non_finite_quad(x0, x1, x2, x3, y0, y1, y2, y3, flags)
        w = full_quad_word(r0, t0, x0, x1, x2, x3, y0, y1, y2, y3, tau_sq)
        a0 += w
        emit_word(w, c0, last, q, num_points, write_mask, packed, mask_words, mask_bytes)
        w = full_quad_word(r1, t1, x0, x1, x2, x3, y0, y1, y2, y3, tau_sq)
        a1 += w
        emit_word(w, c0 + 1, last, q, num_points, write_mask, packed, mask_words, mask_bytes)
        w = full_quad_word(r2, t2, x0, x1, x2, x3, y0, y1, y2, y3, tau_sq)
        a2 += w
        emit_word(w, c0 + 2, last, q, num_points, write_mask, packed, mask_words, mask_bytes)
        w = full_quad_word(r3, t3, x0, x1, x2, x3, y0, y1, y2, y3, tau_sq)
        a3 += w
        emit_word(w, c0 + 3, last, q, num_points, write_mask, packed, mask_words, mask_bytes)
        w = full_quad_word(r4, t4, x0, x1, x2, x3, y0, y1, y2, y3, tau_sq)
        a4 += w
        emit_word(w, c0 + 4, last, q, num_points, write_mask, packed, mask_words, mask_bytes)
        w = full_quad_word(r5, t5, x0, x1, x2, x3, y0, y1, y2, y3, tau_sq)
        a5 += w
        emit_word(w, c0 + 5, last, q, num_points, write_mask, packed, mask_words, mask_bytes)
        w = full_quad_word(r6, t6, x0, x1, x2, x3, y0, y1, y2, y3, tau_sq)
        a6 += w
        emit_word(w, c0 + 6, last, q, num_points, write_mask, packed, mask_words, mask_bytes)
        w = full_quad_word(r7, t7, x0, x1, x2, x3, y0, y1, y2, y3, tau_sq)
        a7 += w
        emit_word(w, c0 + 7, last, q, num_points, write_mask, packed, mask_words, mask_bytes)
    n = vec8i(byte_sum(a0), byte_sum(a1), byte_sum(a2), byte_sum(a3),
              byte_sum(a4), byte_sum(a5), byte_sum(a6), byte_sum(a7))
    tail = full_quads * 4
    if lane == 0 and tail < num_points and chunk == num_chunks - 1:
        # the last partial quad: indices clamped to the cloud, points past it masked out by nvalid
        nvalid = num_points - tail
        p1 = wp.min(tail + 1, num_points - 1)
        p2 = wp.min(tail + 2, num_points - 1)
        x0 = src[tail]
        x1 = src[p1]
        x2 = src[p2]
        y0 = ref[tail]
        y1 = ref[p1]
        y2 = ref[p2]
        if check != 0 and g == 0:
            flag_non_finite_quad(x0, x1, x2, x2, y0, y1, y2, y2, flags)
        for i in range(8):
            c = wp.min(c0 + i, last)
            word, cnt = quad_inliers(rot[c], trans[c], x0, x1, x2, x2, y0, y1, y2, y2, tau_sq, nvalid)
            n[i] = n[i] + cnt
            if write_mask != 0 and c0 + i <= last:
                store_quad(word, c0 + i, full_quads, nvalid, num_points, packed, mask_words, mask_bytes)
    tot = wp.tile_sum(wp.tile(n, preserve_type=True))[0]
    if lane == 0:
        store_pose_counts(tot, c0, 8, last, num_chunks, counts)


@wp.kernel
def validate_poses(
    rot: wp.array(dtype=Any),
    trans: wp.array(dtype=Any),
    check_rotation: int,
    tol: Any,
    slot: int,
    flags: wp.array(dtype=wp.int32),
    err: wp.array(dtype=Any),
):
    """Thread per pose: non-finite R -> flags[slot], non-finite t -> flags[slot + 1], with ``check_rotation``
    |R^T R - I|_max > tol or det R <= 0 -> flags[slot + 2]; err[0] = max |R^T R - I| (an atomic max:
    order-independent, so deterministic)."""
    c = wp.tid()
    r = rot[c]
    if not wp.isfinite(r):
        flags[slot] = 1
    if not wp.isfinite(trans[c]):
        flags[slot + 1] = 1
    if check_rotation != 0:
        e = wp.transpose(r) * r - wp.identity(n=3, dtype=type(tol))
        m = wp.abs(e[0, 0])
        for i in range(3):
            for j in range(3):
                m = wp.max(m, wp.abs(e[i, j]))
        if not (m <= tol) or not (wp.determinant(r) > type(tol)(0.0)):
            flags[slot + 2] = 1
        if m > type(tol)(0.0) or not (m <= tol):
            wp.atomic_max(err, 0, m)


@wp.kernel
def validate_points(points: wp.array(dtype=Any), slot: int, flags: wp.array(dtype=wp.int32)):
    i = wp.tid()
    if not wp.isfinite(points[i]):
        flags[slot] = 1


for _s, _v, _m in ((wp.float32, wp.vec3f, wp.mat33f), (wp.float64, wp.vec3d, wp.mat33d)):
    _va, _ma, _sa = wp.array(dtype=_v), wp.array(dtype=_m), wp.array(dtype=_s)
    wp.overload(transform_points, {"rot": _ma, "trans": _va, "points": _va, "out": _va})
    wp.overload(count_inliers, {"rot": _ma, "trans": _va, "src": _va, "ref": _va, "tau_sq": _s})
    wp.overload(
        pose_distance,
        {"rot_a": _ma, "trans_a": _va, "rot_b": _ma, "trans_b": _va, "points": _va, "out": _sa},
    )
    wp.overload(pose_add, {"rot_a": _ma, "trans_a": _va, "rot_b": _ma, "trans_b": _va, "points": _va, "out": _sa})
    wp.overload(pose_add_s, {"rot_a": _ma, "trans_a": _va, "rot_b": _ma, "trans_b": _va, "points": _va,
                             "partial": wp.array2d(dtype=_s)})
    wp.overload(mean_rows, {"values": wp.array2d(dtype=_s), "out": _sa})
    wp.overload(pose_add_split, {"rot_a": _ma, "trans_a": _va, "rot_b": _ma, "trans_b": _va, "points": _va,
                                 "partial": wp.array2d(dtype=_s)})
    wp.overload(pose_add_split4, {"rot": _ma, "trans": _va, "points": _va, "partial": wp.array2d(dtype=_s)})
    wp.overload(mean_columns, {"values": wp.array2d(dtype=_s), "out": _sa})
    wp.overload(mean_columns_mirrored, {"values": wp.array2d(dtype=_s), "zero": _s, "out": _sa})
    wp.overload(
        refine_poses,
        {"rot_in": _ma, "trans_in": _va, "src": _va, "ref": _va, "weights": _sa, "tau_sq": _s, "rot_out": _ma,
         "trans_out": _va},
    )
    wp.overload(count_inliers_blocked, {"rot": _ma, "trans": _va, "src": _va, "ref": _va, "tau_sq": _s})
    wp.overload(validate_poses, {"rot": _ma, "trans": _va, "tol": _s, "err": _sa})
    wp.overload(validate_points, {"points": _va})
# float32 only: 8 float64 poses per thread spill registers; float64 counting keeps count_inliers_blocked
wp.overload(count_inliers_wide, {"rot": wp.array(dtype=wp.mat33f), "trans": wp.array(dtype=wp.vec3f),
                                 "src": wp.array(dtype=wp.vec3f), "ref": wp.array(dtype=wp.vec3f),
                                 "tau_sq": wp.float32})
