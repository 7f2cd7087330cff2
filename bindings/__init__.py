"""Torch autograd functions around the Warp kernels (installed as ``miretr_fast.bindings``).

One module per op, each exposing the same function names and signatures as
:mod:`miretr_fast.reference`; the public API in :mod:`miretr_fast.ops` validates inputs and dispatches here
for ``backend="warp"``. :mod:`.runtime` holds all Warp plumbing (init, devices, streams, zero-copy views).
"""
