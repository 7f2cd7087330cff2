"""Metrics on hand-computed cases."""
import numpy as np
import pytest
import torch

from miretr_fast import metrics as M


def rz(deg):
    a = np.deg2rad(deg)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])


def pose(r=np.eye(3), t=(0, 0, 0)):
    p = np.eye(4)
    p[:3, :3], p[:3, 3] = r, t
    return p


RING = np.stack([np.cos(np.linspace(0, 2 * np.pi, 36, endpoint=False)),
                 np.sin(np.linspace(0, 2 * np.pi, 36, endpoint=False)), np.zeros(36)], 1) * 0.05


def test_rre_rte_add():
    assert M.rre(rz(90), np.eye(3)) == pytest.approx(90.0)
    assert M.rre(torch.tensor(rz(30)), torch.tensor(rz(-15))) == pytest.approx(45.0)
    assert M.rte([0.003, 0.004, 0], [0, 0, 0]) == pytest.approx(0.005)
    pts = np.array([[0.0, 0, 0], [1.0, 0, 0]])
    assert M.add(pts, pose(t=(0.01, 0, 0)), pose()) == pytest.approx(0.01)
    # rotation by 180 deg about z: points move by 0 and 2 -> mean 1
    assert M.add(pts, pose(rz(180)), pose()) == pytest.approx(1.0)


def test_adds_is_zero_under_a_symmetry_and_add_is_not():
    est, gt = pose(rz(10)), pose()  # 10 deg = one ring step
    assert M.adds(RING, est, gt) == pytest.approx(0.0, abs=1e-12)
    assert M.add(RING, est, gt) == pytest.approx(2 * 0.05 * np.sin(np.deg2rad(5)))


def test_box_iou():
    cube = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], dtype=float)
    assert M.box_iou(cube, pose(t=(0.5, 0, 0)), pose()) == pytest.approx(0.5 / 1.5)
    assert M.box_iou(cube, pose(t=(2, 0, 0)), pose()) == 0.0


def test_registration_matches_thresholds():
    gt = np.stack([pose(), pose(t=(0.1, 0, 0))])
    est = np.stack([pose(rz(14.9), (0, 0, 0.005)), pose(rz(15.1)), pose(t=(0.1, 0.007, 0)), pose(t=(0.1, 0, 0.009))])
    m = M.registration_matches(est, gt, RING, symmetric=False, diameter=0.1, rte_threshold=0.008)
    np.testing.assert_array_equal(m, [[True, False], [False, False], [False, True], [False, False]])
    # symmetric: a 90 deg rotation of the ring is perfect (ADD-S 0), a 6 mm shift is > 0.1 * 0.05
    est_s = np.stack([pose(rz(90)), pose(t=(0.006, 0, 0))])
    ms = M.registration_matches(est_s, gt[:1], RING, symmetric=True, diameter=0.05, rte_threshold=0.008)
    np.testing.assert_array_equal(ms, [[True], [False]])
    # box-IoU pre-check (authors' evaluator) rejects a shifted box even when ADD-S passes
    ms2 = M.registration_matches(pose(t=(0.004, 0, 0)), gt[:1], RING, True, 0.05, 0.008)
    ms3 = M.registration_matches(pose(t=(0.004, 0, 0)), gt[:1], RING, True, 0.05, 0.008, box_iou_threshold=0.95)
    assert ms2[0, 0] and not ms3[0, 0]


def test_precision_recall_and_meter():
    m = np.array([[True, False], [True, False], [False, False]])
    assert M.precision_recall(m) == pytest.approx((2 / 3, 1 / 2))
    assert M.precision_recall(np.zeros((0, 3), bool)) == (0.0, 0.0)
    meter = M.RegistrationMeter(rte_threshold=0.008)
    gt = np.stack([pose(), pose(t=(0.1, 0, 0))])
    assert meter.update(gt[:1], gt, RING, False, 0.1, inlier_ratio_value=0.5) == pytest.approx((1.0, 0.5))
    assert meter.update(np.zeros((0, 4, 4)), gt, RING, False, 0.1, inlier_ratio_value=0.0) == (0.0, 0.0)
    s = meter.summary()
    assert s["MP"] == pytest.approx(0.5) and s["MR"] == pytest.approx(0.25)
    assert s["MF"] == pytest.approx(2 * 0.5 * 0.25 / 0.75) and s["IR"] == pytest.approx(0.25)
    with pytest.raises(ValueError, match="matches"):
        M.precision_recall(np.zeros((2, 0), bool))


