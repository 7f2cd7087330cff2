"""Mutual top-k of a batch of score matrices (the point matching of the instance candidates).

Launched by :mod:`miretr_fast.bindings.matching` on the (P, A+1, B+1) log assignment (dustbins not read), with
the candidates' (P, A) / (P, B) slot masks:

* ``line_topk`` over the rows: one thread per row (p, a) walks its valid columns b in increasing order and keeps
  the k largest ``la[p, a, b]`` in its own slice of ``top_val`` / ``top_idx`` (P, A, k), sorted, by insertion
  with a strict comparison: among equal values the lower index ranks first. Rows of a masked slot keep -1.
* ``line_topk`` over the columns: the same per column (p, b) over the valid rows a (adjacent threads read
  adjacent columns: the loads of a warp are coalesced).
* ``mutual_select``: one thread per row (p, a) writes ``out[p, a, b] = 1`` for each b of its top-k whose
  column top-k holds a and whose probability ``exp(la) > threshold``; ``out`` comes zeroed.

Every output element has one writer: deterministic, no atomics, no host synchronisation.
"""
from typing import Any

import warp as wp

wp.set_module_options({"enable_backward": False})


@wp.func
def insert_sorted(top_val: wp.array3d(dtype=Any), top_idx: wp.array3d(dtype=wp.int32), p: int, r: int, k: int,
                  value: Any, index: int):
    """Insert (value, index) into the descending list top_val[p, r, :k] when it beats the last entry."""
    pos = k - 1
    if top_idx[p, r, pos] >= 0 and not (value > top_val[p, r, pos]):
        return
    while pos > 0:
        prev = top_idx[p, r, pos - 1]
        if prev >= 0 and not (value > top_val[p, r, pos - 1]):
            break
        top_val[p, r, pos] = top_val[p, r, pos - 1]
        top_idx[p, r, pos] = prev
        pos -= 1
    top_val[p, r, pos] = value
    top_idx[p, r, pos] = wp.int32(index)


@wp.kernel
def line_topk(
    la: wp.array3d(dtype=Any),
    line_masks: wp.array2d(dtype=wp.bool),
    other_masks: wp.array2d(dtype=wp.bool),
    rows: int,
    k: int,
    top_val: wp.array3d(dtype=Any),
    top_idx: wp.array3d(dtype=wp.int32),
):
    """top_idx[p, r, :k]: the k valid entries of line r with the largest la, best first (-1: fewer). Lines
    are the rows a (``rows`` = 1; ``line_masks`` the row masks, ``other_masks`` the column masks) or the
    columns b (``rows`` = 0, the masks swapped)."""
    p, r = wp.tid()
    for j in range(k):
        top_idx[p, r, j] = -1
    if not line_masks[p, r]:
        return
    for j in range(other_masks.shape[1]):
        if other_masks[p, j]:
            if rows != 0:
                insert_sorted(top_val, top_idx, p, r, k, la[p, r, j], j)
            else:
                insert_sorted(top_val, top_idx, p, r, k, la[p, j, r], j)


@wp.kernel
def mutual_select(
    la: wp.array3d(dtype=Any),
    row_idx: wp.array3d(dtype=wp.int32),
    col_idx: wp.array3d(dtype=wp.int32),
    k_row: int,
    k_col: int,
    threshold: Any,
    out: wp.array3d(dtype=wp.bool),
):
    """out[p, a, b] = True for b in row a's top-k_row, a in column b's top-k_col and exp(la[p, a, b]) >
    threshold."""
    p, a = wp.tid()
    for j in range(k_row):
        b = int(row_idx[p, a, j])
        if b >= 0:
            if wp.exp(la[p, a, b]) > threshold:
                for i in range(k_col):
                    if int(col_idx[p, b, i]) == a:
                        out[p, a, b] = True


def _overloads():
    for scalar in (wp.float32, wp.float64):
        f3 = wp.array3d(dtype=scalar)
        wp.overload(line_topk, {"la": f3, "top_val": f3})
        wp.overload(mutual_select, {"la": f3, "threshold": scalar})


_overloads()
