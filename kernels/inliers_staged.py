"""Staged streamed inlier counting: the streamed kernel with the group's poses staged in shared memory and a
lean per-pose loop.

The layout is that of :mod:`kernels.inliers_streamed` with one quad per thread (``dim = groups *
threads_per_group``, a group holds all correspondences and walks ``poses_per_group <= STAGE_POSES`` poses),
but per warp the group's pose rows are first copied into the warp's slice of shared memory (one coalesced
copy, then ``__syncwarp``), so each pose is three ``ld.shared.v4`` broadcasts at a running address instead of
three L1/L2 loads whose latency needed a read-ahead (and its 12 register copies per pose). The rest of the
per-pose bookkeeping is cut too:

- the mask word goes through a running 64-bit pointer (no index arithmetic, no negative-index wrap);
- the counts (the tally build, the default since run 30): each lane puts its popcount of a pose into its byte
  of the warp's 32 x 32-byte tally in shared memory (one ``st.shared.u8`` per pose, conflict-free), and at the
  end of each chunk of 32 poses lane ``j`` sums the 32 bytes of the chunk's ``j``-th pose (two
  ``ld.shared.v4`` and a byte sum) and adds them with the warp's one atomic instruction (integer atomics:
  deterministic); -tau^2 comes through a shuffle, so ptxas keeps it in a register instead of reloading it
  from the constant bank every pose. The loop is 78 SASS instructions per pose (sm_90) against 83 for the
  loop of runs 22-28 (``tally`` False), where every pose took a warp reduction (REDUX and its
  ``WARPSYNC``) and lane ``j`` kept the sum of the chunk's ``j``-th pose by a compare and select;
- a build with the mask and one without it (``STAGED_KERNELS``) keep the store and its run-time switch out
  of the loop that has none.

Timed and gone (H200 unless named, 100k poses x 4096, GPU time; bench/RESULTS.md runs 22-32), against 0.327 ms
for the tally loop (run 30; 0.331 and 0.327 on H100 in runs 31-32; the reduction loop 0.335 on H200 in runs
27, 29 and 30, 0.338 and 0.335 on H100): byte-wise warp sums of the mask
words instead of a popcount per pose (0.335, tied); poses in pairs with those sums (0.364); two quads per
thread (0.385: 80 registers); a pose's rows and mask word indexed from its place in the group (0.370, though
~2 SASS instructions shorter per pose); the warp sum taken in the next step (0.336, tied); a 48-register cap
(0.373: 10 blocks per SM, spills outside the loop); every lane's mask pointer advancing, no per-pose select
of the stride (0.370); two poses per step, both poses' rows and tests first (0.382); the tally with the
mask stored through a 32-bit running offset from the lane's first word, every lane storing (77 instructions:
0.344 and 0.353 in runs 29-30; 0.331 with -tau^2 from the constant bank); the reduction loop with -tau^2 in a
register (0.330); the tally loop two poses a step (149 instructions per two poses: 0.354 against 0.327,
H100, run 32); stores adding to the address's low half only, where a group's words stay inside 4 GiB (71
registers, not timed). The timings of this loop swing by up to ~10 % with how ptxas schedules it (0.335-0.338 or
0.370-0.373 for builds a few instructions apart), so keep changes to it measured on a GPU.

Packed masks only (P % 4 == 0) or no mask; the binding takes the read-ahead kernel for byte-wise masks. On the
CPU ``warp_width`` is 1: a thread is its own warp, reads the pose rows in place and adds its own count.
"""
import warp as wp

from miretr_fast.kernels.inliers_streamed import check_group_pose, inlier_word, load_quad, popcount_u32, warp_sum_i32

wp.set_module_options({"enable_backward": False})

#: Most poses a group walks (the binding caps ``poses_per_group`` here) and most warps per block: a block's
#: shared memory is STAGE_WARPS slices of SLICE rows of 16 bytes (12 KB: at 56 registers an SM then holds 9
#: blocks of 128 threads, where 24 KB for 8 warps held 8), plus the tally build's 1 KB per warp.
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
return __shfl_sync(0xffffffffu, x, 0);
#else
return x;
#endif
""")
def in_register(x: wp.float32) -> wp.float32:
    """``x`` (warp-uniform), through a shuffle: held in a register, where ptxas would reload a kernel argument
    from the constant bank on every step of the loop."""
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


@wp.func_native(f"""
#if defined(__CUDA_ARCH__)
__shared__ unsigned char tally[{STAGE_WARPS * 32 * 32}];
return (int)__cvta_generic_to_shared(tally + (threadIdx.x >> 5) * 1024 + lane);
#else
return 0;
#endif
""")
def tally_slot(lane: int) -> int:
    """The shared-memory address of the calling lane's count byte of a chunk's first pose (its warp's 32 x 32
    byte tally: pose-major, a byte per lane); 0 on the CPU, where no tally is kept."""
    ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
asm volatile("st.shared.u8 [%0], %1;" :: "r"(slot), "r"(n) : "memory");
return 0;
#else
return n;
#endif
""")
def deposit(slot: int, n: int) -> int:
    """Puts the lane's count ``n`` (at most 4) of one pose into its tally byte at ``slot``; returns 0 on CUDA
    and ``n`` on the CPU (a thread there is its own warp: its count is the pose's sum)."""
    ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
