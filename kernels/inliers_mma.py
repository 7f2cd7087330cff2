"""Inlier counting on the tensor cores: the residuals of C poses over P shared correspondences as 3xTF32 MMAs.

Per pose p and correspondence k the three residual components are small matrix products,

    d_c(p, k) = [R_p[c, 0], R_p[c, 1], R_p[c, 2], t_p[c]] . [x_k, 1] - y_k[c]      (c = 0, 1, 2)

so a (16 poses) x (8 correspondences) tile of one component is one ``mma.sync.m16n8k4`` (TF32 inputs, FP32
accumulator) with the accumulator seeded with -y exactly. TF32 keeps 10 mantissa bits; each operand is split
into a TF32 "big" part and the TF32-rounded remainder ("small"), and big*big + big*small + small*big (three
MMAs, the small*small term dropped) gives the residual to ~2^-21 relative, close to FP32 (the "3xTF32"
scheme). The FP32 units only square and add the three components (``e = -tau^2 + |d|^2``, negative: an
inlier) and pack sign bits, so the issue slots per test drop ~2.5x against the FMA kernels
(:mod:`miretr_fast.kernels.inliers_streamed`): this kernel is bound by the tensor pipe and the mask stores.

Layout (``dim = chunks * pose_blocks * 32``, 1D, whole warps): warp ``w`` takes pose block ``w % pose_blocks``
(``m_tiles`` tiles of 16 poses, 1 or 2) and the correspondence groups of chunk ``w // pose_blocks``; a group is 32
correspondences, four 8-column tiles. Lane = 4 * gid + tig (the PTX fragment roles): the lane holds, for each
16-pose tile, the A fragments of poses gid and gid + 8 at column tig (R row entries, or t for tig = 3), loaded
once. Tile ``j`` of a group maps its accumulator column 2 * tig + e to correspondence 8 * tig + 2 * j + e, so
over the four tiles a lane collects 8 consecutive mask bytes of each of its two pose rows: one 64-bit store per
row and group (a warp's store covers 8 rows x 32 contiguous bytes). Counts are popcounts summed per lane,
added over the 4 lanes of a row by two shuffles, and one integer atomic per row and chunk adds them
(deterministic).

Correspondences past P get the seed -inf (residual +inf: never an inlier); rows past C are neither stored nor
counted. The fused input check (``check``) looks at the loaded pose values in every warp and at the loaded
correspondence values in the warps of pose block 0 (together they cover every input value once).

CUDA only (sm_80+), float32. The ``emulate`` build replaces the three MMAs of a tile by the same four
accumulator elements computed from the arrays with the same TF32 split and product order (in FP32 sums: the
tensor cores' internal accumulation may round differently); everything else (the index mapping, mask packing,
stores, counts and checks) is the same code, so the CPU tests run it, numerics included. On the CPU ``warp_width`` is 1
(no shuffles: every thread adds its own counts).
"""
import warp as wp

from miretr_fast.kernels.inliers_streamed import popcount_u32

wp.set_module_options({"enable_backward": False})

GROUP = 32  # correspondences per group (four 8-column tiles)


@wp.func_native("""
#if defined(__CUDA_ARCH__)
unsigned hi, lo;
asm("cvt.rna.tf32.f32 %0, %1;" : "=r"(hi) : "f"(x));
float rest = x - __uint_as_float(hi);
asm("cvt.rna.tf32.f32 %0, %1;" : "=r"(lo) : "f"(rest));
return wp::vec_t<2, wp::uint32>(hi, lo);
#else
wp::uint32 u;
__builtin_memcpy(&u, &x, 4);
return wp::vec_t<2, wp::uint32>(u, 0u);
#endif
""")
def split_tf32(x: wp.float32) -> wp.vec2ui:
    """(big, small): x rounded to TF32 and the TF32-rounded remainder, as the bit patterns the MMA reads."""
    ...


