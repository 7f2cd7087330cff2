"""Local geodesic distances: hop-bounded Bellman-Ford inside each point's own neighbourhood graph.

Launched by :mod:`miretr_fast.bindings.geodesic`; one thread per source point i, so no synchronisation and no
atomics. The local graph of i has the L = k + 1 nodes ``ids = [i, nbr[i, 0], ..., nbr[i, k-1]]`` (padding
nodes are isolated); nodes a, b are joined when one lists the other in its neighbour row, their ids differ and
the edge is no longer than ``max_edge``. Scratch per source, all O(k) (in global memory, private to the
thread): the ids, their order sorted by id (for membership tests by binary search), an adjacency bitmask per
node (W = ceil(L / 64) words) and two distance rows (Bellman-Ford reads round r, writes round r + 1, so after r
rounds a distance uses at most r edges: the hop bound is exact). Cost per source: O(L k log L) to build the
adjacency plus O(L^2) per round, rounds <= min(max_steps, k), stopping early when a round changes nothing.
"""
from typing import Any

import warp as wp

wp.set_module_options({"enable_backward": False})


@wp.func
def lower_bound(ids: wp.array2d(dtype=wp.int64), order: wp.array2d(dtype=wp.int32), i: int, count: int, g: wp.int64):
    """First position t in the id-sorted order of row i with ids[i, order[i, t]] >= g."""
    lo = int(0)
    hi = count
    while lo < hi:
        mid = (lo + hi) // 2
        if ids[i, order[i, mid]] < g:
            lo = mid + 1
        else:
            hi = mid
    return lo


@wp.func
def set_bit(adj: wp.array3d(dtype=wp.int64), i: int, a: int, b: int):
    w = b // 64
    adj[i, a, w] = adj[i, a, w] | (wp.int64(1) << wp.int64(b - w * 64))


@wp.kernel
def local_geodesics(
    points: wp.array(dtype=Any),
    nbr: wp.array2d(dtype=wp.int64),
    max_edge: Any,
    rounds: int,
    ids: wp.array2d(dtype=wp.int64),
    order: wp.array2d(dtype=wp.int32),
    adj: wp.array3d(dtype=wp.int64),
    dist: wp.array3d(dtype=Any),
    out: wp.array2d(dtype=Any),
):
    """out[i, c]: hop-bounded shortest path from i to nbr[i, c] in i's local graph (inf if none)."""
    i = wp.tid()
    n = nbr.shape[0]
    kk = nbr.shape[1]
    nodes = kk + 1
    words = adj.shape[2]
    inf = type(max_edge)(wp.inf)
    # local node ids and their order by id (insertion sort: nodes is small)
    ids[i, 0] = wp.int64(i)
    for c in range(kk):
        ids[i, c + 1] = nbr[i, c]
    order[i, 0] = 0
    for a in range(1, nodes):
        key = ids[i, a]
        b = a - 1
        while b >= 0:
            y = order[i, b]
            if ids[i, y] <= key:
                break
            order[i, b + 1] = y
            b -= 1
        order[i, b + 1] = a
    for a in range(nodes):
        for w in range(words):
            adj[i, a, w] = wp.int64(0)
    # adjacency: a -- b when b's id is in a's neighbour row (both directions), ids differ, edge short enough
    for a in range(nodes):
        ga = ids[i, a]
        if ga < wp.int64(n):
            pa = points[int(ga)]
            for c in range(kk):
                g = nbr[int(ga), c]
                if g < wp.int64(n) and g != ga:
                    if wp.length(points[int(g)] - pa) <= max_edge:
                        t = lower_bound(ids, order, i, nodes, g)
                        while t < nodes:
                            b = order[i, t]
                            if ids[i, b] != g:
                                break
                            set_bit(adj, i, a, b)
                            set_bit(adj, i, b, a)
                            t += 1
    src = wp.int64(i)
    for a in range(nodes):
        d0 = inf
        if ids[i, a] == src:
            d0 = type(max_edge)(0.0)
        dist[i, 0, a] = d0
    cur = int(0)
    for r in range(rounds):
        nxt = 1 - cur
        changed = int(0)
        for b in range(nodes):
            best = dist[i, cur, b]
            gb = ids[i, b]
            if gb < wp.int64(n):
                pb = points[int(gb)]
                for w in range(words):
                    bits = adj[i, b, w]
                    a = w * 64
                    # walk the set bits only; the mask after the shift makes it logical for bit 63
                    while bits != wp.int64(0):
                        if (bits & wp.int64(1)) != wp.int64(0):
                            da = dist[i, cur, a]
                            if da < inf:
                                cand = da + wp.length(points[int(ids[i, a])] - pb)
                                if cand < best:
                                    best = cand
                                    changed = 1
                        bits = (bits >> wp.int64(1)) & wp.int64(0x7FFFFFFFFFFFFFFF)
                        a += 1
            dist[i, nxt, b] = best
        cur = nxt
        if changed == 0:
            break
    for c in range(kk):
        d = inf
        if nbr[i, c] < wp.int64(n):
            d = dist[i, cur, c + 1]
        out[i, c] = d


for _t, _v in ((wp.float32, wp.vec3f), (wp.float64, wp.vec3d)):
    wp.overload(local_geodesics, {"points": wp.array(dtype=_v), "max_edge": _t, "dist": wp.array3d(dtype=_t),
                                  "out": wp.array2d(dtype=_t)})
