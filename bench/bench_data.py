"""Scene generation speed (one scene per call = scenes/s is 1 / time), CPU and CUDA.

Bin scenes ray-cast their depth image on the device (the pile is built on the host either way). Complete
scenes never use the device: on a CUDA run they are still measured, as the case "complete (host only)", so
the report shows what a data loader on that machine pays for them."""
import itertools

import pytest

from bench.harness import DEVICES, measure
from miretr_fast.data.dataset import make_scene

_seeds = itertools.count()


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("protocol", ["bin", "complete"])
def test_make_scene(benchmark, protocol, device):
    case = protocol if protocol == "bin" or device == "cpu" else f"{protocol} (host only)"
    measure(benchmark, lambda: make_scene(protocol, "train", next(_seeds), device=device),
            op="make_scene", case=case, backend="warp", device=device, rounds=5)
