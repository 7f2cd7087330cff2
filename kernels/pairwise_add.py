"""Pairwise ADD in one launch: a warp per 4 upper-triangle pose pairs, the model points split over its lanes.

``dim = warps * warp_width`` (1D). Warp ``w`` takes the upper-triangle pairs 4w .. 4w + 3 (:func:`tri_pair`,
a < b); lane ``l`` sums |(R_a - R_b) p + (t_a - t_b)| over the model points l, l + W, l + 2W, ... (W =
``warp_width``: the lanes of one load read consecutive points, coalesced) for the 4 pairs at once, so every
point load serves 4 pairs. A butterfly of ``__shfl_xor_sync`` adds the lanes' sums (a fixed order: the result
is deterministic and the same in every lane), and the first lane writes the mean to (a, b) and (b, a), bitwise
equal. Thread ``i < C`` writes the zero diagonal entry (i, i). No partial-sum buffer and no second launch
(``kernels.poses.pose_add_split4`` + ``mean_columns_mirrored`` write and re-read C^2 / 2 * P / 64 partial sums).

On the CPU ``warp_width`` is 1: a thread is its own warp and walks all points of its 4 pairs.

This module also holds the general quadratic form of a pair's squared distance (:func:`quad_form`,
:func:`shuffled_quad_sums`) and the shuffles and stores of the float32 kernels in :mod:`kernels.add_axis`.
"""
from typing import Any

import warp as wp

from miretr_fast.kernels.intrinsics import sqrt_approx_f32
from miretr_fast.kernels.poses import add_lengths1, add_lengths4, pair_delta, pair_deltas4, tri_pair

wp.set_module_options({"enable_backward": False})

PAIRS_PER_WARP = 4


@wp.func_native("""
#if defined(__CUDA_ARCH__)
for (int m = 16; m > 0; m >>= 1) x += __shfl_xor_sync(0xffffffffu, x, m);
#endif
return x;
""")
def warp_sum_f32(x: wp.float32) -> wp.float32: ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
for (int m = 16; m > 0; m >>= 1) x += __shfl_xor_sync(0xffffffffu, x, m);
#endif
return x;
""")
def warp_sum_f64(x: wp.float64) -> wp.float64: ...


@wp.func
def warp_sum(x: wp.float32):
    """Sum over the 32 lanes of a warp on CUDA (every lane active), in butterfly order: every lane gets the
    same bits. On the CPU, x (a thread is its own warp)."""
    return warp_sum_f32(x)


@wp.func
def warp_sum(x: wp.float64):  # noqa: F811 (overload)
    return warp_sum_f64(x)


@wp.func
def lane_sum(s: Any):
    """The fixed-order sum of a lane's 4 running sums (points p = 0, 1, 2, 3 mod 4 of its stride)."""
    return (s[0] + s[1]) + (s[2] + s[3])


@wp.func
def store_mirrored(out: wp.array(dtype=Any), k: int, num_poses: int, value: Any):
    """out[a * C + b] = out[b * C + a] = value for upper-triangle pair k = (a, b)."""
    a, b = tri_pair(k, num_poses)
    out[a * num_poses + b] = value
    out[b * num_poses + a] = value


@wp.func
def warp_means4(count: Any, s0: Any, s1: Any, s2: Any, s3: Any):
    """The warp sums of the lanes' s0 .. s3 (:func:`warp_sum`), each divided by ``count``."""
    return warp_sum(s0) / count, warp_sum(s1) / count, warp_sum(s2) / count, warp_sum(s3) / count


@wp.func
def store_means4(out: wp.array(dtype=Any), k0: int, last: int, num_poses: int, lane: int, count: Any, s0: Any,
                 s1: Any, s2: Any, s3: Any):
    """The means of upper-triangle pairs k0 .. k0 + 3 (those <= ``last``) from the lanes' sums s0 .. s3 (a
    warp sum each; every lane calls it), stored mirrored by the first lane."""
    m0, m1, m2, m3 = warp_means4(count, s0, s1, s2, s3)
    if lane == 0:
        store_mirrored(out, k0, num_poses, m0)
        if k0 + 1 <= last:
            store_mirrored(out, k0 + 1, num_poses, m1)
        if k0 + 2 <= last:
            store_mirrored(out, k0 + 2, num_poses, m2)
        if k0 + 3 <= last:
            store_mirrored(out, k0 + 3, num_poses, m3)


