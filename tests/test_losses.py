"""Losses and ground truth of MIRETR: circle loss, NLL labels, mask loss (no double sigmoid), targets."""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from miretr_fast.model import Targets, build_targets, circle_loss, get_config, mask_loss, nll_loss
from miretr_fast.model.losses import (point_match_labels, sample_gt_correspondence_slots,
                                     targets_from_collate)

CFG = get_config("tiny").loss


def _targets(pairs, overlaps, n, k=1):
    pairs = torch.tensor(pairs, dtype=torch.long).view(-1, 2)
    return Targets(node_corr=pairs, node_corr_overlaps=torch.tensor(overlaps, dtype=torch.float32),
                   node_corr_instance=torch.zeros(len(pairs), dtype=torch.long),
                   ref_node_instance=torch.zeros(n, dtype=torch.long), gt_masks=torch.ones(n, k, dtype=torch.bool))


def test_circle_loss_rewards_matching_features():
    g = torch.Generator().manual_seed(0)
    n = 6
    t = _targets([[i, i] for i in range(n)], [0.8] * n, n)
    good = torch.eye(n)  # positives identical, negatives orthogonal (distance sqrt 2)
    bad = torch.randn(n, n, generator=g)
    lg = circle_loss(good, good.clone(), t, CFG)
    lb = circle_loss(bad, torch.randn(n, n, generator=g), t, CFG)
    assert torch.isfinite(lg) and torch.isfinite(lb) and lg < lb
    # hand check at the optimum: positives at distance 0 (< optimum 0.1) and negatives at sqrt(2) (> 1.4) get
    # weight 0, so each of the n entries of both log-sum-exps is 0: loss = softplus(2 log n) / 24
    torch.testing.assert_close(lg, torch.tensor(math.log(1 + n * n) / CFG.log_scale))
    x = bad.clone().requires_grad_(True)
    circle_loss(x, bad.flip(0), t, CFG).backward()
    assert torch.isfinite(x.grad).all() and x.grad.abs().sum() > 0


def test_circle_loss_without_positives_is_zero_with_gradient():
    x = torch.randn(4, 5, requires_grad=True)
    loss = circle_loss(x, torch.randn(3, 5), _targets([], [], 4), CFG)
    assert float(loss.detach()) == 0.0
    loss.backward()
    assert x.grad is not None


def test_mask_loss_single_sigmoid_and_dice():
    logits = torch.tensor([[2.0, -1.0, 0.5], [0.0, 3.0, -2.0]])
    gt = torch.tensor([[True, False, True], [False, True, True]])
    valid = torch.tensor([[True, True, True], [True, True, False]])
    rows = torch.tensor([0, 1])
    bce, dice = mask_loss([logits, logits], gt, valid, rows)
    p = torch.sigmoid(logits)
    y = gt.float()
    manual = -(y * torch.log(p) + (1 - y) * torch.log(1 - p))
    expect_bce = manual[valid].mean()
    torch.testing.assert_close(bce, expect_bce)
    pv, yv = p * valid, y * valid
    expect_dice = (1 - (2 * (pv * yv).sum(1) + 1) / (pv.sum(1) + yv.sum(1) + 1)).mean()
    torch.testing.assert_close(dice, expect_dice)
    # the authors' double sigmoid would give a different value
    double = F.binary_cross_entropy_with_logits(p[valid], y[valid])
    assert not torch.isclose(bce, double)
    # near-perfect logits give near-zero BCE and Dice
    perfect = torch.where(gt, 20.0, -20.0)
    b2, d2 = mask_loss([perfect], gt, valid, rows)
    assert b2 < 1e-6 and d2 < 0.2  # Dice smoothing keeps it above 0 for small masks


def test_point_match_labels_and_nll():
    ref = torch.tensor([[[0.0, 0, 0], [1.0, 0, 0], [5.0, 5, 5]]])
    src = torch.tensor([[[0.0, 0, 0], [1.0, 0.0, 0.0], [9.0, 9, 9]]])
    rmask = torch.tensor([[True, True, True]])
    smask = torch.tensor([[True, True, False]])
    eye = torch.eye(4)[None]
    lab = point_match_labels(ref, src, rmask, smask, eye, 0.1)
    expect = torch.zeros(1, 4, 4, dtype=torch.bool)
    expect[0, 0, 0] = expect[0, 1, 1] = True
    expect[0, 2, 3] = True  # unmatched valid row -> dustbin column
    assert torch.equal(lab, expect)  # invalid column 2 gets no label
    scores = torch.log(torch.full((1, 4, 4), 0.25))
    torch.testing.assert_close(nll_loss(scores, lab), torch.tensor(math.log(4.0)))
    assert float(nll_loss(scores, torch.zeros_like(lab))) == 0.0


