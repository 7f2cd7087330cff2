"""Input checks shared by the public ops.

Every check raises ``TypeError`` (wrong Python/tensor type or dtype) or ``ValueError`` (wrong shape, value or
device) whose message names the argument and what was expected. Ops validate before dispatching, so both
backends see the same, already-checked inputs.

The checks of tensor *values* (finite coordinates, index ranges, the values of ``lengths``, cross-cloud
neighbours) read the device: on CUDA each one is a host synchronisation. Inside :func:`trusted_inputs` they are
skipped (type, dtype, shape and device checks still run); the model and the pipeline use it for the tensors
they make themselves, after the user's inputs were checked once.
"""
from __future__ import annotations

import contextlib
import math
import threading
from numbers import Integral, Real

import torch

FLOAT_DTYPES = (torch.float32, torch.float64)
INT_DTYPES = (torch.int8, torch.int16, torch.int32, torch.int64, torch.uint8)


_state = threading.local()


def values_checked() -> bool:
    """False inside :func:`trusted_inputs` (on this thread), and while ``torch.compile`` traces: a read of the
    data would break the graph, and the checks only turn bad input into a clear error (the warp attention's
    custom op makes its index check at run time instead, see :mod:`miretr_fast.bindings.attention`)."""
    if torch.compiler.is_compiling():  # first: no guard on the thread-local flag in the compiled graph
        return False
    return not getattr(_state, "trusted", False)


@contextlib.contextmanager
def trusted_inputs():
    """Skip the value checks that read tensor data (each a device-to-host synchronisation on CUDA) in the ops
    called on this thread inside the block. For code whose op inputs come from this library (the model's
    forward, the pipeline after it validated the user's clouds): a wrong value there would be a library bug,
    not user input. Nested use is fine; the previous state comes back on exit."""
    previous = getattr(_state, "trusted", False)
    _state.trusted = True
    try:
        yield
    finally:
        _state.trusted = previous


def device_checked_entry(impl):
    """The backend's ``unchecked`` entry, which validates the data on the device with one host read, or None:
    inside :func:`trusted_inputs`, or when the backend has none. With None the caller runs the host checks
    (skipped inside trusted_inputs) and calls ``impl`` itself."""
    return getattr(impl, "unchecked", None) if values_checked() else None


def tensor(x: object, name: str) -> torch.Tensor:
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    return x


def float_tensor(x: object, name: str, shape: tuple[int | None, ...], finite: bool = True) -> torch.Tensor:
    """A float32/float64 tensor of ``shape`` (``None`` = any size along that dim), finite unless told."""
    x = tensor(x, name)
    if x.dtype not in FLOAT_DTYPES:
        raise TypeError(f"{name} must be float32 or float64, got {x.dtype}")
    check_shape(x, name, shape)
    if x.device.type == "meta":
        raise ValueError(f"{name} is on the meta device, which holds no data; no backend can run on it")
    if finite and x.numel() > 0 and values_checked():
        lo, hi = torch.aminmax(x.detach())  # one pass; NaN propagates into both
        lo, hi = torch.stack([lo, hi]).tolist()  # one device-to-host read
        if not (math.isfinite(lo) and math.isfinite(hi)):
            raise ValueError(f"{name} contains NaN or inf")
    return x


def points(x: object, name: str = "points") -> torch.Tensor:
    """(N, 3) float32/float64 coordinates, all finite."""
    return float_tensor(x, name, (None, 3))


def check_shape(x: torch.Tensor, name: str, shape: tuple[int | None, ...]) -> None:
    ok = x.dim() == len(shape) and all(s is None or s == d for s, d in zip(shape, x.shape))
    if not ok:
        want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{name} must have shape {want}, got {tuple(x.shape)}")


def same_device(device: torch.device, **tensors: torch.Tensor | None) -> None:
    for name, t in tensors.items():
        if t is not None and t.device != device:
            raise ValueError(f"{name} is on {t.device} but the other inputs are on {device}")


def same_dtype(dtype: torch.dtype, **tensors: torch.Tensor | None) -> None:
    for name, t in tensors.items():
        if t is not None and t.dtype != dtype:
            raise TypeError(f"{name} must have dtype {dtype} like the other inputs, got {t.dtype}")


def lengths(x: object, name: str, total: int, device: torch.device) -> torch.Tensor:
    """Per-cloud sizes of a stacked batch: 1-D, integer, non-negative, summing to ``total``.

    Accepts a tensor (any device) or a sequence of ints; returns int64 on ``device``.
    """
    x = lengths_structure(x, name, x.device if isinstance(x, torch.Tensor) else torch.device("cpu"))
    if values_checked():
        check_length_values(x.tolist(), name, total)  # B is small: check on the host, one read at most
    return x.to(device)


def lengths_structure(x: object, name: str, device: torch.device) -> torch.Tensor:
    """The type, dtype and rank checks of :func:`lengths` (no data read); int64 on ``device``."""
    if isinstance(x, (list, tuple)):
        if not all(isinstance(v, Integral) and not isinstance(v, bool) for v in x):
            raise TypeError(f"{name} must contain integers")
        x = torch.tensor(list(x), dtype=torch.int64)
    x = tensor(x, name)
    if x.dtype not in INT_DTYPES:
        raise TypeError(f"{name} must be an integer tensor, got {x.dtype}")
    if x.dim() != 1:
        raise ValueError(f"{name} must be 1-D (one size per cloud), got shape {tuple(x.shape)}")
    return x.to(device=device, dtype=torch.int64)


