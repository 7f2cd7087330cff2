"""Instance candidates, OT point matching and mutual top-k on hand-made cases; register() end to end on a
tiny model (shapes, determinism, torch vs warp final poses, MIRETR.register)."""
from __future__ import annotations

import pytest
import torch

from miretr_fast import ops
from miretr_fast.model import get_config
from miretr_fast.pipeline import (PipelineConfig, instance_candidates, load_model, mutual_topk,
                                  point_correspondences, predicted_masks)
from miretr_fast.pipeline.candidates import pad_gather


def hand_out():
    """4 scene superpoints with patches of 2 points, 3 model superpoints with patches of 2 points."""
    ref_knn = torch.tensor([[0, 1, 2], [1, 0, 3], [2, 0, 4], [3, 1, 4]])  # 4 = padding
    src_knn = torch.tensor([[0, 1, 2], [1, 2, 0], [2, 1, 3]])  # 3 = padding
    ref_patch = torch.tensor([[0, 1], [2, 3], [4, 8], [5, 6]])  # 8 = padding (8 scene points)
    ref_pmask = ref_patch < 8
    src_patch = torch.tensor([[0, 1], [2, 3], [4, 5]])
    return {"ref_knn": ref_knn, "src_knn": src_knn, "ref_patches": (ref_patch, ref_pmask),
            "src_patches": (src_patch, torch.ones_like(src_patch, dtype=torch.bool)),
            "ref_points": torch.rand(8, 3), "src_points": torch.rand(6, 3),
            "mask_logits": [torch.zeros(4, 3), torch.tensor([[5.0, 5.0, -5.0], [5.0, -5.0, -5.0],
                                                             [5.0, 5.0, 0.0], [-5.0, -5.0, -5.0]])]}


def test_candidates_follow_masks_and_first_n_model_neighbours():
    out = hand_out()
    masks = predicted_masks(out, 0.5)
    assert masks.tolist() == [[True, True, False], [True, False, False], [True, True, False],
                              [False, False, False]]
    cand = instance_candidates(out, torch.tensor([0, 1, 2, 3]), torch.tensor([0, 2, 1, 0]), masks, 16)
    ref = [set(r[m].tolist()) for r, m in zip(cand.ref_idx, cand.ref_masks)]
    src = [set(r[m].tolist()) for r, m in zip(cand.src_idx, cand.src_masks)]
    assert ref == [{0, 1, 2, 3}, {2, 3}, {4, 0, 1}, set()]  # superpoints {0,1}, {1}, {2,0} (4 padded), none
    assert src == [{0, 1, 2, 3}, {4, 5}, {2, 3, 4, 5}, set()]  # the first n = 2, 1, 2, 0 model neighbours
    assert (cand.ref_idx[~cand.ref_masks] == 8).all() and (cand.src_idx[~cand.src_masks] == 6).all()
    assert len(cand) == 4 and cand.ref_idx.shape[1] == 6 and cand.src_idx.shape[1] == 6


def test_candidates_sample_to_a_fixed_size_deterministically():
    out = hand_out()
    masks = torch.ones(4, 3, dtype=torch.bool) & (out["ref_knn"] < 4)
    a = instance_candidates(out, torch.tensor([0, 0]), torch.tensor([0, 0]), masks, 3, seed=5)
    b = instance_candidates(out, torch.tensor([0, 0]), torch.tensor([0, 0]), masks, 3, seed=5)
    assert a.ref_idx.shape == (2, 3) and a.ref_masks.all() and a.src_masks.all()
    assert torch.equal(a.ref_idx, b.ref_idx) and torch.equal(a.src_idx, b.src_idx)
    assert set(a.ref_idx[0].tolist()) <= {0, 1, 2, 3, 4}
    assert len(set(a.ref_idx[0].tolist())) == 3  # sampled without replacement
    with pytest.raises(ValueError, match="neighbor_masks"):
        instance_candidates(out, torch.tensor([0]), torch.tensor([0]), masks[:, :2], 3)