def test_build_targets_recovers_instances_and_pairs():
    # model: 4 nodes with 3-point patches; scene: two copies under known poses + 1 background node
    g = torch.Generator().manual_seed(0)
    src_nodes = torch.tensor([[0.0, 0, 0], [0.02, 0, 0], [0, 0.02, 0], [0, 0, 0.02]])
    offs = torch.randn(4, 3, 3, generator=g) * 0.002
    src_points = (src_nodes[:, None] + offs).reshape(-1, 3)
    src_patches = (torch.arange(12).view(4, 3), torch.ones(4, 3, dtype=torch.bool))
    poses = torch.eye(4).repeat(2, 1, 1)
    poses[1, :3, 3] = torch.tensor([0.2, 0, 0])
    ref_nodes = torch.cat([src_nodes, src_nodes + poses[1, :3, 3], torch.tensor([[0.5, 0.5, 0.5]])])
    ref_points = torch.cat([src_points, src_points + poses[1, :3, 3], torch.tensor([[0.5, 0.5, 0.5]] * 3)])
    ref_patches = (torch.arange(27).view(9, 3), torch.ones(9, 3, dtype=torch.bool))
    ref_knn = torch.tensor([[i, (i + 1) % 9] for i in range(9)])
    t = build_targets(ref_nodes, src_nodes, ref_points, src_points, ref_patches, src_patches, poses, ref_knn, CFG)
    assert t.ref_node_instance.tolist() == [0, 0, 0, 0, 1, 1, 1, 1, -1]
    full = t.node_corr_overlaps > 0.99
    got = {(int(a), int(b), int(k)) for (a, b), k in zip(t.node_corr[full], t.node_corr_instance[full])}
    assert got == {(i, i, 0) for i in range(4)} | {(4 + i, i, 1) for i in range(4)}
    assert t.gt_masks[3].tolist() == [True, False] and t.gt_masks[8].tolist() == [True, False]
    sel, valid = sample_gt_correspondence_slots(t, CFG, torch.Generator().manual_seed(0))
    assert bool(valid.any()) and (t.node_corr_overlaps[sel[valid]] > CFG.positive_overlap).all()
    # the collate's ground truth gives the same targets over the same kNN
    gt = {"node_corr": t.node_corr, "node_corr_overlap": t.node_corr_overlaps,
          "node_corr_instance": t.node_corr_instance, "node_labels": t.ref_node_instance}
    t2 = targets_from_collate(gt, ref_knn)
    assert torch.equal(t2.gt_masks, t.gt_masks)


def test_gt_correspondence_slots_sample_positives_uniformly_in_a_host_known_size():
    """P = min(N_g, #correspondences) slots; the positives first (at most P, distinct, uniform without
    replacement), marked valid; the other slots invalid."""
    cfg = get_config("tiny").loss  # N_g = 16
    overlaps = [0.9, 0.05, 0.3, 0.0, 0.5, 0.2, 0.01]  # 4 positives (> 0.1)
    t = _targets([[i, i] for i in range(7)], overlaps, 7)
    sel, valid = sample_gt_correspondence_slots(t, cfg, torch.Generator().manual_seed(0))
    assert sel.shape == valid.shape == (7,) and valid.dtype == torch.bool
    assert sorted(sel.tolist()) == list(range(7))
    assert valid.tolist() == [True] * 4 + [False] * 3
    assert set(sel[valid].tolist()) == {0, 2, 4, 5}
    # N_g below the positives: a uniform subset of them, every slot valid
    small = type(cfg)(**{**cfg.__dict__, "num_gt_correspondences": 2})
    picks = torch.zeros(7)
    g = torch.Generator().manual_seed(1)
    for _ in range(3000):
        sel, valid = sample_gt_correspondence_slots(t, small, g)
        assert sel.shape == (2,) and bool(valid.all()) and sel[0] != sel[1]
        picks[sel] += 1
    assert torch.equal(picks[[1, 3, 6]], torch.zeros(3))
    torch.testing.assert_close(picks[[0, 2, 4, 5]] / 3000, torch.full((4,), 0.5), atol=0.04, rtol=0)
    # no correspondence at all: no slot
    empty = _targets([], [], 3)
    sel, valid = sample_gt_correspondence_slots(empty, cfg)
    assert sel.numel() == 0 and valid.numel() == 0


def test_mask_loss_row_valid_is_the_loss_of_the_valid_rows():
    g = torch.Generator().manual_seed(2)
    n, k = 8, 4
    logits = [torch.randn(n, k, generator=g, requires_grad=True) for _ in range(2)]
    gt = torch.rand(n, k, generator=g) > 0.5
    valid = torch.rand(n, k, generator=g) > 0.2
    rows = torch.tensor([0, 3, 5, 6, 1])
    row_valid = torch.tensor([True, False, True, True, False])
    got = mask_loss(logits, gt, valid, rows, row_valid)
    want = mask_loss(logits, gt, valid, rows[row_valid])
    for a, b in zip(got, want):
        torch.testing.assert_close(a, b)
    none = mask_loss(logits, gt, valid, rows, torch.zeros(5, dtype=torch.bool))
    assert all(float(x) == 0.0 for x in none)
    sum(none).backward()  # a gradient path, all zeros
    assert all(torch.equal(l.grad, torch.zeros_like(l)) for l in logits)
