"""Pairwise ADD from posed points, in 32 x 32 pose tiles: |(R_a - R_b) p + (t_a - t_b)| = |q_a(p) - q_b(p)|.

``posed_points_by_point`` writes q_i(p_k) = R_i p_k + t_i once for every pose and model point, laid out
(P, C) as 16-byte vec4 (so the lanes of a warp, consecutive poses at one point, read one contiguous line).
``pose_add_tiles`` then sums the lengths of the differences: per pose pair and point only three subtractions,
the squared norm (one multiply, two FMAs), one MUFU square root and the running add, against the nine FMAs of
``dR p + dt`` per pair and point in :mod:`miretr_fast.kernels.poses` (``pose_add_split4``) and
:mod:`miretr_fast.kernels.pairwise_add`.

Layout (``dim = chunks * tiles (tiles + 1) / 2 * 256``, 1D): a block of 256 threads takes one upper-triangle
tile (I <= J) of 32 x 32 poses and one chunk of the model points; thread t owns poses a in {32 I + t % 16,
+ 16} and b in {32 J + t // 16, + 16} (4 pairs), so the 16 lanes of a half-warp read 16 consecutive poses of
the point's row and the other operand is a broadcast. The tile's 64 posed points per model point stay in L1
for the block's 8 warps. Each pair (a < b) writes its chunk's sum to ``partial[chunk, tri(a, b)]`` (pairs
a >= b of the diagonal tiles and poses past C are skipped), and ``kernels.poses.mean_columns_mirrored`` adds
the chunks in order (deterministic), divides by P and fills both halves and the zero diagonal; or (``full``)
to both ``partial[chunk, a * C + b]`` and ``[chunk, b * C + a]`` with zeros on the diagonal, and
``kernels.poses.mean_columns`` reads the chunks back coalesced (the mirrored read is strided for a > b).

float32 (the length is :func:`~miretr_fast.kernels.intrinsics.fast_length`, one MUFU op on CUDA); the CPU runs
the same kernels (tests).
"""
import warp as wp

from miretr_fast.kernels.intrinsics import fast_length
from miretr_fast.kernels.poses import tri_start

wp.set_module_options({"enable_backward": False})

TILE = 32
TILE_THREADS = 256


@wp.kernel
def posed_points_by_point(rot: wp.array(dtype=wp.mat33f), trans: wp.array(dtype=wp.vec3f),
                          points: wp.array(dtype=wp.vec3f), num_poses: int, out: wp.array(dtype=wp.vec4f)):
    """out[k * C + i] = (R_i p_k + t_i, 0); dim = P * C."""
    tid = wp.tid()
    k = tid // num_poses
    i = tid - k * num_poses
    q = rot[i] * points[k] + trans[i]
    out[tid] = wp.vec4f(q[0], q[1], q[2], 0.0)


@wp.func_native("""
#if defined(__CUDA_ARCH__)
float4 v = __ldg(reinterpret_cast<const float4*>(posed.data) + i);
return wp::vec3f(v.x, v.y, v.z);
#else
wp::vec4f v = posed.data[i];
return wp::vec3f(v[0], v[1], v[2]);
#endif
""")
def posed_point(posed: wp.array(dtype=wp.vec4f), i: int) -> wp.vec3f:
    """The xyz of entry i, one 16-byte load on CUDA."""
    ...


@wp.func
def tile_of(u: int, tiles: int):
    """(I, J), I <= J, of upper-triangle tile index u (row-major, the diagonal included)."""
    row = int(0)
    start = int(0)
    while start + tiles - row <= u:
        start += tiles - row
        row += 1
    return row, row + u - start


@wp.func
def is_pair(a: int, b: int, last: int):
    return a < b and b <= last


@wp.func
def store_pair(partial: wp.array2d(dtype=wp.float32), chunk: int, a: int, b: int, num_poses: int, full: int,
               s: wp.float32):
    """The chunk's sum of pair (a, b): at tri(a, b) (``full`` 0), or at a * C + b and b * C + a with zeros on
    the diagonal (``full`` 1: the (C, C) layout, read back coalesced)."""
    if is_pair(a, b, num_poses - 1):
        if full != 0:
            partial[chunk, a * num_poses + b] = s
            partial[chunk, b * num_poses + a] = s
        else:
            partial[chunk, tri_start(a, num_poses) + b - a - 1] = s
    elif full != 0 and a == b and a < num_poses:
        partial[chunk, a * num_poses + a] = wp.float32(0.0)


@wp.kernel
def pose_add_tiles(posed: wp.array(dtype=wp.vec4f), num_poses: int, num_points: int, tiles: int,
                   chunk_points: int, full: int, partial: wp.array2d(dtype=wp.float32)):
    """partial[chunk, tri(a, b)] = sum over the chunk's model points of |q_a(p) - q_b(p)| (module docstring)."""
    tid = wp.tid()
    block = tid // TILE_THREADS
    t = tid - block * TILE_THREADS
    num_tiles = tiles * (tiles + 1) // 2
    chunk = block // num_tiles
    row, col = tile_of(block - chunk * num_tiles, tiles)
    a0 = TILE * row + t % 16
    a1 = a0 + 16
    b0 = TILE * col + t // 16
    b1 = b0 + 16
    last = num_poses - 1
    if not (is_pair(a0, b0, last) or is_pair(a0, b1, last) or is_pair(a1, b0, last) or is_pair(a1, b1, last)):
        if full != 0:  # the diagonal entries of a full layout still need their zeros
            store_pair(partial, chunk, a0, b0, num_poses, full, wp.float32(0.0))
            store_pair(partial, chunk, a1, b1, num_poses, full, wp.float32(0.0))
        return  # none of the thread's 4 pose pairs is an upper-triangle pair
    ia0 = wp.min(a0, last)
    ia1 = wp.min(a1, last)
    ib0 = wp.min(b0, last)
    ib1 = wp.min(b1, last)
    k_begin = chunk * chunk_points
    k_end = wp.min(k_begin + chunk_points, num_points)
    s00 = wp.float32(0.0)
    s01 = wp.float32(0.0)
    s10 = wp.float32(0.0)
    s11 = wp.float32(0.0)
    for k in range(k_begin, k_end):
        at = k * num_poses
        qa0 = posed_point(posed, at + ia0)
        qa1 = posed_point(posed, at + ia1)
        qb0 = posed_point(posed, at + ib0)
        qb1 = posed_point(posed, at + ib1)
        s00 += fast_length(qa0 - qb0)
        s01 += fast_length(qa0 - qb1)
        s10 += fast_length(qa1 - qb0)
        s11 += fast_length(qa1 - qb1)
    store_pair(partial, chunk, a0, b0, num_poses, full, s00)
    store_pair(partial, chunk, a0, b1, num_poses, full, s01)
    store_pair(partial, chunk, a1, b0, num_poses, full, s10)
    store_pair(partial, chunk, a1, b1, num_poses, full, s11)
