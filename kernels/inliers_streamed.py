"""Streamed inlier counting: the correspondences stay in registers, the poses stream past them.

``dim = groups * threads_per_group`` (1D). The threads of a group hold all correspondences of the shared
set, one or two quads of 4 per thread (quads ``i`` and ``i + threads_per_group``, so the lanes of a warp hold
consecutive quads and every mask store of a warp is one contiguous 128-byte line), and walk the group's
``poses_per_group`` poses in order. Per pose a thread reads the pose as three 16-byte rows (R_k., t_k) of the
binding's packed (C, 3, 4) tensor (one warp-uniform address: a broadcast), by default one pose ahead; tests
its correspondences (per test one add and three FMAs per component, three FMAs for the norm seeded with
-tau^2: :func:`excess`); builds each quad's mask word from the four sign bits (:func:`sign_word`), stores it
and adds the quad's count into a warp sum (``__reduce_add_sync``); the warp's first lane adds the sum to the
pose's count with one integer atomic (skipped when zero; integer atomics keep the counts deterministic).

The kernel is bound by the warps resident per SM (H100 runs 14-15): one quad per thread (63 registers, 32
warps per SM) beats two (95 registers) and a pose-pair variant (80 registers), so one quad is the binding's
default; ``count_inliers_streamed1_direct`` (no read-ahead, 56 registers), ``_r48`` (capped at 48) and
``_pingpong`` (the read-ahead unrolled by two poses: no per-pose copy of the 12 row registers; capped at 64
registers) are variants still to measure.

Slots past the cloud read a clamped real correspondence and ref = +inf: their residual is +inf (never an
inlier) with no per-test bounds check. The fused input check (``check``) looks at the real points only.
On CUDA ``threads_per_group`` is a multiple of 32 (``warp_width``), so a warp never spans two groups and
the warp sum sees one pose; on the CPU ``warp_width`` is 1 and every thread adds its own count.
"""
from typing import Any

import warp as wp

from miretr_fast.kernels.poses import flag_non_finite_quad, store_quad

wp.set_module_options({"enable_backward": False})


@wp.func_native("""
#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 800
return (int32_t)__reduce_add_sync(0xffffffffu, (unsigned)x);
#elif defined(__CUDA_ARCH__)
int v = x;
for (int m = 16; m > 0; m >>= 1) v += __shfl_xor_sync(0xffffffffu, v, m);
return v;
#else
return x;
#endif
""")
def warp_sum_i32(x: int) -> int: ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
return __popc(a);
#else
return __builtin_popcount(a);
#endif
""")
def popcount_u32(a: wp.uint32) -> int: ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
unsigned lo, hi, w;
asm("prmt.b32 %0, %1, %2, 0x00FB;" : "=r"(lo) : "r"(__float_as_uint(n0)), "r"(__float_as_uint(n1)));
asm("prmt.b32 %0, %1, %2, 0x00FB;" : "=r"(hi) : "r"(__float_as_uint(n2)), "r"(__float_as_uint(n3)));
asm("prmt.b32 %0, %1, %2, 0x5410;" : "=r"(w) : "r"(lo), "r"(hi));
return w & 0x01010101u;
#else
unsigned u0, u1, u2, u3;
__builtin_memcpy(&u0, &n0, 4);
__builtin_memcpy(&u1, &n1, 4);
__builtin_memcpy(&u2, &n2, 4);
__builtin_memcpy(&u3, &n3, 4);
return (u0 >> 31) | ((u1 >> 31) << 8) | ((u2 >> 31) << 16) | ((u3 >> 31) << 24);
#endif
""")
def sign_word(n0: wp.float32, n1: wp.float32, n2: wp.float32, n3: wp.float32) -> wp.uint32:
    """Byte i is 1 where n_i has its sign bit set (n_i < 0): on CUDA three byte permutes that replicate the
    sign bytes (``prmt`` selector nibbles with bit 3 set) and one mask."""
    ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
float4 v = __ldg(reinterpret_cast<const float4*>(rows.data) + i);
return wp::vec4f(v.x, v.y, v.z, v.w);
#else
return rows.data[i];
#endif
""")
def pose_row(rows: wp.array(dtype=wp.vec4f), i: int) -> wp.vec4f:
    """Row i of the packed poses, (R_k0, R_k1, R_k2, t_k) of pose i // 3: one 16-byte load on CUDA (the
    binding's packed tensor is 16-byte aligned and contiguous)."""
    ...


