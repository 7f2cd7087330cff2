"""Pure-torch implementations of every op: the oracle for parity tests and the speed baseline.

One module per op with the same function names and signatures as :mod:`miretr_fast.bindings`; inputs are
validated by :mod:`miretr_fast.ops` before they arrive here. Gradients come from torch autograd.
"""
