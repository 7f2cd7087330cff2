"""kpconv: torch reference vs Warp, forward and forward+backward, at the backbone stage shapes of a ~30k-point
scene (see :mod:`miretr_fast.quickbench.kpconv`), CPU and CUDA, with peak memory.

Stages 0-1 (~31k and ~8k queries) run on CUDA only; CPU keeps stages 2-3 so the CPU run stays near a minute.
"""
import pytest

from bench.harness import DEVICES, measure
from miretr_fast.quickbench.kpconv import STAGE_CASES, _stage_points, make_call


def _params():
    out = []
    for name, stage, c_in, c_out in STAGE_CASES:
        for device in DEVICES:
            if device == "cpu" and stage < 2:
                continue
            out.append(pytest.param(stage, c_in, c_out, device, id=f"{name.replace(' ', '-')}-{c_in}-{device}"))
    return out


@pytest.mark.parametrize("mode", ["fwd", "fwd+bwd"])
@pytest.mark.parametrize("backend", ["torch", "warp"])
@pytest.mark.parametrize("stage,c_in,c_out,device", _params())
def test_kpconv(benchmark, stage, c_in, c_out, device, backend, mode):
    fn = make_call(stage, c_in, c_out, device, backend, backward=mode == "fwd+bwd")
    m = _stage_points()[stage].shape[0]
    measure(benchmark, fn, op=f"kpconv {mode}", case=f"stage {stage} M=S={m:,} {c_in}->{c_out}",
            backend=backend, device=device)