def test_inlier_ratio():
    src = np.array([[0, 0, 0], [0, 0, 0], [1, 0, 0], [5, 5, 5.0]])
    ref = np.array([[0.001, 0, 0], [0.1, 0, 0], [11.0, 0, 0.004], [0, 0, 0.0]])
    gt = np.stack([pose(), pose(t=(10, 0, 0))])
    assert M.inlier_ratio(src, ref, gt, 0.005) == pytest.approx(0.5)
    assert M.inlier_ratio(np.zeros((0, 3)), np.zeros((0, 3)), gt, 0.005) == 0.0
    with pytest.raises(ValueError, match="same length"):
        M.inlier_ratio(src, ref[:2], gt, 0.005)


def test_mask_miou():
    pred = np.array([[1, 1, 0, 0], [0, 0, 0, 0], [1, 0, 1, 0]], bool)
    gt = np.array([[1, 0, 0, 0], [0, 0, 0, 0], [1, 0, 1, 1]], bool)
    assert M.mask_miou(pred, gt) == pytest.approx((1 / 2 + 2 / 3) / 2)
    valid = np.array([[1, 1, 1, 1], [1, 1, 1, 1], [1, 1, 1, 0]], bool)
    assert M.mask_miou(pred, gt, valid) == pytest.approx((1 / 2 + 1) / 2)


def test_bad_shapes():
    with pytest.raises(ValueError, match="gt_poses"):
        M.registration_matches(np.eye(4), np.eye(3), RING, False, 0.1, 0.008)
    with pytest.raises(ValueError, match="model_points"):
        M.add(np.zeros((3, 2)), np.eye(4), np.eye(4))
    with pytest.raises(ValueError, match="rte_threshold"):
        M.registration_matches(np.eye(4), np.eye(4), RING, False, 0.1, 0.0)


def _random_rotation(rng):
    q = rng.normal(size=4)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def _adds_brute(pts, est, gt):
    """ADD-S by explicit differences (the definition, no shortcuts)."""
    a = pts @ gt[:3, :3].T + gt[:3, 3]
    b = pts @ est[:3, :3].T + est[:3, 3]
    return float(np.sqrt(((a[:, None, :] - b[None, :, :]) ** 2).sum(-1)).min(1).mean())


def test_adds_matches_the_definition():
    rng = np.random.default_rng(7)
    pts = rng.normal(size=(300, 3)) * 0.02 + [0.4, -0.3, 0.8]  # off-origin, metre-scale scene coordinates
    for scale in (0.0, 1e-4, 0.003, 0.05):
        gt = pose(_random_rotation(rng), rng.uniform(-0.5, 0.5, 3))
        est = pose(gt[:3, :3] @ _random_rotation(rng) if scale > 0.01 else gt[:3, :3],
                   gt[:3, 3] + rng.normal(size=3) * scale)
        assert M.adds(pts, est, gt, chunk=64) == pytest.approx(_adds_brute(pts, est, gt), rel=1e-9, abs=1e-12)


def test_adds_bound_never_skips_a_pair_within_the_limit():
    """The centroid bound is a true lower bound of ADD-S, and the pruned symmetric matching equals the brute
    force over all pairs (estimates near and far from the GT instances)."""
    rng = np.random.default_rng(3)
    pts = rng.normal(size=(200, 3)) * [0.03, 0.02, 0.01]
    diameter = 0.08
    gt = np.stack([pose(_random_rotation(rng), rng.uniform(-0.2, 0.2, 3)) for _ in range(8)])
    est = []
    for g in gt:  # near-misses of every size around each instance, plus far-off ones
        for scale in (0.0, 0.005, 0.02, 0.05):
            est.append(pose(g[:3, :3] @ _random_rotation(rng) if scale > 0.02 else g[:3, :3],
                            g[:3, 3] + rng.normal(size=3) * scale))
    est.append(pose(t=(1.0, 1.0, 1.0)))
    est = np.stack(est)
    limit = 0.1 * diameter
    may = M.adds_may_pass(est, gt, pts, limit)
    brute = np.array([[_adds_brute(pts, e, g) for g in gt] for e in est])
    centroid = pts.mean(0)
    r = np.linalg.norm(pts - centroid, axis=1).max()
    gap = np.linalg.norm((est[:, None, :3, :3] @ centroid + est[:, None, :3, 3])
                         - (gt[None, :, :3, :3] @ centroid + gt[None, :, :3, 3]), axis=-1)
    assert np.all(brute >= gap - r - 1e-12)  # the bound itself
    assert np.all(may[brute <= limit])  # no passing pair is skipped
    assert 0 < may.sum() < may.size / 2  # and it does prune
    matches = M.registration_matches(est, gt, pts, symmetric=True, diameter=diameter, rte_threshold=0.008)
    np.testing.assert_array_equal(matches, brute <= limit)
    assert matches.any()
