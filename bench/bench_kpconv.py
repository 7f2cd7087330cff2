"""kpconv: torch reference vs Warp, forward and forward+backward, at the backbone stage shapes of a ~30k-point
scene (see :mod:`miretr_fast.quickbench.kpconv`), CPU and CUDA, with peak memory.

``warp`` is the warp backend as shipped: on CUDA its kernels, on the CPU the chunked BLAS form of
``bindings.kpconv_blas``, beside ``warp-kernels`` (the Warp kernels on the CPU, ``bindings.kpconv.CPU_BLAS =
False``).
"""
import pytest

from bench.harness import DEVICES, measure, warp_kernels_on_cpu
from miretr_fast.quickbench.kpconv import STAGE_CASES, _stage_points, make_call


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
