"""Recorded CUDA graphs of a module's forward and backward, one per input-shape key, sharing one memory pool.

What :mod:`.backbone_graphs` and :mod:`.transformer_graphs` build on: each key (a bucket of padded shapes) gets
one :func:`torch.cuda.make_graphed_callables` recording (a few eager warm-up passes, then the capture of the
forward and of the backward) on its first call, replayed on every later call with that key. The recordings
run under :func:`miretr_fast.ops.trusted_inputs` (no value checks, i.e. no host reads, inside a capture).

Graphs read and write fixed buffers: each call copies its inputs into the recording's, and the outputs (and
the gradients the backward hands to autograd) live in the recording's memory until it replays again. The keys
share one memory pool, so a recording's saved activations may sit where another key's graphs write: each
call's backward must run before the next forward of any key, as in a training step (no gradient accumulation
over several forwards).
"""
from __future__ import annotations

from typing import Callable, Hashable

import torch
from torch import nn

from miretr_fast import ops


class GraphRecordings:
    """``recordings.call(key, make_module, args)``: ``make_module()`` (an ``nn.Module`` whose forward takes
    ``args``) recorded under ``key`` on first use, then replayed with ``args``."""

    def __init__(self, warmup_iters: int = 3):
        self.warmup_iters = int(warmup_iters)
        self._graphed: dict = {}
        self._pool = None

    def __len__(self) -> int:
        """Keys recorded so far."""
        return len(self._graphed)

    def call(self, key: Hashable, make_module: Callable[[], nn.Module], args: tuple):
        graphed = self._graphed.get(key)
        if graphed is None:
            graphed = self._graphed[key] = self._record(make_module(), args)
        return graphed(*args)

    def _record(self, module: nn.Module, args: tuple):
        if self._pool is None:
            self._pool = torch.cuda.graph_pool_handle()
        ops.prepare_graph_capture(args[0].device)  # outside the capture
        # the recording's own input buffers, with the inputs' requires_grad (make_graphed_callables' contract)
        sample = tuple(t.detach().clone().requires_grad_(t.requires_grad) for t in args)
        with ops.trusted_inputs():
            return torch.cuda.make_graphed_callables(module, sample, num_warmup_iters=self.warmup_iters,
                                                     allow_unused_input=True, pool=self._pool)

