"""Candidate selection on hand-made correspondences: known poses come back exactly once, duplicates are merged,
weak instances are pruned, junk candidates are filtered, and the torch and warp backends agree."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from miretr_fast.metrics import rre, rte
from miretr_fast.pipeline.config import PipelineConfig
from miretr_fast.pipeline.selection import greedy_nms, model_point_inliers, select_instances


def _rot(g):
    q = torch.randn(4, generator=g, dtype=torch.float64)
    w, x, y, z = q / q.norm()
    return torch.tensor([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                         [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                         [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def _box(n, g):
    sides = torch.tensor([0.05, 0.03, 0.02], dtype=torch.float64)
    p = (torch.rand(n, 3, generator=g, dtype=torch.float64) - 0.5) * sides
    f = torch.randint(0, 3, (n,), generator=g)
    p[torch.arange(n), f] = torch.where(torch.rand(n, generator=g) < 0.5, -0.5, 0.5).double() * sides[f]
    return p


CFG = PipelineConfig(acceptance_radius=0.006, min_correspondences=30, min_inliers=30)


def make_case(seed=0, instances=3, copies=3, weak=False):
    """Instances of a box far apart; ``copies`` candidates per instance (40 noisy correspondences + 8
    wrong pairs on the same instance each), one junk candidate, and with ``weak`` a 4th instance the
    correspondences hallucinate: the scene does not show it."""
    g = torch.Generator().manual_seed(seed)
    model = _box(400, g)
    poses = []
    for i in range(instances + int(weak)):
        T = torch.eye(4, dtype=torch.float64)
        T[:3, :3] = _rot(g)
        T[:3, 3] = torch.tensor([0.15 * i, 0.02 * (i % 2), 0.0], dtype=torch.float64)
        poses.append(T)
    poses = torch.stack(poses)
    scene = [model @ T[:3, :3].T + T[:3, 3] for T in poses]
    if weak:
        scene[-1] = scene[-1][:0]
    scene = torch.cat(scene + [torch.rand(300, 3, generator=g, dtype=torch.float64) * 0.5 - 0.1])
    src, ref, lengths = [], [], []
    for T in poses:
        for _ in range(copies):
            pick = torch.randperm(400, generator=g)[:40]
            s = model[pick]
            r = s @ T[:3, :3].T + T[:3, 3] + 0.0005 * torch.randn(40, 3, generator=g, dtype=torch.float64)
            out_s = model[torch.randperm(400, generator=g)[:8]]
            out_r = model[torch.randperm(400, generator=g)[:8]] @ T[:3, :3].T + T[:3, 3]  # wrong pairs
            src += [s, out_s]
            ref += [r, out_r]
            lengths.append(48)
    src.append(model[torch.randperm(400, generator=g)[:35]])  # junk: random pairs
    ref.append(scene[torch.randperm(scene.shape[0], generator=g)[:35]])
    lengths.append(35)
    src, ref = torch.cat(src).float(), torch.cat(ref).float()
    w = torch.rand(src.shape[0], generator=g).float() * 0.5 + 0.5
    diameter = float(torch.cdist(model, model).max())
    return src, ref, w, torch.tensor(lengths), model.float(), scene.float(), diameter, poses


def _match(inst, poses):
    """(K_est, K_gt) bool: RRE < 1 deg and RTE < 1.5 mm."""
    r = rre(inst.R[:, None].double().numpy(), poses[None, :, :3, :3].numpy())
    t = rte(inst.t[:, None].double().numpy(), poses[None, :, :3, 3].numpy())
    return (r < 1.0) & (t < 0.0015)


@pytest.mark.parametrize("backend", ["torch", "warp"])
def test_known_poses_come_back_exactly_once(backend):
    src, ref, w, lengths, model, scene, diam, poses = make_case()
    inst = select_instances(src, ref, w, lengths, model, scene, diam, CFG, backend=backend)
    m = _match(inst, poses)
    assert len(inst) == 3, inst.num_candidates
    assert (m.sum(0) == 1).all() and (m.sum(1) == 1).all()
    assert inst.num_candidates["candidates"] == 10 and inst.num_candidates["clusters"] == 3
    assert inst.num_candidates["inliers_refined"] == 9  # the junk candidate is dropped
    assert (inst.inliers[:-1] >= inst.inliers[1:]).all()  # best first
    assert torch.allclose(inst.scores, inst.inliers.float() / model.shape[0])
    assert inst.poses.shape == (3, 4, 4)


def test_duplicates_are_merged_without_repeats():
    src, ref, w, lengths, model, scene, diam, poses = make_case(seed=1, instances=2, copies=4)
    keys = torch.arange(src.shape[0])
    # candidate 1 repeats candidate 0 exactly: its correspondences must be merged once
    n0 = int(lengths[0])
    src = torch.cat([src[:n0], src[:n0], src[n0:]])
    ref = torch.cat([ref[:n0], ref[:n0], ref[n0:]])
    w = torch.cat([w[:n0], w[:n0], w[n0:]])
    keys = torch.cat([keys[:n0], keys[:n0], keys[n0:]])
    lengths = torch.cat([lengths[:1], lengths])
    inst = select_instances(src, ref, w, lengths, model, scene, diam, CFG, keys=keys, backend="torch")
    assert len(inst) == 2 and inst.num_candidates["clusters"] == 2
    assert (_match(inst, poses).sum(0) == 1).all()
    pairs = torch.cat([inst.corr_src, inst.corr_ref], 1)
    assert torch.unique(pairs, dim=0).shape[0] == pairs.shape[0]
    # every kept correspondence belongs to one of the instances; 5 candidates of ~48 pairs per instance
    assert sorted(inst.corr_instance.unique().tolist()) == [0, 1]
    assert (torch.bincount(inst.corr_instance) <= 4 * 48).all()


def test_pruning_drops_instances_with_few_model_inliers():
    src, ref, w, lengths, model, scene, diam, poses = make_case(seed=2, weak=True)
    inst = select_instances(src, ref, w, lengths, model, scene, diam, CFG, backend="torch")
    assert inst.num_candidates["clusters"] == 4 and len(inst) == 3
    m = _match(inst, poses)
    assert m[:, 3].sum() == 0 and (m[:, :3].sum(0) == 1).all()
    loose = select_instances(src, ref, w, lengths, model, scene, diam, CFG.replace(prune_factor=-1.0),
                             backend="torch")
    assert len(loose) == 4 and (_match(loose, poses).sum(0) == 1).all()


def test_no_candidate_falls_back_to_one_global_fit():
    src, ref, w, lengths, model, scene, diam, poses = make_case(seed=3, instances=1, copies=1)
    n = int(lengths[0])
    inst = select_instances(src[:n], ref[:n], w[:n], lengths[:1], model, scene, diam,
                            CFG.replace(min_correspondences=100), backend="torch")
    assert inst.num_candidates.get("fallback") == 1 and len(inst) == 1
    assert _match(inst, poses).all()


def test_nothing_survives_gives_empty():
    src, ref, w, lengths, model, scene, diam, poses = make_case(seed=4, instances=1, copies=1)
    inst = select_instances(src, ref, w, lengths, model, scene, diam, CFG.replace(min_inliers=1000),
                            backend="torch")
    assert len(inst) == 0 and inst.poses.shape == (0, 4, 4) and inst.corr_src.shape == (0, 3)


def test_greedy_nms_by_hand():
    d = np.array([[0, .1, .5, .2], [.1, 0, .25, .6], [.5, .25, 0, .9], [.2, .6, .9, 0]])
    assert greedy_nms(d, 0.3).tolist() == [0, 0, 1, 0]
    assert greedy_nms(d, 0.05).tolist() == [0, 1, 2, 3]
    assert greedy_nms(np.zeros((0, 0)), 0.3).tolist() == []


def test_model_point_inliers_by_hand():
    model = torch.tensor([[0.0, 0, 0], [0.01, 0, 0], [0.02, 0, 0]])
    scene = torch.tensor([[1.0, 0, 0], [1.011, 0, 0], [5.0, 5, 5]])
    R = torch.eye(3).repeat(2, 1, 1)
    t = torch.tensor([[1.0, 0, 0], [0.0, 0, 0]])
    assert model_point_inliers(R, t, model, scene, 0.003, backend="torch").tolist() == [2, 0]
    # the nearest-point search on its own backend (register's "auto" on the CPU: pose ops torch, search warp)
    assert model_point_inliers(R, t, model, scene, 0.003, backend="torch", neighbor_backend="warp").tolist() == [2, 0]
    with pytest.raises(ValueError, match="backend"):  # the search really goes through neighbor_backend
        model_point_inliers(R, t, model, scene, 0.003, backend="torch", neighbor_backend="no-such-backend")


def test_selection_neighbour_search_on_its_own_backend():
    src, ref, w, lengths, model, scene, diam, poses = make_case(seed=5)
    a = select_instances(src, ref, w, lengths, model, scene, diam, CFG, backend="torch")
    b = select_instances(src, ref, w, lengths, model, scene, diam, CFG, backend="torch", neighbor_backend="warp")
    assert len(a) == len(b) == 3 and torch.equal(a.inliers, b.inliers) and torch.equal(a.R, b.R)


def test_backends_agree_on_final_poses():
    src, ref, w, lengths, model, scene, diam, poses = make_case(seed=5)
    a = select_instances(src, ref, w, lengths, model, scene, diam, CFG, backend="torch")
    b = select_instances(src, ref, w, lengths, model, scene, diam, CFG, backend="warp")
    assert len(a) == len(b) == 3
    assert torch.equal(a.inliers, b.inliers)
    assert torch.allclose(a.R, b.R, atol=1e-4) and torch.allclose(a.t, b.t, atol=1e-5)


def test_trace_records_the_survivors_of_every_step():
    src, ref, w, lengths, model, scene, diam, poses = make_case(seed=6)
    trace = {}
    inst = select_instances(src, ref, w, lengths, model, scene, diam, CFG, backend="torch", trace=trace)
    plain = select_instances(src, ref, w, lengths, model, scene, diam, CFG, backend="torch")
    assert torch.equal(inst.R, plain.R) and torch.equal(inst.t, plain.t)  # tracing changes nothing
    assert set(trace) == {"fit_all", "fit", "refined", "nms", "merged", "deduplicated", "kept"}
    assert trace["refined"]["ids"].tolist() == list(range(9))  # the junk candidate (index 9) is dropped
    assert trace["nms"]["ids"].numel() == 3 and trace["nms"]["cluster"].shape == (9,)
    # the candidates of one instance (3 consecutive ones) share a cluster
    c = trace["nms"]["cluster"].view(3, 3)
    assert (c == c[:, :1]).all() and c[:, 0].unique().numel() == 3
    assert torch.allclose(trace["kept"]["R"], inst.R) and torch.allclose(trace["kept"]["t"], inst.t)
    assert torch.equal(trace["kept"]["inliers"], inst.inliers)
    assert trace["deduplicated"]["ids"].numel() == 3 and inst.num_candidates["duplicates"] == 0


def test_pipeline_config_defaults_per_protocol():
    from miretr_fast.model import get_config

    complete = PipelineConfig.for_model(get_config("complete"))
    binc = PipelineConfig.for_model(get_config("bin"))
    robi = PipelineConfig.for_model(get_config("robi"))
    assert complete.prune_factor == 0.8 and complete.min_inliers == 15  # whole instances (Scan2CAD-like)
    assert robi.prune_factor == 0.1 and robi.min_inliers == 30  # partial views (ROBI's values)
    assert complete.superpoint_per_ref == binc.superpoint_per_ref == robi.superpoint_per_ref == 1
    assert complete.duplicate_threshold == robi.duplicate_threshold == 0.1  # ADD-S duplicate suppression
    assert complete.min_correspondences == robi.min_correspondences == 30
    assert PipelineConfig.for_model(get_config("complete"), prune_factor=0.3).prune_factor == 0.3
    # complete: confidence 0.02 and N_c 256; bin: its own val sweep (tools/sweep_pipeline.py); robi: the authors'
    assert complete.confidence == 0.02 and complete.num_correspondences == 256
    assert (binc.confidence, binc.num_correspondences, binc.min_correspondences, binc.min_inliers, binc.topk,
            binc.prune_factor, binc.duplicate_threshold) == (0.01, 256, 10, 10, 6, 0.6, 0.3)
    assert robi.confidence == 0.05 and robi.num_correspondences is None and robi.topk == complete.topk == 3
    assert PipelineConfig.for_model(get_config("bin"), min_inliers=30).min_inliers == 30  # overrides still win
    scan2cad = PipelineConfig.for_model(get_config("scan2cad"))
    assert scan2cad.confidence == 0.05 and scan2cad.num_correspondences is None and scan2cad.prune_factor == 0.8
    # num_correspondences=None (evaluate / demo without --correspondences) keeps the per-config default
    assert PipelineConfig.for_model(get_config("complete"), num_correspondences=None).num_correspondences == 256
    assert PipelineConfig.for_model(get_config("complete"), num_correspondences=128).num_correspondences == 128
    assert PipelineConfig.for_model(get_config("complete"), num_correspondences=32).confidence == 0.02


def _candidates_for(model, placements, g, n=60):
    """One candidate per (R, t) of ``placements``: ``n`` exact correspondences model -> scene."""
    src, ref = [], []
    for R, t in placements:
        s = model[torch.randperm(model.shape[0], generator=g)[:n]]
        src.append(s)
        ref.append(s @ R.T + t)
    src, ref = torch.cat(src).float(), torch.cat(ref).float()
    return src, ref, torch.ones(src.shape[0]), torch.full((len(placements),), n)


def _rz(angle):
    c, s = np.cos(angle), np.sin(angle)
    return torch.tensor([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=torch.float64)


@pytest.mark.parametrize("backend", ["torch", "warp"])
def test_symmetric_variants_of_one_placement_come_back_once(backend):
    # a ring (6-fold: a hex nut's symmetry) placed twice; the first placement gets two candidates whose poses
    # differ by a 60 deg turn about the axis: ADD ~ the radius (> tau_s, NMS keeps both), ADD-S ~ 0
    g = torch.Generator().manual_seed(7)
    a = torch.arange(360, dtype=torch.float64) * (2 * np.pi / 360)
    z = (torch.arange(360) % 4).double() * 0.002 - 0.003
    model = torch.stack([0.02 * torch.cos(a), 0.02 * torch.sin(a), z], 1)
    diam = float(torch.cdist(model, model).max())
    R0, t0 = _rot(g), torch.tensor([0.0, 0.0, 0.0], dtype=torch.float64)
    R1, t1 = _rot(g), torch.tensor([0.2, 0.0, 0.0], dtype=torch.float64)
    scene = torch.cat([model @ R0.T + t0, model @ R1.T + t1]).float()
    placements = [(R0, t0), (R0 @ _rz(np.pi / 3), t0), (R1, t1)]
    src, ref, w, lengths = _candidates_for(model, placements, g)
    cfg = CFG.replace(duplicate_threshold=0.1)
    for disabled in (None, 0.0):  # the authors' pipeline: NMS by ADD keeps both variants, 3 poses
        off = select_instances(src, ref, w, lengths, model.float(), scene, diam,
                               cfg.replace(duplicate_threshold=disabled), backend=backend)
        assert len(off) == 3 and off.num_candidates["duplicates"] == 0
    trace = {}
    inst = select_instances(src, ref, w, lengths, model.float(), scene, diam, cfg, backend=backend, trace=trace)
    assert len(inst) == 2 and inst.num_candidates["duplicates"] == 1
    assert trace["deduplicated"]["ids"].numel() == 2
    centres = inst.t.double()
    assert torch.allclose(centres.sort(0).values, torch.stack([t0, t1]).sort(0).values, atol=1e-4)
    # the correspondences and their instance ranks stay consistent with the kept instances
    assert sorted(inst.corr_instance.unique().tolist()) == [0, 1]
    for k in range(2):
        mine = inst.corr_instance == k
        moved = inst.corr_src[mine] @ inst.R[k].T + inst.t[k]
        near = ((moved - inst.corr_ref[mine]).norm(dim=1) < 1e-3).float().mean()
        assert near > 0.3  # the dropped variant's correspondences are not attached to a kept instance
    assert (inst.inliers[:-1] >= inst.inliers[1:]).all()


def test_nearby_distinct_instances_are_both_kept():
    # two boxes (not symmetric) side by side, touching: ADD-S ~ their offset (> 0.1 diameter), both stay
    g = torch.Generator().manual_seed(8)
    model = _box(400, g)
    diam = float(torch.cdist(model, model).max())
    R0 = _rot(g)
    t0 = torch.zeros(3, dtype=torch.float64)
    t1 = torch.tensor([0.0, 0.0, 0.02], dtype=torch.float64)  # a box's thickness apart, same orientation
    scene = torch.cat([model @ R0.T + t0, model @ R0.T + t1]).float()
    src, ref, w, lengths = _candidates_for(model, [(R0, t0), (R0, t1)], g)
    cfg = CFG.replace(nms_threshold=0.1)  # the 2 cm offset is ~0.3 diameter: keep NMS from merging them first
    inst = select_instances(src, ref, w, lengths, model.float(), scene, diam, cfg, backend="torch")
    assert len(inst) == 2 and inst.num_candidates["duplicates"] == 0
    assert torch.allclose(inst.t.double().sort(0).values, torch.stack([t0, t1]).sort(0).values, atol=1e-4)
