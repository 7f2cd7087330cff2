"""Warp runtime plumbing, in one place.

* :func:`ensure_init` initialises Warp lazily and quietly, and points its kernel cache at
  ``$MIRETR_FAST_KERNEL_CACHE`` when set (otherwise Warp's default, ``~/.cache/warp/<version>``, or
  ``$WARP_CACHE_PATH``).
* :func:`warp_device` maps a torch device to a Warp device; :func:`check_device` raises a clear error for
  devices Warp cannot use.
* :func:`launch` launches a kernel on torch's *current* CUDA stream, so Warp work is ordered with the torch
  work around it without synchronisation; :func:`torch_stream` scopes Warp utilities (sorts, scans) likewise.
* :func:`wp_array` is a zero-copy view of a torch tensor (``wp.from_torch``); all memory the bindings use
  is allocated by torch, so torch's caching allocator reuses it and ``torch.cuda.max_memory_allocated``
  accounts for it.
* :func:`precompile` builds every kernel module for a device ahead of time (``miretr-fast info --warmup``).
"""
from __future__ import annotations

import contextlib
import importlib
import os
import pkgutil
from typing import Iterator, Sequence

import torch
import warp as wp

from miretr_fast.ops._dispatch import BackendError

_initialized = False
_streams: dict[tuple[int, int], wp.Stream] = {}

_WP_DTYPES = {
    torch.float32: wp.float32,
    torch.float64: wp.float64,
    torch.int32: wp.int32,
    torch.int64: wp.int64,
    torch.bool: wp.bool,
    torch.uint8: wp.uint8,
}


def ensure_init() -> None:
    """Initialise Warp once, quietly, with the project's kernel cache location."""
    global _initialized
    if _initialized:
        return
    if not os.environ.get("MIRETR_FAST_VERBOSE"):
        wp.config.log_level = wp.LOG_WARNING  # no init banner or per-module load lines
    cache = os.environ.get("MIRETR_FAST_KERNEL_CACHE")
    if cache:
        wp.config.kernel_cache_dir = cache
    wp.init()
    _initialized = True


def kernel_cache_dir() -> str:
    ensure_init()
    return str(wp.config.kernel_cache_dir)


def cuda_available() -> bool:
    """True when Warp can run on CUDA here (driver and a device present)."""
    ensure_init()
    return wp.is_cuda_available()


def check_device(device: torch.device) -> None:
    ensure_init()
    if device.type == "cpu":
        return
    if device.type == "cuda":
        if not cuda_available():
            raise BackendError(f"backend 'warp' cannot run on {device}: Warp sees no CUDA device here")
        return
    raise BackendError(f"backend 'warp' cannot run on device {device}; it supports cpu and cuda")


def warp_device(device: torch.device) -> wp.Device:
    ensure_init()
    if device.type == "cuda":
        index = device.index if device.index is not None else torch.cuda.current_device()
        return wp.get_device(f"cuda:{index}")
    if device.type == "cpu":
        return wp.get_device("cpu")
    raise BackendError(f"backend 'warp' cannot run on device {device}")


def _stream_for(device: torch.device) -> wp.Stream | None:
    if device.type != "cuda":
        return None
    ts = torch.cuda.current_stream(device)
    key = (ts.device.index, ts.cuda_stream)
    stream = _streams.get(key)
    if stream is None:
        stream = wp.stream_from_torch(ts)
        _streams[key] = stream
    return stream


@contextlib.contextmanager
def torch_stream(device: torch.device) -> Iterator[None]:
    """Run the Warp calls inside on torch's current stream of ``device`` (no-op on CPU)."""
    stream = _stream_for(device)
    if stream is None:
        yield
    else:
        with wp.ScopedStream(stream, sync_enter=False, sync_exit=False):
            yield


def wp_array(t: torch.Tensor, dtype=None) -> wp.array:
    """Zero-copy Warp view of ``t`` (made contiguous first). ``dtype`` may be a Warp vector type, e.g.
    ``wp.vec3d`` for an (N, 3) float64 tensor."""
    if not t.is_contiguous():
        t = t.contiguous()
    if dtype is None:
        dtype = _WP_DTYPES[t.dtype]
    return wp.from_torch(t, dtype=dtype, requires_grad=False)


class Typed:
    """A torch tensor to be passed to a kernel as a Warp array of ``dtype`` (e.g. ``wp.vec3f`` for (N, 3))."""

    __slots__ = ("tensor", "dtype")

    def __init__(self, tensor: torch.Tensor, dtype):
        self.tensor = tensor
        self.dtype = dtype


def typed(tensor: torch.Tensor, dtype) -> Typed:
    return Typed(tensor, dtype)


