"""Inlier counting on the tensor cores (kernels.inliers_mma): the emulated build on the CPU (the same index
mapping, mask packing, stores, chunked counts and fused checks, with the MMA elements computed directly), and on
CUDA the 3xTF32 MMAs against the FMA kernels."""
from __future__ import annotations

import pytest
import torch

from miretr_fast import ops
from test_poses import _assert_counts_match, _inlier_case, _with_blocked


def _mma(fn, monkeypatch, m_tiles=2, target_warps=None, emulate=False):
    from miretr_fast.bindings import poses as bpo

    with monkeypatch.context() as m:
        m.setattr(bpo, "MMA", True)
        m.setattr(bpo, "MMA_M_TILES", m_tiles)
        m.setattr(bpo, "MMA_EMULATE", emulate)
        if target_warps is not None:
            m.setattr(bpo, "MMA_TARGET_WARPS", target_warps)
        return fn()


@pytest.mark.parametrize("m_tiles", [1, 2])
@pytest.mark.parametrize("c,p,target", [(1, 5, None), (7, 4, None), (17, 8, None), (40, 5000, None),
                                        (33, 1024, 1), (70, 2051, 1), (300, 4096, None), (5, 3, None),
                                        (48, 200, 2)])
def test_count_inliers_mma_emulated_matches_reference(c, p, target, m_tiles, monkeypatch):
    # P % 8 == 0: 64-bit mask stores (4096, 1024, 200, 8); else byte stores and a partial last group (5, 5000,
    # 2051, 3); C not a multiple of the 16 * m_tiles pose block; target 1 / 2: a chunk walks several groups
    # (one chunk, or two with a short last one), else one group per chunk (many atomics per row)
    rot, trans, src, ref = _inlier_case(c=c, p=p, seed=60 + c)
    want = ops.count_inliers(rot, trans, src, ref, 0.2, return_mask=True, backend="torch")
    got = _mma(lambda: ops.count_inliers(rot, trans, src, ref, 0.2, return_mask=True, backend="warp"), monkeypatch,
               m_tiles, target)
    assert got[1].shape == (c, p) and got[1].dtype == torch.bool and got[0].dtype == torch.int64
    _assert_counts_match(got, want, rot, trans, src, ref, 0.2)
    counts = _mma(lambda: ops.count_inliers(rot, trans, src, ref, 0.2, backend="warp"), monkeypatch, m_tiles, target)
    assert torch.equal(counts, got[0]) and counts.sum() > 0
    everything = _mma(lambda: ops.count_inliers(rot, trans, src, ref, 1e6, backend="warp"), monkeypatch, m_tiles,
                      target)
    assert everything.tolist() == [p] * c
    nothing = _mma(lambda: ops.count_inliers(rot, trans, src, ref + 1e3, 0.2, backend="warp"), monkeypatch, m_tiles,
                   target)
    assert nothing.tolist() == [0] * c


def test_mma_layout(monkeypatch):
    from miretr_fast.bindings import poses as bpo

    monkeypatch.setattr(bpo, "MMA_TARGET_WARPS", 16384)
    monkeypatch.setattr(bpo, "MMA_M_TILES", 2)
    assert bpo.mma_layout(100_000, 4096) == (3125, 22, 6)  # 128 groups in 6 chunks (the last short)
    assert bpo.mma_layout(1000, 4096) == (32, 1, 128)  # 32 pose blocks: a chunk per group
    assert bpo.mma_layout(1000, 70001) == (32, 5, 438)  # 2188 groups in 438 chunks of 5 (the last short)
    monkeypatch.setattr(bpo, "MMA_TARGET_WARPS", 1)
    assert bpo.mma_layout(100_000, 4096) == (3125, 128, 1)
    monkeypatch.setattr(bpo, "MMA_M_TILES", 1)
    assert bpo.mma_layout(17, 8)[:1] == (2,)
    monkeypatch.setattr(bpo, "MMA_M_TILES", 3)
    rot, trans, src, ref = _inlier_case(c=3, p=40)
    with pytest.raises(ValueError, match="no tensor-core counting kernel"):
        bpo._count_mma(rot, trans, src, ref, 0.1, False, False)