def check_length_values(values: list[int], name: str, total: int) -> None:
    """ValueError unless the cloud sizes ``values`` are non-negative and sum to ``total``."""
    if any(v < 0 for v in values):
        raise ValueError(f"{name} must be non-negative, got {values if len(values) < 20 else 'negative entries'}")
    if sum(values) != total:
        raise ValueError(f"{name} must sum to {total} (the number of stacked points), got {sum(values)}")


def same_tensor(a: torch.Tensor, b: torch.Tensor) -> bool:
    """Same storage, shape, strides and dtype: checking one checks the other."""
    return (a.data_ptr() == b.data_ptr() and a.shape == b.shape and a.stride() == b.stride()
            and a.dtype == b.dtype and a.device == b.device)


def stacked_values(points: list[tuple[torch.Tensor, str]], lengths: list[tuple[torch.Tensor, str, int]]) -> None:
    """The value checks of :func:`points` (finite) and :func:`lengths` (non-negative, summing to the point
    count) for several tensors in ONE device-to-host read per device instead of one per tensor. Tensors that
    are the same tensor are read once. No-op inside :func:`trusted_inputs`."""
    if not values_checked():
        return
    seen: list[torch.Tensor] = []
    parts: dict[torch.device, list[torch.Tensor]] = {}
    checks: list[tuple[str, str, int, torch.device, int, int]] = []  # kind, name, total, device, start, count
    for x, name in points:
        if x.numel() == 0 or any(same_tensor(x, y) for y in seen):
            continue
        seen.append(x)
        lo, hi = torch.aminmax(x.detach())
        bucket = parts.setdefault(x.device, [])
        checks.append(("finite", name, 0, x.device, sum(t.numel() for t in bucket), 2))
        bucket.append(torch.stack([lo, hi]).to(torch.float64))
    for x, name, total in lengths:
        bucket = parts.setdefault(x.device, [])
        checks.append(("lengths", name, total, x.device, sum(t.numel() for t in bucket), x.numel()))
        bucket.append(x.to(torch.float64))  # exact: cloud sizes are far below 2^53
    host = {d: torch.cat(ts).tolist() for d, ts in parts.items() if ts}  # one read per device
    for kind, name, total, device, start, count in checks:
        values = host[device][start:start + count]
        if kind == "finite":
            if not (math.isfinite(values[0]) and math.isfinite(values[1])):
                raise ValueError(f"{name} contains NaN or inf")
        else:
            check_length_values([int(v) for v in values], name, total)


def query_support_values(q_points: torch.Tensor, s_points: torch.Tensor, q_lengths: torch.Tensor,
                         s_lengths: torch.Tensor) -> None:
    """:func:`stacked_values` for a query / support pair of the neighbour ops (one read per device)."""
    stacked_values([(q_points, "q_points"), (s_points, "s_points")],
                   [(q_lengths, "q_lengths", q_points.shape[0]), (s_lengths, "s_lengths", s_points.shape[0])])


def points_with_lengths(points: object, lengths: object, points_name: str = "points",
                        lengths_name: str = "lengths") -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`points` and :func:`lengths` (on the points' device) with their value checks in one read."""
    points = float_tensor(points, points_name, (None, 3), finite=False)
    lengths = lengths_structure(lengths, lengths_name, points.device)
    stacked_values([(points, points_name)], [(lengths, lengths_name, points.shape[0])])
    return points, lengths


def positive_float(x: object, name: str) -> float:
    """A finite real > 0 (Python number or 0-d tensor)."""
    if isinstance(x, torch.Tensor):
        if x.numel() != 1:
            raise ValueError(f"{name} must be a scalar, got shape {tuple(x.shape)}")
        x = x.item()
    if isinstance(x, bool) or not isinstance(x, Real):
        raise TypeError(f"{name} must be a real number, got {type(x).__name__}")
    x = float(x)
    if not math.isfinite(x) or x <= 0:
        raise ValueError(f"{name} must be a finite number > 0, got {x}")
    return x


def positive_int(x: object, name: str) -> int:
    """An integer >= 1 (Python int or 0-d integer tensor)."""
    if isinstance(x, torch.Tensor) and x.numel() == 1 and x.dtype in INT_DTYPES:
        x = int(x.item())
    if isinstance(x, bool) or not isinstance(x, Integral):
        raise TypeError(f"{name} must be an integer, got {type(x).__name__}")
    if x < 1:
        raise ValueError(f"{name} must be >= 1, got {x}")
    return int(x)


def index_tensor(x: object, name: str, shape: tuple[int | None, ...], upper: int) -> torch.Tensor:
    """An integer index tensor with values in [0, upper] (``upper`` itself is the padding index)."""
    x = tensor(x, name)
    if x.dtype not in INT_DTYPES:
        raise TypeError(f"{name} must be an integer tensor, got {x.dtype}")
    check_shape(x, name, shape)
    if x.numel() > 0 and values_checked():
        lo, hi = torch.stack(torch.aminmax(x)).tolist()  # one device-to-host read
        if lo < 0 or hi > upper:
            raise ValueError(f"{name} values must lie in [0, {upper}] ({upper} = padding), got range [{lo}, {hi}]")
    return x.to(torch.int64)


def bool_tensor(x: object, name: str, shape: tuple[int | None, ...]) -> torch.Tensor:
    x = tensor(x, name)
    if x.dtype != torch.bool:
        raise TypeError(f"{name} must be a bool tensor, got {x.dtype}")
    check_shape(x, name, shape)
    return x
