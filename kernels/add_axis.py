"""Pairwise ADD with each pair's squared distance in its rotation-axis form: 8 FMAs per pair and point.

For rotations R_a, R_b, M = (R_a - R_b)^T (R_a - R_b) = 2 I - (Q + Q^T) with Q = R_a^T R_b a rotation by
theta about a unit axis n, so M = k (I - n n^T) with k = 2 (1 - cos theta) = tr(M) / 2. Then

    |(R_a - R_b) x + dt|^2 = k |x|^2 - (n' . x)^2 + 2 v . x + |dt|^2,   n' = sqrt(k) n, v = (R_a - R_b)^T dt,

8 FMAs per pair and point on |x|^2 (formed once per point), against 9 on the 9 monomials of the general
quadratic form (:func:`kernels.pairwise_add.quad_form`, 6 of them formed per point), and 8 coefficients a
pair instead of 10. The identity needs orthonormal rotations: float32 rotations are orthonormal to ~1e-7,
which perturbs M by ~1e-7 absolute, a large relative error when the pair's rotations are nearly equal (k
small). So each pair's form is checked: n' n'^T is read off k I - M and the form is used only when the rest,
|M - (k I - n' n'^T)|_F, is at most ``AXIS_TOLERANCE`` * k (so its effect on a squared distance stays below
~2e-6 of k |x|^2); a warp takes the axis loop when all of its four pairs pass, else the general quadratic
form's loop (exact for any matrices). Layout, launch and stores are those of the quadratic-form kernel
(:func:`kernels.pairwise_add.pose_add_quad4`): lane j forms pair k0 + j % 4 and the warp shuffles the
coefficients.
"""
import warp as wp

from miretr_fast.kernels.intrinsics import sqrt_approx_f32
from miretr_fast.kernels.pairwise_add import (PAIRS_PER_WARP, lane_value, lane_vec3, monomials_of, point_at,
                                              quad_form, quad_length, store_pair_means, warp_pair_form,
                                              warp_pairs4)
from miretr_fast.kernels.poses import pair_delta, tri_pair

wp.set_module_options({"enable_backward": False})

#: The largest |M - (k I - n' n'^T)|_F / k for which a pair takes the axis form (float32 rotations of random
#: pairs give ~1e-7; pairs whose rotations differ by ~1e-3 rad, ~1e-5 to 1e-4).
AXIS_TOLERANCE = 2.0e-6


@wp.func
def axis_form(dr: wp.mat33f, dt: wp.vec3f):
    """(n', k, 2 v, |dt|^2, ok) of ``dr`` = R_a - R_b, ``dt`` = t_a - t_b (see the module docstring); ``ok``:
    the form reproduces M = dr^T dr to ``AXIS_TOLERANCE`` * k."""
    m = wp.transpose(dr) * dr
    k = 0.5 * (m[0, 0] + m[1, 1] + m[2, 2])
    d = k - m[0, 0]  # the largest diagonal entry of k I - M and its column
    col = wp.vec3f(d, -m[1, 0], -m[2, 0])
    if k - m[1, 1] > d:
        d = k - m[1, 1]
        col = wp.vec3f(-m[0, 1], d, -m[2, 1])
    if k - m[2, 2] > d:
        d = k - m[2, 2]
        col = wp.vec3f(-m[0, 2], -m[1, 2], d)
    n = wp.vec3f(0.0)
    if d > 0.0:
        n = col / wp.sqrt(d)
    rest = m - k * wp.identity(n=3, dtype=wp.float32) + wp.outer(n, n)
    ok = wp.sqrt(wp.ddot(rest, rest)) <= AXIS_TOLERANCE * k
    return n, k, 2.0 * (wp.transpose(dr) * dt), wp.dot(dt, dt), ok


@wp.func
def axis_length(n: wp.vec3f, k: wp.float32, v2: wp.vec3f, c: wp.float32, x: wp.vec3f, xx: wp.float32):
    """|dr x + dt| from :func:`axis_form`'s coefficients and |x|^2: 8 FMAs and a MUFU sqrt of the magnitude."""
    u = n[0] * x[0] + n[1] * x[1] + n[2] * x[2]
    s = c + v2[0] * x[0] + v2[1] * x[1] + v2[2] * x[2] + k * xx - u * u
    return sqrt_approx_f32(wp.abs(s))


@wp.func
def pair_axis_ok(rot: wp.array(dtype=wp.mat33f), trans: wp.array(dtype=wp.vec3f), k: int, num_poses: int):
    dr, dt = pair_delta(rot, trans, k, num_poses)
    n, kk, v2, c, ok = axis_form(dr, dt)
    return ok


@wp.func
def pair_axis_form(rot: wp.array(dtype=wp.mat33f), trans: wp.array(dtype=wp.vec3f), k: int, num_poses: int):
    dr, dt = pair_delta(rot, trans, k, num_poses)
    n, kk, v2, c, ok = axis_form(dr, dt)
    return n, kk, v2, c


@wp.func_native("""
#if defined(__CUDA_ARCH__)
return __all_sync(0xffffffffu, ok) != 0;
#else
return ok;
#endif
""")
def warp_all(ok: bool) -> bool:
    """Whether ``ok`` holds in every lane of the warp (every lane active); on the CPU, ``ok``."""
    ...


