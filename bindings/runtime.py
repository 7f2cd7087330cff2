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
* :func:`placeholder` is the one cached stand-in tensor for absent optional kernel arguments.
* :func:`precompile` builds every kernel module for a device ahead of time (``miretr-fast info --warmup``).
"""
from __future__ import annotations

import contextlib
import ctypes
import importlib
import os
import pkgutil
from typing import Iterator, Sequence

import torch
import warp as wp

from miretr_fast.ops._dispatch import BackendError

_initialized = False
_cpu_ok = False  # Warp can compile and run CPU kernels (its bundled clang is present); set by ensure_init
_array_t = wp.types.array_t if hasattr(wp.types, 'array_t') else wp._src.types.array_t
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
    global _initialized, _cpu_ok
    if _initialized:
        return
    if not os.environ.get("MIRETR_FAST_VERBOSE"):
        wp.config.log_level = wp.LOG_WARNING  # no init banner or per-module load lines
    cache = os.environ.get("MIRETR_FAST_KERNEL_CACHE")
    if cache:
        wp.config.kernel_cache_dir = cache
    wp.init()
    _cpu_ok = bool(wp.is_cpu_available())
    _initialized = True


def kernel_cache_dir() -> str:
    ensure_init()
    return str(wp.config.kernel_cache_dir)


_cuda_ok = False  # set once Warp has reported a CUDA device (it does not go away within a process)


def cuda_available() -> bool:
    """True when Warp can run on CUDA here (driver and a device present)."""
    global _cuda_ok
    ensure_init()
    _cuda_ok = _cuda_ok or wp.is_cuda_available()
    return _cuda_ok


def check_device(device: torch.device) -> None:
    if device.type == "cpu" and _cpu_ok:
        return
    ensure_init()
    if device.type == "cpu":
        if not _cpu_ok:
            raise BackendError("backend 'warp' cannot run on the CPU here: this Warp install has no CPU compiler "
                               "(warp-clang); use backend 'torch' for CPU tensors")
        return
    if device.type == "cuda":
        if not _cuda_ok and not cuda_available():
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


_raw_stream = getattr(torch._C, "_cuda_getCurrentRawStream", None)


def stream_key(device: torch.device) -> tuple:
    """A cheap hashable identity of torch's current stream on ``device`` ((index, raw handle) on CUDA; the CPU
    has one): what Warp streams and buffers reused between calls are keyed by, so work on other streams never
    shares them (building a torch Stream object per launch costs several microseconds of host time)."""
    if device.type != "cuda":
        return ("cpu",)
    index = device.index if device.index is not None else torch.cuda.current_device()
    if _raw_stream is not None:
        return (index, _raw_stream(index))
    return (index, torch.cuda.current_stream(index).cuda_stream)


def _stream_for(device: torch.device) -> wp.Stream | None:
    """The Warp stream wrapping torch's current stream of ``device`` (cached by :func:`stream_key`)."""
    if device.type != "cuda":
        return None
    key = stream_key(device)
    stream = _streams.get(key)
    if stream is None:
        stream = _streams[key] = wp.stream_from_torch(torch.cuda.current_stream(key[0]))
    return stream


def prepare_stream(device: torch.device, stream: torch.cuda.Stream) -> None:
    """Make (and cache) the Warp wrapper of torch stream ``stream`` now, before a CUDA graph is recorded on it:
    made at the first launch otherwise, it registers the stream with Warp's runtime, not something to do inside
    a capture."""
    with torch.cuda.stream(stream):
        _stream_for(device)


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


_placeholders: dict[tuple, torch.Tensor] = {}


