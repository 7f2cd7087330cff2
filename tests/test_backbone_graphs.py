"""The backbone's CUDA-graph layout: bucket sizes, the padded pyramid, padded ==
unpadded outputs and gradients on both backends (CPU, float64), the trainer's ``graph_backbone`` plumbing, and
on CUDA the recorded graphs against the eager backbone, replayed over scenes of one bucket. (The row-masked
GroupNorm they rely on: tests/test_group_norm.py.)"""
from __future__ import annotations

import pytest
import torch

import miretr_fast
from miretr_fast import ops
from miretr_fast.model import MIRETR, get_config
from miretr_fast.model.backbone_graphs import BackboneGraphs, bucket_size, pad_pyramid
from test_model import make_batch


# ------------------------------------------------------------------------------------------- bucket sizes
def test_bucket_sizes_bound_the_padding_and_are_few():
    sizes = [bucket_size(n) for n in range(1, 70_000)]
    for n, p in zip(range(1, 70_000), sizes):
        assert p >= n and p % 64 == 0
        if n >= 512:
            assert p - n < n / 8 + 1, (n, p)
    assert sizes == sorted(sizes)  # monotone
    # 20k-25k points (a bin scene's first stage): 4 buckets of 2,048 rows
    assert {bucket_size(n) for n in range(20_000, 25_001)} == {20_480, 22_528, 24_576, 26_624}
    assert bucket_size(1000, granule_bits=0) == 1024 and bucket_size(0) == 64
    with pytest.raises(ValueError, match="n must be"):
        bucket_size(-1)
    with pytest.raises(ValueError, match="granule_bits"):
        BackboneGraphs(torch.nn.Identity(), granule_bits=-1)


# ------------------------------------------------------------------------------------------- padded layout
@pytest.fixture(scope="module")
def tiny_batch():
    return make_batch(get_config("tiny"), copies=3)


def test_pad_pyramid_layout(tiny_batch):
    pyr = tiny_batch["pyramid"]
    feats = torch.ones(pyr.points[0].shape[0], 1)
    flat, counts = pad_pyramid(feats, pyr)
    assert counts == [p.shape[0] for p in pyr.points]
    sizes = [bucket_size(n) for n in counts]
    f, pts, nbr, sub, up, masks = flat[0], flat[1:5], flat[5:9], flat[9:12], flat[12:15], flat[15:]
    assert len(flat) == 19 and f.shape == (sizes[0], 1) and torch.equal(f[counts[0]:], torch.zeros_like(f[counts[0]:]))
    for l in range(4):
        assert pts[l].shape == (sizes[l], 3) and torch.equal(pts[l][: counts[l]], pyr.points[l])
        assert masks[l].dtype == torch.bool and int(masks[l].sum()) == counts[l] and bool(masks[l][: counts[l]].all())
        n_orig = pyr.neighbors[l]
        # real rows: the same neighbours, padding index N_l -> P_l; extra rows: padding only
        want = torch.where(n_orig >= counts[l], sizes[l], n_orig)
        assert torch.equal(nbr[l][: counts[l]], want) and bool((nbr[l][counts[l]:] == sizes[l]).all())
    for l in range(3):
        assert sub[l].shape == (sizes[l + 1], pyr.subsampling[l].shape[1])
        assert bool((sub[l][counts[l + 1]:] == sizes[l]).all())
        assert int(sub[l].max()) <= sizes[l]
        assert up[l].shape == (sizes[l], pyr.upsampling[l].shape[1])
        assert torch.equal(up[l][: counts[l]], torch.where(pyr.upsampling[l] >= counts[l + 1], sizes[l + 1],
                                                           pyr.upsampling[l]))


def _backbone_run(model, feats, pyr):
    model.zero_grad(set_to_none=True)
    s3, s1 = model.backbone(feats, pyr)
    (s3.square().sum() + s1.sin().sum()).backward()
    return [s3.detach(), s1.detach()], [p.grad.clone() for p in model.backbone.parameters()]


