"""MIRETR model: configs, forward shapes / finiteness on both backends, torch-vs-warp parity of outputs and
gradients, superpoint matching and instance candidates."""
from __future__ import annotations

import copy
import dataclasses

import pytest
import torch

import miretr_fast
from miretr_fast import ops
from miretr_fast.model import MIRETR, MIRETRLoss, build_candidates, get_config, superpoint_matching


def _box_surface(n, sides, g):
    sides = torch.tensor(sides)
    p = (torch.rand(n, 3, generator=g) - 0.5) * sides
    face = torch.randint(0, 3, (n,), generator=g)
    p[torch.arange(n), face] = torch.where(torch.rand(n, generator=g) < 0.5, -0.5, 0.5) * sides[face]
    return p


def _rotation(g):
    q = torch.randn(4, generator=g)
    w, x, y, z = q / q.norm()
    return torch.tensor([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                         [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                         [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def make_batch(cfg, seed: int = 0, copies: int = 2, n: int = 400, limit: int = 12) -> dict:
    """A small scene: ``copies`` posed copies of a 5 x 3 x 2 cm box surface (independently sampled), and the
    model; voxelised at the config's voxel size, pyramid by ops.precompute_pyramid, GT poses attached."""
    g = torch.Generator().manual_seed(seed)
    sides = [0.05, 0.03, 0.02]
    model = _box_surface(n, sides, g)
    scene, poses = [], []
    for c in range(copies):
        t = torch.eye(4)
        t[:3, :3] = _rotation(g)
        t[:3, 3] = torch.tensor([0.075 * c, 0.01 * c, 0.0])
        poses.append(t)
        scene.append(_box_surface(n, sides, g) @ t[:3, :3].T + t[:3, 3])
    scene = torch.cat(scene)
    v = cfg.voxel_size
    p0, l0 = ops.grid_subsample(torch.cat([scene, model]), torch.tensor([len(scene), len(model)]), v,
                                backend="torch")
    pyr = ops.precompute_pyramid(p0, l0, 4, v, 2.5 * v, [limit] * 4, backend="torch")
    return {"pyramid": pyr, "transforms": torch.stack(poses)}


@pytest.fixture(scope="module")
def tiny():
    return get_config("tiny")


@pytest.fixture(scope="module")
def batch(tiny):
    return make_batch(tiny)


def test_paper_sizes():
    for name, k in (("robi", 32), ("scan2cad", 16)):
        cfg = get_config(name)
        assert cfg.backbone.init_dim == 64 and cfg.backbone.output_dim == 256 and cfg.backbone.kernel_size == 15
        t = cfg.transformer
        assert (t.input_dim, t.hidden_dim, t.output_dim, t.num_heads, t.ffn_dim, t.num_modules) == (
            1024, 256, 256, 4, 512, 3)
        assert t.num_neighbors == k and t.dropout == 0.1
        assert cfg.matching.num_correspondences == 128 and cfg.matching.patch_size == 64
        assert cfg.train.lr == 1e-4 and cfg.train.weight_decay == 1e-6 and cfg.train.lr_gamma == 0.95
    assert get_config("robi").voxel_size == 0.0015 and get_config("scan2cad").voxel_size == 0.025
    assert get_config("robi").transformer.sigma_d == 0.02 and get_config("scan2cad").transformer.sigma_d == 0.2
    for name in ("bin", "complete"):
        assert get_config(name).voxel_size == 0.002
    with pytest.raises(ValueError, match="unknown config"):
        get_config("nope")


def test_backbone_widths_of_the_paper():
    model = MIRETR(get_config("robi"))
    bb = model.backbone
    assert bb.superpoint_dim == 1024 and bb.output_dim == 256
    assert bb.decoder2.mlp.in_features == 1536 and bb.decoder2.mlp.out_features == 512
    assert bb.decoder1.mlp.in_features == 768 and bb.decoder1.mlp.out_features == 256
    assert model.transformer.in_proj.in_features == 1024 and model.transformer.in_proj.out_features == 256
    assert len(model.transformer.self_attn) == 3


@pytest.mark.parametrize("backend", ["torch", "warp"])
def test_forward_shapes_finite(tiny, batch, backend):
    torch.manual_seed(0)
    model = MIRETR(tiny)
    with miretr_fast.use_backend(backend):
        out = model(batch, generator=torch.Generator().manual_seed(0))
        terms = MIRETRLoss(tiny.loss)(out)
    pyr = batch["pyramid"]
    n, m = pyr.lengths[3].tolist()
    nr, ns = pyr.lengths[1].tolist()
    k, d = tiny.transformer.num_neighbors, tiny.transformer.output_dim
    assert out["ref_node_feats"].shape == (n, d) and out["src_node_feats"].shape == (m, d)
    assert out["ref_feats"].shape == (nr, tiny.backbone.output_dim)
    assert out["src_feats"].shape == (ns, tiny.backbone.output_dim)
    assert out["ref_knn"].shape == (n, k) and out["src_knn"].shape == (m, k)
    assert len(out["mask_logits"]) == len(out["masks"]) == tiny.transformer.num_modules
    assert out["masks"][-1].shape == (n, k) and out["masks"][-1].dtype == torch.bool
    assert out["ref_patches"][0].shape == (n, tiny.matching.patch_size)
    assert out["corr_ref"].shape == out["corr_src"].shape and out["corr_ref"].numel() > 0
    assert out["targets"].node_corr.shape[0] > 0
    cand = out["candidates"]
    p = out["gt_corr_sel"].numel()
    assert p > 0 and cand["log_assignment"].shape[0] == p
    assert cand["labels"].shape == cand["log_assignment"].shape
    for key in ("ref_node_feats", "src_node_feats", "ref_feats", "src_feats"):
        assert torch.isfinite(out[key]).all(), key
    assert all(torch.isfinite(x).all() for x in out["mask_logits"])
    for key, v in terms.items():
        assert torch.isfinite(v), key
    # every row keeps at least one valid neighbour; padded slots are never kept
    valid = out["ref_knn"] < n
    for mk in out["masks"]:
        assert not (mk & ~valid).any() and mk.any(1).all()


def _run(model, batch, backend):
    model.zero_grad(set_to_none=True)
    with miretr_fast.use_backend(backend):
        out = model(batch, generator=torch.Generator().manual_seed(1))
        terms = MIRETRLoss(model.config.loss)(out)
    terms["loss"].backward()
    grads = {k: p.grad.clone() for k, p in model.named_parameters() if p.grad is not None}
    return out, terms, grads


def _as_dtype(batch: dict, dtype: torch.dtype) -> dict:
    """``batch`` with the pyramid points and the GT transforms in ``dtype`` (indices and lengths unchanged)."""
    pyr = dataclasses.replace(batch["pyramid"], points=[p.to(dtype) for p in batch["pyramid"].points])
    return {"pyramid": pyr, "transforms": batch["transforms"].to(dtype)}


def _parity_runs(cfg, batch, dtype):
    torch.manual_seed(0)
    model = MIRETR(cfg).eval().to(dtype)  # no dropout: both runs see the same function
    with torch.no_grad():  # keep the predicted masks far from the threshold so both backends pick the same ones
        model.transformer.mask_head.mlp[-1].bias.fill_(4.0)
    batch = _as_dtype(batch, dtype)
    run_t, run_w = _run(model, batch, "torch"), _run(model, batch, "warp")
    out_t, _, grads_t = run_t
    assert grads_t.keys() == run_w[2].keys() and len(grads_t) > 0
    assert out_t["candidates"]["log_assignment"].dtype == dtype and out_t["ref_node_feats"].dtype == dtype
    assert all(g.dtype == dtype for g in grads_t.values())
    for mt, mw in zip(out_t["masks"], run_w[0]["masks"]):
        assert torch.equal(mt, mw)
    assert torch.equal(out_t["corr_ref"], run_w[0]["corr_ref"])
    assert torch.equal(out_t["corr_src"], run_w[0]["corr_src"])
    return run_t, run_w


def _grad_errors(grads_t, grads_w, floor: float) -> dict:
    """Per parameter: max |warp - torch| over max(that tensor's largest |torch gradient|, ``floor`` x the largest
    gradient of the model). The floor is for gradients that are zero in exact arithmetic (key and position biases,
    under the softmax's shift invariance), where both backends hold only rounding noise."""
    top = max(float(g.abs().max()) for g in grads_t.values())
    return {k: float((grads_w[k] - grads_t[k]).abs().max()) / max(float(grads_t[k].abs().max()), floor * top)
            for k in grads_t}


def test_backends_agree_outputs_and_gradients_float64(tiny, batch):
    # float64: rounding is ~1e-16, so real bugs stand far above it. Measured over 3 (model seed, batch seed)
    # pairs: outputs agree to ~2e-15 relative, gradients of real size to ~3e-14, and the rounding noise on the
    # exact-zero gradients is <= 8e-18 of the largest gradient, i.e. <= 8e-9 against the 1e-9 floor
    (out_t, terms_t, grads_t), (out_w, terms_w, grads_w) = _parity_runs(tiny, batch, torch.float64)
    for key in ("ref_node_feats", "src_node_feats", "ref_feats", "src_feats", "geodesic"):
        torch.testing.assert_close(out_w[key], out_t[key], rtol=1e-8, atol=1e-10, msg=key)
    torch.testing.assert_close(out_w["candidates"]["log_assignment"], out_t["candidates"]["log_assignment"],
                               rtol=1e-8, atol=1e-10)
    for key in terms_t:
        torch.testing.assert_close(terms_w[key], terms_t[key], rtol=1e-8, atol=1e-10, msg=key)
    errors = _grad_errors(grads_t, grads_w, floor=1e-9)
    worst = max(errors, key=errors.get)
    assert errors[worst] < 1e-7, (worst, errors[worst])


def test_backends_agree_outputs_and_gradients(tiny, batch):
    (out_t, terms_t, grads_t), (out_w, terms_w, grads_w) = _parity_runs(tiny, batch, torch.float32)
    for key in ("ref_node_feats", "src_node_feats", "ref_feats", "src_feats", "geodesic"):
        torch.testing.assert_close(out_w[key], out_t[key], rtol=1e-4, atol=1e-4, msg=key)
    torch.testing.assert_close(out_w["candidates"]["log_assignment"], out_t["candidates"]["log_assignment"],
                               rtol=1e-3, atol=1e-3)
    for key in terms_t:
        torch.testing.assert_close(terms_w[key], terms_t[key], rtol=1e-4, atol=1e-4, msg=key)
    # float32 gradients through the whole network (the float64 test above is the exact one). Measured over 10
    # (model seed, batch seed) pairs: gradients of real size agree to <= 6.1e-5 relative; gradients that are zero
    # in exact arithmetic carry noise of ~5.6e-9 of the largest gradient (measured; ~2.5e-8 in the reported
    # failure: torch's multi-threaded CPU reductions are not even run-to-run identical), which against the former
    # 1e-5 floor read as up to 2.5e-3 and failed a 2e-3 bound at random. Against a 1e-3 floor that noise is <= 2.5e-5, so the worst measured
    # error is 6.1e-5 and the 5e-4 bound leaves an 8x margin.
    errors = _grad_errors(grads_t, grads_w, floor=1e-3)
    worst = max(errors, key=errors.get)
    assert errors[worst] < 5e-4, (worst, errors[worst])


def test_superpoint_matching_is_global_topk():
    g = torch.Generator().manual_seed(3)
    a, b = torch.randn(20, 8, generator=g), torch.randn(15, 8, generator=g)
    ri, si, sc = superpoint_matching(a, b, 10)
    an, bn = torch.nn.functional.normalize(a, dim=1), torch.nn.functional.normalize(b, dim=1)
    dense = torch.exp(-((an[:, None] - bn[None]) ** 2).sum(-1))  # the broadcast form, as an oracle
    top = dense.flatten().topk(10)
    torch.testing.assert_close(sc, top.values)
    assert torch.equal(ri * 15 + si, top.indices)
    mask = torch.ones(20, dtype=torch.bool)
    mask[ri[0]] = False
    ri2, _, _ = superpoint_matching(a, b, 10, ref_masks=mask)
    assert not (ri2 == ri[0]).any()


def test_build_candidates_uses_masked_neighbours_and_their_patches():
    # 4 scene nodes, 3 model nodes; patches of 2 points each (node i owns points 2i, 2i+1)
    ref_knn = torch.tensor([[0, 1, 2], [1, 0, 2], [2, 3, 1], [3, 2, 4]])  # 4 = padding
    src_knn = torch.tensor([[0, 1, 2], [1, 0, 2], [2, 1, 0]])
    masks = torch.tensor([[True, False, True], [True, True, True], [True, True, True], [True, True, False]])
    ref_patches = (torch.arange(8).view(4, 2), torch.ones(4, 2, dtype=torch.bool))
    src_patches = (torch.arange(6).view(3, 2), torch.tensor([[True, True], [True, False], [True, True]]))
    ri, rm, si, sm = build_candidates(ref_knn, src_knn, masks, ref_patches, src_patches, torch.tensor([0, 3]),
                                      torch.tensor([2, 0]), 16, 8, 6, torch.Generator().manual_seed(0))
    assert set(ri[0][rm[0]].tolist()) == {0, 1, 4, 5}  # nodes 0 and 2 (node 1 masked out)
    assert set(si[0][sm[0]].tolist()) == {4, 5, 2}  # first 2 model neighbours of node 2: nodes 2, 1 (1 valid pt)
    assert set(ri[1][rm[1]].tolist()) == {6, 7, 4, 5}  # padding slot dropped
    assert set(si[1][sm[1]].tolist()) == {0, 1, 2}
    assert (ri[~rm] == 8).all() and (si[~sm] == 6).all()
    ri, rm, _, _ = build_candidates(ref_knn, src_knn, masks, ref_patches, src_patches, torch.tensor([1]),
                                    torch.tensor([0]), 3, 8, 6)
    assert ri.shape == (1, 3) and rm.all()  # capped at max_points


def test_invalid_gt_slots_change_no_loss(tiny, batch):
    """With more sample slots than positive GT correspondences, the invalid slots' candidates are empty and
    every loss term equals the one over the valid slots alone; ``superpoint_matches=False`` drops the matches."""
    cfg = copy.deepcopy(tiny)
    cfg.loss.num_gt_correspondences = 100_000
    torch.manual_seed(0)
    model = MIRETR(cfg).eval()
    out = model(batch, generator=torch.Generator().manual_seed(0), superpoint_matches=False)
    assert "corr_ref" not in out and "corr_scores" not in out
    valid = out["gt_corr_valid"]
    assert valid.shape == out["gt_corr_sel"].shape and bool(valid.any()) and bool((~valid).any())
    cand = out["candidates"]
    assert not cand["ref_masks"][~valid].any() and not cand["src_masks"][~valid].any()
    assert not cand["labels"][~valid].any() and torch.isfinite(cand["log_assignment"]).all()
    sub = dict(out, gt_corr_sel=out["gt_corr_sel"][valid], gt_corr_valid=None,
               candidates={k: v[valid] for k, v in cand.items()})
    got, want = MIRETRLoss(cfg.loss)(out), MIRETRLoss(cfg.loss)(sub)
    for key in want:
        torch.testing.assert_close(got[key], want[key], msg=key)