_overloads: dict[tuple, object] = {}
_launches: dict[tuple, object] = {}
# MIRETR_FAST_LAUNCH_CACHE=1 records each launch once and replays it (Warp's Launch objects), which cuts
# wp.launch's per-call checks. Opt-in until it has run on CUDA: the CUDA runs so far used plain wp.launch, and
# a replayed launch keeps its last arguments' packed descriptors (not the tensors) between calls.
_LAUNCH_CACHE = os.environ.get("MIRETR_FAST_LAUNCH_CACHE", "0") == "1"


def _as_typed(x) -> Typed | None:
    if isinstance(x, Typed):
        return x if x.tensor.is_contiguous() else Typed(x.tensor.contiguous(), x.dtype)
    if isinstance(x, torch.Tensor):
        return Typed(x if x.is_contiguous() else x.contiguous(), _WP_DTYPES[x.dtype])
    return None


def _signature_of(x):
    """Overload-relevant type of a non-tensor argument: Warp arrays by dtype and dims, scalars by type."""
    if isinstance(x, wp.array):
        return (wp.array, x.dtype, x.ndim)
    return type(x)


def launch(kernel, dim: int | Sequence[int], inputs: Sequence, device: torch.device, block_dim: int = 256) -> None:
    """Launch ``kernel`` over ``dim`` threads on ``device``, on torch's current CUDA stream.

    ``inputs`` may hold torch tensors (viewed with their scalar dtype), :class:`Typed` tensors (viewed as
    vectors etc.), ``wp.array`` objects and plain scalars. Tensors are passed as zero-copy array
    descriptors (``return_ctype``), several times cheaper to make than ``wp.array`` objects; a generic
    kernel's overload is resolved once per signature and cached.
    """
    if (isinstance(dim, int) and dim == 0) or (not isinstance(dim, int) and 0 in tuple(dim)):
        return
    staged = [_as_typed(x) for x in inputs]
    if any(s is not None for s in staged):
        sig = (kernel,) + tuple(
            (s.dtype, s.tensor.dim()) if s is not None else _signature_of(x) for s, x in zip(staged, inputs)
        )
        target = _overloads.get(sig)
        if target is None:
            target = kernel
            if kernel.is_generic:  # resolve once with full array objects, then cache the overload
                full = [wp.from_torch(s.tensor, dtype=s.dtype, requires_grad=False) if s is not None else x
                        for s, x in zip(staged, inputs)]
                target = kernel._add_normalized_overload(kernel.infer_argument_types(full))
            _overloads[sig] = target
        kernel = target
        inputs = [wp.from_torch(s.tensor, dtype=s.dtype, requires_grad=False, return_ctype=True) if s is not None
                  else x for s, x in zip(staged, inputs)]
    elif kernel.is_generic:
        kernel = kernel._add_normalized_overload(kernel.infer_argument_types(list(inputs)))
    stream = _stream_for(device)
    wdevice = warp_device(device)
    if not _LAUNCH_CACHE:
        wp.launch(kernel, dim=dim, inputs=list(inputs), device=wdevice, stream=stream, block_dim=block_dim)
        return
    key = (kernel, wdevice.alias, block_dim)
    cmd = _launches.get(key)
    if cmd is not None and kernel.module.execs.get((wdevice.context, cmd.block_dim)) is not cmd.module_exec:
        cmd = None  # the module was rebuilt (e.g. a new overload was added): record again
    if cmd is None:
        # Record the launch once per (kernel overload, device, block size); later calls only swap dims and
        # parameters, skipping wp.launch's per-call overload, module and argument-count checks.
        cmd = wp.launch(kernel, dim=dim, inputs=list(inputs), device=wdevice, stream=stream, block_dim=block_dim,
                        record_cmd=True)
        cmd.fwd_args = None  # keep no references to this call's arrays
        _launches[key] = cmd
    else:
        cmd.set_dim(dim)
        for i, value in enumerate(inputs):
            cmd.set_param_at_index(i, value)
    cmd.launch(stream=stream)


def vec3_dtype(dtype: torch.dtype):
    """The Warp 3-vector type matching a torch float dtype."""
    return wp.vec3d if dtype == torch.float64 else wp.vec3f


def kernel_modules() -> list[str]:
    """Names of all kernel modules (every module of :mod:`miretr_fast.kernels`)."""
    import miretr_fast.kernels as pkg  # noqa: PLC0415

    return sorted(
        f"{pkg.__name__}.{m.name}" for m in pkgutil.walk_packages(pkg.__path__) if not m.name.startswith("_")
    )


def precompile(device: str = "cpu") -> list[str]:
    """Compile (or load from the cache) every kernel module for ``device``; returns the module names."""
    ensure_init()
    names = kernel_modules()
    for name in names:
        module = importlib.import_module(name)
        wp.load_module(module=module, device=device)
    return names
