"""miretr-fast: GPU-optional kernels for multi-instance point cloud registration (MIRETR).

Quick start::

    import torch, miretr_fast
    from miretr_fast import ops
    pts, lens = ops.grid_subsample(torch.rand(1000, 3), torch.tensor([600, 400]), 0.1)
    with miretr_fast.use_backend("torch"):
        ...
"""
from .ops import BACKENDS, BackendError, get_backend, set_backend, use_backend

__version__ = "0.1.0"

__all__ = ["BACKENDS", "BackendError", "get_backend", "set_backend", "use_backend", "__version__"]
