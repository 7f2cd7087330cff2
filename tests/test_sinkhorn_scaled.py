"""The scaling-form CPU path of the warp backend's log_sinkhorn (bindings.sinkhorn_scaled): when it is taken,
its accuracy at the edge of its range against the float64 numpy oracle, and the fallback to the Warp kernels.
The general behaviour (oracle, parity, gradients, masks, degenerate input) runs on both CPU paths in
tests/test_sinkhorn.py."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from miretr_fast import ops
from miretr_fast.bindings import sinkhorn as bind
from miretr_fast.bindings import sinkhorn_scaled as scaled
from miretr_fast.reference.sinkhorn import FILL
from tests.test_sinkhorn import numpy_sinkhorn, random_masks


@pytest.fixture
def calls(monkeypatch):
    """Counts the calls that take the scaling form."""
    monkeypatch.setattr(bind, "CPU_SCALED", True)
    seen = []
    original = scaled.log_sinkhorn

    def counting(*args):
        seen.append(args[0].shape)
        return original(*args)

    monkeypatch.setattr(scaled, "log_sinkhorn", counting)
    return seen


def _spread_scores(shape, spread, gen, dtype=torch.float64):
    """Scores spanning exactly ``spread`` (min -spread/2, max +spread/2) in every matrix."""
    x = torch.rand(shape, generator=gen, dtype=dtype) * spread - spread / 2
    x[:, 0, 0] = spread / 2
    x[:, -1, -1] = -spread / 2
    return x


def test_taken_for_model_scale_scores_and_float32(calls):
    g = torch.Generator().manual_seed(0)
    scores = torch.randn((4, 20, 17), generator=g) * 0.5
    rm, cm = random_masks(4, 20, 17, g)
    out = ops.log_sinkhorn(scores, 1.0, 30, rm, cm, backend="warp")
    assert calls == [scores.shape] and out.dtype == torch.float32
    want = numpy_sinkhorn(scores.double().numpy(), 1.0, 30, rm.numpy(), cm.numpy())
    # computed in float64: closer to the float64 oracle than float32 rounding of the output itself
    np.testing.assert_allclose(out.double().numpy(), want, rtol=1e-6, atol=2e-6)


@pytest.mark.parametrize("spread", [20.0, 79.0])
def test_accurate_at_the_edge_of_its_range(calls, spread):
    """Scores spanning nearly MAX_RANGE: K reaches exp(-79), and the scalings of the first iterations the
    largest values float64 has to hold; the result matches the log-domain float64 oracle, gradients the
    reference's autograd."""
    g = torch.Generator().manual_seed(int(spread))
    scores = _spread_scores((3, 9, 12), spread, g)
    rm, cm = random_masks(3, 9, 12, g, p=0.8)
    rm[:, 0] = cm[:, 0] = True
    rm[:, -1] = cm[:, -1] = True
    want = numpy_sinkhorn(scores.numpy(), 0.0, 40, rm.numpy(), cm.numpy())
    s = scores.clone().requires_grad_()
    a = torch.tensor(0.0, dtype=torch.float64, requires_grad=True)
    out = ops.log_sinkhorn(s, a, 40, rm, cm, backend="warp")
    assert len(calls) == 1
    np.testing.assert_allclose(out.detach().numpy(), want, rtol=1e-9, atol=1e-9 * spread)
    grad = torch.randn(out.shape, generator=g, dtype=torch.float64) * (out > FILL / 2)
    torch.autograd.backward(out, grad)
    s_ref = scores.clone().requires_grad_()
    a_ref = torch.tensor(0.0, dtype=torch.float64, requires_grad=True)
    torch.autograd.backward(ops.log_sinkhorn(s_ref, a_ref, 40, rm, cm, backend="torch"), grad)
    torch.testing.assert_close(s.grad, s_ref.grad, rtol=1e-7, atol=1e-9)
    torch.testing.assert_close(a.grad, a_ref.grad, rtol=1e-7, atol=1e-8)


def test_wider_range_falls_back_to_the_kernels(calls):
    g = torch.Generator().manual_seed(2)
    scores = _spread_scores((2, 6, 5), scaled.MAX_RANGE + 1.0, g)
    out = ops.log_sinkhorn(scores, 0.0, 20, backend="warp")
    assert calls == []
    want = numpy_sinkhorn(scores.numpy(), 0.0, 20)
    np.testing.assert_allclose(out.numpy(), want, rtol=1e-10, atol=1e-8)
    # the dustbin score counts in the range too
    ok = _spread_scores((2, 6, 5), 10.0, g)
    ops.log_sinkhorn(ok, 0.0, 5, backend="warp")
    ops.log_sinkhorn(ok, scaled.MAX_RANGE + 10.0, 5, backend="warp")
    assert len(calls) == 1


def test_range_ignores_padded_entries_and_empty_matrices(calls):
    g = torch.Generator().manual_seed(3)
    scores = torch.randn((3, 6, 5), generator=g, dtype=torch.float64)
    rm = torch.ones((3, 6), dtype=torch.bool)
    cm = torch.ones((3, 5), dtype=torch.bool)
    rm[0, 4:] = False
    scores[0, 4:] = 1e9   # padded rows
    cm[2] = False
    scores[2] = -1e9      # a matrix without valid columns
    out = ops.log_sinkhorn(scores, 1.0, 15, rm, cm, backend="warp")
    assert len(calls) == 1
    want = numpy_sinkhorn(scores.numpy(), 1.0, 15, rm.numpy(), cm.numpy())
    np.testing.assert_allclose(out.numpy(), want, rtol=1e-10, atol=1e-10)
    assert (out[2] == FILL).all()


def test_no_grad_call_stores_no_scalings_and_inputs_are_untouched():
    g = torch.Generator().manual_seed(4)
    scores = torch.randn((2, 7, 8), generator=g)
    rm, cm = random_masks(2, 7, 8, g)
    before = scores.clone()
    out, stored = scaled.forward(scores, torch.tensor(1.0), 10, rm, cm, store=False)
    assert stored is None and torch.equal(scores, before)
    out2, (us, vs) = scaled.forward(scores, torch.tensor(1.0), 10, rm, cm, store=True)
    assert torch.equal(out, out2)
    assert us.shape == (2, 10, 8) and vs.shape == (2, 11, 9) and us.dtype == vs.dtype == torch.float64
    assert torch.isfinite(us).all() and torch.isfinite(vs).all()
