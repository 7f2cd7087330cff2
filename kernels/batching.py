"""Stacked-batch helpers shared by the kernels: which cloud each point belongs to."""
import warp as wp


@wp.kernel
def cloud_ids(offsets: wp.array(dtype=wp.int64), num_clouds: int, out: wp.array(dtype=wp.int32)):
    """out[i] = b such that offsets[b] <= i < offsets[b + 1] (binary search; offsets has num_clouds + 1 entries)."""
    i = wp.tid()
    idx = wp.int64(i)
    lo = int(0)
    hi = num_clouds - 1
    while lo < hi:
        mid = (lo + hi + 1) // 2
        if offsets[mid] <= idx:
            lo = mid
        else:
            hi = mid - 1
    out[i] = lo
