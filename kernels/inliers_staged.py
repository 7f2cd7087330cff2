"""Staged streamed inlier counting: the streamed kernel with the group's poses staged in shared memory and a
lean per-pose loop.

The layout is that of :mod:`kernels.inliers_streamed` with one quad per thread (``dim = groups *
threads_per_group``, a group holds all correspondences and walks ``poses_per_group <= STAGE_POSES`` poses),
but per warp the group's pose rows are first copied into the warp's slice of shared memory (one coalesced
copy, then ``__syncwarp``), so each pose is three ``ld.shared.v4`` broadcasts at a running address instead of
three L1/L2 loads whose latency needed a read-ahead (and its 12 register copies per pose). The rest of the
per-pose bookkeeping is cut too:

- the mask word goes through a running 64-bit pointer (no index arithmetic, no negative-index wrap);
- instead of the first lane's atomic per pose, lane ``j`` keeps the warp sum of the ``j``-th pose of each
  chunk of 32 poses (one compare and select per pose) and the warp adds its 32 counts with one atomic
  instruction per chunk (integer atomics: deterministic);
- a pose's staged rows and its mask word are one multiply-add each from its place in the group, and a build
  with the mask and one without it (``STAGED_KERNELS[write_mask]``) keep the store out of the loop that has
  none.

Run 22 (H200) also timed two builds that are gone: byte-wise warp sums of the mask words instead of a popcount
per pose tied (0.335 ms at 100k poses x 4096), and walking the poses in pairs lost (0.364).

Packed masks only (P % 4 == 0) or no mask; the binding takes the read-ahead kernel for byte-wise masks. On the
CPU ``warp_width`` is 1: a thread is its own warp, reads the pose rows in place and adds its own count.
"""
import warp as wp

from miretr_fast.kernels.inliers_streamed import check_group_pose, inlier_word, load_quad, popcount_u32, warp_sum_i32

wp.set_module_options({"enable_backward": False})

#: Most poses a group walks (the binding caps ``poses_per_group`` here) and most warps per block: a block's
#: shared memory is STAGE_WARPS slices of SLICE rows of 16 bytes (12 KB: at 56 registers an SM then holds 9
#: blocks of 128 threads, where 24 KB for 8 warps held 8).
STAGE_POSES = 64
STAGE_WARPS = 4
SLICE = 3 * STAGE_POSES


@wp.func_native(f"""
#if defined(__CUDA_ARCH__)
__shared__ float4 staged[{STAGE_WARPS * SLICE}];
float4* mine = staged + (threadIdx.x >> 5) * {SLICE};
const float4* from = reinterpret_cast<const float4*>(rows.data) + first;
__syncwarp();
for (int i = lane; i < count; i += 32) mine[i] = __ldg(from + i);
__syncwarp();
return (int)__cvta_generic_to_shared(mine);
#else
return first;
#endif
""")
def stage_rows(rows: wp.array(dtype=wp.vec4f), first: int, count: int, lane: int) -> int:
    """Copies rows ``first .. first + count - 1`` (``count <= 3 * STAGE_POSES``) into the calling warp's slice
    of shared memory and returns the handle of its first row: on CUDA the slice's shared-memory address (every
    lane of the warp calls it), on the CPU the row index ``first`` (rows are read in place)."""
    ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
float4 v;
asm volatile("ld.shared.v4.f32 {%0, %1, %2, %3}, [%4];"
             : "=f"(v.x), "=f"(v.y), "=f"(v.z), "=f"(v.w) : "r"(handle + 16 * k));
return wp::vec4f(v.x, v.y, v.z, v.w);
#else
return rows.data[handle + k];
#endif
""")
def staged_row(rows: wp.array(dtype=wp.vec4f), handle: int, k: int) -> wp.vec4f:
    """Row ``k`` (0, 1, 2: a constant, folded into the load's offset) of the pose at ``handle``."""
    ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
return handle + 48;
#else
return handle + 3;
#endif
""")
def next_pose(handle: int) -> int:
    """The handle of the next staged pose (3 rows of 16 bytes on; 3 rows in place on the CPU)."""
    ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
return handle + 48 * k;
#else
return handle + 3 * k;
#endif
""")
def handle_at(handle: int, k: int) -> int:
    """The handle of the k-th staged pose after the one at ``handle``."""
    ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
