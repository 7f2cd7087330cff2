import pytest
import torch

import miretr_fast
from miretr_fast import ops


def test_default_is_warp_and_set_backend_roundtrip():
    old = miretr_fast.get_backend()
    try:
        miretr_fast.set_backend("torch")
        assert miretr_fast.get_backend() == "torch"
        miretr_fast.set_backend("warp")
        assert miretr_fast.get_backend() == "warp"
    finally:
        miretr_fast.set_backend(old)


def test_use_backend_nests_and_restores():
    old = miretr_fast.get_backend()
    with miretr_fast.use_backend("torch"):
        assert miretr_fast.get_backend() == "torch"
        with miretr_fast.use_backend("warp"):
            assert miretr_fast.get_backend() == "warp"
        assert miretr_fast.get_backend() == "torch"
    assert miretr_fast.get_backend() == old


def test_use_backend_restores_after_exception():
    old = miretr_fast.get_backend()
    with pytest.raises(RuntimeError):
        with miretr_fast.use_backend("torch"):
            raise RuntimeError("boom")
    assert miretr_fast.get_backend() == old


@pytest.mark.parametrize("bad", ["numpy", "", None, 3, "Warp"])
def test_unknown_backend_names_raise_value_error(bad):
    if bad is not None:
        with pytest.raises(ValueError, match="backend"):
            miretr_fast.set_backend(bad)
        with pytest.raises(ValueError, match="backend"):
            with miretr_fast.use_backend(bad):
                pass
    if bad is not None:
        with pytest.raises(ValueError, match="backend"):
            ops.grid_subsample(torch.rand(4, 3), torch.tensor([4]), 0.1, backend=bad)


def test_backend_error_is_a_value_error():
    assert issubclass(ops.BackendError, ValueError)


def test_warp_on_unsupported_device_is_a_clear_error():
    pts = torch.rand(4, 3, device="meta")
    with pytest.raises(ValueError, match="device"):
        ops.grid_subsample(pts, torch.tensor([4]), 0.1, backend="warp")


def test_per_call_backend_overrides_default():
    pts = torch.rand(50, 3)
    lengths = torch.tensor([50])
    with miretr_fast.use_backend("warp"):
        a = ops.grid_subsample(pts, lengths, 0.3, backend="torch")
    b = ops.grid_subsample(pts, lengths, 0.3, backend="warp")
    assert torch.equal(a[1], b[1])


def test_no_top_level_kernels_or_bindings_module(tmp_path):
    """Installed, the layers live inside the package: outside the repository no top-level module exists."""
    import subprocess
    import sys

    code = (
        "import importlib.util, miretr_fast.kernels, miretr_fast.bindings;"
        "print(miretr_fast.kernels.__name__, miretr_fast.bindings.__name__,"
        " importlib.util.find_spec('kernels'), importlib.util.find_spec('bindings'))"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["miretr_fast.kernels", "miretr_fast.bindings", "None", "None"]


def test_backend_available_reports_devices():
    assert ops.backend_available("torch", "cpu") and ops.backend_available("warp", "cpu")
    assert not ops.backend_available("warp", "meta")
    with pytest.raises(ValueError, match="backend"):
        ops.backend_available("numpy", "cpu")


def test_warp_without_a_cpu_compiler_refuses_cpu_tensors(monkeypatch):
    """A Warp install without its CPU compiler (warp-clang, as on a machine packed for CUDA only) must give a clear
    BackendError for CPU tensors instead of a kernel build failure, and report the CPU as unavailable."""
    from miretr_fast.bindings import runtime

    runtime.ensure_init()
    monkeypatch.setattr(runtime, "_cpu_ok", False)
    assert not ops.backend_available("warp", "cpu")
    assert ops.backend_available("torch", "cpu")
    points = torch.rand(20, 3)
    with pytest.raises(ops.BackendError, match="no CPU compiler"):
        ops.knn(points, points, 2, backend="warp")
    monkeypatch.setattr(runtime, "_cpu_ok", True)
    assert ops.backend_available("warp", "cpu")