@wp.kernel
def pose_add_warp4(
    rot: wp.array(dtype=Any),
    trans: wp.array(dtype=Any),
    points: wp.array(dtype=Any),
    num_poses: int,
    num_pairs: int,
    warp_width: int,
    out: wp.array(dtype=Any),
):
    """out (C * C,): out[a * C + b] = mean over the model points of |(R_a - R_b) p + (t_a - t_b)|; rot (C,)
    mat33, trans (C,) vec3, points (P >= 1,) vec3, one float dtype. Launch with dim = max(ceil(num_pairs / 4),
    ceil(C / warp_width)) * warp_width, num_pairs = C (C - 1) / 2; warp_width 32 on CUDA, 1 on the CPU."""
    tid = wp.tid()
    zero = type(trans[0][0])(0.0)
    if tid < num_poses:
        out[tid * num_poses + tid] = zero
    w = tid // warp_width
    lane = tid - w * warp_width
    k0 = PAIRS_PER_WARP * w
    if k0 >= num_pairs:  # warp-uniform: the whole warp leaves (or none of it), the shuffles see every lane
        return
    last = num_pairs - 1
    dr0, dt0, dr1, dt1, dr2, dt2, dr3, dt3 = pair_deltas4(rot, trans, k0, last, num_poses)
    n = points.shape[0]
    step = 4 * warp_width
    full = n - n % step
    s0 = wp.vector(zero, zero, zero, zero)  # pair 0's running sums over this lane's points, likewise s1 .. s3
    s1 = s0
    s2 = s0
    s3 = s0
    for p in range(lane, full, step):
        x0 = points[p]
        x1 = points[p + warp_width]
        x2 = points[p + 2 * warp_width]
        x3 = points[p + 3 * warp_width]
        s0, s1, s2, s3 = add_lengths4(s0, s1, s2, s3, dr0, dt0, dr1, dt1, dr2, dt2, dr3, dt3, x0, x1, x2, x3)
    for p in range(full + lane, n, warp_width):
        x = points[p]
        s0, s1, s2, s3 = add_lengths1(s0, s1, s2, s3, dr0, dt0, dr1, dt1, dr2, dt2, dr3, dt3, x)
    store_means4(out, k0, last, num_poses, lane, type(zero)(n), lane_sum(s0), lane_sum(s1), lane_sum(s2),
                 lane_sum(s3))


@wp.func
def quad_form(dr: wp.mat33f, dt: wp.vec3f):
    """|dr x + dt|^2 as a quadratic polynomial in x: the coefficients of (x0^2, x1^2, x2^2), of (x0 x1, x0 x2,
    x1 x2), of x, and the constant (M = dr^T dr, v = dr^T dt: x^T M x + 2 v . x + |dt|^2)."""
    m = wp.transpose(dr) * dr
    v = wp.transpose(dr) * dt
    return (wp.vec3f(m[0, 0], m[1, 1], m[2, 2]), wp.vec3f(2.0 * m[0, 1], 2.0 * m[0, 2], 2.0 * m[1, 2]), 2.0 * v,
            wp.dot(dt, dt))


@wp.func
def quad_length(sq: wp.vec3f, cr: wp.vec3f, li: wp.vec3f, c: wp.float32, x: wp.vec3f, xx: wp.vec3f,
                xc: wp.vec3f):
    """|dr x + dt| from :func:`quad_form`'s coefficients and the point's monomials (squares ``xx``, cross
    products ``xc``): one chain of 9 FMAs and a MUFU sqrt of its magnitude (rounding can take a zero length a
    hair below 0)."""
    s = (c + sq[0] * xx[0] + sq[1] * xx[1] + sq[2] * xx[2] + cr[0] * xc[0] + cr[1] * xc[1] + cr[2] * xc[2]
         + li[0] * x[0] + li[1] * x[1] + li[2] * x[2])
    return sqrt_approx_f32(wp.abs(s))