@pytest.mark.parametrize("backend", ["torch", "warp", "warp-masked-kernels"])
def test_padded_backbone_equals_the_unpadded_one(tiny_batch, backend, monkeypatch):
    """float64: the real rows' outputs and every parameter gradient agree to rounding (``warp-masked-kernels``:
    the masked GroupNorm's Warp kernels, CUDA's path, forced on the CPU)."""
    if backend == "warp-masked-kernels":
        from miretr_fast.bindings import group_norm as binding

        monkeypatch.setattr(binding, "MASKED_KERNELS", True)
        backend = "warp"
    torch.manual_seed(0)
    model = MIRETR(get_config("tiny")).double().train()
    pyr = tiny_batch["pyramid"]
    p64 = {"points": [p.double() for p in pyr.points], "neighbors": pyr.neighbors,
           "subsampling": pyr.subsampling, "upsampling": pyr.upsampling}
    feats = torch.ones(pyr.points[0].shape[0], 1, dtype=torch.float64)
    assert any(bucket_size(p.shape[0]) != p.shape[0] for p in pyr.points)  # there is padding to get right
    with miretr_fast.use_backend(backend):
        want = _backbone_run(model, feats, p64)
        model.backbone.replay_cuda_graphs()
        got = _backbone_run(model, feats, p64)
        model.eval()  # evaluation takes the eager path
        with torch.no_grad():
            ev = model.backbone(feats, p64)
    assert got[0][0].shape == want[0][0].shape and got[0][1].shape == want[0][1].shape
    for a, b in zip(got[0] + got[1], want[0] + want[1]):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)
    for a, b in zip(ev, want[0]):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)
    model.backbone.replay_cuda_graphs(False)
    assert model.backbone._graphs is None
    assert "_graphs" not in "".join(model.state_dict())


def test_trainer_graph_backbone_step_matches_eager(tiny_batch):
    """On the CPU ``graph_backbone`` runs the padded layout eagerly: same loss terms and gradients as the plain
    trainer from the same seed; the state_dict keys are unchanged."""
    from miretr_fast.train import Trainer

    runs = []
    for graphs in (False, True):
        cfg = get_config("tiny")
        cfg.train.lr, cfg.train.graph_backbone = 1e-3, graphs
        trainer = Trainer(cfg, [tiny_batch], progress=False)
        assert (trainer.model.backbone._graphs is not None) == graphs
        terms = trainer.train_step(tiny_batch)
        runs.append((terms, [p.grad for p in trainer.model.parameters()], trainer.model.state_dict().keys()))
    (t0, g0, k0), (t1, g1, k1) = runs
    assert k0 == k1
    assert_same_step(t0, g0, t1, g1, rtol=1e-3, atol=1e-6)


def assert_same_step(terms0, grads0, terms1, grads1, rtol: float, atol: float) -> None:
    """Two training steps' loss terms (relative 1e-4) and parameter gradients (``rtol`` / ``atol``) agree."""
    assert not terms0["skipped"] and not terms1["skipped"]
    for key in terms0:
        if key != "skipped":
            assert terms1[key] == pytest.approx(terms0[key], rel=1e-4, abs=1e-6), key
    for a, b in zip(grads1, grads0):
        assert (a is None) == (b is None)
        if a is not None:
            torch.testing.assert_close(a, b, rtol=rtol, atol=atol)


def test_graph_backbone_refuses_ddp(monkeypatch, tiny_batch):
    from miretr_fast.train import trainer as trainer_module

    monkeypatch.setattr(trainer_module, "init_distributed", lambda device: (0, 2))
    cfg = get_config("tiny")
    cfg.train.graph_backbone = True
    with pytest.raises(ValueError, match="one process"):
        trainer_module.Trainer(cfg, [tiny_batch], progress=False)


def test_graph_backbone_refuses_inductor_graph_trees(tiny_batch):
    cfg = get_config("tiny")
    cfg.train.graph_backbone, cfg.train.compile, cfg.train.compile_mode = True, True, "reduce-overhead"
    from miretr_fast.train import Trainer

    with pytest.raises(ValueError, match="excludes compile_mode 'reduce-overhead'"):
        Trainer(cfg, [tiny_batch], progress=False)