@wp.func_native("words.data[i] = (wp::int32)w;")
def store_word(words: wp.array(dtype=wp.int32), i: wp.int64, w: wp.uint32): ...


@wp.func
def excess(r0: wp.vec4f, r1: wp.vec4f, r2: wp.vec4f, x: wp.vec3f, y: wp.vec3f, neg_tau_sq: wp.float32):
    """|R x + t - y|^2 - tau^2 from the pose rows (R_k., t_k) in 15 ops: per component one add and three FMAs,
    then three FMAs for the norm seeded with -tau^2 (negative: an inlier)."""
    d0 = (r0[3] - y[0]) + r0[0] * x[0] + r0[1] * x[1] + r0[2] * x[2]
    d1 = (r1[3] - y[1]) + r1[0] * x[0] + r1[1] * x[1] + r1[2] * x[2]
    d2 = (r2[3] - y[2]) + r2[0] * x[0] + r2[1] * x[1] + r2[2] * x[2]
    return neg_tau_sq + d0 * d0 + d1 * d1 + d2 * d2


@wp.func
def inlier_word(r0: wp.vec4f, r1: wp.vec4f, r2: wp.vec4f, x0: wp.vec3f, x1: wp.vec3f, x2: wp.vec3f,
                x3: wp.vec3f, y0: wp.vec3f, y1: wp.vec3f, y2: wp.vec3f, y3: wp.vec3f, neg_tau_sq: wp.float32):
    """Mask word of 4 correspondences under one pose: byte i is 1 where point i is an inlier."""
    return sign_word(excess(r0, r1, r2, x0, y0, neg_tau_sq), excess(r0, r1, r2, x1, y1, neg_tau_sq),
                     excess(r0, r1, r2, x2, y2, neg_tau_sq), excess(r0, r1, r2, x3, y3, neg_tau_sq))


@wp.func
def load_quad(src: wp.array(dtype=Any), ref: wp.array(dtype=Any), q: int, num_points: int, far: Any,
              check: int, flags: wp.array(dtype=wp.int32)):
    """Correspondences 4q .. 4q + 3 (x0..x3 from ``src``, y0..y3 from ``ref``) and how many are real;
    slots past the cloud get a clamped real src point and ref = ``far`` (+inf), an outlier for every pose."""
    p = 4 * q
    last = num_points - 1
    nvalid = wp.max(wp.min(num_points - p, 4), 0)
    i0 = wp.min(p, last)
    i1 = wp.min(p + 1, last)
    i2 = wp.min(p + 2, last)
    i3 = wp.min(p + 3, last)
    x0 = src[i0]
    x1 = src[i1]
    x2 = src[i2]
    x3 = src[i3]
    y0 = ref[i0]
    y1 = ref[i1]
    y2 = ref[i2]
    y3 = ref[i3]
    if check != 0:
        flag_non_finite_quad(x0, x1, x2, x3, y0, y1, y2, y3, flags)
    if nvalid < 1:
        y0 = far
    if nvalid < 2:
        y1 = far
    if nvalid < 3:
        y2 = far
    if nvalid < 4:
        y3 = far
    return x0, x1, x2, x3, y0, y1, y2, y3, nvalid


@wp.func
def check_group_pose(rot: wp.array(dtype=wp.mat33f), trans: wp.array(dtype=wp.vec3f), c_begin: int, c_end: int,
                     i: int, threads_per_group: int, flags: wp.array(dtype=wp.int32)):
    """The fused input check of the group's poses c_begin .. c_end - 1: thread i of a group looks at poses
    c_begin + i, c_begin + i + threads_per_group, ... (a group may walk more poses than it has threads);
    non-finite R -> flags[0], t -> flags[1]."""
    for c in range(c_begin + i, c_end, threads_per_group):
        if not wp.isfinite(rot[c]):
            flags[0] = 1
        if not wp.isfinite(trans[c]):
            flags[1] = 1


@wp.func
def count_floor(i: int, warp_width: int):
    """The warp sum a thread adds to a pose's count when above it: 0 for a warp's first lane (its warp's count
    when positive), never for the others (one compare per pose)."""
    if i % warp_width == 0:
        return 0
    return 2147483647


