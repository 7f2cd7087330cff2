"""Backend selection: which implementation of an op runs.

Two backends share one signature per op:

* ``"torch"``: :mod:`miretr_fast.reference`, pure torch, the oracle for parity and the speed baseline;
* ``"warp"``: :mod:`miretr_fast.bindings`, torch autograd functions around the Warp kernels.

The default comes from, in order: the innermost :func:`use_backend` block, :func:`set_backend`, the
environment variable ``MIRETR_FAST_BACKEND``, and finally ``"warp"``. A per-call ``backend=`` wins over all.
"""
from __future__ import annotations

import contextlib
import contextvars
import importlib
import os
from typing import Callable, Iterator

import torch

BACKENDS = ("torch", "warp")
_PACKAGES = {"torch": "miretr_fast.reference", "warp": "miretr_fast.bindings"}
# Devices each backend can run on (torch device types).
_DEVICE_TYPES = {"torch": None, "warp": ("cpu", "cuda")}


class BackendError(ValueError):
    """A backend name is unknown, or the backend cannot run on the tensor's device."""


def _check_name(name: object) -> str:
    if not isinstance(name, str) or name not in BACKENDS:
        raise BackendError(f"backend must be one of {BACKENDS}, got {name!r}")
    return name


_default = _check_name(os.environ.get("MIRETR_FAST_BACKEND", "warp"))
_scoped: contextvars.ContextVar[str | None] = contextvars.ContextVar("miretr_fast_backend", default=None)


def set_backend(name: str) -> None:
    """Set the process-wide default backend (``"torch"`` or ``"warp"``)."""
    global _default
    _default = _check_name(name)


def get_backend() -> str:
    """The backend an op called with ``backend=None`` uses here and now."""
    scoped = _scoped.get()
    return scoped if scoped is not None else _default


@contextlib.contextmanager
def use_backend(name: str) -> Iterator[str]:
    """Context manager: ops inside the block default to backend ``name`` (thread- and task-local)."""
    token = _scoped.set(_check_name(name))
    try:
        yield name
    finally:
        _scoped.reset(token)


def resolve_backend(backend: str | None, device: torch.device) -> str:
    """The backend to run for a call with ``backend`` on tensors living on ``device``."""
    name = get_backend() if backend is None else _check_name(backend)
    allowed = _DEVICE_TYPES[name]
    if allowed is not None and device.type not in allowed:
        raise BackendError(f"backend {name!r} cannot run on device {device}; it supports {allowed}")
    if name == "warp":
        from miretr_fast.bindings import runtime  # noqa: PLC0415  (imports warp lazily)

        runtime.check_device(device)
    return name


def prepare_graph_capture(device: torch.device) -> None:
    """Get the backends ready for a CUDA graph recorded by ``torch.cuda.graph`` on ``device`` (on its default
    capture stream, made here if torch has not yet): the warp backend makes its wrapper of that stream now,
    outside the capture (see ``bindings.runtime.prepare_stream``). A no-op where Warp cannot run."""
    graph = torch.cuda.graphs.graph
    if graph.default_capture_stream is None:  # torch creates it lazily, at the first capture
        graph.default_capture_stream = torch.cuda.Stream(device)
    if backend_available("warp", device):
        implementation("warp", "runtime", "prepare_stream")(device, graph.default_capture_stream)


_implementations: dict[tuple[str, str, str], Callable] = {}


def implementation(backend: str, module: str, function: str) -> Callable:
    """The function ``function`` of backend package submodule ``module`` (e.g. ``"grid_subsample"``),
    looked up once (ops dispatch on every call; the import machinery costs microseconds each time)."""
    key = (backend, module, function)
    impl = _implementations.get(key)
    if impl is None:
        impl = getattr(importlib.import_module(f"{_PACKAGES[backend]}.{module}"), function)
        _implementations[key] = impl
    return impl


def dispatch(backend: str | None, device: torch.device, module: str, function: str) -> Callable:
    """Resolve the backend for ``device`` and return its implementation of ``module.function``.

    While ``torch.compile`` traces, the checks and the import run once at trace time (:func:`_traced_resolve`:
    dynamo can trace neither the import machinery nor Warp's device check), and the implementation's
    ``traceable`` variant, where it has one, is returned. The default backend is read from a ``ContextVar``,
    which dynamo cannot trace (a graph break): pass ``backend`` by name there; dynamo specialises the graph on
    it.
    """
    if torch.compiler.is_compiling():
        key = _traced_resolve(get_backend() if backend is None else backend, device, module, function)
        impl = _implementations[key]
        return getattr(impl, "traceable", impl)
    return implementation(resolve_backend(backend, device), module, function)


@torch._dynamo.assume_constant_result
def _traced_resolve(backend: str, device: torch.device, module: str, function: str) -> tuple[str, str, str]:
    """Check ``backend`` for ``device`` and look its ``module.function`` up into the implementation cache;
    returns the cache key. Evaluated by dynamo at trace time as a constant: the result depends on the arguments
    only, and dynamo guards on those (the backend name and the tensors' device)."""
    name = resolve_backend(backend, device)
    implementation(name, module, function)
    return (name, module, function)


def backend_available(name: str, device: torch.device | str) -> bool:
    """Whether backend ``name`` can run on ``device`` here (e.g. ``backend_available("warp", "cuda")``).
    An unknown backend name is still a :class:`BackendError`."""
    name = _check_name(name)
    try:
        resolve_backend(name, torch.device(device))
    except (BackendError, ImportError, RuntimeError):
        return False
    return True
