"""kpconv: torch reference vs Warp, forward and forward+backward, at the backbone stage shapes of a ~30k-point
scene (see :mod:`miretr_fast.quickbench.kpconv`), CPU and CUDA, with peak memory.

``warp`` is the warp backend as shipped: on CUDA its kernels, on the CPU the chunked BLAS form of
``bindings.kpconv_blas``, beside ``warp-kernels`` (the Warp kernels on the CPU, ``bindings.kpconv.CPU_BLAS =
False``).

max_pool: the stage-1 strided block's shortcut, fwd+bwd, at this scene's pooling neighbours (the stage-1
points querying the stage-0 points within r_0 = 2.5 v, limit 38, as ``ops.precompute_pyramid`` builds them),
C = 64. ``warp`` is again the backend as shipped (its kernels on CUDA, the torch reference on the CPU),
``warp-kernels`` its Warp kernels on the CPU (``bindings.max_pool.KERNELS = True``).
"""
import functools

import pytest
import torch

from bench.harness import DEVICES, measure, switches, warp_kernels_on_cpu
from miretr_fast import ops
from miretr_fast.quickbench.kpconv import LIMITS, STAGE_CASES, VOXEL, _stage_points, make_call


def _params():
    out = []
    for name, stage, c_in, c_out in STAGE_CASES:
        for device in DEVICES:
            for backend in ("torch", "warp") + (("warp-kernels",) if device == "cpu" else ()):
                out.append(pytest.param(stage, c_in, c_out, device, backend,
                                        id=f"{name.replace(' ', '-')}-{c_in}-{device}-{backend}"))
    return out


@pytest.mark.parametrize("mode", ["fwd", "fwd+bwd"])
@pytest.mark.parametrize("stage,c_in,c_out,device,backend", _params())
def test_kpconv(benchmark, stage, c_in, c_out, device, backend, mode):
    with warp_kernels_on_cpu(backend == "warp-kernels"):
        fn = make_call(stage, c_in, c_out, device, "warp" if backend.startswith("warp") else backend,
                       backward=mode == "fwd+bwd")
        m = _stage_points()[stage].shape[0]
        measure(benchmark, fn, op=f"kpconv {mode}", case=f"stage {stage} M=S={m:,} {c_in}->{c_out}",
                backend=backend, device=device)


@functools.lru_cache(maxsize=1)
def _pool_neighbors() -> torch.Tensor:
    """(M1, 38) int64: each stage-1 point's stage-0 neighbours within r_0, closest first, padded with S0."""
    fine, coarse = _stage_points()[:2]
    try:
        from scipy.spatial import cKDTree  # noqa: PLC0415
    except ImportError:  # Warp's grid search (serial on the CPU, under a second here)
        return ops.radius_search(coarse, fine, torch.tensor([coarse.shape[0]]), torch.tensor([fine.shape[0]]),
                                 2.5 * VOXEL, LIMITS[0], backend="warp")
    _, idx = cKDTree(fine.double().numpy()).query(coarse.double().numpy(), k=LIMITS[0],
                                                  distance_upper_bound=2.5 * VOXEL)
    return torch.from_numpy(idx).to(torch.int64)  # missing neighbours come back as index S0


@pytest.mark.parametrize("device,backend", [
    pytest.param(d, b, id=f"{d}-{b}")
    for d in DEVICES for b in ("torch", "warp") + (("warp-kernels",) if d == "cpu" else ())
])
def test_max_pool(benchmark, device, backend):
    idx = _pool_neighbors().to(device)
    s, (m, h), c = _stage_points()[0].shape[0], idx.shape, 64
    g = torch.Generator().manual_seed(2)
    feats = (torch.randn((s, c), generator=g) - 0.2).to(device).requires_grad_(True)
    grad = torch.randn((m, c), generator=g).to(device)
    impl = "torch" if backend == "torch" else "warp"

    def call():
        return torch.autograd.grad(ops.max_pool(feats, idx, backend=impl), feats, grad)

    with switches("miretr_fast.bindings.max_pool", {"KERNELS": True} if backend == "warp-kernels" else {}):
        measure(benchmark, call, op="max_pool fwd+bwd", case=f"stage 1 strided S={s:,} M={m:,} H={h} C={c}",
                backend=backend, device=device, device_time=True)