def placeholder(device: torch.device, dtype: torch.dtype, shape: tuple[int, ...] = (1,)) -> torch.Tensor:
    """A zero tensor of ``shape`` standing in for an absent optional kernel argument (a flag argument switches
    its use off, so no kernel reads or writes it): made once per (device, dtype, shape), not allocated every
    call, and outside inference mode so that it can meet autograd later."""
    key = (device, dtype, shape)
    t = _placeholders.get(key)
    if t is None:
        with torch.inference_mode(False):
            t = _placeholders[key] = torch.zeros(shape, dtype=dtype, device=device)
    return t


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
_cmd_dims: dict[tuple, object] = {}  # the launch size each recorded launch currently holds
# Warp scalar instances (wp.float64(x), wp.int64(n), ...): their .value re-initialises the recorded ctypes
# parameter in place, skipping set_param_at_index's per-call type resolution (measured ~8 us per scalar)
_WARP_SCALARS = frozenset((wp.int8, wp.uint8, wp.int16, wp.uint16, wp.int32, wp.uint32, wp.int64, wp.uint64,
                           wp.float32, wp.float64))
# Launch replay (default on; MIRETR_FAST_LAUNCH_CACHE=0 turns it off): each kernel overload's launch is
# recorded once per (device, block size) as a Warp Launch object and later calls only swap the launch size and
# the packed parameters, skipping wp.launch's per-call overload, module and argument checks. Tensors become
# array descriptors built directly from data_ptr / shape / strides (no wp.array objects).
_LAUNCH_CACHE = os.environ.get("MIRETR_FAST_LAUNCH_CACHE", "1") != "0"
_dtype_info: dict[object, tuple[int, int, tuple]] = {}


def _info(dtype) -> tuple[int, int, tuple]:
    """(scalar byte size, number of trailing tensor dims the Warp dtype consumes, their sizes)."""
    info = _dtype_info.get(dtype)
    if info is None:
        inner = tuple(getattr(dtype, "_shape_", ()))
        info = (ctypes.sizeof(dtype._type_), len(inner), inner)
        _dtype_info[dtype] = info
    return info


_descriptors: dict[tuple, object] = {}


def descriptor(t: torch.Tensor, dtype) -> tuple:
    """(zero-copy Warp array descriptor, its address) of ``t`` viewed as ``dtype`` (a scalar or vector/matrix
    Warp type whose trailing dims must match ``t``'s trailing, contiguous dims).

    Memoised by (address, shape, strides, dtype): torch's caching allocator hands the same addresses back call
    after call, and a descriptor is a pure function of that key (it owns no memory)."""
    key = (t.data_ptr(), t.shape, t.stride(), dtype)
    entry = _descriptors.get(key)
    if entry is not None:
        return entry
    shape, strides = key[1], key[2]
    size, ninner, inner = _info(dtype)
    if ninner:
        if tuple(shape[-ninner:]) != inner:
            raise ValueError(f"tensor of shape {tuple(shape)} cannot be viewed as {dtype.__name__} arrays")
        shape, strides = shape[:-ninner] or (1,), strides[:-ninner] or (1,)
    d = _array_t()
    d.data = key[0]
    d.ndim = len(shape)
    for i, (n, st) in enumerate(zip(shape, strides)):
        d.shape[i] = n
        d.strides[i] = st * size
    if len(_descriptors) > 8192:
        _descriptors.clear()
    entry = (d, ctypes.addressof(d))
    _descriptors[key] = entry
    return entry


def _signature_of(x):
    """Overload-relevant type of a non-tensor argument: Warp arrays by dtype and dims, scalars by type."""
    if isinstance(x, wp.array):
        return (wp.array, x.dtype, x.ndim)
    return type(x)


def _resolve(kernel, sig: tuple, staged: list, inputs: Sequence):
    """The concrete overload of ``kernel`` for the argument signature ``sig`` (cached)."""
    target = _overloads.get(sig)
    if target is None:
        target = kernel
        if kernel.is_generic:  # resolve once with full array objects
            full = [wp.from_torch(s[0], dtype=s[1], requires_grad=False) if s is not None else x
                    for s, x in zip(staged, inputs)]
            target = kernel._add_normalized_overload(kernel.infer_argument_types(full))
        _overloads[sig] = target
    return target


_devices: dict[torch.device, wp.Device] = {}


