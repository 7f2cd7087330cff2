"""Scene generation speed (one scene per call = scenes/s is 1 / time), CPU and CUDA ray casting."""
import itertools

import pytest

from bench.harness import DEVICES, measure
from miretr_fast.data.dataset import make_scene

_seeds = itertools.count()


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("protocol", ["bin", "complete"])
def test_make_scene(benchmark, protocol, device):
    if protocol == "complete" and device != "cpu":
        pytest.skip("the complete protocol does not use the device")
    measure(benchmark, lambda: make_scene(protocol, "train", next(_seeds), device=device),
            op="make_scene", case=protocol, backend="warp", device=device, rounds=5)
