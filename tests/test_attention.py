"""masked_local_attention: numpy float64 oracle, torch vs warp parity, gradcheck, edge rows, bad input."""
import math

import numpy as np
import pytest
import torch

from miretr_fast import ops
from miretr_fast.ops import BackendError


def make_inputs(n=37, m=29, kk=7, h=2, d=5, dtype=torch.float32, rel=True, bias=True, mask=True, device="cpu",
                seed=0):
    g = torch.Generator().manual_seed(seed)
    q = torch.randn(n, h, d, generator=g, dtype=torch.float64)
    k = torch.randn(m, h, d, generator=g, dtype=torch.float64)
    v = torch.randn(m, h, d, generator=g, dtype=torch.float64)
    nbr = torch.randint(0, m + 1, (n, kk), generator=g)  # about 1/(m+1) padding
    nbr[0] = m  # a row without any valid neighbour
    nbr[1, :3] = m  # partly padded
    r = torch.randn(n, kk, h, d, generator=g, dtype=torch.float64) if rel else None
    b = torch.randn(n, kk, h, generator=g, dtype=torch.float64) if bias else None
    msk = None
    if mask:
        msk = torch.rand(n, kk, generator=g) > 0.4
        msk[2] = False  # fully masked row: falls back to all valid neighbours
        msk[3, 0] = True
        msk[3, 1:] = False
    conv = lambda t: None if t is None else t.to(dtype=dtype, device=device)  # noqa: E731
    return conv(q), conv(k), conv(v), nbr.to(device), conv(r), conv(b), None if msk is None else msk.to(device)


def numpy_attention(q, k, v, nbr, rel, bias, mask):
    """Loop-per-row float64 oracle, written from the contract independently of both backends."""
    q, k, v = (t.detach().double().cpu().numpy() for t in (q, k, v))
    nbr = nbr.cpu().numpy()
    rel = None if rel is None else rel.detach().double().cpu().numpy()
    bias = None if bias is None else bias.detach().double().cpu().numpy()
    mask = None if mask is None else mask.cpu().numpy()
    n, h, d = q.shape
    m, kk = k.shape[0], nbr.shape[1]
    out = np.zeros((n, h, d))
    w = np.zeros((n, h, kk))
    for i in range(n):
        valid = nbr[i] < m
        keep = valid & (mask[i] if mask is not None else True)
        if not keep.any():
            keep = valid
        cols = np.nonzero(keep)[0]
        if cols.size == 0:
            continue
        for hh in range(h):
            s = np.array([q[i, hh] @ (k[nbr[i, c], hh] + (rel[i, c, hh] if rel is not None else 0)) / math.sqrt(d)
                          + (bias[i, c, hh] if bias is not None else 0) for c in cols])
            e = np.exp(s - s.max())
            p = e / e.sum()
            w[i, hh, cols] = p
            out[i, hh] = sum(pc * v[nbr[i, c], hh] for pc, c in zip(p, cols))
    return out, w