def _warp_device_cached(device: torch.device) -> wp.Device:
    wdevice = _devices.get(device)
    if wdevice is None:
        wdevice = warp_device(device)
        if device.type != "cuda" or device.index is not None:  # "cuda" alone follows the current device
            _devices[device] = wdevice
    return wdevice


def _pack_one(x, generic: bool, sig: list | None, staged: list):
    """One kernel argument as passed to a recorded launch: a (descriptor, address) pair for tensors (made
    contiguous first: the copy goes into ``staged``, which the caller keeps until the launch is issued, as
    the descriptor does not own it), the value itself otherwise; records the overload signature of generic
    kernels (``sig``)."""
    tx = type(x)
    if tx is Typed:
        t, dt = x.tensor, x.dtype
    elif tx is torch.Tensor or isinstance(x, torch.Tensor):
        t, dt = x, _WP_DTYPES[x.dtype]
    else:
        if generic:
            sig.append(_signature_of(x))
            staged.append(None)
        return x
    if not t.is_contiguous():
        t = t.contiguous()
        if not generic:
            staged.append((t, dt))
    if generic:
        sig.append((dt, t.dim()))
        staged.append((t, dt))
    return descriptor(t, dt)


def _pack(kernel, inputs: Sequence) -> tuple:
    """(the overload of ``kernel`` for these arguments, their packed values (see :func:`_pack_one`), the
    tensors to keep alive until the launch is issued)."""
    generic = kernel.is_generic
    sig = [kernel] if generic else None
    staged: list = []
    packed = [_pack_one(x, generic, sig, staged) for x in inputs]
    if generic:
        kernel = _resolve(kernel, tuple(sig), staged, inputs)
    return kernel, packed, staged


def _set_param(cmd, i: int, value) -> None:
    """Parameter ``i`` (0-based kernel argument) of a recorded launch from a packed value: what
    Launch.set_param_at_index_from_ctype does, inlined (the per-call cost is host time here)."""
    params, addrs = cmd.params, cmd.params_addr
    tv = type(value)
    if tv is tuple:
        params[i + 1] = value[0]
        if addrs:
            addrs[i + 1] = value[1]
    elif tv is int or tv is float or tv is bool:
        params[i + 1].__init__(value)  # the recorded ctypes scalar, in place (its address is kept)
    elif tv in _WARP_SCALARS:
        params[i + 1].__init__(value.value)
    else:
        cmd.set_param_at_index(i, value)


def _record(kernel, dim, packed: list, wdevice, stream, block_dim: int):
    values = [v[0] if type(v) is tuple else v for v in packed]
    cmd = wp.launch(kernel, dim=dim, inputs=values, device=wdevice, stream=stream, block_dim=block_dim,
                    record_cmd=True)
    cmd.fwd_args = None  # keep no references to this call's arguments
    return cmd


def launch(kernel, dim: int | Sequence[int], inputs: Sequence, device: torch.device, block_dim: int = 256) -> None:
    """Launch ``kernel`` over ``dim`` threads on ``device``, on torch's current CUDA stream.

    ``inputs`` may hold torch tensors (viewed with their scalar dtype), :class:`Typed` tensors (viewed as
    vectors etc.), ``wp.array`` objects and plain scalars. Tensors are passed as zero-copy array descriptors
    (non-contiguous ones are copied first); a generic kernel's overload is resolved once per signature; with
    launch replay (the default) the recorded launch of that overload is reused.
    """
    if (isinstance(dim, int) and dim == 0) or (not isinstance(dim, int) and 0 in tuple(dim)):
        return
    kernel, packed, _keep = _pack(kernel, inputs)  # _keep: contiguous copies, alive until the launch
    stream = _stream_for(device)
    wdevice = _warp_device_cached(device)
    if not _LAUNCH_CACHE:
        values = [v[0] if type(v) is tuple else v for v in packed]
        wp.launch(kernel, dim=dim, inputs=values, device=wdevice, stream=stream, block_dim=block_dim)
        return
    key = (kernel, wdevice.alias, block_dim)
    cmd = _launches.get(key)
    if cmd is not None and kernel.module.execs.get((wdevice.context, cmd.block_dim)) is not cmd.module_exec:
        cmd = None  # the module was rebuilt (e.g. a new overload was added): record again
    if cmd is None:
        cmd = _launches[key] = _record(kernel, dim, packed, wdevice, stream, block_dim)
        _cmd_dims[key] = dim
    else:
        if _cmd_dims.get(key) != dim:  # set_dim rebuilds and re-validates the launch bounds: only on change
            cmd.set_dim(dim)
            _cmd_dims[key] = dim
        for i, value in enumerate(packed):
            _set_param(cmd, i, value)
    cmd.launch(stream=stream)