def test_mutual_topk_by_hand():
    s = torch.full((1, 4, 4), 0.01)
    s[0, 0, 0], s[0, 1, 1], s[0, 2, 1], s[0, 3, 3] = 0.9, 0.5, 0.6, 0.04
    la = torch.full((1, 5, 5), -30.0)
    la[:, :4, :4] = s.log()
    rm = torch.tensor([[True, True, True, True]])
    cm = torch.tensor([[True, True, True, False]])
    m = mutual_topk(la, rm, cm, k=1, threshold=0.05)
    assert m[0].nonzero().tolist() == [[0, 0], [2, 1]]  # (1, 1) loses its column; (3, 3) is a padded column
    m2 = mutual_topk(la, rm, cm, k=2, threshold=0.05)
    assert m2[0].nonzero().tolist() == [[0, 0], [1, 1], [2, 1]]


def test_point_correspondences_are_stacked_by_candidate():
    out = hand_out()
    masks = torch.ones(4, 3, dtype=torch.bool) & (out["ref_knn"] < 4)
    cand = instance_candidates(out, torch.tensor([0, 3, 1]), torch.tensor([0, 1, 2]), masks, 4)
    la = torch.randn(3, 5, 5)
    corr = point_correspondences(la, cand, out["ref_points"], out["src_points"], k=3, threshold=0.0)
    assert corr.lengths.tolist() == torch.bincount(corr.candidate, minlength=3).tolist()
    assert (corr.candidate[1:] >= corr.candidate[:-1]).all()
    assert torch.equal(corr.ref, out["ref_points"][corr.ref_index])
    assert torch.equal(pad_gather(out["src_points"], corr.src_index), corr.src)


# ------------------------------------------------------------------ end to end on a tiny model
def _box(n, g):
    sides = torch.tensor([0.05, 0.03, 0.02])
    p = (torch.rand(n, 3, generator=g) - 0.5) * sides
    f = torch.randint(0, 3, (n,), generator=g)
    p[torch.arange(n), f] = torch.where(torch.rand(n, generator=g) < 0.5, -0.5, 0.5) * sides[f]
    return p


def small_scene(seed=0):
    g = torch.Generator().manual_seed(seed)
    model = _box(500, g)
    scene = torch.cat([_box(500, g) + torch.tensor([0.08 * c, 0.0, 0.0]) for c in range(2)])
    return model, scene


@pytest.fixture(scope="module")
def tiny_model():
    model, info = load_model("tiny", warn=False)
    assert not info["trained"] and "untrained" in info["message"]
    return model


def test_register_end_to_end_and_deterministic(tiny_model):
    model, scene = small_scene()
    a = tiny_model.register(model, scene, backend="warp", time_stages=True)
    b = tiny_model.register(model, scene, backend="warp")
    assert a.poses.shape == (len(a), 4, 4) and a.scores.shape == (len(a),)
    assert set(a.timings) == {"pyramid", "backbone", "transformer", "candidates", "ot", "selection"}
    assert all(v >= 0 for v in a.timings.values())
    assert set(b.timings) == {"total"} and b.timings["total"] > 0  # no per-stage synchronisation by default
    assert torch.equal(a.poses, b.poses)
    if len(a):
        R = a.poses[:, :3, :3]
        assert torch.allclose(R.transpose(1, 2) @ R, torch.eye(3, dtype=R.dtype).expand_as(R), atol=1e-5)


def test_register_backends_agree(tiny_model):
    model, scene = small_scene(1)
    cfg = PipelineConfig.for_model(tiny_model.config, min_correspondences=3, min_inliers=3, confidence=0.0)
    a = tiny_model.register(model, scene, config=cfg, backend="torch", return_outputs=True)
    b = tiny_model.register(model, scene, config=cfg, backend="warp", return_outputs=True)
    # same superpoint correspondences -> same candidates -> same poses
    assert torch.equal(a.outputs["candidates"].ref_idx, b.outputs["candidates"].ref_idx)
    ca, cb = a.outputs["correspondences"], b.outputs["correspondences"]
    assert torch.equal(ca.ref_index, cb.ref_index) and torch.equal(ca.src_index, cb.src_index)
    assert torch.allclose(ca.scores, cb.scores, atol=1e-4)
    assert a.instances.num_candidates["clusters"] == b.instances.num_candidates["clusters"]
    # random weights give random correspondences, so the weaker poses hinge on inlier-boundary ties; the best
    # one is well determined (the exact-parity test of the selection is in test_pipeline_selection.py)
    assert len(a) >= 1 and len(b) >= 1 and int(a.inliers[0]) == int(b.inliers[0])
    assert torch.allclose(a.poses[0], b.poses[0], atol=1e-4)


