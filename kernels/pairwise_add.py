"""Pairwise ADD in one launch: a warp per 4 upper-triangle pose pairs, the model points split over its lanes.

``dim = warps * warp_width`` (1D). Warp ``w`` takes the upper-triangle pairs 4w .. 4w + 3 (:func:`tri_pair`,
a < b); lane ``l`` sums |(R_a - R_b) p + (t_a - t_b)| over the model points l, l + W, l + 2W, ... (W =
``warp_width``: the lanes of one load read consecutive points, coalesced) for the 4 pairs at once, so every
point load serves 4 pairs. A butterfly of ``__shfl_xor_sync`` adds the lanes' sums (a fixed order: the result
is deterministic and the same in every lane), and the first lane writes the mean to (a, b) and (b, a), bitwise
equal. Thread ``i < C`` writes the zero diagonal entry (i, i). No partial-sum buffer and no second launch
(``kernels.poses.pose_add_split4`` + ``mean_columns_mirrored`` write and re-read C^2 / 2 * P / 64 partial sums).

On the CPU ``warp_width`` is 1: a thread is its own warp and walks all points of its 4 pairs.
"""
from typing import Any

import warp as wp

from miretr_fast.kernels.poses import add_lengths1, add_lengths4, pair_deltas4, tri_pair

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
    count = type(zero)(n)
    m0 = warp_sum(lane_sum(s0)) / count
    m1 = warp_sum(lane_sum(s1)) / count
    m2 = warp_sum(lane_sum(s2)) / count
    m3 = warp_sum(lane_sum(s3)) / count
    if lane == 0:
        store_mirrored(out, k0, num_poses, m0)
        if k0 + 1 <= last:
            store_mirrored(out, k0 + 1, num_poses, m1)
        if k0 + 2 <= last:
            store_mirrored(out, k0 + 2, num_poses, m2)
        if k0 + 3 <= last:
            store_mirrored(out, k0 + 3, num_poses, m3)
