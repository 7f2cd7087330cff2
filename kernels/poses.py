"""Pose kernels of candidate selection, batched over C candidate poses (R_c, t_c).

* ``transform_points``: one thread per (pose, point); ``points`` shared by all poses or one set per pose.
* ``count_inliers``: blocks of ``lanes`` threads, each block one (pose, chunk of the shared correspondences);
  lanes stride over the chunk (coalesced, the correspondences stay in L2 across poses), a block reduction
  counts, and one integer atomic per block adds the chunk's count (integer atomics: deterministic).
* ``pose_distance``: ADD / ADD-S between two poses on a model cloud, one block per pair; lanes stride over the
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

from miretr_fast.kernels.procrustes import rotation_from_covariance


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
    a = k
    b = k
    if pairwise != 0:
        a = k // num_poses
        b = k - a * num_poses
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


for _s, _v, _m in ((wp.float32, wp.vec3f, wp.mat33f), (wp.float64, wp.vec3d, wp.mat33d)):
    _va, _ma, _sa = wp.array(dtype=_v), wp.array(dtype=_m), wp.array(dtype=_s)
    wp.overload(transform_points, {"rot": _ma, "trans": _va, "points": _va, "out": _va})
    wp.overload(count_inliers, {"rot": _ma, "trans": _va, "src": _va, "ref": _va, "tau_sq": _s})
    wp.overload(
        pose_distance,
        {"rot_a": _ma, "trans_a": _va, "rot_b": _ma, "trans_b": _va, "points": _va, "out": _sa},
    )
    wp.overload(
        refine_poses,
        {"rot_in": _ma, "trans_in": _va, "src": _va, "ref": _va, "weights": _sa, "tau_sq": _s, "rot_out": _ma,
         "trans_out": _va},
    )
