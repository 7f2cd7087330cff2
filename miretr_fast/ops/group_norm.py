"""Public ``group_norm``: validation and backend dispatch."""
from __future__ import annotations

import math
from numbers import Real

import torch

from . import _validate as check
from ._dispatch import dispatch


def group_norm(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, num_groups: int, eps: float = 1e-5,
               negative_slope: float | None = None, *, valid: torch.Tensor | None = None,
               backend: str | None = None) -> torch.Tensor:
    """GroupNorm of point features laid out (N, C), as ``nn.GroupNorm`` on the (1, C, N) view, optionally
    followed by LeakyReLU (fused in the Warp kernels).

    Per group of C / G channels: mean and biased variance over all N points and the group's channels, then
    ``y = (x - mean) / sqrt(var + eps) * weight + bias`` per channel.

    With ``valid``, the statistics run over the rows it marks only (as the op on ``x[valid]``), with their
    count on the device (fixed shapes, no host read: the padded layout of CUDA-graph replays); the other rows
    come out as ``bias`` (then the activation) whatever they hold, NaN included, and get no input gradient.

    Args:
        x: (N, C) float32/float64 features. Differentiable.
        weight, bias: (C,) affine parameters, same dtype and device. Differentiable.
        num_groups: G >= 1, dividing C.
        eps: variance floor, a finite float > 0.
        negative_slope: None (no activation) or the LeakyReLU slope, a finite float.
        valid: None or (N,) bool on the device of ``x``: the rows the statistics cover (none valid: every row
            comes out as ``bias``).
        backend: ``"torch"``, ``"warp"`` or ``None`` (the current default).

    Returns:
        (N, C) contiguous, the dtype and device of ``x``.
    """
    if not _well_formed(x, weight, bias, num_groups, eps, negative_slope, valid):
        eps, negative_slope = _checked(x, weight, bias, num_groups, eps, negative_slope, valid)
    if x.shape[0] == 0:
        return x.new_empty((0, x.shape[1]))
    impl = dispatch(backend, x.device, "group_norm", "group_norm")
    if valid is None:  # the common call: the signature every backend has had
        return impl(x, weight, bias, num_groups, float(eps), negative_slope)
    return impl(x, weight, bias, num_groups, float(eps), negative_slope, valid)


_FLOATS = (torch.float32, torch.float64)


def _well_formed(x, weight, bias, num_groups, eps, negative_slope, valid=None) -> bool:
    """The common case in a few attribute reads (the model calls this op ~30 times per forward): tensors of
    one float dtype and device, (N, C) and (C,) shapes, G dividing C, a finite eps > 0 and slope, no mask or
    an (N,) bool one on that device."""
    if valid is not None and not (isinstance(valid, torch.Tensor) and valid.dtype == torch.bool
                                  and isinstance(x, torch.Tensor) and valid.shape == (x.shape[0],)
                                  and valid.device == x.device):
        return False
    return (isinstance(x, torch.Tensor) and isinstance(weight, torch.Tensor) and isinstance(bias, torch.Tensor)
            and x.dim() == 2 and x.dtype in _FLOATS and weight.dtype == x.dtype and bias.dtype == x.dtype
            and weight.shape == bias.shape == (x.shape[1],) and weight.device == x.device == bias.device
            and x.device.type != "meta" and type(num_groups) is int and num_groups >= 1
            and x.shape[1] % num_groups == 0 and type(eps) is float and 0.0 < eps < math.inf
            and (negative_slope is None or (type(negative_slope) is float and math.isfinite(negative_slope))))


def _checked(x, weight, bias, num_groups, eps, negative_slope, valid=None) -> tuple[float, float | None]:
    """The clear error for inputs :func:`_well_formed` refused; for valid ones (an int eps, a numpy slope),
    (eps, negative_slope) as floats."""
    x = check.float_tensor(x, "x", (None, None), finite=False)
    c = x.shape[1]
    if valid is not None:
        if not isinstance(valid, torch.Tensor):
            raise TypeError(f"valid must be a torch.Tensor or None, got {type(valid).__name__}")
        if valid.dtype != torch.bool:
            raise TypeError(f"valid must be a bool tensor, got {valid.dtype}")
        if valid.shape != (x.shape[0],):
            raise ValueError(f"valid must have shape ({x.shape[0]},), got {tuple(valid.shape)}")
        check.same_device(x.device, valid=valid)
    weight = check.float_tensor(weight, "weight", (c,), finite=False)
    bias = check.float_tensor(bias, "bias", (c,), finite=False)
    check.same_device(x.device, weight=weight, bias=bias)
    check.same_dtype(x.dtype, weight=weight, bias=bias)
    if isinstance(num_groups, bool) or not isinstance(num_groups, int):
        raise TypeError(f"num_groups must be an int, got {type(num_groups).__name__}")
    if num_groups < 1 or c % num_groups != 0:
        raise ValueError(f"num_groups must be >= 1 and divide the {c} channels, got {num_groups}")
    eps = check.positive_float(eps, "eps")
    if negative_slope is not None:
        if isinstance(negative_slope, bool) or not isinstance(negative_slope, Real):
            raise TypeError(f"negative_slope must be a real number or None, got {type(negative_slope).__name__}")
        negative_slope = float(negative_slope)
        if not math.isfinite(negative_slope):
            raise ValueError(f"negative_slope must be finite, got {negative_slope}")
    return eps, negative_slope