const unsigned row = (unsigned)slot - (unsigned)(lane) + 32u * (unsigned)(lane);
unsigned a0, a1, a2, a3, b0, b1, b2, b3;
__syncwarp();
asm volatile("ld.shared.v4.u32 {%0, %1, %2, %3}, [%4];" : "=r"(a0), "=r"(a1), "=r"(a2), "=r"(a3) : "r"(row));
asm volatile("ld.shared.v4.u32 {%0, %1, %2, %3}, [%4 + 16];" : "=r"(b0), "=r"(b1), "=r"(b2), "=r"(b3) : "r"(row));
__syncwarp();
const unsigned s = ((a0 + a1) + (a2 + a3)) + ((b0 + b1) + (b2 + b3));  // bytes: sums of 8 counts <= 32
return (int)((s * 0x01010101u) >> 24);
#else
return mine;
#endif
""")
def tally_total(slot: int, lane: int, mine: int) -> int:
    """The warp's count of the chunk's ``lane``-th pose from the tally whose lane-0 byte of pose 0 is at
    ``slot - lane`` (``slot`` from :func:`tally_slot`): the 32 bytes of that pose's row, summed; on the CPU
    ``mine``."""
    ...


def _staged_kernel(write_mask: bool, tally: bool):
    """The staged counting kernel, storing the packed mask (``write_mask``) or not, summing each pose's lane
    counts per chunk of 32 poses from a shared-memory tally with -tau^2 held in a register (``tally``: 56
    registers on sm_90) or, the loop of runs 22-28, by a warp reduction per pose (56 registers)."""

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
        groups * threads_per_group, groups = ceil(C / poses_per_group), ``threads_per_group`` = ceil(P / 4)
        rounded up to ``warp_width`` (32 on CUDA, 1 on the CPU), blocks of at most STAGE_WARPS warps,
        ``poses_per_group <= STAGE_POSES``."""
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
            check_group_pose(rot, trans, c_begin, c_end, i, threads_per_group, flags)
        # (the loops timed in runs 30-33, the tally, and 24-28, the reduction, line for line: see the module
        # docstring)
        store = i < num_quads
        ptr = wp.uint64(0)
        stride = wp.uint64(0)
        if store:
            ptr = word_pointer(mask_words, wp.int64(c_begin) * wp.int64(num_quads) + wp.int64(i))
            stride = wp.uint64(row_bytes)
        tau_term = neg_tau_sq
        if wp.static(tally):
            tau_term = in_register(neg_tau_sq)
        base = stage_rows(rows, 3 * c_begin, 3 * (c_end - c_begin), lane)
        handle = base
        first_slot = int(0)
        if wp.static(tally):
            first_slot = tally_slot(lane)
        for chunk in range(c_begin, c_end, warp_width):
            chunk_end = wp.min(chunk + warp_width, c_end)
            target = chunk + lane  # lane j keeps the warp sum of the chunk's j-th pose
            mine = int(0)
            if wp.static(tally):
                # the loop runs on the tally address, the pose index is not needed (one counter less)
                slot = first_slot
                last_slot = first_slot + 32 * (chunk_end - chunk)
                while slot != last_slot:
                    w = staged_word(rows, handle, x0, x1, x2, x3, y0, y1, y2, y3, tau_term)
                    handle = next_pose(handle)
                    if wp.static(write_mask):
                        if store:
                            store_at(ptr, w)
                        ptr += stride
                    mine += deposit(slot, popcount_u32(w))
                    slot += 32
                mine = tally_total(first_slot, lane, mine)
                if target >= chunk_end:
                    mine = 0
            else:
                for c in range(chunk, chunk_end):
                    w = staged_word(rows, handle, x0, x1, x2, x3, y0, y1, y2, y3, tau_term)
                    handle = next_pose(handle)
                    if wp.static(write_mask):
                        if store:
                            store_at(ptr, w)
                        ptr += stride  # 0 for the lanes past the last quad
                    s = warp_sum_i32(popcount_u32(w))
                    mine = wp.where(c == target, s, mine)
            if mine > 0:  # only lanes whose pose is in the chunk got a sum
                wp.atomic_add(counts, chunk + lane, wp.int64(mine))

    return count_inliers_staged


#: The staged kernels by (whether they store the mask, whether they sum through the tally).
STAGED_KERNELS = {(m, t): _staged_kernel(m, t) for m in (True, False) for t in (True, False)}
