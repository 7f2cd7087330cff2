"""radius_search and knn at 10k / 100k / 1M points, limit / k = 16, 32, 64: torch reference vs Warp, with
scipy cKDTree (workers=1, CPU) and pykeops (CUDA, if importable) as peers. 1M cases are CUDA-only; the
torch reference (brute force) runs up to 100k points. On CUDA, A/B labels run the Warp op with other top-k
kernels side by side: "warp-loop" the shifting-loop insertion (local memory) instead of the compile-time
unrolled one (registers, ``kernels.neighbors.UNROLL_MAX_CAP`` / ``KNN_UNROLL_MAX_CAP``), and, for the radius
search, "warp-staged" / "warp-direct" the staged / in-scan insertion at every capacity
(``kernels.neighbors.STAGED_MIN_CAP``), "warp-staged-sort" the staged kernel that sorts a buffer holding all
of a query's candidates (``STAGED_SORT_MIN_CAP``), "warp-buffered" the kernel without a register top-k (a
local buffer sorted at the end, capacities up to 64, ``BUFFERED_MIN_CAP``), "warp-rows" / "-r64" the two-launch
family at capacities 32 and 64 (an unsorted scan into the output rows, a warp sorts each row:
``kernels.radius_rows``, ``ROWS_MIN_CAP``, the default at 64 since run 16; the scan with 80 registers or capped
at 64)."""
import contextlib

import numpy as np
import pytest
import torch

from bench.harness import QUICK, device_params, measure
from miretr_fast import ops

SIZES = [10_000, 100_000] if QUICK else [10_000, 50_000, 100_000, 1_000_000]
LIMITS = [16, 32, 64]
VOXEL = 0.02


