"""Warp kernels, framework-free: Warp arrays in, Warp arrays out (installed as ``miretr_fast.kernels``).

One module per op. Kernels are plain typed ``@wp.kernel`` functions defined at import time; generic ones are
given their float32/float64 overloads at import time too (``wp.overload``), because a kernel added after a
module's first launch makes Warp recompile the whole module. Launch logic lives in :mod:`miretr_fast.bindings`.
"""
