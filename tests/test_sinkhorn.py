"""log_sinkhorn: numpy float64 oracle, torch vs Warp parity (forward and gradients), gradcheck, marginals,
masks, degenerate and extreme inputs, bad input, CUDA parity."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.special import logsumexp

from miretr_fast import ops
from miretr_fast.bindings import sinkhorn as bind
from miretr_fast.kernels import sinkhorn as ksink
from miretr_fast.nn.optimal_transport import LearnableLogOptimalTransport
from miretr_fast.reference.sinkhorn import FILL


def numpy_sinkhorn(scores, alpha, iters, row_mask=None, col_mask=None):
    """Independent float64 oracle: per matrix, cut out the valid sub-problem and iterate on it densely."""
    scores = np.asarray(scores, dtype=np.float64)
    b, m_all, n_all = scores.shape
    row_mask = np.ones((b, m_all), bool) if row_mask is None else np.asarray(row_mask)
    col_mask = np.ones((b, n_all), bool) if col_mask is None else np.asarray(col_mask)
    out = np.full((b, m_all + 1, n_all + 1), FILL)
    for k in range(b):
        rows = np.flatnonzero(row_mask[k])
        cols = np.flatnonzero(col_mask[k])
        m, n = len(rows), len(cols)
        if m == 0 or n == 0:
            continue
        z = np.full((m + 1, n + 1), float(alpha))
        z[:m, :n] = scores[k][np.ix_(rows, cols)]
        lmu = np.r_[np.full(m, -np.log(m + n)), np.log(n) - np.log(m + n)]
        lnu = np.r_[np.full(n, -np.log(m + n)), np.log(m) - np.log(m + n)]
        u, v = np.zeros(m + 1), np.zeros(n + 1)
        for _ in range(iters):
            u = lmu - logsumexp(z + v[None, :], axis=1)
            v = lnu - logsumexp(z + u[:, None], axis=0)
        sub = z + u[:, None] + v[None, :] + np.log(m + n)
        ri = np.r_[rows, m_all]
        ci = np.r_[cols, n_all]
        out[k][np.ix_(ri, ci)] = sub
    return out


def random_masks(b, m, n, gen, p=0.7):
    rm = torch.rand((b, m), generator=gen) < p
    cm = torch.rand((b, n), generator=gen) < p
    return rm, cm


def both(scores, alpha, iters, rm=None, cm=None):
    return [ops.log_sinkhorn(scores, alpha, iters, rm, cm, backend=be) for be in ("torch", "warp")]


ALL_FAMILIES = ["lines", "sliced", "sliced512", "serial", "shift", "shift512", "shift-smem", "shift-smem512",
                "staged"]


@pytest.fixture(params=["kernels", "scaled"])
def cpu_path(request, monkeypatch):
    """Both CPU paths of the warp backend: the Warp kernels, and the scaling form of bindings.sinkhorn_scaled
    (the default for CPU tensors whose score range allows it)."""
    monkeypatch.setattr(bind, "CPU_SCALED", request.param == "scaled")
    return request.param


@pytest.fixture
def kernels_on_cpu(monkeypatch):
    """Tests of the Warp kernels themselves run them on the CPU, not the scaling form."""
    monkeypatch.setattr(bind, "CPU_SCALED", False)


def test_fill_constant_agrees():
    assert float(ksink.FILL) == FILL and FILL <= -1e4


@pytest.mark.usefixtures("cpu_path")
@pytest.mark.parametrize("shape", [(1, 1, 1), (1, 5, 3), (3, 4, 9), (2, 16, 11)])
@pytest.mark.parametrize("masked", [False, True])
def test_numpy_oracle_float64(shape, masked):
    g = torch.Generator().manual_seed(sum(shape) + masked)
    scores = torch.randn(shape, generator=g, dtype=torch.float64) * 3
    rm, cm = random_masks(*shape, g) if masked else (None, None)
    want = numpy_sinkhorn(scores.numpy(), 0.7, 25, None if rm is None else rm.numpy(),
                          None if cm is None else cm.numpy())
    for out in both(scores, 0.7, 25, rm, cm):
        np.testing.assert_allclose(out.numpy(), want, rtol=1e-10, atol=1e-10)


@pytest.mark.usefixtures("cpu_path")
@pytest.mark.parametrize("shape", [(1, 7, 7), (4, 13, 6), (3, 1, 20), (2, 33, 40)])
def test_parity_float32_forward_and_grads(shape):
    g = torch.Generator().manual_seed(shape[1] * 7 + shape[2])
    scores = torch.randn(shape, generator=g) * 2
    rm, cm = random_masks(*shape, g, p=0.8)
    grad = torch.randn((shape[0], shape[1] + 1, shape[2] + 1), generator=g)
    results = []
    for be in ("torch", "warp"):
        s = scores.clone().requires_grad_()
        a = torch.tensor(0.5, requires_grad=True)
        out = ops.log_sinkhorn(s, a, 30, rm, cm, backend=be)
        valid = out > FILL / 2
        (out * grad * valid).sum().backward()
        results.append((out.detach(), s.grad, a.grad))
    (o1, gs1, ga1), (o2, gs2, ga2) = results
    torch.testing.assert_close(o2, o1, rtol=1e-5, atol=1e-4)
    torch.testing.assert_close(gs2, gs1, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(ga2, ga1, rtol=1e-4, atol=1e-3)
    assert torch.isfinite(gs2).all()


@pytest.mark.usefixtures("kernels_on_cpu")
def test_transposed_row_source_path(monkeypatch):
    """The CUDA layout (rows read from a transposed copy) run on CPU gives the same results bit for bit."""

    g = torch.Generator().manual_seed(12)
    scores = torch.randn((3, 9, 14), generator=g, dtype=torch.float64)
    rm, cm = random_masks(3, 9, 14, g)
    grad = torch.randn((3, 10, 15), generator=g, dtype=torch.float64)
    res = []
    for layout in (set(), {"cpu"}):
        monkeypatch.setattr(bind, "TRANSPOSED_ROWS", layout)
        s = scores.clone().requires_grad_()
        a = torch.tensor(0.4, dtype=torch.float64, requires_grad=True)
        out = ops.log_sinkhorn(s, a, 12, rm, cm, backend="warp")
        torch.autograd.backward(out, grad * (out > FILL / 2))
        res.append((out.detach(), s.grad, a.grad))
    want = ops.log_sinkhorn(scores, 0.4, 12, rm, cm, backend="torch")
    torch.testing.assert_close(res[1][0], want, rtol=1e-12, atol=1e-12)
    for x, y in zip(res[0], res[1]):
        torch.testing.assert_close(y, x, rtol=1e-13, atol=1e-13)


def _warp_run(scores, alpha, iters, rm, cm, grad):
    s = scores.clone().requires_grad_()
    a = torch.tensor(alpha, dtype=scores.dtype, requires_grad=True)
    out = ops.log_sinkhorn(s, a, iters, rm, cm, backend="warp")
    torch.autograd.backward(out, grad * (out > FILL / 2))
    return out.detach(), s.grad, a.grad


@pytest.mark.usefixtures("kernels_on_cpu")
@pytest.mark.parametrize("layout", [set(), {"cpu"}], ids=["direct", "transposed"])
def test_kernel_families_agree(monkeypatch, layout):
    """The kernel families (bindings.sinkhorn.FAMILY: lines = default, sliced, serial) agree on CPU,
    forward and gradients, with a fully padded matrix among real ones."""

    monkeypatch.setattr(bind, "TRANSPOSED_ROWS", layout)
    g = torch.Generator().manual_seed(13)
    scores = torch.randn((4, 11, 7), generator=g, dtype=torch.float64) * 3
    rm, cm = random_masks(4, 11, 7, g)
    rm[1] = False
    grad = torch.randn((4, 12, 8), generator=g, dtype=torch.float64)
    res = []
    for fam in ALL_FAMILIES:
        monkeypatch.setattr(bind, "FAMILY", fam)
        res.append(_warp_run(scores, 0.3, 9, rm, cm, grad))
    for other in res[1:]:
        for x, y in zip(res[0], other):
            torch.testing.assert_close(x, y, rtol=1e-12, atol=1e-12)


def test_default_family_is_auto():
    """Default: the staged kernels while their dual tiles hold the lines, above shift-smem forward + sliced
    backward."""

    from miretr_fast.kernels import sinkhorn_staged as kstaged

    cap = int(kstaged.STAGED_LINES)
    assert bind.FAMILY == "auto" and bind._kernels()[0] is kstaged.sinkhorn_forward_staged
    for backward in (False, True):
        assert bind._family(backward, 64, 64) == "staged" and bind._family(backward, 256, 256) == "staged"
        assert bind._family(backward, cap - 1, 20) == "staged"
    assert bind._family(False, cap, 20) == "shift-smem" and bind._family(True, 20, cap) == "sliced"


@pytest.mark.usefixtures("kernels_on_cpu")
def test_shift_fallback_and_staging(monkeypatch):
    """shift kernels: extreme scores (the shifted sum leaves its window, exact per-line fallback), fully padded
    matrices and partly staged fp32 rows (budget shrunk to 5 of 23 rows) against the torch reference."""

    monkeypatch.setattr(bind, "STAGE_ON_CPU", True)
    monkeypatch.setattr(bind, "STAGE_FLOATS", 5 * 17)
    g = torch.Generator().manual_seed(21)
    for scale, tol in ((1.0, 1e-5), (1e3, 2e-3)):
        scores = (torch.rand((3, 23, 16), generator=g) * 2 - 1) * 3 * scale
        rm, cm = random_masks(3, 23, 16, g, p=0.8)
        rm[2] = False
        want = ops.log_sinkhorn(scores, 0.5, 25, rm, cm, backend="torch")
        for fam in ("shift", "shift-smem", "shift512", "staged"):
            monkeypatch.setattr(bind, "FAMILY", fam)
            got = ops.log_sinkhorn(scores, 0.5, 25, rm, cm, backend="warp")
            torch.testing.assert_close(got, want, rtol=1e-5, atol=tol)


def _cooperative_cpu_blocks(monkeypatch, family: str, threads: int, stage_floats: int) -> None:
    """Run the CUDA block structure on CPU: Warp's cooperative CPU blocks (fibers, real barriers, shared
    tiles) with ``threads`` per matrix, the transposed row source and fp32 staging of ``stage_floats``."""
    import warp as wp

    from miretr_fast.bindings import runtime


    runtime.ensure_init()
    assert hasattr(wp.config, "enable_cpu_blocks"), "the pinned Warp (1.19) has cooperative CPU blocks"
    monkeypatch.setattr(wp.config, "enable_cpu_blocks", True)
    monkeypatch.setattr(bind, "CPU_BLOCK_DIM", threads)
    monkeypatch.setattr(bind, "TRANSPOSED_ROWS", {"cpu"})
    monkeypatch.setattr(bind, "FAMILY", family)
    monkeypatch.setattr(bind, "STAGE_ON_CPU", True)
    monkeypatch.setattr(bind, "STAGE_FLOATS", stage_floats)


@pytest.mark.usefixtures("kernels_on_cpu")
@pytest.mark.parametrize("family", ALL_FAMILIES)
def test_cooperative_blocks_on_cpu(monkeypatch, family):
    """The CUDA block structure on CPU: Warp's cooperative CPU blocks (fibers, real barriers and shared
    scratch) with 40 threads per matrix and the transposed row source. Shapes cover several threads per
    line with idle lanes (13 rows -> 3 slices of 13 lanes, 15 columns -> 2 slices) and lines in chunks
    (46 rows > 40 threads)."""
    _cooperative_cpu_blocks(monkeypatch, family, 40, 7 * 15)  # shift-smem: rows 0..6 staged (fp32 case below)
    for shape in ((3, 12, 14), (2, 45, 20)):
        g = torch.Generator().manual_seed(shape[1])
        scores = torch.randn(shape, generator=g, dtype=torch.float64) * 2
        rm, cm = random_masks(*shape, g, p=0.8)
        rm[0, :3] = True
        if shape[0] > 2:
            cm[2] = False  # a fully padded matrix among real ones
        grad = torch.randn((shape[0], shape[1] + 1, shape[2] + 1), generator=g, dtype=torch.float64)
        got = _warp_run(scores, 0.6, 7, rm, cm, grad)
        s = scores.clone().requires_grad_()
        a = torch.tensor(0.6, dtype=torch.float64, requires_grad=True)
        out = ops.log_sinkhorn(s, a, 7, rm, cm, backend="torch")
        torch.autograd.backward(out, grad * (out > FILL / 2))
        for x, y in zip(got, (out.detach(), s.grad, a.grad)):
            torch.testing.assert_close(x, y, rtol=1e-11, atol=1e-11)
        s32 = scores.float()
        got32 = ops.log_sinkhorn(s32, 0.6, 7, rm, cm, backend="warp")
        torch.testing.assert_close(got32, ops.log_sinkhorn(s32, 0.6, 7, rm, cm, backend="torch"),
                                   rtol=1e-5, atol=1e-5)


@pytest.mark.usefixtures("kernels_on_cpu")
@pytest.mark.parametrize("scale", [1.0, 300.0])
def test_staged_sliced_rows_cooperative(monkeypatch, scale):
    """The staged family's CUDA layout on cooperative CPU blocks (64 threads): fp32 rows 0..7 staged, the
    other 14 rows split over 4 threads each (8 + 1 + 4 * 14 = 65 lanes would not fit, so 3 slices: 8 + 1 +
    42 = 51), forward and gradients against float64 torch autograd; scale 300 makes the shifted sums leave
    their window so lines fall back to the exact log-sum-exp."""
    _cooperative_cpu_blocks(monkeypatch, "staged", 64, 8 * 19)  # N = 18: row stride 19, rows 0..7 staged
    g = torch.Generator().manual_seed(5)
    scores = (torch.rand((3, 22, 18), generator=g, dtype=torch.float64) * 2 - 1) * scale
    rm, cm = random_masks(3, 22, 18, g, p=0.8)
    cm[1] = False
    grad = torch.randn((3, 23, 19), generator=g, dtype=torch.float64)


    # the staged partial-sum tile has STAGED_PARTS - 1 lane slots: wider CPU blocks are capped
    monkeypatch.setattr(bind, "CPU_BLOCK_DIM", 1024)
    cpu = torch.device("cpu")
    assert bind._block_dim(cpu, "staged") == 512 and bind._block_dim(cpu, "sliced") == 1024
    monkeypatch.setattr(bind, "CPU_BLOCK_DIM", 64)
    s32 = scores.float().double()  # the fp32 values, so both sides see the same scores
    got = _warp_run(s32.float(), 0.4, 12, rm, cm, grad.float())
    want_s = s32.clone().requires_grad_()
    want_a = torch.tensor(0.4, dtype=torch.float64, requires_grad=True)
    out = ops.log_sinkhorn(want_s, want_a, 12, rm, cm, backend="torch")
    torch.autograd.backward(out, grad * (out > FILL / 2))
    tol = 2e-5 * scale
    torch.testing.assert_close(got[0].double(), out.detach(), rtol=1e-5, atol=tol)
    # fp32 conditioning: at scale 300 every fp32 family is 2e-4..1e-3 off the fp64 gradients (duals of
    # magnitude ~300 carry an ulp of 3e-5 each, amplified along the near-permutation transport)
    torch.testing.assert_close(got[1].double(), want_s.grad, rtol=1e-4, atol=max(1e-4, 1e-5 * scale))
    torch.testing.assert_close(got[2].double(), want_a.grad, rtol=1e-4, atol=1e-3)


@pytest.mark.usefixtures("cpu_path")
def test_gradcheck_float64_warp():
    g = torch.Generator().manual_seed(3)
    scores = torch.randn((2, 3, 4), generator=g, dtype=torch.float64, requires_grad=True)
    alpha = torch.tensor(0.3, dtype=torch.float64, requires_grad=True)
    rm = torch.tensor([[True, True, True], [True, False, True]])
    cm = torch.tensor([[True, True, True, True], [False, True, True, True]])
    fn = lambda s, a: ops.log_sinkhorn(s, a, 4, rm, cm, backend="warp")  # noqa: E731
    assert torch.autograd.gradcheck(fn, (scores, alpha), eps=1e-6, atol=1e-6)


@pytest.mark.usefixtures("cpu_path")
def test_grads_float64_match_reference_autograd_exactly():
    g = torch.Generator().manual_seed(4)
    scores = torch.randn((3, 6, 5), generator=g, dtype=torch.float64) * 4
    rm, cm = random_masks(3, 6, 5, g)
    grad = torch.randn((3, 7, 6), generator=g, dtype=torch.float64)
    grads = []
    for be in ("torch", "warp"):
        s = scores.clone().requires_grad_()
        a = torch.tensor(1.0, dtype=torch.float64, requires_grad=True)
        torch.autograd.backward(ops.log_sinkhorn(s, a, 50, rm, cm, backend=be), grad)
        grads.append((s.grad, a.grad))
    torch.testing.assert_close(grads[1][0], grads[0][0], rtol=1e-9, atol=1e-10)
    torch.testing.assert_close(grads[1][1], grads[0][1], rtol=1e-9, atol=1e-10)


@pytest.mark.usefixtures("cpu_path")
@pytest.mark.parametrize("backend", ["torch", "warp"])
def test_marginals_after_convergence(backend):
    g = torch.Generator().manual_seed(5)
    scores = torch.randn((3, 12, 9), generator=g, dtype=torch.float64)
    rm, cm = random_masks(3, 12, 9, g, p=0.8)
    out = ops.log_sinkhorn(scores, 1.0, 300, rm, cm, backend=backend)
    p = out.exp()
    for k in range(3):
        m, n = int(rm[k].sum()), int(cm[k].sum())
        rows = torch.cat([rm[k], torch.tensor([True])])
        cols = torch.cat([cm[k], torch.tensor([True])])
        sub = p[k][rows][:, cols]
        want_rows = torch.cat([torch.ones(m), torch.tensor([float(n)])]).double()
        want_cols = torch.cat([torch.ones(n), torch.tensor([float(m)])]).double()
        torch.testing.assert_close(sub.sum(0), want_cols, rtol=1e-9, atol=1e-9)  # exact after a v update
        torch.testing.assert_close(sub.sum(1), want_rows, rtol=1e-6, atol=1e-6)
        assert (p[k][~rows] == 0).all() and (p[k][:, ~cols] == 0).all()


@pytest.mark.usefixtures("cpu_path")
def test_masked_entries_are_fill_and_ignored():
    g = torch.Generator().manual_seed(6)
    scores = torch.randn((2, 6, 5), generator=g)
    rm = torch.tensor([[True] * 4 + [False] * 2, [True] * 6])
    cm = torch.tensor([[True] * 5, [True, False, True, True, False]])
    garbage = scores.clone()
    garbage[0, 4:] = 1e6
    garbage[1, :, 1] = -3e7
    for be in ("torch", "warp"):
        out = ops.log_sinkhorn(scores, 1.0, 20, rm, cm, backend=be)
        out_g = ops.log_sinkhorn(garbage, 1.0, 20, rm, cm, backend=be)
        torch.testing.assert_close(out_g, out)
        assert (out[0, 4:6] == FILL).all() and (out[1, :, [1, 4]] == FILL).all()
        # masking = cropping: the valid sub-problem alone gives the same values
        crop = ops.log_sinkhorn(scores[:1, :4], 1.0, 20, backend=be)
        torch.testing.assert_close(out[0, [0, 1, 2, 3, 6]], crop[0], rtol=1e-5, atol=1e-5)


@pytest.mark.usefixtures("cpu_path")
@pytest.mark.parametrize("which", ["rows", "cols", "both"])
def test_fully_padded_matrix(which):
    g = torch.Generator().manual_seed(7)
    scores = torch.randn((3, 5, 4), generator=g, dtype=torch.float64)
    rm = torch.ones((3, 5), dtype=torch.bool)
    cm = torch.ones((3, 4), dtype=torch.bool)
    if which in ("rows", "both"):
        rm[1] = False
    if which in ("cols", "both"):
        cm[1] = False
    results = []
    for be in ("torch", "warp"):
        s = scores.clone().requires_grad_()
        a = torch.tensor(1.0, dtype=torch.float64, requires_grad=True)
        out = ops.log_sinkhorn(s, a, 10, rm, cm, backend=be)
        assert not torch.isnan(out).any()
        assert (out[1] == FILL).all()
        (out * (out > FILL / 2)).sum().backward()
        assert torch.isfinite(s.grad).all() and (s.grad[1] == 0).all() and torch.isfinite(a.grad)
        results.append((out.detach(), s.grad))
        alone = ops.log_sinkhorn(scores[[0, 2]], 1.0, 10, backend=be)
        torch.testing.assert_close(out[[0, 2]].detach(), alone)
    torch.testing.assert_close(results[1][0], results[0][0])
    torch.testing.assert_close(results[1][1], results[0][1])


@pytest.mark.usefixtures("cpu_path")
@pytest.mark.parametrize("shape", [(2, 0, 3), (2, 3, 0), (0, 4, 4), (1, 0, 0)])
def test_empty_dimensions(shape):
    scores = torch.randn(shape, requires_grad=True)
    for be in ("torch", "warp"):
        out = ops.log_sinkhorn(scores, 1.0, 5, backend=be)
        assert out.shape == (shape[0], shape[1] + 1, shape[2] + 1)
        assert (out == FILL).all()
        out.sum().backward()
        assert scores.grad is None or (scores.grad == 0).all()


@pytest.mark.usefixtures("cpu_path")
@pytest.mark.parametrize("scale", [1e2, 1e4])
def test_extreme_scores(scale):
    g = torch.Generator().manual_seed(8)
    scores = (torch.rand((2, 9, 7), generator=g) * 2 - 1) * scale
    scores[0, 0, 0] = scale
    scores[1, 3] = -scale
    ref64 = torch.as_tensor(numpy_sinkhorn(scores.double().numpy(), 1.0, 20))
    for be in ("torch", "warp"):
        s = scores.clone().requires_grad_()
        out = ops.log_sinkhorn(s, 1.0, 20, backend=be)
        assert torch.isfinite(out).all()
        # fp32 Z + u + v cancels values of size ~scale: error scales with it
        torch.testing.assert_close(out.double(), ref64, rtol=0, atol=scale * 2e-6)
        out.logsumexp((1, 2)).sum().backward()
        assert torch.isfinite(s.grad).all()
        col = out.double().exp().sum(1)
        torch.testing.assert_close(col, torch.tensor([1.0] * 7 + [9.0]).double().expand(2, -1),
                                   rtol=1e-3, atol=1e-3)


@pytest.mark.usefixtures("cpu_path")
def test_alpha_float_equals_tensor_and_alpha_gradient():
    g = torch.Generator().manual_seed(9)
    scores = torch.randn((2, 4, 6), generator=g, dtype=torch.float64)
    for be in ("torch", "warp"):
        a = torch.tensor(0.25, dtype=torch.float64, requires_grad=True)
        out_t = ops.log_sinkhorn(scores, a, 8, backend=be)
        torch.testing.assert_close(out_t.detach(), ops.log_sinkhorn(scores, 0.25, 8, backend=be))
        (ga,) = torch.autograd.grad(out_t[:, -1, :].sum() + out_t[:, :-1, -1].sum(), [a])
        h = 1e-6
        num = [(ops.log_sinkhorn(scores, 0.25 + d, 8, backend=be)) for d in (h, -h)]
        f = [x[:, -1, :].sum() + x[:, :-1, -1].sum() for x in num]
        assert abs(float(ga) - float(f[0] - f[1]) / (2 * h)) < 1e-5
        a1 = torch.tensor([0.25], dtype=torch.float64)
        torch.testing.assert_close(ops.log_sinkhorn(scores, a1, 8, backend=be), out_t.detach())


@pytest.mark.usefixtures("cpu_path")
def test_no_grad_path_matches_grad_path_and_is_deterministic():
    g = torch.Generator().manual_seed(10)
    scores = torch.randn((3, 10, 12), generator=g)
    rm, cm = random_masks(3, 10, 12, g)
    with torch.no_grad():
        a = ops.log_sinkhorn(scores, 1.0, 15, rm, cm, backend="warp")
    s = scores.clone().requires_grad_()
    b = ops.log_sinkhorn(s, 1.0, 15, rm, cm, backend="warp")
    assert torch.equal(a, b.detach())
    g1 = torch.autograd.grad(b.exp().sum(), [s])[0]
    b2 = ops.log_sinkhorn(s, 1.0, 15, rm, cm, backend="warp")
    g2 = torch.autograd.grad(b2.exp().sum(), [s])[0]
    assert torch.equal(g1, g2)


@pytest.mark.usefixtures("cpu_path")
def test_module_learns_alpha():
    mod = LearnableLogOptimalTransport(num_iters=10, alpha_init=1.0).double()
    assert isinstance(mod.alpha, torch.nn.Parameter) and float(mod.alpha.detach()) == 1.0
    scores = torch.randn((2, 5, 6), dtype=torch.float64)
    out = mod(scores)
    assert out.shape == (2, 6, 7)
    out[:, -1, :-1].sum().backward()
    assert mod.alpha.grad is not None and float(mod.alpha.grad) != 0.0
    with pytest.raises(ValueError, match="num_iters"):
        LearnableLogOptimalTransport(num_iters=0)


@pytest.mark.parametrize(
    "kwargs, err, match",
    [
        (dict(scores=[[1.0]]), TypeError, "scores"),
        (dict(scores=torch.ones((2, 3, 4), dtype=torch.int64)), TypeError, "scores"),
        (dict(scores=torch.ones((3, 4))), ValueError, "scores"),
        (dict(scores=torch.tensor([[[1.0, float("nan")]]])), ValueError, "scores"),
        (dict(scores=torch.tensor([[[1.0, float("inf")]]])), ValueError, "scores"),
        (dict(alpha="1"), TypeError, "alpha"),
        (dict(alpha=True), TypeError, "alpha"),
        (dict(alpha=float("nan")), ValueError, "alpha"),
        (dict(alpha=torch.ones(2)), ValueError, "alpha"),
        (dict(alpha=torch.tensor(1.0, dtype=torch.float64)), TypeError, "alpha"),
        (dict(alpha=torch.tensor(1)), TypeError, "alpha"),
        (dict(alpha=torch.tensor(float("inf"))), ValueError, "alpha"),
        (dict(num_iters=0), ValueError, "num_iters"),
        (dict(num_iters=2.5), TypeError, "num_iters"),
        (dict(row_mask=torch.ones((2, 3))), TypeError, "row_mask"),
        (dict(row_mask=torch.ones((2, 4), dtype=torch.bool)), ValueError, "row_mask"),
        (dict(col_mask=torch.ones((2, 3), dtype=torch.bool)), ValueError, "col_mask"),
        (dict(col_mask=torch.ones((3, 4), dtype=torch.bool)), ValueError, "col_mask"),
        (dict(backend="nope"), ValueError, "backend"),
    ],
)
def test_bad_input(kwargs, err, match):
    args = dict(scores=torch.zeros((2, 3, 4)), alpha=1.0, num_iters=3, row_mask=None, col_mask=None)
    backend = kwargs.pop("backend", "warp")
    args.update(kwargs)
    with pytest.raises(err, match=match):
        ops.log_sinkhorn(**args, backend=backend)


@pytest.mark.cuda
@pytest.mark.parametrize("family", ALL_FAMILIES)
@pytest.mark.parametrize("shape", [(3, 20, 17), (16, 256, 256), (4, 300, 290), (2, 1, 1), (3, 1100, 40),
                                   (2, 64, 64), (2, 128, 128)])
def test_cuda_parity(shape, family, monkeypatch):
    """Warp on CUDA (multi-thread blocks, real barriers) against the torch reference, fp32 and fp64, for
    every kernel family (lines = the default: a warp per line, lines longer than 256 in several chunks;
    sliced: 1100 rows > 1024 threads run in chunks; serial)."""

    monkeypatch.setattr(bind, "FAMILY", family)
    g = torch.Generator().manual_seed(11)
    for dtype, tol in ((torch.float32, 2e-4), (torch.float64, 1e-9)):
        scores = (torch.randn(shape, generator=g, dtype=dtype) * 3).cuda()
        rm, cm = (x.cuda() for x in random_masks(*shape, g, p=0.85))
        if shape[0] > 2:
            rm[0] = False  # a fully padded matrix among real ones
        grad = torch.randn((shape[0], shape[1] + 1, shape[2] + 1), generator=g, dtype=dtype).cuda()
        res = []
        for be in ("torch", "warp"):
            s = scores.clone().requires_grad_()
            a = torch.tensor(0.8, dtype=dtype, device="cuda", requires_grad=True)
            out = ops.log_sinkhorn(s, a, 100, rm, cm, backend=be)
            torch.autograd.backward(out, grad * (out > FILL / 2))
            res.append((out.detach(), s.grad, a.grad))
        (o1, s1, a1), (o2, s2, a2) = res
        torch.testing.assert_close(o2, o1, rtol=tol, atol=tol * 10)
        torch.testing.assert_close(s2, s1, rtol=tol * 10, atol=tol * 10)
        torch.testing.assert_close(a2, a1, rtol=tol * 10, atol=tol * 100)
        with torch.no_grad():
            again = ops.log_sinkhorn(scores, 0.8, 100, rm, cm, backend="warp")
        assert torch.equal(again, o2)