def cloud_pair(n: int, device: str):
    """Scene + model in one stacked batch: points on thin sphere shells, 2 points per VOXEL^2 of surface, so a
    2.5 VOXEL ball holds ~40 neighbours (KPConv stage-0 density; the 16/32 caps bind, 64 mostly not)."""
    g = torch.Generator().manual_seed(n)
    parts, lengths = [], [n - n // 4, n // 4]
    for m in lengths:
        d = torch.randn((m, 3), generator=g)
        shell = 1.0 + torch.rand((m, 1), generator=g) * 0.01
        radius = (m * VOXEL**2 / (2 * 4 * np.pi)) ** 0.5
        parts.append(d / d.norm(dim=1, keepdim=True) * shell * radius)
    return torch.cat(parts).to(device), torch.tensor(lengths, device=device)


def _runs(backend: str, n: int, device: str, radius: bool) -> bool:
    """Which (backend, size, device) cases are benchmarked: peers on their own device (scipy CPU, HashGrid
    and pykeops CUDA; pykeops has no capped radius search), the A/B kernel labels on CUDA only (the loop
    insertion is the CPU default), the brute-force torch reference up to 100k points (10k on the CPU)."""
    if backend == "torch":
        return n <= (10_000 if device == "cpu" else 100_000)
    if backend == "scipy":
        return device == "cpu"
    if backend == "pykeops":
        return device == "cuda" and not radius
    if backend == "hashgrid":
        return device == "cuda" and radius
    if backend in _VARIANTS:
        return device == "cuda"
    return True


def _cases(backends, radius: bool):
    """pytest params (backend, n, device) of the cases :func:`_runs` keeps."""
    return [pytest.param(b, n, dev, id=f"{b}-{n}-{dev}") for n in SIZES
            for dev in device_params(cpu_ok=n <= 100_000) for b in backends if _runs(b, n, dev, radius)]


def _scipy_radius(pts, lengths, r, limit):
    p = pts.cpu().numpy()
    from scipy.spatial import cKDTree

    o = 0
    for m in lengths.tolist():
        c = p[o:o + m]
        cKDTree(c).query(c, k=limit, distance_upper_bound=r, workers=1)
        o += m


def _scipy_knn(pts, lengths, k):
    from scipy.spatial import cKDTree

    p = pts.cpu().numpy()
    o = 0
    for m in lengths.tolist():
        c = p[o:o + m]
        cKDTree(c).query(c, k=k, workers=1)
        o += m


def _pykeops_knn(pts, lengths, k):
    from pykeops.torch import LazyTensor

    o = 0
    for m in lengths.tolist():
        c = pts[o:o + m].contiguous()
        d = ((LazyTensor(c[:, None, :]) - LazyTensor(c[None, :, :])) ** 2).sum(-1)
        d.argKmin(k, dim=1)
        o += m


def _has_pykeops() -> bool:
    try:
        import pykeops  # noqa: F401

        return True
    except Exception:  # noqa: BLE001
        return False


# ("warp-direct" and "warp-loop" lost at every radius case of runs 11-12 and are left out of the radius runs)
BACKENDS = ["torch", "warp", "warp-staged", "warp-staged-sort", "warp-buffered", "warp-rows", "warp-rows-r64",
            "scipy", "pykeops", "hashgrid"]
KNN_BACKENDS = ["torch", "warp", "warp-loop", "scipy", "pykeops"]  # HashGrid: the radius search's peer


# "warp" is the default (direct register kernel at capacity 16, staged at 32, rows at 64 since run 16); every
# label but the rows ones switches the rows family off, so it times its own family at every capacity
_VARIANTS = {"warp-loop": {"UNROLL_MAX_CAP": 0, "KNN_UNROLL_MAX_CAP": 0, "ROWS_MIN_CAP": 1 << 30},
             "warp-staged": {"STAGED_MIN_CAP": 0, "ROWS_MIN_CAP": 1 << 30},
             "warp-staged-sort": {"STAGED_MIN_CAP": 0, "STAGED_SORT_MIN_CAP": 0, "ROWS_MIN_CAP": 1 << 30},
             "warp-buffered": {"BUFFERED_MIN_CAP": 0, "ROWS_MIN_CAP": 1 << 30},
             "warp-direct": {"STAGED_MIN_CAP": 1 << 30, "ROWS_MIN_CAP": 1 << 30},
             "warp-rows": {"ROWS_MIN_CAP": 0}, "warp-rows-r64": {"ROWS_MIN_CAP": 0, "radius_rows.MAX_REGISTERS": 64}}


@contextlib.contextmanager
def _kernel_variant(backend: str):
    """Select another top-k kernel family (kernels.neighbors and kernels.radius_rows read these switches per
    call; a "radius_rows." prefix names the latter's)."""
    from miretr_fast.kernels import neighbors as kn, radius_rows as kr

    def target(name):
        return (kr, name.split(".", 1)[1]) if name.startswith("radius_rows.") else (kn, name)

    switches = _VARIANTS.get(backend, {})
    saved = {name: getattr(*target(name)) for name in switches}
    for name, value in switches.items():
        setattr(*target(name), value)
    try:
        yield
    finally:
        for name, value in saved.items():
            setattr(*target(name), value)


def _warp_op(backend, fn):
    """``fn`` for the warp backend, under the kernel switches of an A/B label."""
    if backend not in _VARIANTS:
        return fn

    def run():
        with _kernel_variant(backend):
            return fn()
    return run


@pytest.mark.parametrize("limit", LIMITS)
@pytest.mark.parametrize("backend,n,device", _cases(BACKENDS, radius=True))
def test_radius_search(benchmark, backend, n, device, limit):
    pts, lengths = cloud_pair(n, device)
    r = 2.5 * VOXEL
    if backend == "scipy":
        fn = lambda: _scipy_radius(pts, lengths, r, limit)  # noqa: E731
    elif backend == "hashgrid":
        from bench.peer_hashgrid import HashGridRadius

        peer, host_lengths = HashGridRadius(pts.device), lengths.tolist()
        fn = lambda: peer(pts, host_lengths, r, limit)  # noqa: E731
    else:
        fn = _warp_op(backend, lambda: ops.radius_search(pts, pts, lengths, lengths, r, limit,  # noqa: E731
                                                         backend="torch" if backend == "torch" else "warp"))
    measure(benchmark, fn, op="radius_search", case=f"N={n:,} limit={limit}", backend=backend, device=device,
            rounds=3 if backend == "torch" and n >= 50_000 else None)  # brute force: seconds per call


@pytest.mark.parametrize("k", LIMITS)
@pytest.mark.parametrize("backend,n,device", _cases(KNN_BACKENDS, radius=False))
def test_knn(benchmark, backend, n, device, k):
    if backend == "pykeops" and not _has_pykeops():
        pytest.skip("pykeops is the CUDA peer (needs `import pykeops`)")
    if backend == "pykeops" and n >= 1_000_000 and k != 32:
        pytest.skip("pykeops at 1M points takes seconds per call: k = 32 only (the issue's comparison point)")
    pts, lengths = cloud_pair(n, device)
    if backend == "scipy":
        fn = lambda: _scipy_knn(pts, lengths, k)  # noqa: E731
    elif backend == "pykeops":
        fn = lambda: _pykeops_knn(pts, lengths, k)  # noqa: E731
    else:
        fn = _warp_op(backend, lambda: ops.knn(pts, pts, k, lengths, lengths,  # noqa: E731
                                               backend="torch" if backend == "torch" else "warp"))
    measure(benchmark, fn, op="knn", case=f"N={n:,} k={k}", backend=backend, device=device,
            rounds=3 if (backend == "pykeops" and n >= 1_000_000) or (backend == "torch" and n >= 50_000) else None)