@pytest.mark.parametrize("backend", ["torch", "warp"])
@pytest.mark.parametrize("opts", [dict(), dict(rel=False, bias=False, mask=False), dict(rel=True, bias=False, mask=True)])
def test_matches_numpy_oracle(backend, opts):
    q, k, v, nbr, rel, bias, mask = make_inputs(dtype=torch.float64, **opts)
    out, w = ops.masked_local_attention(q, k, v, nbr, rel, bias, mask, return_weights=True, backend=backend)
    ref_out, ref_w = numpy_attention(q, k, v, nbr, rel, bias, mask)
    np.testing.assert_allclose(out.numpy(), ref_out, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(w.numpy(), ref_w, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("backend", ["torch", "warp"])
def test_edge_rows(backend):
    q, k, v, nbr, rel, bias, mask = make_inputs(dtype=torch.float64)
    m = k.shape[0]
    out, w = ops.masked_local_attention(q, k, v, nbr, rel, bias, mask, True, backend=backend)
    assert torch.all(out[0] == 0) and torch.all(w[0] == 0)  # no valid neighbour
    assert torch.all(w.permute(0, 2, 1)[nbr == m] == 0)  # padded slots never count
    has_valid = (nbr < m).any(1)
    torch.testing.assert_close(w.sum(-1)[has_valid], torch.ones_like(w.sum(-1)[has_valid]))
    # fully masked row 2 == the same row without a mask
    out_nomask, w_nomask = ops.masked_local_attention(q, k, v, nbr, rel, bias, None, True, backend=backend)
    torch.testing.assert_close(out[2], out_nomask[2])
    torch.testing.assert_close(w[2], w_nomask[2])
    # row 3 keeps only slot 0 (if valid): it copies that value row
    if nbr[3, 0] < m:
        torch.testing.assert_close(out[3], v[nbr[3, 0]])
    else:
        torch.testing.assert_close(out[3], out_nomask[3])


@pytest.mark.parametrize("opts", [dict(), dict(rel=False, bias=False, mask=False), dict(rel=False, bias=True, mask=True)])
def test_parity_float32_forward_and_grads(opts):
    inputs = make_inputs(n=64, m=50, kk=9, h=3, d=8, **opts)
    results = {}
    for backend in ("torch", "warp"):
        ins = [t.clone().requires_grad_(t.is_floating_point()) if t is not None else None for t in inputs]
        out, w = ops.masked_local_attention(*ins, return_weights=True, backend=backend)
        g = torch.Generator().manual_seed(1)
        loss = (out * torch.randn(out.shape, generator=g)).sum() + (w * torch.randn(w.shape, generator=g)).sum()
        loss.backward()
        grads = [t.grad for t in ins if t is not None and t.is_floating_point()]
        results[backend] = [out, w] + grads
    for a, b in zip(results["torch"], results["warp"]):
        torch.testing.assert_close(b, a, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("return_weights", [False, True])
def test_gradcheck_warp(return_weights):
    q, k, v, nbr, rel, bias, mask = make_inputs(n=9, m=7, kk=4, h=2, d=3, dtype=torch.float64)
    args = [t.requires_grad_() for t in (q, k, v, rel, bias)]

    def f(q, k, v, rel, bias):
        return ops.masked_local_attention(q, k, v, nbr, rel, bias, mask, return_weights, backend="warp")

    assert torch.autograd.gradcheck(f, args, eps=1e-6, atol=1e-7)


def test_gradcheck_warp_partial_inputs():
    q, k, v, nbr, _, _, _ = make_inputs(n=8, m=6, kk=3, h=1, d=4, dtype=torch.float64, rel=False, bias=False,
                                        mask=False)
    k.requires_grad_()
    f = lambda k: ops.masked_local_attention(q, k, v, nbr, backend="warp")  # noqa: E731
    assert torch.autograd.gradcheck(f, [k], eps=1e-6, atol=1e-7)


def test_backward_is_deterministic():
    inputs = make_inputs(n=80, m=20, kk=12, h=2, d=8)  # many queries per key: the scatter into keys
    grads = []
    for _ in range(2):
        ins = [t.clone().requires_grad_(t.is_floating_point()) if t is not None else None for t in inputs]
        ops.masked_local_attention(*ins, backend="warp").square().sum().backward()
        grads.append(torch.cat([ins[1].grad.flatten(), ins[2].grad.flatten()]))
    assert torch.equal(grads[0], grads[1])


@pytest.mark.parametrize("backend", ["torch", "warp"])
def test_empty_shapes(backend):
    q = torch.randn(0, 2, 4)
    k = torch.randn(5, 2, 4)
    assert ops.masked_local_attention(q, k, k, torch.zeros(0, 3, dtype=torch.int64), backend=backend).shape == (0, 2, 4)
    q = torch.randn(3, 2, 4, requires_grad=True)
    out, w = ops.masked_local_attention(q, k, k, torch.zeros(3, 0, dtype=torch.int64), return_weights=True,
                                        backend=backend)
    assert out.shape == (3, 2, 4) and w.shape == (3, 2, 0) and torch.all(out == 0)
    kz = torch.zeros(0, 2, 4)
    out = ops.masked_local_attention(q, kz, kz, torch.zeros(3, 2, dtype=torch.int64), backend=backend)
    assert torch.all(out == 0)


def test_bad_input():
    q, k, v, nbr, rel, bias, mask = make_inputs()
    f = ops.masked_local_attention
    with pytest.raises(ValueError, match="k must have shape"):
        f(q, k[:, :1], v, nbr)
    with pytest.raises(ValueError, match="v must have shape"):
        f(q, k, v[:-1], nbr)
    with pytest.raises(ValueError, match="neighbor_idx"):
        f(q, k, v, nbr[:-1])
    with pytest.raises(ValueError, match="neighbor_idx values"):
        f(q, k, v, nbr + 1)
    with pytest.raises(TypeError, match="neighbor_idx"):
        f(q, k, v, nbr.float())
    with pytest.raises(ValueError, match="rel must have shape"):
        f(q, k, v, nbr, rel=rel[:, :-1])
    with pytest.raises(ValueError, match="bias must have shape"):
        f(q, k, v, nbr, bias=bias[..., None])
    with pytest.raises(TypeError, match="mask must be a bool"):
        f(q, k, v, nbr, mask=mask.int())
    with pytest.raises(TypeError, match="v must have dtype"):
        f(q, k, v.double(), nbr)
    with pytest.raises(TypeError, match="q must be float32 or float64"):
        f(q.half(), k, v, nbr)
    with pytest.raises(BackendError):
        f(q, k, v, nbr, backend="nope")


@pytest.mark.cuda
@pytest.mark.parametrize("opts", [dict(), dict(rel=False, bias=False, mask=False)])
def test_cuda_parity(opts):
    cpu = make_inputs(n=3000, m=2500, kk=32, h=4, d=64, **opts)
    outs = {}
    for device in ("cpu", "cuda"):
        backend = "torch" if device == "cpu" else "warp"
        ins = [t.to(device).clone().requires_grad_(t.is_floating_point()) if t is not None else None for t in cpu]
        out, w = ops.masked_local_attention(*ins, return_weights=True, backend=backend)
        g = torch.Generator().manual_seed(3)
        go = torch.randn(out.shape, generator=g).to(device)
        gw = torch.randn(w.shape, generator=g).to(device)
        ((out * go).sum() + (w * gw).sum()).backward()
        outs[device] = [out, w] + [t.grad for t in ins if t is not None and t.is_floating_point()]
    for a, b in zip(outs["cpu"], outs["cuda"]):
        torch.testing.assert_close(b.cpu(), a, rtol=1e-4, atol=1e-4)


def test_warp_double_backward_raises():
    """The Warp backward is not itself differentiable: a second derivative raises instead of being zero."""
    q, k, v, nbr, rel, bias, msk = make_inputs()
    q.requires_grad_(True)
    out = ops.masked_local_attention(q, k, v, nbr, rel, bias, msk, backend="warp")
    (gq,) = torch.autograd.grad(out.square().sum(), q, create_graph=True)
    with pytest.raises(RuntimeError, match="once_differentiable"):
        gq.sum().backward()