@wp.func_native("""
#if defined(__CUDA_ARCH__)
const float* q = reinterpret_cast<const float*>(points.data) + 3 * i;
return wp::vec3f(__ldg(q), __ldg(q + 1), __ldg(q + 2));
#else
return points.data[i];
#endif
""")
def point_at(points: wp.array(dtype=wp.vec3f), i: int) -> wp.vec3f:
    """points[i] without the bounds wrap of array indexing (three read-only-cache loads on CUDA)."""
    ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
return __shfl_sync(0xffffffffu, x, src);
#else
return x;
#endif
""")
def lane_value(x: wp.float32, src: int) -> wp.float32:
    """x of lane ``src`` of the warp (every lane active); on the CPU, x."""
    ...


@wp.func
def lane_vec3(v: wp.vec3f, src: int):
    """v of lane ``src``."""
    return wp.vec3f(lane_value(v[0], src), lane_value(v[1], src), lane_value(v[2], src))


@wp.func
def pair_quad_form(rot: wp.array(dtype=wp.mat33f), trans: wp.array(dtype=wp.vec3f), k: int, num_poses: int):
    """:func:`quad_form` of upper-triangle pair k."""
    dr, dt = pair_delta(rot, trans, k, num_poses)
    return quad_form(dr, dt)


@wp.func
def warp_pair_form(rot: wp.array(dtype=wp.mat33f), trans: wp.array(dtype=wp.vec3f), k0: int, i: int, last: int,
                   num_poses: int, warp_width: int, sq: wp.vec3f, cr: wp.vec3f, li: wp.vec3f, c: wp.float32):
    """The quadratic form of pair k0 + i (clamped to ``last``): on CUDA shuffled from lane i, which formed it
    (``sq, cr, li, c``: the calling lane's own pair k0 + lane % 4); on the CPU (a thread is its own warp)
    formed here."""
    if warp_width == 1:
        return pair_quad_form(rot, trans, wp.min(k0 + i, last), num_poses)
    return lane_vec3(sq, i), lane_vec3(cr, i), lane_vec3(li, i), lane_value(c, i)


@wp.func
def shuffled_quad_sums(rot: wp.array(dtype=wp.mat33f), trans: wp.array(dtype=wp.vec3f),
                       points: wp.array(dtype=wp.vec3f), k0: int, last: int, num_poses: int, warp_width: int,
                       lane: int, dr: wp.mat33f, dt: wp.vec3f):
    """The running sums of |dr x + dt| over the lane's points (lane, lane + W, ...; W = ``warp_width``) for
    upper-triangle pairs k0 .. k0 + 3 in the quadratic form (:func:`quad_form`): lane j forms pair k0 + j % 4's
    form from its ``dr``, ``dt`` and the warp shuffles it (:func:`warp_pair_form`); per pair and point 9 FMAs
    on the point's monomials, formed once per point. Rounding in the expanded form is relative to the pair's
    scale (|dr| |x| + |dt|)^2, so a point whose distance is near 0 gets up to ~sqrt(2^-23) of that scale; over
    a mean of many points the error stays ~1e-6 relative."""
    sq, cr, li, c = quad_form(dr, dt)
    sq0, cr0, li0, c0 = warp_pair_form(rot, trans, k0, 0, last, num_poses, warp_width, sq, cr, li, c)
    sq1, cr1, li1, c1 = warp_pair_form(rot, trans, k0, 1, last, num_poses, warp_width, sq, cr, li, c)
    sq2, cr2, li2, c2 = warp_pair_form(rot, trans, k0, 2, last, num_poses, warp_width, sq, cr, li, c)
    sq3, cr3, li3, c3 = warp_pair_form(rot, trans, k0, 3, last, num_poses, warp_width, sq, cr, li, c)
    s0 = float(0.0)
    s1 = float(0.0)
    s2 = float(0.0)
    s3 = float(0.0)
    for p in range(lane, points.shape[0], warp_width):
        x = point_at(points, p)
        xx, xc = monomials_of(x)
        s0 += quad_length(sq0, cr0, li0, c0, x, xx, xc)
        s1 += quad_length(sq1, cr1, li1, c1, x, xx, xc)
        s2 += quad_length(sq2, cr2, li2, c2, x, xx, xc)
        s3 += quad_length(sq3, cr3, li3, c3, x, xx, xc)
    return s0, s1, s2, s3


@wp.func
def store_own_mean(out: wp.array(dtype=wp.float32), k0: int, last: int, num_poses: int, lane: int, a: int, b: int,
                   count: wp.float32, s0: wp.float32, s1: wp.float32, s2: wp.float32, s3: wp.float32):
    """:func:`store_means4` on CUDA when lane j (j < 4) formed pair k0 + j = (a, b) itself: the warp sums, then
    lanes 0 .. 3 store their own pair's mean at once (no upper-triangle inversion after the loop)."""
    m0, m1, m2, m3 = warp_means4(count, s0, s1, s2, s3)
    if lane < PAIRS_PER_WARP and k0 + lane <= last:
        m = m0
        if lane == 1:
            m = m1
        elif lane == 2:
            m = m2
        elif lane == 3:
            m = m3
        out[a * num_poses + b] = m
        out[b * num_poses + a] = m


@wp.func
def monomials_of(x: wp.vec3f):
    """(x0^2, x1^2, x2^2) and (x0 x1, x0 x2, x1 x2)."""
    return wp.cw_mul(x, x), wp.vec3f(x[0] * x[1], x[0] * x[2], x[1] * x[2])


@wp.func
def warp_pairs4(out: wp.array(dtype=wp.float32), tid: int, num_poses: int, warp_width: int):
    """The float32 one-launch ADD kernels' layout: zeroes out's diagonal entry ``tid`` (tid < C) and returns
    (lane, k0) of the thread: its lane in its warp, whose pairs are k0 .. k0 + 3."""
    if tid < num_poses:
        out[tid * num_poses + tid] = 0.0
    w = tid // warp_width
    return tid - w * warp_width, PAIRS_PER_WARP * w


@wp.func
def store_pair_means(out: wp.array(dtype=wp.float32), k0: int, last: int, num_poses: int, lane: int, a: int,
                     b: int, warp_width: int, count: wp.float32, s0: wp.float32, s1: wp.float32, s2: wp.float32,
                     s3: wp.float32):
    """The four pairs' means from the lanes' sums: :func:`store_means4` on the CPU (a thread is its own warp
    and formed all four pairs), :func:`store_own_mean` on CUDA (lane j < 4 formed pair k0 + j = (a, b))."""
    if warp_width == 1:
        store_means4(out, k0, last, num_poses, lane, count, s0, s1, s2, s3)
    else:
        store_own_mean(out, k0, last, num_poses, lane, a, b, count, s0, s1, s2, s3)


# capped at 64 registers (ptxas sm_90: 64; 32 warps per SM)
@wp.kernel(enable_backward=False, cuda_max_registers=64)
def pose_add_quad4(
    rot: wp.array(dtype=wp.mat33f),
    trans: wp.array(dtype=wp.vec3f),
    points: wp.array(dtype=wp.vec3f),
    num_poses: int,
    num_pairs: int,
    warp_width: int,
    out: wp.array(dtype=wp.float32),
):
    """:func:`pose_add_warp4` (same layout and launch) for float32 with each pair's |dr x + dt|^2 as a quadratic
    form in the point (:func:`shuffled_quad_sums`); lanes 0 .. 3 store their own pairs' means. Float64 keeps
    the direct form; the float32 default is the axis form (:mod:`kernels.add_axis`), whose fallback this is.

    Timed and gone (H200, 256 poses x 2048 points; bench/RESULTS.md runs 20-24), against 0.0499 ms for this
    kernel: every lane forming all four pairs' forms (0.0575), two points per lane and step (0.0618; with the
    shuffled forms 0.0554), the first lane storing all four means (0.0538), the point monomials from a first
    launch (0.0698)."""
    lane, k0 = warp_pairs4(out, wp.tid(), num_poses, warp_width)
    if k0 >= num_pairs:  # warp-uniform
        return
    last = num_pairs - 1
    pa, pb = tri_pair(wp.min(k0 + lane % PAIRS_PER_WARP, last), num_poses)  # the lane's own pair
    s0, s1, s2, s3 = shuffled_quad_sums(rot, trans, points, k0, last, num_poses, warp_width, lane,
                                        rot[pa] - rot[pb], trans[pa] - trans[pb])
    store_pair_means(out, k0, last, num_poses, lane, pa, pb, warp_width, float(points.shape[0]), s0, s1, s2, s3)