def _needs_copy(x) -> bool:
    """Whether :func:`_pack_one` packs a contiguous copy of argument ``x`` (a non-contiguous tensor)."""
    t = x.tensor if type(x) is Typed else x
    return isinstance(t, torch.Tensor) and not t.is_contiguous()


class PreparedLaunch:
    """A launch of one kernel, mostly with the same buffers call after call (a kept workspace's): it owns its
    recorded Warp launch, re-packs only the arguments at the ``varying`` positions (and any other argument
    that is not the very object it was recorded with) and launches. :func:`launch` packs every argument
    every call (a descriptor lookup per tensor, ~1.5 us each on the 2-core dev VM): for a 10-argument kernel
    most of its host time. The launch holds the recorded objects (not the varying ones), so their memory
    stays valid while it lives."""

    __slots__ = ("kernel", "device", "block_dim", "varying", "fixed", "cmd", "exec_key", "module_exec", "dim")

    def __init__(self, kernel, device: torch.device, varying: Sequence[int] = (), block_dim: int = 256):
        self.kernel, self.device, self.block_dim = kernel, device, block_dim
        self.varying = frozenset(varying)
        self.fixed: list = []
        self.cmd = None
        self.exec_key = self.module_exec = self.dim = None

    def __call__(self, dim: int, inputs: Sequence) -> None:
        if dim == 0:
            return
        cmd, device = self.cmd, self.device
        stream = _stream_for(device)
        if cmd is None or cmd.kernel.module.execs.get(self.exec_key) is not self.module_exec:
            kernel, packed, _keep = _pack(self.kernel, inputs)
            wdevice = _warp_device_cached(device)
            if not _LAUNCH_CACHE:
                wp.launch(kernel, dim=dim, inputs=[v[0] if type(v) is tuple else v for v in packed],
                          device=wdevice, stream=stream, block_dim=self.block_dim)
                return
            cmd = self.cmd = _record(kernel, dim, packed, wdevice, stream, self.block_dim)
            self.exec_key, self.module_exec, self.dim = (wdevice.context, cmd.block_dim), cmd.module_exec, dim
            # a fixed argument that had to be copied (not contiguous) is re-packed every call: the recorded
            # descriptor points into a copy that dies with this call
            self.fixed = [None if i in self.varying or _needs_copy(x) else x for i, x in enumerate(inputs)]
            cmd.launch(stream=stream)
            return
        if dim != self.dim:
            cmd.set_dim(dim)
            self.dim = dim
        fixed, varying = self.fixed, self.varying
        keep: list = []  # contiguous copies, alive until the launch is issued
        for i, x in enumerate(inputs):
            if i in varying:
                _set_param(cmd, i, _pack_one(x, False, None, keep))
            elif x is not fixed[i]:  # not the recorded object: pack it (and keep it, it is the new fixed one)
                copies = len(keep)
                _set_param(cmd, i, _pack_one(x, False, None, keep))
                fixed[i] = x if len(keep) == copies else None  # a copy: re-packed next call too
        cmd.launch(stream=stream)


def vec3_dtype(dtype: torch.dtype):
    """The Warp 3-vector type matching a torch float dtype."""
    return wp.vec3d if dtype == torch.float64 else wp.vec3f


def scalar(x: float, dtype: torch.dtype):
    """Kernel argument: the Python number x as the Warp scalar of a torch float dtype."""
    return wp.float64(x) if dtype == torch.float64 else wp.float32(x)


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
