"""Host overhead of one Warp ``precompute_pyramid`` call, counted on the CPU: Warp kernel launches, Warp sorts
and scans, aten ops and device-to-host reads. On a GPU host each launch costs ~25-35 us, each aten op ~4-6 us
and each read a sync that drains the queue, so these counts (not the CPU time) set the call's wall time there.
The bounds sit at what the fused path (bindings/pyramid.py) achieves, so a regression fails.

Before the fused path (composed grid_subsample + pyramid_neighbors): 48 launches, 7 sorts, 7 scans, 238 aten
ops, 12 host reads (9 .tolist() + 3 scalar reads) for the 2-cloud, 4-stage case below; fused: 17, 4, 4, 64, 6.
"""
from __future__ import annotations

import collections
import contextlib

import pytest
import torch
from torch.utils._python_dispatch import TorchDispatchMode

from miretr_fast import ops

MAX_LAUNCHES = 17
MAX_SORTS = 4
MAX_SCANS = 4
MAX_ATEN = 68
MAX_HOST_READS = 6  # 2 in the input validation + 1 per stage


class _AtenCounter(TorchDispatchMode):
    def __init__(self):
        super().__init__()
        self.ops: collections.Counter = collections.Counter()

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        self.ops[str(func.overloadpacket)] += 1
        return func(*args, **(kwargs or {}))


@contextlib.contextmanager
def count_overhead():
    """Counts inside the block: ``launch`` (per kernel name), ``sort``, ``scan``, ``host_reads``, ``aten``."""
    import warp as wp

    from miretr_fast.bindings import runtime

    counts = {"launch": collections.Counter(), "sort": 0, "scan": 0, "reads": 0}
    saved = {
        (runtime, "launch"): runtime.launch,
        (wp.utils, "radix_sort_pairs"): wp.utils.radix_sort_pairs,
        (wp.utils, "array_scan"): wp.utils.array_scan,
        (torch.Tensor, "tolist"): torch.Tensor.tolist,
        (torch.Tensor, "cpu"): torch.Tensor.cpu,
        (torch.Tensor, "numpy"): torch.Tensor.numpy,
    }

    def launch(kernel, *args, **kwargs):
        counts["launch"][kernel.key] += 1
        return saved[(runtime, "launch")](kernel, *args, **kwargs)

    def counted(key, name):
        def wrapper(*args, **kwargs):
            counts[key] += 1
            return saved[name](*args, **kwargs)

        return wrapper

    runtime.launch = launch
    wp.utils.radix_sort_pairs = counted("sort", (wp.utils, "radix_sort_pairs"))
    wp.utils.array_scan = counted("scan", (wp.utils, "array_scan"))
    # .tolist() / .numpy() always read to the host; .cpu() does when the tensor is not there yet. Scalar
    # reads (.item(), int(t)) show up as aten._local_scalar_dense below.
    torch.Tensor.tolist = counted("reads", (torch.Tensor, "tolist"))
    torch.Tensor.numpy = counted("reads", (torch.Tensor, "numpy"))

    def cpu(self, *args, **kwargs):
        if self.device.type != "cpu":
            counts["reads"] += 1
        return saved[(torch.Tensor, "cpu")](self, *args, **kwargs)

    torch.Tensor.cpu = cpu
    mode = _AtenCounter()
    try:
        with mode:
            yield counts
    finally:
        for (owner, name), value in saved.items():
            setattr(owner, name, value)
        counts["aten"] = mode.ops
        counts["host_reads"] = counts["reads"] + mode.ops.get("aten._local_scalar_dense", 0)


def _scene_and_model(n_scene=3000, n_model=1000, voxel=0.025):
    """bench_pyramid's surface-like scene + model, smaller (the counts do not depend on the sizes)."""
    g = torch.Generator().manual_seed(0)
    side = n_scene**0.5 * voxel
    xy = torch.rand((n_scene, 2), generator=g) * side
    scene = torch.cat([xy, torch.rand((n_scene, 1), generator=g) * voxel], 1)
    d = torch.randn((n_model, 3), generator=g)
    model = d / d.norm(dim=1, keepdim=True) * (n_model * voxel**2 / 12.57) ** 0.5
    return torch.cat([scene, model]), torch.tensor([n_scene, n_model])


def test_pyramid_host_overhead():
    pytest.importorskip("warp")
    points, lengths = _scene_and_model()
    call = lambda: ops.precompute_pyramid(points, lengths, 4, 0.025, 2.5 * 0.025, [38, 36, 36, 38],  # noqa: E731
                                          backend="warp")
    want = call()  # compiles / loads the kernels outside the counted call
    with count_overhead() as c:
        got = call()
    launches = sum(c["launch"].values())
    aten = sum(c["aten"].values())
    summary = (f"{launches} launches {dict(c['launch'])}, {c['sort']} sorts, {c['scan']} scans, {aten} aten ops "
               f"{dict(c['aten'])}, {c['host_reads']} host reads")
    print(summary)
    assert launches <= MAX_LAUNCHES, summary
    assert c["sort"] <= MAX_SORTS and c["scan"] <= MAX_SCANS, summary
    assert aten <= MAX_ATEN, summary
    assert c["host_reads"] <= MAX_HOST_READS, summary
    for field in ("points", "lengths", "neighbors", "subsampling", "upsampling"):
        assert all(torch.equal(a, b) for a, b in zip(getattr(want, field), getattr(got, field)))