@wp.func
def all_axis_ok(rot: wp.array(dtype=wp.mat33f), trans: wp.array(dtype=wp.vec3f), k0: int, last: int,
                num_poses: int, warp_width: int, ok: bool):
    """Whether pairs k0 .. k0 + 3 (clamped to ``last``) all pass: on CUDA a warp vote on the lanes' own pairs
    (``ok``), on the CPU (a thread is its own warp) checked here."""
    if warp_width != 1:
        return warp_all(ok)
    return (pair_axis_ok(rot, trans, k0, num_poses) and pair_axis_ok(rot, trans, wp.min(k0 + 1, last), num_poses)
            and pair_axis_ok(rot, trans, wp.min(k0 + 2, last), num_poses)
            and pair_axis_ok(rot, trans, wp.min(k0 + 3, last), num_poses))


@wp.func
def warp_pair_axis(rot: wp.array(dtype=wp.mat33f), trans: wp.array(dtype=wp.vec3f), k0: int, i: int, last: int,
                   num_poses: int, warp_width: int, n: wp.vec3f, k: wp.float32, v2: wp.vec3f, c: wp.float32):
    """The axis form of pair k0 + i (clamped to ``last``): on CUDA shuffled from lane i, on the CPU formed
    here."""
    if warp_width == 1:
        return pair_axis_form(rot, trans, wp.min(k0 + i, last), num_poses)
    return lane_vec3(n, i), lane_value(k, i), lane_vec3(v2, i), lane_value(c, i)


# capped at 64 registers as the quadratic-form kernels (32 warps per SM)
@wp.kernel(enable_backward=False, cuda_max_registers=64)
def pose_add_axis4(
    rot: wp.array(dtype=wp.mat33f),
    trans: wp.array(dtype=wp.vec3f),
    points: wp.array(dtype=wp.vec3f),
    num_poses: int,
    num_pairs: int,
    warp_width: int,
    out: wp.array(dtype=wp.float32),
):
    """:func:`kernels.pairwise_add.pose_add_warp4` (same layout and launch) for float32 with each pair's
    squared distance in its axis form where the pair's rotations allow it (module docstring), else the general
    quadratic form. The axis loop adds each point's four lengths to the running sums in the next step (the
    same order of additions, so the same bits), so no add waits for its MUFU sqrt within the step: run 26
    (H200, 256 poses x 2048 points) 0.0448 ms against 0.0477 for the loop that adds them at once."""
    lane, k0 = warp_pairs4(out, wp.tid(), num_poses, warp_width)
    if k0 >= num_pairs:  # warp-uniform
        return
    last = num_pairs - 1
    pa, pb = tri_pair(wp.min(k0 + lane % PAIRS_PER_WARP, last), num_poses)  # the lane's own pair
    dr = rot[pa] - rot[pb]
    dt = trans[pa] - trans[pb]
    an, ak, av, ac, ok = axis_form(dr, dt)
    n = points.shape[0]
    s0 = float(0.0)
    s1 = float(0.0)
    s2 = float(0.0)
    s3 = float(0.0)
    if all_axis_ok(rot, trans, k0, last, num_poses, warp_width, ok):  # warp-uniform
        n0, kk0, v0, c0 = warp_pair_axis(rot, trans, k0, 0, last, num_poses, warp_width, an, ak, av, ac)
        n1, kk1, v1, c1 = warp_pair_axis(rot, trans, k0, 1, last, num_poses, warp_width, an, ak, av, ac)
        n2, kk2, v2, c2 = warp_pair_axis(rot, trans, k0, 2, last, num_poses, warp_width, an, ak, av, ac)
        n3, kk3, v3, c3 = warp_pair_axis(rot, trans, k0, 3, last, num_poses, warp_width, an, ak, av, ac)
        r0 = float(0.0)  # the previous point's lengths (0 before the first: 0 + x is x, bitwise)
        r1 = float(0.0)
        r2 = float(0.0)
        r3 = float(0.0)
        for p in range(lane, n, warp_width):
            s0 += r0
            s1 += r1
            s2 += r2
            s3 += r3
            x = point_at(points, p)
            x_sq = wp.dot(x, x)  # (not "xx": the other branch's monomials, a vec3, merge by name)
            r0 = axis_length(n0, kk0, v0, c0, x, x_sq)
            r1 = axis_length(n1, kk1, v1, c1, x, x_sq)
            r2 = axis_length(n2, kk2, v2, c2, x, x_sq)
            r3 = axis_length(n3, kk3, v3, c3, x, x_sq)
        s0 += r0
        s1 += r1
        s2 += r2
        s3 += r3
    else:  # (kernels.pairwise_add.shuffled_quad_sums inline: called here, it moves ptxas's schedule of the axis
        # loop above away from the one timed in runs 26-27)
        sq, cr, li, c = quad_form(dr, dt)
        sq0, cr0, li0, c0 = warp_pair_form(rot, trans, k0, 0, last, num_poses, warp_width, sq, cr, li, c)
        sq1, cr1, li1, c1 = warp_pair_form(rot, trans, k0, 1, last, num_poses, warp_width, sq, cr, li, c)
        sq2, cr2, li2, c2 = warp_pair_form(rot, trans, k0, 2, last, num_poses, warp_width, sq, cr, li, c)
        sq3, cr3, li3, c3 = warp_pair_form(rot, trans, k0, 3, last, num_poses, warp_width, sq, cr, li, c)
        for p in range(lane, n, warp_width):
            x = point_at(points, p)
            xx, xc = monomials_of(x)
            s0 += quad_length(sq0, cr0, li0, c0, x, xx, xc)
            s1 += quad_length(sq1, cr1, li1, c1, x, xx, xc)
            s2 += quad_length(sq2, cr2, li2, c2, x, xx, xc)
            s3 += quad_length(sq3, cr3, li3, c3, x, xx, xc)
    store_pair_means(out, k0, last, num_poses, lane, pa, pb, warp_width, float(n), s0, s1, s2, s3)

