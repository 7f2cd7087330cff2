"""Reproducible random sort keys generated on the tensor's device."""
from __future__ import annotations

import math

import torch

_MASK32 = 0xFFFFFFFF


def _mix32(x: torch.Tensor) -> torch.Tensor:
    """A 32-bit integer hash (xor-shift-multiply rounds) of int64 values in [0, 2^32), elementwise. Both
    multipliers are below 2^31, so no int64 product overflows (signed overflow is undefined in C++)."""
    x = x ^ (x >> 16)
    x = (x * 0x7FEB352D) & _MASK32
    x = x ^ (x >> 15)
    x = (x * 0x5BD1E995) & _MASK32
    return x ^ (x >> 16)


def uniform_keys(shape: tuple[int, ...], generator: torch.Generator | None, device: torch.device | str,
                 dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """``shape`` keys in [0, 1) with 24 random bits each, made on ``device`` from one 31-bit seed drawn from
    ``generator`` (a CPU generator, or torch's default one when None): the same keys on every device for the
    same generator state, and the generator advances by one draw per call.

    Replaces ``torch.rand(shape, generator=cpu_generator).to(device)``, whose host-side generation and copy
    took ~1.3 ms per call for the candidates of a bin scene on the GPU machine (run 9 profile)."""
    seed = torch.randint(0, 2**31 - 1, (1,), generator=generator).to(device)  # 8 bytes over, nothing read back
    counter = torch.arange(math.prod(shape), dtype=torch.int64, device=device)
    x = _mix32((counter + _mix32(seed)) & _MASK32)
    x = _mix32(x ^ seed)
    return ((x >> 8).to(dtype) * (1.0 / (1 << 24))).view(shape)