@wp.func_native("""
#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 800
__syncwarp();  // .aligned: the lanes reconverge after the per-lane loads and tail branches
float d0 = c.c[0], d1 = c.c[1], d2 = c.c[2], d3 = c.c[3];
asm("mma.sync.aligned.m16n8k4.row.col.f32.tf32.tf32.f32 {%0,%1,%2,%3}, {%4,%5}, {%6}, {%0,%1,%2,%3};"
    : "+f"(d0), "+f"(d1), "+f"(d2), "+f"(d3) : "r"(a.c[2]), "r"(a.c[3]), "r"(b.c[0]));
asm("mma.sync.aligned.m16n8k4.row.col.f32.tf32.tf32.f32 {%0,%1,%2,%3}, {%4,%5}, {%6}, {%0,%1,%2,%3};"
    : "+f"(d0), "+f"(d1), "+f"(d2), "+f"(d3) : "r"(a.c[0]), "r"(a.c[1]), "r"(b.c[1]));
asm("mma.sync.aligned.m16n8k4.row.col.f32.tf32.tf32.f32 {%0,%1,%2,%3}, {%4,%5}, {%6}, {%0,%1,%2,%3};"
    : "+f"(d0), "+f"(d1), "+f"(d2), "+f"(d3) : "r"(a.c[0]), "r"(a.c[1]), "r"(b.c[0]));
return wp::vec4f(d0, d1, d2, d3);
#else
return c;
#endif
""")
def mma_3xtf32(a: wp.vec4ui, b: wp.vec2ui, c: wp.vec4f) -> wp.vec4f:
    """One 16 x 8 residual-component tile: c + A B with A = (a big rows gid, gid + 8; a small rows gid, gid + 8)
    and B = (b big, b small), small*big + big*small + big*big in that order (the small terms first)."""
    ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
unsigned w;
asm("prmt.b32 %0, %1, %2, 0x00FB;" : "=r"(w) : "r"(__float_as_uint(e0)), "r"(__float_as_uint(e1)));
return w;
#else
wp::uint32 u0, u1;
__builtin_memcpy(&u0, &e0, 4);
__builtin_memcpy(&u1, &e1, 4);
return ((u0 >> 31) * 0xFFu) | (((u1 >> 31) * 0xFFu) << 8);
#endif
""")
def sign_pair(e0: wp.float32, e1: wp.float32) -> wp.uint32:
    """Bytes 0 and 1 are 0xFF where e0, e1 have the sign bit set (one byte permute on CUDA); bytes 2, 3 are
    don't-care."""
    ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
unsigned w;
asm("prmt.b32 %0, %1, %2, 0x5410;" : "=r"(w) : "r"(lo), "r"(hi));
return w & 0x01010101u;
#else
return ((lo & 0xFFFFu) | (hi << 16)) & 0x01010101u;
#endif
""")
def mask_word(lo: wp.uint32, hi: wp.uint32) -> wp.uint32:
    """Mask bytes (0 / 1) of two sign pairs: (lo's bytes 0, 1, hi's bytes 0, 1)."""
    ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
x += __shfl_xor_sync(0xffffffffu, x, 1);
x += __shfl_xor_sync(0xffffffffu, x, 2);
#endif
return x;
""")
def quad_sum(x: int) -> int:
    """Sum over the 4 lanes gid * 4 .. gid * 4 + 3 (the lanes of one accumulator row) on CUDA; x on the CPU."""
    ...


@wp.func_native("mask.data[i] = (wp::int64)(((wp::uint64)hi << 32) | (wp::uint64)lo);")
def store_mask_word64(mask: wp.array(dtype=wp.int64), i: wp.int64, lo: wp.uint32, hi: wp.uint32): ...


@wp.func
def pose_entry(r: wp.mat33f, t: wp.vec3f, c: int, col: int):
    """A_c[col] of a pose: R[c, col] for col < 3, t[c] for col 3 (selects, no dynamically indexed local copy)."""
    return wp.where(col == 0, r[c, 0], wp.where(col == 1, r[c, 1], wp.where(col == 2, r[c, 2], t[c])))


