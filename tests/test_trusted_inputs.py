"""ops.trusted_inputs: the value checks that read tensor data (a host synchronisation each on CUDA) are skipped
inside it and only there; type/shape checks still run; the model's forward and the losses read nothing back."""
from __future__ import annotations

import math
import threading

import pytest
import torch
from torch.utils._python_dispatch import TorchDispatchMode

from miretr_fast import ops
from miretr_fast.model import MIRETR, circle_loss, get_config, nll_loss
from miretr_fast.ops import _validate as check
from test_losses import _targets
from test_model import make_batch

HOST_READS = {"_local_scalar_dense", "is_nonzero", "nonzero", "aminmax"}  # aminmax: the validators' value pass


class HostReads(TorchDispatchMode):
    """Records the dispatched ops that read device data back to the host (or that only the validators use)."""

    def __init__(self):
        super().__init__()
        self.seen: list[str] = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        name = func.__name__.split(".")[0]
        bool_index = name == "index" and any(t is not None and t.dtype == torch.bool for t in args[1])
        if name in HOST_READS or bool_index:
            self.seen.append(name + ("[bool]" if bool_index else ""))
        return func(*args, **(kwargs or {}))


def test_value_checks_skipped_only_inside():
    bad = torch.tensor([[0.0, math.nan, 0.0]])
    with pytest.raises(ValueError, match="NaN or inf"):
        ops.grid_subsample(bad, torch.tensor([1]), 0.1)
    with pytest.raises(ValueError, match="values must lie"):
        check.index_tensor(torch.tensor([[3]]), "idx", (1, 1), 2)
    with ops.trusted_inputs():
        assert not check.values_checked()
        assert check.points(bad) is bad
        check.index_tensor(torch.tensor([[3]]), "idx", (1, 1), 2)
        check.lengths(torch.tensor([5]), "lengths", 1, torch.device("cpu"))  # sum not checked either
        # type, dtype and shape checks still run
        with pytest.raises(TypeError, match="float32 or float64"):
            check.points(torch.zeros(2, 3, dtype=torch.int32))
        with pytest.raises(ValueError, match="shape"):
            check.points(torch.zeros(2, 4))
        with pytest.raises(TypeError, match="integer tensor"):
            check.index_tensor(torch.zeros(1, 1), "idx", (1, 1), 2)
    assert check.values_checked()


def test_nesting_exceptions_and_threads():
    with ops.trusted_inputs():
        with ops.trusted_inputs():
            pass
        assert not check.values_checked()  # the inner block restored the outer state
        seen = []
        t = threading.Thread(target=lambda: seen.append(check.values_checked()))
        t.start()
        t.join()
        assert seen == [True]  # another thread still checks
    with pytest.raises(RuntimeError):
        with ops.trusted_inputs():
            raise RuntimeError("boom")
    assert check.values_checked()


def test_model_forward_reads_only_what_it_needs():
    """A forward dispatches no validator pass; its host reads are the few that size tensors (on CPU also the
    tolist reads of the backends, which this mode does not see)."""
    cfg = get_config("tiny")
    torch.manual_seed(0)
    model = MIRETR(cfg).eval()
    batch = make_batch(cfg)
    mode = HostReads()
    with torch.no_grad(), mode:
        model(batch, generator=torch.Generator().manual_seed(0))
    assert "aminmax" not in mode.seen, mode.seen
    assert len(mode.seen) <= 4, mode.seen  # the superpoint matching's top-k filter and the geodesic sizing
    assert check.values_checked()


def test_losses_have_no_host_reads():
    g = torch.Generator().manual_seed(1)
    t = _targets([[0, 0], [1, 2], [3, 1]], [0.8, 0.5, 0.05], 4)
    ref, src = torch.randn(4, 8, generator=g), torch.randn(3, 8, generator=g)
    scores = torch.randn(2, 4, 5, generator=g).log_softmax(-1)
    labels = torch.rand(2, 4, 5, generator=g) < 0.3
    mode = HostReads()
    with mode:
        c = circle_loss(ref, src, t, get_config("tiny").loss)
        n = nll_loss(scores, labels)
    assert mode.seen == []
    assert torch.isfinite(c) and c > 0
    torch.testing.assert_close(n, -scores[labels].mean())


