"""Point-to-node partition: per-node runs of a (node, distance, index)-sorted point list.

The binding sorts points by their distance to their assigned node, then stably by node id, so each node's
points form one contiguous run ordered by (distance, point index). ``node_runs`` finds each node's run with
two binary searches and writes its first k points (padded) and masks.
"""
import warp as wp

wp.set_module_options({"enable_backward": False, "fuse_fp": False})


@wp.func
def lower_bound_i32(keys: wp.array(dtype=wp.int32), n: int, key: int):
    lo = int(0)
    hi = n
    while lo < hi:
        mid = (lo + hi) // 2
        if keys[mid] < key:
            lo = mid + 1
        else:
            hi = mid
    return lo


@wp.kernel
def node_runs(
    sorted_node: wp.array(dtype=wp.int32),
    order: wp.array(dtype=wp.int32),
    k: int,
    pad: wp.int64,
    node_masks: wp.array(dtype=wp.bool),
    knn_index: wp.array2d(dtype=wp.int64),
    knn_masks: wp.array2d(dtype=wp.bool),
):
    m = wp.tid()
    n = sorted_node.shape[0]
    begin = lower_bound_i32(sorted_node, n, m)
    end = lower_bound_i32(sorted_node, n, m + 1)
    node_masks[m] = end > begin
    for j in range(k):
        if begin + j < end:
            knn_index[m, j] = wp.int64(order[begin + j])
            knn_masks[m, j] = True
        else:
            knn_index[m, j] = pad
            knn_masks[m, j] = False