@pytest.mark.parametrize("m_tiles", [1, 2])
def test_count_inliers_mma_bad_input(m_tiles, monkeypatch):
    rot, trans, src, ref = _inlier_case(c=20, p=70)  # pose block 0 checks the points; 70: a partial last group

    def run(r=rot, t=trans, s=src, y=ref):
        return _mma(lambda: ops.count_inliers(r, t, s, y, 0.1, backend="warp"), monkeypatch, m_tiles)

    for i in (0, 37, 69):
        bad = src.clone()
        bad[i, i % 3] = float("nan")
        with pytest.raises(ValueError, match="src contains NaN"):
            run(s=bad)
        bad = ref.clone()
        bad[i, 2 - i % 3] = float("inf")
        with pytest.raises(ValueError, match="ref contains NaN"):
            run(y=bad)
    for i in (0, 9, 19):  # rows gid and gid + 8 of both tiles of the first pose block
        bad = rot.clone()
        bad[i, 2, 1] = float("nan")
        with pytest.raises(ValueError, match="R contains NaN"):
            run(r=bad)
        bad = trans.clone()
        bad[i, 1] = float("inf")
        with pytest.raises(ValueError, match="t contains NaN"):
            run(t=bad)
    assert int(run().sum()) > 0


@pytest.mark.cuda
@pytest.mark.parametrize("p", [4096, 32640, 70001])
@pytest.mark.parametrize("m_tiles,emulate", [(2, False), (1, False), (2, True)])
def test_cuda_count_inliers_mma_matches_blocked(p, m_tiles, emulate, monkeypatch):
    # 1001 poses: a partial last pose block; 70001: byte stores and a partial last group; 3xTF32 residuals must
    # agree with the FMA kernels away from the threshold (the emulated build isolates the MMA fragments)
    rot, trans, src, ref = (x.cuda() for x in _inlier_case(c=1001, p=p, seed=27))
    blocked = _with_blocked(lambda: ops.count_inliers(rot, trans, src, ref, 0.1, return_mask=True, backend="warp"))
    got = _mma(lambda: ops.count_inliers(rot, trans, src, ref, 0.1, return_mask=True, backend="warp"), monkeypatch,
               m_tiles, emulate=emulate)
    _assert_counts_match(got, blocked, rot, trans, src, ref, 0.1)
    assert int(got[0].sum()) > 1000
    for target in (1, 64):  # one chunk per pose block, then a few
        again = _mma(lambda: ops.count_inliers(rot, trans, src, ref, 0.1, backend="warp"), monkeypatch, m_tiles,
                     target, emulate)
        assert torch.equal(again, got[0])
    everything = _mma(lambda: ops.count_inliers(rot[:9], trans[:9], src, ref, 1e6, backend="warp"), monkeypatch,
                      m_tiles, emulate=emulate)
    assert everything.tolist() == [p] * 9
    bad = src.clone()
    bad[-1, 0] = float("inf")
    with pytest.raises(ValueError, match="src contains NaN"):
        _mma(lambda: ops.count_inliers(rot, trans, bad, ref, 0.1, backend="warp"), monkeypatch, m_tiles,
             emulate=emulate)


def _far_case():
    rot, trans, src, ref = _inlier_case(c=300, p=4096, seed=28)
    return rot, trans + 10.0 - (rot @ torch.full((3,), 10.0)), src + 10.0, ref + 10.0


def test_count_inliers_mma_emulated_split_far_from_the_origin(monkeypatch):
    # the emulated build forms the residuals with the MMAs' TF32 split and product order: ~10 m coordinates
    # (one TF32 product alone would be ~1e-2 off) and 0.1 m residuals agree with the float64 reference away
    # from the threshold (1e-4)
    rot, trans, src, ref = _far_case()
    want = ops.count_inliers(rot, trans, src, ref, 0.1, return_mask=True, backend="torch")
    got = _mma(lambda: ops.count_inliers(rot, trans, src, ref, 0.1, return_mask=True, backend="warp"), monkeypatch)
    _assert_counts_match(got, want, rot, trans, src, ref, 0.1)
    assert int(got[0].sum()) > 1000


@pytest.mark.cuda
def test_cuda_count_inliers_mma_far_from_the_origin(monkeypatch):
    # scene coordinates ~10 m from the origin with 0.1 m residuals: the split keeps ~2^-21 of each product
    rot, trans, src, ref = _far_case()
    args = [x.cuda() for x in (rot, trans, src, ref)]
    blocked = _with_blocked(lambda: ops.count_inliers(*args, 0.1, return_mask=True, backend="warp"))
    got = _mma(lambda: ops.count_inliers(*args, 0.1, return_mask=True, backend="warp"), monkeypatch)
    _assert_counts_match(got, blocked, rot, trans, src, ref, 0.1)
    assert int(got[0].sum()) > 1000
