"""The transformer's CUDA-graph replay of its eager layers (``replay_cuda_graphs``): on the CPU the padded layout
against the plain transformer in training mode (float64, both backends), the switches and their refusals, the
trainer's ``graph_transformer``; on CUDA the recordings against the padded eager run and the plain transformer."""
from __future__ import annotations

import dataclasses

import pytest
import torch

import miretr_fast
from miretr_fast.model import get_config
from miretr_fast.model.transformer import InstanceAwareGeometricTransformer
from test_backbone_graphs import assert_same_step
from test_compile import _run_and_grads, _transformer_inputs


def _no_dropout(cfg):
    return dataclasses.replace(cfg, dropout=0.0)  # training mode without random draws: comparable runs


def _pair(cfg, device="cpu", dtype=torch.float32):
    torch.manual_seed(0)
    plain = InstanceAwareGeometricTransformer(cfg).to(device, dtype).train()
    graphed = InstanceAwareGeometricTransformer(cfg).to(device, dtype).train()
    graphed.load_state_dict(plain.state_dict())
    graphed.replay_cuda_graphs(pad_multiple=16)
    return plain, graphed


def _inputs(n, m, cfg, device="cpu", dtype=torch.float32):
    return [t.to(device, dtype) if isinstance(t, torch.Tensor) and t.is_floating_point()
            else (t.to(device) if isinstance(t, torch.Tensor) else t) for t in _transformer_inputs(n, m, cfg, seed=n)]


@pytest.mark.parametrize("backend", ["warp", "torch"])
def test_padded_layers_equal_the_plain_transformer_in_training_mode(backend):
    cfg = _no_dropout(get_config("tiny").transformer)
    plain, graphed = _pair(cfg, dtype=torch.float64)
    with miretr_fast.use_backend(backend):
        for n, m in [(21, 9), (30, 17), (40, 5)]:  # (40, 5): a model cloud smaller than k
            inputs = _inputs(n, m, cfg, dtype=torch.float64)
            got, want = _run_and_grads(graphed, inputs), _run_and_grads(plain, inputs)
            assert got[0][0].shape == (n, cfg.output_dim) and got[0][1].shape == (m, cfg.output_dim)
            for a, b in zip(sum(got, []), sum(want, [])):
                assert (a is None) == (b is None)
                if a is not None:
                    assert a.shape == b.shape
                    torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-11)
    assert graphed.state_dict().keys() == plain.state_dict().keys()
    assert graphed._graphs.num_graphs == 0  # nothing is recorded on the CPU


def test_graph_switches_and_refusals():
    cfg = get_config("tiny").transformer
    net = InstanceAwareGeometricTransformer(cfg)
    for bad in (0, -1, 2.0, True):
        with pytest.raises(ValueError, match="pad_multiple"):
            net.replay_cuda_graphs(pad_multiple=bad)
    net.replay_cuda_graphs()
    with pytest.raises(ValueError, match="exclusive"):
        net.compile_forward(backend="aot_eager")
    net.replay_cuda_graphs(False)
    net.compile_forward(backend="aot_eager")
    with pytest.raises(ValueError, match="exclusive"):
        net.replay_cuda_graphs()
    net.compile_forward(False)
    assert net.replay_cuda_graphs() is net


def test_evaluation_runs_the_plain_layers():
    """Eval mode (or no gradients) takes the plain path: bitwise the plain transformer's outputs."""
    cfg = get_config("tiny").transformer
    plain, graphed = _pair(cfg)
    plain.eval(), graphed.eval()
    inputs = _inputs(25, 11, cfg)
    a, b = graphed(*inputs), plain(*inputs)
    assert torch.equal(a["ref_feats"], b["ref_feats"]) and torch.equal(a["src_feats"], b["src_feats"])


def test_trainer_graph_transformer_step_matches_eager():
    """``train.graph_transformer`` (and the backbone's) on the CPU, without dropout, in float64 (the backbone's
    float32 gradients carry ~1e-3 of rounding, test_backbone_graphs): the same loss terms and gradients as the
    plain trainer from the same seed; compile or amp beside it is refused."""
    from miretr_fast.train import Trainer
    from test_model import _as_dtype, make_batch

    batch = _as_dtype(make_batch(get_config("tiny"), seed=5), torch.float64)
    runs = []
    for graphs in (False, True):
        cfg = get_config("tiny")
        cfg.transformer = _no_dropout(cfg.transformer)
        cfg.train.graph_transformer = cfg.train.graph_backbone = graphs
        trainer = Trainer(cfg, [batch], progress=False)
        trainer.model.double()
        assert (trainer.model.transformer._graphs is not None) == graphs
        terms = trainer.train_step(batch)
        runs.append((terms, [p.grad for p in trainer.model.parameters()]))
    (t0, g0), (t1, g1) = runs
    assert_same_step(t0, g0, t1, g1, rtol=1e-7, atol=1e-10)
    for other in ("compile", "amp"):
        cfg = get_config("tiny")
        cfg.train.graph_transformer = True
        setattr(cfg.train, other, True)
        with pytest.raises(ValueError, match="excludes compile and amp"):
            Trainer(cfg, [batch], progress=False)


# ------------------------------------------------------------------------------------------- CUDA
class _PaddedEagerly:
    """Stands in for a TransformerGraphs: its padded layout, run eagerly."""

    def __init__(self, graphs):
        self.graphs = graphs

    def __call__(self, *args):
        return self.graphs.padded_forward(*args)


@pytest.mark.cuda
@pytest.mark.parametrize("backend", ["warp", "torch"])
def test_cuda_recorded_transformer_matches_eager(backend):
    """The bin config's transformer on CUDA (float32, training mode without dropout): recorded at (70, 30),
    replayed at (75, 20) (the same padded shape), recorded at (90, 41), replayed at (70, 30) again. Each call
    against the same padded layout run eagerly (the same kernels: within 1e-4 of each tensor's largest value)
    and the plain transformer (within 1e-3); one recording per padded shape."""
    cfg = _no_dropout(get_config("bin").transformer)
    plain, graphed = _pair(cfg, "cuda")
    graphs = graphed._graphs
    counts = []
    with miretr_fast.use_backend(backend):
        for n, m in [(70, 30), (75, 20), (90, 41), (70, 30)]:
            inputs = _inputs(n, m, cfg, "cuda")
            got = _run_and_grads(graphed, inputs)
            counts.append(graphs.num_graphs)
            want = _run_and_grads(plain, inputs)
            graphed._graphs = _PaddedEagerly(graphs)
            padded = _run_and_grads(graphed, inputs)
            graphed._graphs = graphs
            # a tensor's largest value, floored at 1e-3 of the largest over all of them: some gradients are zero
            # in exact arithmetic (key biases under softmax) and hold only rounding noise
            floor = 1e-3 * max(float(q.detach().float().abs().max())
                               for q in sum(want, []) if q is not None and q.numel())
            for a, p, q in zip(sum(got, []), sum(padded, []), sum(want, [])):
                assert (a is None) == (q is None)
                if a is not None and a.numel():
                    scale = max(float(q.float().abs().max()), floor)
                    assert float((a.float() - p.float()).abs().max()) < 1e-4 * scale
                    assert float((a.float() - q.float()).abs().max()) < 1e-3 * scale
    assert counts == [1, 1, 2, 2]