wp::uint64 r;
asm("mad.wide.u32 %0, %1, %2, %3;" : "=l"(r) : "r"(k), "r"(step), "l"(ptr));
return r;
#else
return ptr + (wp::uint64)(unsigned)k * (wp::uint64)(unsigned)step;
#endif
""")
def address_at(ptr: wp.uint64, k: int, step: int) -> wp.uint64:
    """``ptr + k * step`` bytes (``k * step`` < 2^32: one wide multiply-add)."""
    ...


@wp.func_native("return (wp::uint64)(words.data + i);")
def word_pointer(words: wp.array(dtype=wp.int32), i: wp.int64) -> wp.uint64: ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
asm volatile("st.global.u32 [%0], %1;" :: "l"(ptr), "r"(w) : "memory");
#else
*reinterpret_cast<wp::uint32*>(ptr) = w;
#endif
""")
def store_at(ptr: wp.uint64, w: wp.uint32):
    """Stores the mask word at ``ptr`` (a global-memory address from :func:`word_pointer`)."""
    ...


@wp.func
def staged_word(rows: wp.array(dtype=wp.vec4f), handle: int, x0: wp.vec3f, x1: wp.vec3f, x2: wp.vec3f,
                x3: wp.vec3f, y0: wp.vec3f, y1: wp.vec3f, y2: wp.vec3f, y3: wp.vec3f, neg_tau_sq: wp.float32):
    """The quad's mask word under the staged pose at ``handle``."""
    return inlier_word(staged_row(rows, handle, 0), staged_row(rows, handle, 1), staged_row(rows, handle, 2),
                       x0, x1, x2, x3, y0, y1, y2, y3, neg_tau_sq)


def _staged_kernel(write_mask: bool, quads: int = 1):
    """The staged counting kernel, storing the packed mask (``write_mask``) or not, with ``quads`` (1 or 2)
    correspondence quads per thread (2: quads 2i and 2i + 1, eight correspondences, so each pose's staged
    rows, warp sum and bookkeeping serve eight tests)."""
    if quads not in (1, 2):
        raise ValueError("built: one or two quads per thread")

    @wp.kernel(module="unique", enable_backward=False)
    def count_inliers_staged(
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
        check: int,
        row_bytes: int,
        mask_words: wp.array(dtype=wp.int32),
        counts: wp.array(dtype=wp.int64),
        flags: wp.array(dtype=wp.int32),
    ):
        """counts (C,) int64, zeroed, += the inliers of each pose; mask_words (C * P / 4,) int32 (P % 4 == 0)
        the packed bool mask in the ``write_mask`` build, whose rows are ``row_bytes`` = P bytes apart; rows
        (3 C,) vec4 the poses' rows (R_k., t_k); src, ref (P,) vec3; ``neg_tau_sq`` = -tau^2. Launch with dim =
        groups * threads_per_group, groups = ceil(C / poses_per_group), ``threads_per_group`` = ceil(P / (4 *
        quads)) rounded up to ``warp_width`` (32 on CUDA, 1 on the CPU), blocks of at most STAGE_WARPS warps,
        ``poses_per_group <= STAGE_POSES``."""
        tid = wp.tid()
        g = tid // threads_per_group
        i = tid - g * threads_per_group
        lane = i % warp_width
        num_quads = (num_points + 3) // 4
        check_points = int(0)
        if check != 0 and g == 0:
            check_points = 1
        q = quads * i  # the thread's first quad
        x0, x1, x2, x3, y0, y1, y2, y3, nvalid = load_quad(src, ref, q, num_points, far, check_points, flags)
        if wp.static(quads == 2):
            u0, u1, u2, u3, v0, v1, v2, v3, nvalid_b = load_quad(src, ref, q + 1, num_points, far, check_points,
                                                                 flags)
        c_begin = g * poses_per_group
        c_end = wp.min(c_begin + poses_per_group, num_poses)
        if check != 0:
            check_group_pose(rot, trans, c_begin, c_end, i, threads_per_group, flags)
        store = q < num_quads
        store_b = q + 1 < num_quads
        ptr = wp.uint64(0)
        if wp.static(write_mask):
            ptr = word_pointer(mask_words, wp.int64(c_begin) * wp.int64(num_quads) + wp.int64(wp.min(q, num_quads - 1)))
        base = stage_rows(rows, 3 * c_begin, 3 * (c_end - c_begin), lane)
        # the loop runs on k, the pose's place in the group: its staged rows and its mask word are one
        # multiply-add each from it (a running pointer and handle cost register copies per pose)
        for chunk in range(0, c_end - c_begin, warp_width):
            target = chunk + lane  # lane j keeps the warp sum of the chunk's j-th pose
            mine = int(0)
            for k in range(chunk, wp.min(chunk + warp_width, c_end - c_begin)):
                h = handle_at(base, k)
                w = staged_word(rows, h, x0, x1, x2, x3, y0, y1, y2, y3, neg_tau_sq)
                n = popcount_u32(w)
                if wp.static(quads == 2):
                    wb = staged_word(rows, h, u0, u1, u2, u3, v0, v1, v2, v3, neg_tau_sq)
                    n += popcount_u32(wb)
                if wp.static(write_mask):
                    at = address_at(ptr, k, row_bytes)
                    if store:
                        store_at(at, w)
                    if wp.static(quads == 2):
                        if store_b:
                            store_at(at + wp.uint64(4), wb)
                s = warp_sum_i32(n)
                mine = wp.where(k == target, s, mine)
            if mine > 0:  # only lanes whose pose is in the chunk got a sum
                wp.atomic_add(counts, c_begin + target, wp.int64(mine))

    return count_inliers_staged