def test_train_cli_graph_backbone_flag(monkeypatch, tmp_path):
    from miretr_fast.commands import train as train_command

    seen = {}

    class Stop(Exception):
        pass

    def fake_trainer(cfg, *a, **k):
        seen["graph_backbone"] = cfg.train.graph_backbone
        raise Stop

    monkeypatch.setattr("miretr_fast.train.Trainer", fake_trainer)
    from miretr_fast.cli import main

    with pytest.raises(Stop):
        main(["train", "--config", "tiny", "--device", "cpu", "--graph-backbone", "--epochs", "1",
              "--steps-per-epoch", "1", "--val-scenes", "0", "--out", str(tmp_path)])
    assert seen == {"graph_backbone": True}


def test_padded_backbone_equals_the_unpadded_one_on_a_bin_scene():
    """The bin config on a bin scene (four stages of real sizes, 32 groups), float64, warp backend."""
    from miretr_fast.data.collate import collate
    from miretr_fast.data.dataset import make_scene, scene_to_item

    with miretr_fast.use_backend("warp"):
        b = collate([scene_to_item(make_scene("bin", "train", 0))])
    pyr = b["pyramid"]
    p64 = {"points": [p.double() for p in pyr.points], "neighbors": pyr.neighbors,
           "subsampling": pyr.subsampling, "upsampling": pyr.upsampling}
    feats = torch.ones(pyr.points[0].shape[0], 1, dtype=torch.float64)
    torch.manual_seed(0)
    model = MIRETR(get_config("bin")).double().train()
    with miretr_fast.use_backend("warp"), ops.trusted_inputs():
        want = _backbone_run(model, feats, p64)
        model.backbone.replay_cuda_graphs()
        got = _backbone_run(model, feats, p64)
    for a, b in zip(got[0] + got[1], want[0] + want[1]):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-11 * float(b.abs().max()))


def _normalised_error(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).abs().max() / b.abs().max().clamp_min(1e-30))


# ------------------------------------------------------------------------------------------- CUDA
@pytest.mark.cuda
@pytest.mark.parametrize("backend", ["warp", "torch"])
def test_cuda_recorded_backbone_matches_eager(backend):
    """The bin config's backbone on CUDA (float32): recorded on the first scene, replayed for another of the
    same bucket (when one of 12 scenes shares it), for one of another bucket and for the first again. Each call
    against the same padded layout run eagerly (the same kernels: outputs and gradients within 1e-4 of each
    tensor's largest value) and against the plain backbone (float32 GroupNorm statistics of another form: within
    3e-2, what float32 gets on a bin scene against float64 either way, ~7e-3 measured on the CPU). One recording
    per bucket; a replay's gradients are the replayed scene's, not a stale recording's."""
    from miretr_fast.data.collate import collate
    from miretr_fast.data.dataset import make_scene, scene_to_item

    cfg = get_config("bin")
    torch.manual_seed(0)
    model = MIRETR(cfg).cuda().train()
    graphs = model.backbone.replay_cuda_graphs()._graphs
    batches = []
    for seed in range(12):
        with miretr_fast.use_backend("warp"):
            b = collate([scene_to_item(make_scene("bin", "train", seed, device="cuda"))], device="cuda")
        batches.append((tuple(bucket_size(p.shape[0]) for p in b["pyramid"].points), b["pyramid"]))
    first = batches[0][0]
    same = [p for k, p in batches[1:] if k == first][:1]
    other = next(p for k, p in batches[1:] if k != first)
    recorded = []
    with miretr_fast.use_backend(backend), ops.trusted_inputs():
        for pyr in [batches[0][1]] + same + [other, batches[0][1]]:
            feats = torch.ones(pyr.points[0].shape[0], 1, device="cuda")
            got = _backbone_run(model, feats, pyr)
            recorded.append(graphs.num_graphs)
            model.backbone.replay_cuda_graphs(False)
            plain = _backbone_run(model, feats, pyr)
            model.backbone._graphs = graphs
            model.zero_grad(set_to_none=True)
            s3, s1 = graphs.padded_forward(feats, pyr)
            (s3.square().sum() + s1.sin().sum()).backward()
            padded = [s3.detach(), s1.detach()], [p.grad.clone() for p in model.backbone.parameters()]
            for a, p, q in zip(got[0] + got[1], padded[0] + padded[1], plain[0] + plain[1]):
                assert a.shape == p.shape == q.shape
                assert _normalised_error(a, p) < 1e-4
                assert _normalised_error(a, q) < 3e-2
    assert recorded == [1] + [1] * len(same) + [2, 2]
