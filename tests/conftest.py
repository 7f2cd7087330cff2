"""Shared fixtures and markers.

* ``@pytest.mark.cuda``: the test needs CUDA (torch and Warp); it skips here and runs on the GPU machine.
* ``devices`` / ``backends``: parametrisation helpers for parity tests.
"""
from __future__ import annotations

import pytest
import torch


def _warp_cuda() -> bool:
    if not torch.cuda.is_available():
        return False
    try:
        from miretr_fast.bindings import runtime

        return runtime.cuda_available()
    except Exception:  # noqa: BLE001 - no Warp CUDA = skip, the reason is in the skip message
        return False


HAS_CUDA = _warp_cuda()


def pytest_collection_modifyitems(config, items):
    if HAS_CUDA:
        return
    skip = pytest.mark.skip(reason="needs CUDA (torch + Warp); run on the GPU machine")
    for item in items:
        if "cuda" in item.keywords:
            item.add_marker(skip)


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)