count_inliers_staged = _staged_kernel(write_mask=True)
count_inliers_staged_counts = _staged_kernel(write_mask=False)
count_inliers_staged2 = _staged_kernel(write_mask=True, quads=2)
count_inliers_staged2_counts = _staged_kernel(write_mask=False, quads=2)
#: The staged kernels by (quads per thread, whether they store the mask).
STAGED_KERNELS = {(1, True): count_inliers_staged, (1, False): count_inliers_staged_counts,
                  (2, True): count_inliers_staged2, (2, False): count_inliers_staged2_counts}


def _staged_running_kernel(static_mask: bool, one_pose_check: bool = False, deferred: bool = False):
    """A/B builds of the one-quad mask kernel with the loop of run 20-21's staged kernel: the pose handle and
    the mask pointer advanced per pose (``static_mask`` False: also its run-time mask switch, a stride of 0
    without a store)."""

    @wp.kernel(module="unique", enable_backward=False)
    def count_inliers_staged_running(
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
        check: int,
        row_bytes: int,
        mask_words: wp.array(dtype=wp.int32),
        counts: wp.array(dtype=wp.int64),
        flags: wp.array(dtype=wp.int32),
    ):
        tid = wp.tid()
        g = tid // threads_per_group
        i = tid - g * threads_per_group
        lane = i % warp_width
        num_quads = (num_points + 3) // 4
        check_points = int(0)
        if check != 0 and g == 0:
            check_points = 1
        x0, x1, x2, x3, y0, y1, y2, y3, nvalid = load_quad(src, ref, i, num_points, far, check_points, flags)
        c_begin = g * poses_per_group
        c_end = wp.min(c_begin + poses_per_group, num_poses)
        if check != 0:
            if wp.static(one_pose_check):  # A/B only: runs 20-22's check of pose c_begin + i alone
                if i < poses_per_group and c_begin + i < c_end:
                    if not wp.isfinite(rot[c_begin + i]):
                        flags[0] = 1
                    if not wp.isfinite(trans[c_begin + i]):
                        flags[1] = 1
            else:
                check_group_pose(rot, trans, c_begin, c_end, i, threads_per_group, flags)
        write = int(1)
        if wp.static(not static_mask):
            write = wp.where(row_bytes > 0, 1, 0)
        store = write != 0 and i < num_quads
        ptr = wp.uint64(0)
        stride = wp.uint64(0)
        if store:
            ptr = word_pointer(mask_words, wp.int64(c_begin) * wp.int64(num_quads) + wp.int64(i))
            stride = wp.uint64(row_bytes)
        base = stage_rows(rows, 3 * c_begin, 3 * (c_end - c_begin), lane)
        handle = base
        for chunk in range(c_begin, c_end, warp_width):
            chunk_end = wp.min(chunk + warp_width, c_end)
            target = chunk + lane
            mine = int(0)
            if wp.static(deferred):  # a pose's warp sum taken in the next step, off its REDUX's latency
                s = int(0)
                for c in range(chunk, chunk_end):
                    mine = wp.where(c - 1 == target, s, mine)
                    w = staged_word(rows, handle, x0, x1, x2, x3, y0, y1, y2, y3, neg_tau_sq)
                    handle = next_pose(handle)
                    if store:
                        store_at(ptr, w)
                    ptr += stride
                    s = warp_sum_i32(popcount_u32(w))
                mine = wp.where(chunk_end - 1 == target, s, mine)
            else:
                for c in range(chunk, chunk_end):
                    w = staged_word(rows, handle, x0, x1, x2, x3, y0, y1, y2, y3, neg_tau_sq)
                    handle = next_pose(handle)
                    if store:
                        store_at(ptr, w)
                    ptr += stride  # 0 without a store
                    s = warp_sum_i32(popcount_u32(w))
                    mine = wp.where(c == target, s, mine)
            if mine > 0:
                wp.atomic_add(counts, chunk + lane, wp.int64(mine))

    return count_inliers_staged_running


#: A/B builds (bindings.poses.STAGED_LOOP): "running" and "s18" (the run-time mask switch of runs 20-21).
RUNNING_KERNELS = {"running": _staged_running_kernel(True), "s18": _staged_running_kernel(False),
                   "running-check1": _staged_running_kernel(True, one_pose_check=True),
                   "s18-check1": _staged_running_kernel(False, one_pose_check=True),
                   "running-deferred": _staged_running_kernel(True, deferred=True)}