@wp.func
def count_pose(p0: wp.vec4f, p1: wp.vec4f, p2: wp.vec4f, x0: wp.vec3f, x1: wp.vec3f, x2: wp.vec3f, x3: wp.vec3f,
               y0: wp.vec3f, y1: wp.vec3f, y2: wp.vec3f, y3: wp.vec3f, neg_tau_sq: wp.float32, c: int,
               store: bool, word: wp.int64, floor: int, mask_words: wp.array(dtype=wp.int32),
               counts: wp.array(dtype=wp.int64)):
    """One pose of the ping-pong kernel: the quad's mask word (a packed 32-bit store at ``word``), the warp
    sum, and the warp's atomic add to the pose's count."""
    w = inlier_word(p0, p1, p2, x0, x1, x2, x3, y0, y1, y2, y3, neg_tau_sq)
    if store:
        store_word(mask_words, word, w)
    s = warp_sum_i32(popcount_u32(w))
    if s > floor:
        wp.atomic_add(counts, c, wp.int64(s))


def _streamed_kernel(quads: int, read_ahead: bool | str = True, max_registers: int | None = None):
    """The streamed counting kernel with ``quads`` (1 or 2) correspondence quads per thread: 2 amortises each
    pose's loads and warp sum over 8 tests, 1 holds half the registers (more resident warps). ``read_ahead``
    loads the next pose's rows during this pose's tests (12 more registers); ``max_registers`` caps the
    registers per thread on CUDA (more resident warps).

    ``read_ahead="pingpong"`` (one quad) unrolls the read-ahead by two poses: the rows of pose c + 1 load into
    the second register set while pose c is tested from the first, then the roles swap, so no loop-carried
    copy of the 12 row registers is needed (the plain read-ahead moves them every pose). Packed masks only
    (P % 4 == 0) or none: the binding takes the plain kernel for byte-wise masks. Uncapped, ptxas sm_90 gives
    it 95 registers (it interleaves the two poses' tests), where 95-register kernels lost in runs 14-15, so it
    is built capped at 64 (a 68-byte spill)."""
    pingpong = read_ahead == "pingpong"
    ahead = read_ahead is True
    if pingpong and quads != 1:
        raise ValueError("the ping-pong read-ahead is built for one quad per thread")

    @wp.kernel(module="unique", enable_backward=False, cuda_max_registers=max_registers)
    def count_inliers_streamed(
        rot: wp.array(dtype=wp.mat33f),
        trans: wp.array(dtype=wp.vec3f),
        rows: wp.array(dtype=wp.vec4f),
        src: wp.array(dtype=wp.vec3f),
        ref: wp.array(dtype=wp.vec3f),
        neg_tau_sq: wp.float32,
        far: wp.vec3f,
        num_poses: int,
        num_points: int,
        threads_per_group: int,
        poses_per_group: int,
        warp_width: int,
        write_mask: int,
        packed: int,
        check: int,
        mask_words: wp.array(dtype=wp.int32),
        mask_bytes: wp.array(dtype=wp.bool),
        counts: wp.array(dtype=wp.int64),
        flags: wp.array(dtype=wp.int32),
    ):
        tid = wp.tid()
        g = tid // threads_per_group
        i = tid - g * threads_per_group
        num_quads = (num_points + 3) // 4
        check_points = int(0)
        if check != 0 and g == 0:
            check_points = 1
        qa = i
        xa0, xa1, xa2, xa3, ya0, ya1, ya2, ya3, na = load_quad(src, ref, qa, num_points, far, check_points, flags)
        store_a = write_mask != 0 and qa < num_quads
        qb = i + threads_per_group
        if wp.static(quads == 2):
            xb0, xb1, xb2, xb3, yb0, yb1, yb2, yb3, nb = load_quad(src, ref, qb, num_points, far, check_points,
                                                                   flags)
            store_b = write_mask != 0 and qb < num_quads
        c_begin = g * poses_per_group
        c_end = wp.min(c_begin + poses_per_group, num_poses)
        if check != 0:
            check_group_pose(rot, trans, c_begin, c_end, i, threads_per_group, flags)
        words_per_pose = wp.int64(num_points // 4)
        word_a = wp.int64(c_begin) * words_per_pose + wp.int64(qa)
        word_b = word_a + wp.int64(threads_per_group)
        floor = count_floor(i, warp_width)
        last_row = 3 * (c_end - 1)  # every group has a pose (groups = ceil(C / poses_per_group))
        if wp.static(ahead or pingpong):
            # the next pose's rows are loaded one iteration ahead (their L2 latency overlaps this pose's tests)
            r0 = pose_row(rows, 3 * c_begin)
            r1 = pose_row(rows, 3 * c_begin + 1)
            r2 = pose_row(rows, 3 * c_begin + 2)
        packed_mask = write_mask != 0 and packed != 0
        if wp.static(pingpong):
            store = store_a and packed_mask
            for c in range(c_begin, c_end, 2):
                nxt = wp.min(3 * (c + 1), last_row)
                b0 = pose_row(rows, nxt)
                b1 = pose_row(rows, nxt + 1)
                b2 = pose_row(rows, nxt + 2)
                count_pose(r0, r1, r2, xa0, xa1, xa2, xa3, ya0, ya1, ya2, ya3, neg_tau_sq, c, store, word_a, floor,
                           mask_words, counts)
                word_a += words_per_pose
                if c + 1 < c_end:  # group-uniform
                    nxt = wp.min(3 * (c + 2), last_row)
                    r0 = pose_row(rows, nxt)
                    r1 = pose_row(rows, nxt + 1)
                    r2 = pose_row(rows, nxt + 2)
                    count_pose(b0, b1, b2, xa0, xa1, xa2, xa3, ya0, ya1, ya2, ya3, neg_tau_sq, c + 1, store, word_a,
                               floor, mask_words, counts)
                    word_a += words_per_pose
            return
        for c in range(c_begin, c_end):
            if wp.static(ahead):
                p0 = r0
                p1 = r1
                p2 = r2
                nxt = wp.min(3 * (c + 1), last_row)
                r0 = pose_row(rows, nxt)
                r1 = pose_row(rows, nxt + 1)
                r2 = pose_row(rows, nxt + 2)
            else:
                p0 = pose_row(rows, 3 * c)
                p1 = pose_row(rows, 3 * c + 1)
                p2 = pose_row(rows, 3 * c + 2)
            wa = inlier_word(p0, p1, p2, xa0, xa1, xa2, xa3, ya0, ya1, ya2, ya3, neg_tau_sq)
            n = popcount_u32(wa)
            if wp.static(quads == 2):
                wb = inlier_word(p0, p1, p2, xb0, xb1, xb2, xb3, yb0, yb1, yb2, yb3, neg_tau_sq)
                n += popcount_u32(wb)
            if packed_mask:
                # P % 4 == 0: one 32-bit store per quad, word indices carried along
                if store_a:
                    store_word(mask_words, word_a, wa)
                word_a += words_per_pose
                if wp.static(quads == 2):
                    if store_b:
                        store_word(mask_words, word_b, wb)
                    word_b += words_per_pose
            elif store_a:
                store_quad(int(wa), c, qa, na, num_points, 0, mask_words, mask_bytes)
            if wp.static(quads == 2):
                if not packed_mask and store_b:
                    store_quad(int(wb), c, qb, nb, num_points, 0, mask_words, mask_bytes)
            s = warp_sum_i32(n)
            if s > floor:
                wp.atomic_add(counts, c, wp.int64(s))

    return count_inliers_streamed


count_inliers_streamed = _streamed_kernel(2)
count_inliers_streamed1 = _streamed_kernel(1)
count_inliers_streamed1_direct = _streamed_kernel(1, read_ahead=False)
count_inliers_streamed1_r48 = _streamed_kernel(1, read_ahead=False, max_registers=48)
count_inliers_streamed1_pingpong = _streamed_kernel(1, read_ahead="pingpong", max_registers=64)
#: The streamed kernels by (quads per thread, read-ahead (False, True or "pingpong"), register cap).
STREAMED_KERNELS = {
    (1, "pingpong", None): count_inliers_streamed1_pingpong,
    (2, True, None): count_inliers_streamed,
    (1, True, None): count_inliers_streamed1,
    (1, False, None): count_inliers_streamed1_direct,
    (1, False, 48): count_inliers_streamed1_r48,
}