@wp.func
def pose_fragments(rot: wp.array(dtype=wp.mat33f), trans: wp.array(dtype=wp.vec3f), p_lo: int, tig: int,
                   num_poses: int, check: int, flags: wp.array(dtype=wp.int32)):
    """The A fragments of poses p_lo and p_lo + 8 (zero past C) at column tig, per component c a vec4ui
    (big lo, big hi, small lo, small hi); the fused check flags a non-finite R (flags[0]) or t (flags[1])."""
    zero_r = wp.mat33f(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    zero_t = wp.vec3f(0.0, 0.0, 0.0)
    r_lo = zero_r
    t_lo = zero_t
    r_hi = zero_r
    t_hi = zero_t
    p_hi = p_lo + 8
    if p_lo < num_poses:
        r_lo = rot[p_lo]
        t_lo = trans[p_lo]
    if p_hi < num_poses:
        r_hi = rot[p_hi]
        t_hi = trans[p_hi]
    if check != 0:
        if not (wp.isfinite(r_lo) and wp.isfinite(r_hi)):
            flags[0] = 1
        if not (wp.isfinite(t_lo) and wp.isfinite(t_hi)):
            flags[1] = 1
    lo0 = split_tf32(pose_entry(r_lo, t_lo, 0, tig))
    hi0 = split_tf32(pose_entry(r_hi, t_hi, 0, tig))
    lo1 = split_tf32(pose_entry(r_lo, t_lo, 1, tig))
    hi1 = split_tf32(pose_entry(r_hi, t_hi, 1, tig))
    lo2 = split_tf32(pose_entry(r_lo, t_lo, 2, tig))
    hi2 = split_tf32(pose_entry(r_hi, t_hi, 2, tig))
    return (wp.vec4ui(lo0[0], hi0[0], lo0[1], hi0[1]), wp.vec4ui(lo1[0], hi1[0], lo1[1], hi1[1]),
            wp.vec4ui(lo2[0], hi2[0], lo2[1], hi2[1]))


@wp.func
def seed_of(ref: wp.array(dtype=wp.float32), k: int, num_points: int, check_points: int,
            flags: wp.array(dtype=wp.int32)):
    """-y_k (the accumulator seed of correspondence k), -inf past the cloud; the fused check flags a
    non-finite ref point (flags[3])."""
    if k >= num_points:
        inf = wp.float32(wp.inf)
        return wp.vec3f(-inf, -inf, -inf)
    y = wp.vec3f(ref[3 * k], ref[3 * k + 1], ref[3 * k + 2])
    if check_points != 0:
        if not wp.isfinite(y):
            flags[3] = 1
    return -y


@wp.func
def corr_operands(src: wp.array(dtype=wp.float32), ref: wp.array(dtype=wp.float32), base: int, j: int, gid: int,
                  tig: int, num_points: int, check_points: int, flags: wp.array(dtype=wp.int32)):
    """Tile j of the group at ``base``: the B fragment (big, small) of the lane (x_kb[tig] of the correspondence
    kb of column gid, or 1 for tig = 3) and the seeds -y of the correspondences k0, k0 + 1 of its accumulator
    columns 2 tig, 2 tig + 1 (k0 = base + 8 tig + 2 j)."""
    kb = base + 8 * (gid // 2) + 2 * j + gid % 2
    x = wp.float32(1.0)
    if tig < 3:
        x = src[3 * wp.min(kb, num_points - 1) + tig]
        if check_points != 0 and kb < num_points:
            if not wp.isfinite(x):
                flags[2] = 1
    k0 = base + 8 * tig + 2 * j
    return split_tf32(x), seed_of(ref, k0, num_points, check_points, flags), seed_of(ref, k0 + 1, num_points,
                                                                                     check_points, flags), k0


@wp.func
def excess4(d0: wp.vec4f, d1: wp.vec4f, d2: wp.vec4f, neg_tau_sq: wp.float32):
    """e = -tau^2 + d0^2 + d1^2 + d2^2 for the four accumulator elements (negative: an inlier)."""
    return wp.vec4f(neg_tau_sq + d0[0] * d0[0] + d1[0] * d1[0] + d2[0] * d2[0],
                    neg_tau_sq + d0[1] * d0[1] + d1[1] * d1[1] + d2[1] * d2[1],
                    neg_tau_sq + d0[2] * d0[2] + d1[2] * d1[2] + d2[2] * d2[2],
                    neg_tau_sq + d0[3] * d0[3] + d1[3] * d1[3] + d2[3] * d2[3])


@wp.func
def tile_rows(a0: wp.vec4ui, a1: wp.vec4ui, a2: wp.vec4ui, b: wp.vec2ui, s0: wp.vec3f, s1: wp.vec3f,
              neg_tau_sq: wp.float32):
    """Sign pairs of one 16-pose x 8-correspondence tile: (row gid, row gid + 8), each 2 bytes."""
    d0 = mma_3xtf32(a0, b, wp.vec4f(s0[0], s1[0], s0[0], s1[0]))
    d1 = mma_3xtf32(a1, b, wp.vec4f(s0[1], s1[1], s0[1], s1[1]))
    d2 = mma_3xtf32(a2, b, wp.vec4f(s0[2], s1[2], s0[2], s1[2]))
    e = excess4(d0, d1, d2, neg_tau_sq)
    return sign_pair(e[0], e[1]), sign_pair(e[2], e[3])


@wp.func_native("""
#if defined(__CUDA_ARCH__)
wp::uint32 u = __float_as_uint(x);
#else
wp::uint32 u;
__builtin_memcpy(&u, &x, 4);
#endif
wp::uint32 b = (u + 0x1000u) & 0xFFFFE000u;  // round to nearest, ties away, to 10 mantissa bits (cvt.rna)
float big;
#if defined(__CUDA_ARCH__)
big = __uint_as_float(b);
#else
__builtin_memcpy(&big, &b, 4);
#endif
float rest = x - big;
#if defined(__CUDA_ARCH__)
wp::uint32 v = __float_as_uint(rest);
#else
wp::uint32 v;
__builtin_memcpy(&v, &rest, 4);
#endif
v = (v + 0x1000u) & 0xFFFFE000u;
float small;
#if defined(__CUDA_ARCH__)
small = __uint_as_float(v);
#else
__builtin_memcpy(&small, &v, 4);
#endif
return wp::vec2f(big, small);
""")
def split_tf32_values(x: wp.float32) -> wp.vec2f:
    """:func:`split_tf32` as float values (big, small), in portable code: the emulated build's operands."""
    ...


@wp.func
def product_3xtf32(a: wp.float32, b: wp.float32):
    """(small a * big b, big a * small b, big a * big b): the three MMA products of one operand pair."""
    sa = split_tf32_values(a)
    sb = split_tf32_values(b)
    return sa[1] * sb[0], sa[0] * sb[1], sa[0] * sb[0]


@wp.func
def component_3xtf32(r0: wp.float32, r1: wp.float32, r2: wp.float32, t: wp.float32, x: wp.vec3f, seed: wp.float32):
    """One residual component as the MMAs form it: seed + the small*big products, + the big*small ones, + the
    big*big ones (each a 4-term sum over [R_c., t_c] . [x, 1])."""
    p0 = product_3xtf32(r0, x[0])
    p1 = product_3xtf32(r1, x[1])
    p2 = product_3xtf32(r2, x[2])
    p3 = product_3xtf32(t, wp.float32(1.0))
    d = seed + (p0[0] + p1[0] + p2[0] + p3[0])
    d = d + (p0[1] + p1[1] + p2[1] + p3[1])
    return d + (p0[2] + p1[2] + p2[2] + p3[2])


@wp.func
def residual_emulated(rot: wp.array(dtype=wp.mat33f), trans: wp.array(dtype=wp.vec3f),
                      src: wp.array(dtype=wp.float32), ref: wp.array(dtype=wp.float32), p: int, k: int,
                      num_poses: int, num_points: int):
    """The accumulator element (p, k) as the MMAs compute it: R_p x_k + t_p - y_k with 3xTF32 products (R, t =
    0 past C; -inf past P)."""
    if k >= num_points:
        inf = wp.float32(wp.inf)
        return wp.vec3f(-inf, -inf, -inf)
    x = wp.vec3f(src[3 * k], src[3 * k + 1], src[3 * k + 2])
    y = wp.vec3f(ref[3 * k], ref[3 * k + 1], ref[3 * k + 2])
    if p >= num_poses:
        return -y
    r = rot[p]
    t = trans[p]
    return wp.vec3f(component_3xtf32(r[0, 0], r[0, 1], r[0, 2], t[0], x, -y[0]),
                    component_3xtf32(r[1, 0], r[1, 1], r[1, 2], t[1], x, -y[1]),
                    component_3xtf32(r[2, 0], r[2, 1], r[2, 2], t[2], x, -y[2]))


@wp.func
def tile_rows_emulated(rot: wp.array(dtype=wp.mat33f), trans: wp.array(dtype=wp.vec3f),
                       src: wp.array(dtype=wp.float32), ref: wp.array(dtype=wp.float32), p_lo: int, k0: int,
                       num_poses: int, num_points: int, neg_tau_sq: wp.float32):
    """:func:`tile_rows` with the accumulator elements (p_lo | p_lo + 8, k0 | k0 + 1) computed by
    :func:`residual_emulated`."""
    r0 = residual_emulated(rot, trans, src, ref, p_lo, k0, num_poses, num_points)
    r1 = residual_emulated(rot, trans, src, ref, p_lo, k0 + 1, num_poses, num_points)
    r2 = residual_emulated(rot, trans, src, ref, p_lo + 8, k0, num_poses, num_points)
    r3 = residual_emulated(rot, trans, src, ref, p_lo + 8, k0 + 1, num_poses, num_points)
    e = excess4(wp.vec4f(r0[0], r1[0], r2[0], r3[0]), wp.vec4f(r0[1], r1[1], r2[1], r3[1]),
                wp.vec4f(r0[2], r1[2], r2[2], r3[2]), neg_tau_sq)
    return sign_pair(e[0], e[1]), sign_pair(e[2], e[3])


@wp.func
def insert_pair(word: wp.uint32, pair: wp.uint32, j: int):
    """Tile j's sign pair into a row's 32-bit half (tiles 0, 1 -> low half, 2, 3 -> high half): the even tile
    starts the word, the odd one completes it as mask bytes."""
    if j % 2 == 0:
        return pair
    return mask_word(word, pair)


@wp.func
def add_tile_pairs(lo0: wp.uint32, hi0: wp.uint32, lo1: wp.uint32, hi1: wp.uint32, q0: wp.uint32, q1: wp.uint32,
                   j: int):
    """Tile j's sign pairs of a pose tile's rows gid (q0) and gid + 8 (q1) into their 64-bit rows (lo, hi
    halves): tiles 0, 1 fill the low halves, 2, 3 the high ones."""
    if j < 2:
        return insert_pair(lo0, q0, j), hi0, insert_pair(lo1, q1, j), hi1
    return lo0, insert_pair(hi0, q0, j), lo1, insert_pair(hi1, q1, j)


@wp.func
def store_row(p: int, k_start: int, lo: wp.uint32, hi: wp.uint32, num_poses: int, num_points: int, mask_mode: int,
              mask_words: wp.array(dtype=wp.int64), mask_bytes: wp.array(dtype=wp.bool)):
    """Mask bytes k_start .. k_start + 7 of row p (those inside the mask): one 64-bit store when P % 8 == 0
    (``mask_mode`` 1), else byte stores (2); the kernel skips the call without a mask (mode 0)."""
    if p < num_poses and k_start < num_points:
        at = wp.int64(p) * wp.int64(num_points) + wp.int64(k_start)
        if mask_mode == 1:
            store_mask_word64(mask_words, at // wp.int64(8), lo, hi)
        else:
            for i in range(wp.min(8, num_points - k_start)):  # a dynamic loop (no unrolled int64 constants)
                word = lo
                if i >= 4:
                    word = hi
                shift = wp.uint32(8 * (i % 4))
                mask_bytes[at + wp.int64(i)] = ((word >> shift) & wp.uint32(1)) != wp.uint32(0)


@wp.func
def add_row_count(counts: wp.array(dtype=wp.int64), p: int, n: int, num_poses: int):
    if p < num_poses and n > 0:
        wp.atomic_add(counts, p, wp.int64(n))


def _mma_kernel(m_tiles: int, emulate: bool):
    """The counting kernel with ``m_tiles`` (1 or 2) 16-pose tiles per warp (2 reuses each correspondence
    fragment for 32 poses); ``emulate`` computes the accumulator elements directly (module docstring)."""
    if m_tiles not in (1, 2):
        raise ValueError("the MMA counting kernel is built for 1 or 2 pose tiles per warp")

    @wp.kernel(module="unique", enable_backward=False)
    def count_inliers_mma(
        rot: wp.array(dtype=wp.mat33f),
        trans: wp.array(dtype=wp.vec3f),
        src: wp.array(dtype=wp.float32),
        ref: wp.array(dtype=wp.float32),
        neg_tau_sq: wp.float32,
        num_poses: int,
        num_points: int,
        pose_blocks: int,
        groups_per_chunk: int,
        warp_width: int,
        mask_mode: int,
        check: int,
        mask_words: wp.array(dtype=wp.int64),
        mask_bytes: wp.array(dtype=wp.bool),
        counts: wp.array(dtype=wp.int64),
        flags: wp.array(dtype=wp.int32),
    ):
        tid = wp.tid()
        w = tid // 32
        lane = tid - 32 * w
        gid = lane // 4
        tig = lane - 4 * gid
        chunk = w // pose_blocks
        block = w - chunk * pose_blocks
        groups = (num_points + GROUP - 1) // GROUP
        grp_begin = chunk * groups_per_chunk
        grp_end = wp.min(grp_begin + groups_per_chunk, groups)
        p0 = block * 16 * m_tiles + gid  # rows p0, p0 + 8 of pose tile 0; p1, p1 + 8 of tile 1
        p1 = p0 + 16
        a00, a01, a02 = pose_fragments(rot, trans, p0, tig, num_poses, check, flags)
        a10, a11, a12 = a00, a01, a02
        if wp.static(m_tiles == 2):
            a10, a11, a12 = pose_fragments(rot, trans, p1, tig, num_poses, check, flags)
        check_points = int(0)
        if check != 0 and block == 0:
            check_points = 1
        n00 = int(0)  # inlier counts of rows p0, p0 + 8, p1, p1 + 8 over this lane's columns
        n01 = int(0)
        n10 = int(0)
        n11 = int(0)
        for grp in range(grp_begin, grp_end):
            base = GROUP * grp
            lo00 = wp.uint32(0)  # row p0: mask bytes 0-3 and 4-7 of this lane's 8 columns; likewise the rows below
            hi00 = wp.uint32(0)
            lo01 = wp.uint32(0)
            hi01 = wp.uint32(0)
            lo10 = wp.uint32(0)
            hi10 = wp.uint32(0)
            lo11 = wp.uint32(0)
            hi11 = wp.uint32(0)
            for j in range(4):
                b, s0, s1, k0 = corr_operands(src, ref, base, j, gid, tig, num_points, check_points, flags)
                if wp.static(emulate):
                    q00, q01 = tile_rows_emulated(rot, trans, src, ref, p0, k0, num_poses, num_points, neg_tau_sq)
                else:
                    q00, q01 = tile_rows(a00, a01, a02, b, s0, s1, neg_tau_sq)
                lo00, hi00, lo01, hi01 = add_tile_pairs(lo00, hi00, lo01, hi01, q00, q01, j)
                if wp.static(m_tiles == 2):
                    if wp.static(emulate):
                        q10, q11 = tile_rows_emulated(rot, trans, src, ref, p1, k0, num_poses, num_points,
                                                      neg_tau_sq)
                    else:
                        q10, q11 = tile_rows(a10, a11, a12, b, s0, s1, neg_tau_sq)
                    lo10, hi10, lo11, hi11 = add_tile_pairs(lo10, hi10, lo11, hi11, q10, q11, j)
            n00 += popcount_u32(lo00) + popcount_u32(hi00)
            n01 += popcount_u32(lo01) + popcount_u32(hi01)
            k_start = base + 8 * tig
            if mask_mode != 0:
                store_row(p0, k_start, lo00, hi00, num_poses, num_points, mask_mode, mask_words, mask_bytes)
                store_row(p0 + 8, k_start, lo01, hi01, num_poses, num_points, mask_mode, mask_words, mask_bytes)
            if wp.static(m_tiles == 2):
                n10 += popcount_u32(lo10) + popcount_u32(hi10)
                n11 += popcount_u32(lo11) + popcount_u32(hi11)
                if mask_mode != 0:
                    store_row(p1, k_start, lo10, hi10, num_poses, num_points, mask_mode, mask_words, mask_bytes)
                    store_row(p1 + 8, k_start, lo11, hi11, num_poses, num_points, mask_mode, mask_words,
                              mask_bytes)
        n00 = quad_sum(n00)  # every lane takes part in the shuffles
        n01 = quad_sum(n01)
        n10 = quad_sum(n10)
        n11 = quad_sum(n11)
        if warp_width == 1 or tig == 0:
            add_row_count(counts, p0, n00, num_poses)
            add_row_count(counts, p0 + 8, n01, num_poses)
            if wp.static(m_tiles == 2):
                add_row_count(counts, p1, n10, num_poses)
                add_row_count(counts, p1 + 8, n11, num_poses)

    return count_inliers_mma


#: The counting kernels by (pose tiles per warp, emulated).
MMA_KERNELS = {(m, e): _mma_kernel(m, e) for m in (1, 2) for e in (False, True)}