def test_register_rejects_bad_clouds(tiny_model):
    model, scene = small_scene()
    with pytest.raises(ValueError, match="scene_points is empty"):
        tiny_model.register(model, scene[:0])
    with pytest.raises(ValueError, match=r"model_points must be an \(N, 3\)"):
        tiny_model.register(model[:, :2], scene)
    with pytest.raises(ValueError, match="NaN"):
        tiny_model.register(model, scene * float("nan"))
    with pytest.raises(ValueError, match="unknown backend"):
        tiny_model.register(model, scene, backend="cuda")


def test_weights_round_trip(tmp_path, tiny_model):
    from miretr_fast.pipeline import save_weights

    save_weights(tiny_model, tmp_path / "w.pt")
    m2, info = load_model("bin", tmp_path / "w.pt", warn=False)  # the file's config wins
    assert info["trained"] and m2.config.name == "tiny"
    for (k, v), (_, w) in zip(tiny_model.state_dict().items(), m2.state_dict().items()):
        assert torch.allclose(v.float(), w.float(), atol=1e-2, rtol=1e-2), k
    with pytest.warns(UserWarning, match="no trained weights for config tiny"):
        load_model("tiny")
    (tmp_path / "bad.pt").write_text("nope")
    with pytest.raises(ValueError, match="not a weights file"):
        load_model("tiny", tmp_path / "bad.pt")


def test_superpoint_matching_cap_per_scene_superpoint():
    from miretr_fast.model import superpoint_matching

    g = torch.Generator().manual_seed(0)
    src = torch.randn(5, 8, generator=g)
    # scene superpoints 0-3 are near-copies of model superpoints (the "best" copy), 4-11 noisier copies
    ref = torch.cat([src[:4] + 0.01 * torch.randn(4, 8, generator=g),
                     src[torch.arange(8) % 5] + 0.3 * torch.randn(8, 8, generator=g)])
    glob = superpoint_matching(ref, src, 10, per_ref=None)
    ref_idx, src_idx, scores = superpoint_matching(ref, src, 10)
    assert torch.equal(glob[0], ref_idx) and torch.equal(glob[1], src_idx)  # None (default) = global top-k
    r, s, sc = superpoint_matching(ref, src, 10, per_ref=1)
    assert r.numel() == 10 and r.unique().numel() == 10  # one pair per scene superpoint
    assert bool((sc[:-1] >= sc[1:]).all())
    full = torch.exp(-(torch.nn.functional.normalize(ref, dim=1)[:, None]
                       - torch.nn.functional.normalize(src, dim=1)[None]).pow(2).sum(-1))
    assert torch.equal(s, full[r].argmax(1))  # each keeps its best model superpoint
    assert torch.allclose(sc, full[r, s], atol=1e-5)
    # the 10 pairs are the 10 scene superpoints whose best match scores highest
    assert set(r.tolist()) == set(full.max(1).values.topk(10).indices.tolist())
    r2, _, _ = superpoint_matching(ref, src, 10, per_ref=2)
    assert torch.bincount(r2).max() <= 2 and r2.numel() == 10
    # masked superpoints are never proposed, and fewer valid pairs than N_c give fewer correspondences
    rm = torch.zeros(12, dtype=torch.bool)
    rm[[1, 6, 7]] = True
    r3, s3, _ = superpoint_matching(ref, src, 10, ref_masks=rm, per_ref=1)
    assert sorted(r3.tolist()) == [1, 6, 7]
    with pytest.raises(ValueError, match="per_ref"):
        superpoint_matching(ref, src, 10, per_ref=0)


def test_register_uses_the_capped_superpoint_matching(tiny_model):
    model, scene = small_scene(2)
    a = tiny_model.register(model, scene, backend="torch", return_outputs=True)
    anchors = a.outputs["candidates"].ref_anchor
    assert anchors.unique().numel() == anchors.numel()  # default: one candidate per scene superpoint
    assert torch.equal(anchors, a.outputs["model"]["corr_ref"])  # the forward ran the pipeline's matching once
    cfg = PipelineConfig.for_model(tiny_model.config, superpoint_per_ref=None)
    b = tiny_model.register(model, scene, config=cfg, backend="torch", return_outputs=True)
    assert torch.equal(b.outputs["candidates"].ref_anchor, b.outputs["model"]["corr_ref"])  # the model's top-k
    assert b.outputs["candidates"].ref_anchor.unique().numel() < anchors.numel()  # which repeats anchors