def test_pose_and_procrustes_ops_skip_their_device_checks_inside():
    """The warp pose / Procrustes ops validate data on the device with one host read (their ``unchecked``
    entries); inside trusted_inputs they take the plain entries (no read) and give identical results."""
    from miretr_fast.bindings import poses as bposes
    from miretr_fast.bindings import procrustes as bproc

    g = torch.Generator().manual_seed(3)
    c, p = 5, 40
    q = torch.nn.functional.normalize(torch.randn(c, 4, generator=g, dtype=torch.float64), dim=1)
    w, x, y, z = q.unbind(1)
    rot = torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
                       2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
                       2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], 1).view(c, 3, 3)
    trans = torch.randn(c, 3, generator=g, dtype=torch.float64) * 0.1
    src = torch.randn(c * p, 3, generator=g, dtype=torch.float64) * 0.05
    ref = torch.einsum("cij,cpj->cpi", rot, src.view(c, p, 3)).reshape(-1, 3) + trans.repeat_interleave(p, 0)
    weights = torch.rand(c * p, generator=g, dtype=torch.float64)
    lengths = torch.full((c,), p)
    pts = src[:p]

    def run():
        return [
            ops.transform_points(rot, trans, pts, backend="warp"),
            ops.count_inliers(rot, trans, src, ref, 0.01, backend="warp"),
            ops.pairwise_add(rot, trans, pts, backend="warp"),
            ops.add_metric(rot, trans, rot.flip(0), trans.flip(0), pts, backend="warp"),
            *ops.refine_poses(rot, trans, src, ref, weights, lengths, 0.01, 2, backend="warp"),
            *ops.weighted_procrustes(src, ref, weights, lengths, backend="warp"),
        ]

    checked = run()

    def no_read(*args, **kwargs):
        raise AssertionError("a device-side validation read ran inside trusted_inputs")

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(bposes.Checks, "raise_if_bad", no_read)
        mp.setattr(bproc, "raise_flags", no_read)
        mp.setattr(bproc, "check_correspondences", no_read)
        with ops.trusted_inputs():
            trusted = run()
        with pytest.raises(AssertionError, match="inside trusted_inputs"):
            run()  # outside, the checks do run (so the patch above is effective)
    for a, b in zip(checked, trusted):
        assert torch.equal(a, b)


def test_pair_sizes_in_one_read_and_checked():
    from miretr_fast.model.miretr import _split_pairs

    assert _split_pairs((torch.tensor([5, 3]), "a"), (torch.tensor([9, 4]), "b")) == [5, 3, 9, 4]
    with pytest.raises(ValueError, match="b must hold 2 clouds"):
        _split_pairs((torch.tensor([5, 3]), "a"), (torch.tensor([9, 4, 1]), "b"))


def test_neighbour_ops_check_values_in_one_read(monkeypatch):
    """radius_search / knn / radius_count check both clouds' coordinates and both lengths in ONE host read
    (a self search reads its points once), and each bad value still gets its own message."""
    reads = []
    real = torch.Tensor.tolist

    def counting(self):
        reads.append(self.numel())
        return real(self)

    g = torch.Generator().manual_seed(0)
    pts = torch.rand(50, 3, generator=g)
    q = torch.rand(20, 3, generator=g)
    lengths = torch.tensor([30, 20])
    with monkeypatch.context() as mp:
        mp.setattr(torch.Tensor, "tolist", counting)
        check.stacked_values([(pts, "q"), (pts, "s")], [(lengths, "ql", 50), (lengths, "sl", 50)])
        assert reads == [2 + 2 + 2]  # one aminmax pair (same tensor once) and both lengths
        reads.clear()
        check.stacked_values([(q, "q"), (pts, "s")], [(torch.tensor([12, 8]), "ql", 20), (lengths, "sl", 50)])
        assert reads == [4 + 2 + 2]
        reads.clear()
        with ops.trusted_inputs():
            check.stacked_values([(q, "q")], [(lengths, "sl", 50)])
        assert reads == []
    bad = pts.clone()
    bad[3, 1] = math.inf
    with pytest.raises(ValueError, match="s_points contains NaN or inf"):
        ops.radius_search(q, bad, torch.tensor([12, 8]), lengths, 0.1, 4, backend="torch")
    with pytest.raises(ValueError, match="q_points contains NaN or inf"):
        ops.knn(bad, pts, 3, lengths, lengths, backend="torch")
    with pytest.raises(ValueError, match="q_lengths must sum to 20"):
        ops.radius_count(q, pts, torch.tensor([12, 9]), lengths, 0.1, backend="torch")
    with pytest.raises(ValueError, match="s_lengths must be non-negative"):
        ops.radius_search(q, pts, torch.tensor([12, 8]), torch.tensor([60, -10]), 0.1, 4, backend="torch")
