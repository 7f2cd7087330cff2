"""torch.compile of the transformer: the Warp attention's custom ops (opcheck, parity with the autograd.Function),
the compiled transformer against the eager one (outputs and gradients), no graph breaks, no recompiles for other
superpoint counts, an inductor-compiled attention block, and a training step with ``TrainConfig.compile``.

Inductor compiles the whole tiny transformer in about 1.5 minutes on a 2-core CPU, so the transformer and
training tests use the ``aot_eager`` backend (dynamo + AOTAutograd, the same graphs and custom-op nodes
without code generation) and one attention block runs through inductor.
"""
from __future__ import annotations

import pytest
import torch
from torch._dynamo.utils import counters

import miretr_fast
from miretr_fast import ops
from miretr_fast.bindings import attention as warp_attention
from miretr_fast.model import MIRETR, MIRETRConfig, get_config
from miretr_fast.model.superpoint_padding import pad_superpoints, padded_size
from miretr_fast.model.transformer import FeedForward, InstanceAwareGeometricTransformer, LocalRPEAttention
from test_attention import make_inputs
from test_transformer import _cloud_knn


@pytest.fixture(autouse=True)
def _fresh_dynamo():
    """Each test starts from empty dynamo caches and counters (compiled code of earlier tests would count)."""
    torch._dynamo.reset()
    counters.clear()
    yield
    torch._dynamo.reset()


def _graphs() -> int:
    return counters["stats"]["unique_graphs"]


# ------------------------------------------------------------------------------------------- custom ops
@pytest.mark.parametrize("opts", [dict(), dict(rel=False, bias=False, mask=False)])
def test_custom_ops_pass_opcheck(opts):
    q, k, v, nbr, rel, bias, mask = make_inputs(n=9, m=7, kk=4, h=2, d=3, **opts)
    grad = lambda t: None if t is None else t.requires_grad_()  # noqa: E731
    torch.library.opcheck(warp_attention.masked_local_attention_fwd,
                          (grad(q), grad(k), grad(v), nbr, grad(rel), grad(bias), mask))
    out, keep, lse = warp_attention.masked_local_attention_fwd(q, k, v, nbr, rel, bias, mask)
    detach = lambda t: None if t is None else t.detach()  # noqa: E731
    torch.library.opcheck(warp_attention.masked_local_attention_bwd,
                          (detach(q), detach(k), detach(v), nbr, detach(rel), detach(bias), keep, lse, out.detach(),
                           torch.randn_like(out), True, True, rel is not None, bias is not None))


def test_custom_ops_match_the_autograd_function():
    """Same outputs and gradients (float64, bitwise: the same kernels) as the eager path, and
    ``torch.autograd.gradcheck`` through the registered autograd formula."""
    q, k, v, nbr, rel, bias, mask = make_inputs(n=11, m=8, kk=5, h=2, d=3, dtype=torch.float64)
    results = []
    for traced in (False, True):
        ins = [t.clone().requires_grad_() for t in (q, k, v, rel, bias)]
        f = warp_attention.masked_local_attention_traceable if traced else warp_attention.masked_local_attention
        out = f(ins[0], ins[1], ins[2], nbr, ins[3], ins[4], mask)
        out.backward(torch.randn(out.shape, generator=torch.Generator().manual_seed(0), dtype=out.dtype))
        results.append([out] + [t.grad for t in ins])
    for a, b in zip(*results):
        assert torch.equal(a, b)
    args = [t.clone().requires_grad_() for t in (q, k, v, rel, bias)]
    assert torch.autograd.gradcheck(
        lambda q, k, v, rel, bias: warp_attention.masked_local_attention_traceable(q, k, v, nbr, rel, bias, mask),
        args, eps=1e-6, atol=1e-7)


def test_compiled_attention_checks_indices_at_run_time():
    q, k, v, nbr, rel, _, mask = make_inputs(bias=False)
    f = torch.compile(lambda q, k, v, nbr, rel, mask: ops.masked_local_attention(q, k, v, nbr, rel, mask=mask,
                                                                                 backend="warp"),
                      backend="aot_eager", fullgraph=True)
    torch.testing.assert_close(f(q, k, v, nbr, rel, mask),
                               ops.masked_local_attention(q, k, v, nbr, rel, mask=mask, backend="warp"))
    with pytest.raises(ValueError, match="neighbor_idx values"):
        f(q, k, v, nbr + 1, rel, mask)
    with ops.trusted_inputs():  # the model's forward: no check (and no host read)
        f(q, k, v, nbr.clamp(max=k.shape[0]), rel, mask)


# ------------------------------------------------------------------------------------------- transformer
def _transformer_inputs(n: int, m: int, cfg, seed: int):
    """Stacked scene (n) / model (m) superpoints with each cloud's kNN (self included, padded with n + m when a
    cloud has fewer than k points) and random features / embeddings, float32."""
    g = torch.Generator().manual_seed(seed)
    k, d = cfg.num_neighbors, cfg.hidden_dim
    knn = torch.cat([_cloud_knn(torch.rand(n, 3, generator=g), k, 0, n + m),
                     _cloud_knn(torch.rand(m, 3, generator=g), k, n, n + m)])
    return (torch.randn(n + m, cfg.input_dim, generator=g), n, knn, torch.randn(n + m, k, d, generator=g),
            torch.randn(n, k, d, generator=g), torch.randn(n, k, d, generator=g))


def _run_and_grads(net, inputs):
    """Outputs (features, mask logits, masks as floats), parameter gradients and input gradients of a loss that
    touches every output."""
    ins = [t.clone().requires_grad_() if isinstance(t, torch.Tensor) and t.is_floating_point() else t
           for t in inputs]
    net.zero_grad(set_to_none=True)
    out = net(*ins)
    loss = out["ref_feats"].square().sum() + out["src_feats"].sin().sum() + sum(x.sum() for x in out["mask_logits"])
    loss.backward()
    values = [out["ref_feats"], out["src_feats"], *out["mask_logits"], *[x.float() for x in out["masks"]]]
    return values, [p.grad for p in net.parameters()], [t.grad for t in ins if isinstance(t, torch.Tensor)
                                                       and t.is_floating_point()]


@pytest.mark.parametrize("backend", ["warp", "torch"])
def test_compiled_transformer_matches_eager_without_breaks_or_recompiles(backend):
    """Same weights, eval mode (no dropout) with gradients on: outputs, parameter and input gradients agree;
    one graph (no graph break) serves three different superpoint counts (N, M), one of them a model cloud
    smaller than k (padded kNN rows)."""
    cfg = get_config("tiny").transformer
    eager = InstanceAwareGeometricTransformer(cfg).eval()
    compiled = InstanceAwareGeometricTransformer(cfg).eval()
    compiled.load_state_dict(eager.state_dict())
    compiled.compile_forward(backend="aot_eager")
    assert compiled.state_dict().keys() == eager.state_dict().keys()
    with miretr_fast.use_backend(backend):
        for n, m in [(23, 9), (31, 12), (40, 5)]:
            inputs = _transformer_inputs(n, m, cfg, seed=n)
            got, want = _run_and_grads(compiled, inputs), _run_and_grads(eager, inputs)
            for a, b in zip(sum(got, []), sum(want, [])):
                assert (a is None) == (b is None)
                if a is not None:
                    torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)
    assert _graphs() == 1, dict(counters["stats"])  # compiled once (dynamic shapes), never again
    assert not counters["graph_break"], dict(counters["graph_break"])


def test_compiled_transformer_under_bf16_autocast():
    """The trainer's ``--amp`` (bf16 autocast of the dense layers; the attention op stays float32): compiled and
    eager agree to bf16 precision, in one graph without a break."""
    cfg = get_config("tiny").transformer
    eager = InstanceAwareGeometricTransformer(cfg).eval()
    compiled = InstanceAwareGeometricTransformer(cfg).eval()
    compiled.load_state_dict(eager.state_dict())
    compiled.compile_forward(backend="aot_eager")
    inputs = _transformer_inputs(29, 11, cfg, seed=4)
    with miretr_fast.use_backend("warp"), torch.autocast("cpu", dtype=torch.bfloat16):
        got, want = _run_and_grads(compiled, inputs), _run_and_grads(eager, inputs)
    assert got[0][0].dtype == torch.bfloat16 and got[0][2].dtype == torch.float32  # features, mask logits
    for a, b in zip(got[0] + got[1], want[0] + want[1]):
        if a is not None:
            torch.testing.assert_close(a.float(), b.float(), rtol=2e-2, atol=2e-2)
    assert _graphs() == 1 and not counters["graph_break"], dict(counters["graph_break"])


def test_warp_transformer_layers_have_no_graph_break():
    cfg = get_config("tiny").transformer
    net = InstanceAwareGeometricTransformer(cfg).eval()
    explanation = torch._dynamo.explain(net.layers)(*_transformer_inputs(17, 6, cfg, seed=0), "warp")
    assert explanation.graph_break_count == 0, [str(b.reason) for b in explanation.break_reasons]
    assert explanation.graph_count == 1
    assert "masked_local_attention_fwd" in str(explanation.graphs[0].code)


def test_inductor_attention_block_matches_eager():
    """One geometric encoding block (local RPE attention on Warp + feed-forward) through inductor: forward and
    backward match eager, and a second size reuses the compiled code."""
    torch.manual_seed(0)
    d, k = 16, 8
    attention, ffn = LocalRPEAttention(d, 2, 0.0), FeedForward(d, 32, 0.0)
    params = list(attention.parameters()) + list(ffn.parameters())

    def block(x, neighbor_idx, embedding, mask, backend):
        return ffn(attention(x, neighbor_idx, embedding, mask, backend))

    compiled = torch.compile(block, dynamic=True, fullgraph=True)
    for n in (20, 33):
        g = torch.Generator().manual_seed(n)
        x, emb = torch.randn(n, d, generator=g), torch.randn(n, k, d, generator=g)
        nbr = torch.randint(0, n + 1, (n, k), generator=g)
        mask = torch.rand(n, k, generator=g) > 0.3
        results = []
        for f in (compiled, block):
            xx, ee = x.clone().requires_grad_(), emb.clone().requires_grad_()
            for p in params:
                p.grad = None
            y = f(xx, nbr, ee, mask, "warp")
            y.square().sum().backward()
            results.append([y, xx.grad, ee.grad] + [p.grad for p in params])
        for a, b in zip(*results):
            torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)
    assert _graphs() == 1


# ------------------------------------------------------------------------------------------- padding
def test_pad_superpoints_layout():
    """Scene rows keep their indices, model rows move by Np - N, the padding index becomes Np + Mp, padded rows
    are zeros with padding neighbours only, and the key masks mark the real rows."""
    cfg = get_config("tiny").transformer
    inputs = _transformer_inputs(5, 3, cfg, seed=3)
    feats, np_, knn, emb, mask_emb, geo_emb, ref_keys, src_keys = pad_superpoints(*inputs, multiple=4)
    n, m, k = 5, 3, cfg.num_neighbors
    assert (np_, feats.shape[0], knn.shape, emb.shape[0], mask_emb.shape[0]) == (8, 12, (12, k), 12, 8)
    old_knn = inputs[2]
    expected = torch.where(old_knn < n, old_knn, torch.where(old_knn < n + m, old_knn + 3, 12))
    assert torch.equal(knn[:n], expected[:n]) and torch.equal(knn[8:11], expected[n:])
    assert (knn[n:8] == 12).all() and (knn[11:] == 12).all()
    assert torch.equal(feats[:n], inputs[0][:n]) and torch.equal(feats[8:11], inputs[0][n:])
    assert not feats[n:8].any() and not feats[11:].any() and not emb[n:8].any() and not geo_emb[n:].any()
    assert ref_keys.tolist() == [True] * 5 + [False] * 3 and src_keys.tolist() == [True] * 3 + [False]
    assert padded_size(8, 4) == 8 and padded_size(9, 4) == 12 and padded_size(0, 4) == 0


@pytest.mark.parametrize("backend", ["warp", "torch"])
def test_padded_transformer_matches_unpadded(backend):
    """With ``pad_multiple`` the real rows' outputs, masks and every gradient equal those of the unpadded
    transformer (key-masked cross-attention, padded rows with padding neighbours only); a cloud size that is
    already a multiple included."""
    cfg = get_config("tiny").transformer
    eager = InstanceAwareGeometricTransformer(cfg).eval()
    padded = InstanceAwareGeometricTransformer(cfg).eval()
    padded.load_state_dict(eager.state_dict())
    padded.compile_forward(backend="aot_eager", pad_multiple=16)
    with miretr_fast.use_backend(backend):
        for n, m in [(23, 9), (32, 16), (40, 5)]:
            inputs = _transformer_inputs(n, m, cfg, seed=n + m)
            got, want = _run_and_grads(padded, inputs), _run_and_grads(eager, inputs)
            assert got[0][0].shape == (n, cfg.output_dim) and got[0][1].shape == (m, cfg.output_dim)
            for a, b in zip(sum(got, []), sum(want, [])):
                assert (a is None) == (b is None)
                if a is not None:
                    torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)


def test_transformer_with_an_empty_cloud():
    """An empty model (or scene) cloud gives finite outputs of the right shapes, eager and compiled with padding
    (which then pads nothing: there is no key to mask on the empty side)."""
    cfg = get_config("tiny").transformer
    eager = InstanceAwareGeometricTransformer(cfg).eval()
    padded = InstanceAwareGeometricTransformer(cfg).eval()
    padded.load_state_dict(eager.state_dict())
    padded.compile_forward(backend="aot_eager", pad_multiple=8)
    for n, m in [(12, 0), (0, 7)]:
        inputs = _transformer_inputs(n, m, cfg, seed=2)
        want, got = eager(*inputs), padded(*inputs)
        assert want["ref_feats"].shape == (n, cfg.output_dim) and want["src_feats"].shape == (m, cfg.output_dim)
        assert torch.isfinite(want["ref_feats"]).all() and torch.isfinite(want["src_feats"]).all()
        for key in ("ref_feats", "src_feats"):
            torch.testing.assert_close(got[key], want[key], rtol=1e-4, atol=1e-5)


def test_compile_forward_warns_that_codegen_gradients_are_unverified():
    import warnings

    net = InstanceAwareGeometricTransformer(get_config("tiny").transformer)
    with pytest.warns(RuntimeWarning, match="not verified"):
        net.compile_forward(backend="inductor")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        net.compile_forward(backend="aot_eager")
        net.compile_forward(False)


def test_compile_forward_rejects_a_bad_pad_multiple():
    net = InstanceAwareGeometricTransformer(get_config("tiny").transformer)
    for bad in (-1, 2.0, True):
        with pytest.raises(ValueError, match="pad_multiple"):
            net.compile_forward(pad_multiple=bad)
    assert not net.is_compiled


def test_train_cli_rejects_bad_compile_options(capsys):
    from miretr_fast.cli import main

    assert main(["train", "--config", "tiny", "--compile-pad", "32", "--device", "cpu"]) == 2
    assert "with --compile only" in capsys.readouterr().err
    assert main(["train", "--config", "tiny", "--compile", "--compile-pad", "-1", "--device", "cpu"]) == 2
    assert "--compile-pad must be >= 0" in capsys.readouterr().err


# ------------------------------------------------------------------------------------------- CUDA
def _compiled_matches_eager(cfg, device: str, op_backend: str, sizes, **compile_options) -> None:
    """The transformer compiled with ``compile_options`` against eager on ``device``, each (N, M) in ``sizes``
    in turn, both float32 and both measured against the eager transformer in float64: every output, mask and
    gradient of the compiled one is as close to float64 as the eager one's (within 4x its error, or 1e-5 of
    the tensor's largest value). Float32 itself is off by ~1e-3 on some gradients (long reductions in the
    backward), and inductor may order its sums otherwise, so a fixed float32 tolerance does not decide."""
    eager = InstanceAwareGeometricTransformer(cfg).to(device).eval()
    compiled = InstanceAwareGeometricTransformer(cfg).to(device).eval()
    compiled.load_state_dict(eager.state_dict())
    exact = InstanceAwareGeometricTransformer(cfg).to(device).eval()
    exact.load_state_dict(eager.state_dict())
    exact.double()
    compiled.compile_forward(**compile_options)
    with miretr_fast.use_backend(op_backend):
        for n, m in sizes:
            inputs = [t.to(device) if isinstance(t, torch.Tensor) else t
                      for t in _transformer_inputs(n, m, cfg, seed=n)]
            inputs64 = [t.double() if isinstance(t, torch.Tensor) and t.is_floating_point() else t for t in inputs]
            got, want = _run_and_grads(compiled, inputs), _run_and_grads(eager, inputs)
            _assert_as_close_as_eager(got, want, _run_and_grads(exact, inputs64), f"size ({n}, {m})",
                                      cfg.mask_threshold)


def _normalised_error(a: torch.Tensor, ref: torch.Tensor, floor: float = 0.0) -> float:
    """max |a - ref| over max(max |ref|, floor)."""
    if not ref.numel():
        return 0.0
    return float((a.detach().double() - ref).abs().max()) / max(float(ref.abs().max()), floor, 1e-30)


def _assert_as_close_as_eager(got, want, exact, where: str, threshold: float) -> None:
    """:func:`_run_and_grads` results: ``got`` (compiled) within 4x the error of ``want`` (eager, same dtype)
    against ``exact`` (float64), or 1e-5; every failure names its tensor and both errors. A mask entry may
    differ from float64's only where the float64 sigmoid(logit) lies within 1e-4 of ``threshold``."""
    (values_g, params_g, inputs_g), (values_w, params_w, inputs_w), (values_x, params_x, inputs_x) = got, want, exact
    blocks = (len(values_x) - 2) // 2
    names = ["ref_feats", "src_feats"] + [f"mask_logits[{i}]" for i in range(blocks)]
    pairs = [(names[i], values_g[i], values_w[i], values_x[i]) for i in range(2 + blocks)]
    for kind, gs, ws, xs in (("parameter gradient", params_g, params_w, params_x),
                             ("input gradient", inputs_g, inputs_w, inputs_x)):
        for i, (a, b, c) in enumerate(zip(gs, ws, xs)):
            assert (a is None) == (c is None) and (b is None) == (c is None), f"{where} {kind} {i}: None mismatch"
            if a is not None:
                pairs.append((f"{kind} {i} {tuple(a.shape)}", a, b, c))
    # each tensor's scale floored at 1e-3 of the largest of its kind: some gradients are zero in exact arithmetic
    # (key biases under softmax) and hold only rounding noise
    floors = {}
    for name, _, _, c in pairs:
        kind = name.split(" ")[0]
        floors[kind] = max(floors.get(kind, 0.0), 1e-3 * float(c.abs().max()) if c.numel() else 0.0)
    for name, a, b, c in pairs:
        floor = floors[name.split(" ")[0]]
        err_compiled, err_eager = _normalised_error(a, c, floor), _normalised_error(b, c, floor)
        assert err_compiled <= max(4 * err_eager, 1e-5), \
            f"{where} {name}: compiled {err_compiled:.2e} against eager {err_eager:.2e} (of float64)"
    for i in range(blocks):
        mask_g, mask_x = values_g[2 + blocks + i], values_x[2 + blocks + i]
        near = (torch.sigmoid(values_x[2 + i]) - threshold).abs() < 1e-4
        flips = (mask_g != mask_x.to(mask_g.dtype)) & ~near
        assert not flips.any(), f"{where} masks[{i}]: {int(flips.sum())} entries differ from float64's"


def test_compiled_matches_eager_helper_on_the_cpu():
    """The CUDA test's body, on the CPU without code generation (so it is known to run before a GPU does)."""
    _compiled_matches_eager(get_config("tiny").transformer, "cpu", "warp", [(21, 9), (21, 9)],
                            backend="aot_eager", mode="reduce-overhead", pad_multiple=8)


@pytest.mark.cuda
@pytest.mark.parametrize("mode,pad", [(None, 0), ("reduce-overhead", 32)], ids=["inductor", "cuda-graphs"])
def test_cuda_compiled_transformer_matches_eager(mode, pad):
    """The bin config's transformer through inductor on CUDA (and with CUDA graph replay of padded shapes: the
    third size replays the first's graph), warp backend, against eager."""
    _compiled_matches_eager(get_config("bin").transformer, "cuda", "warp", [(70, 30), (90, 41), (75, 20)],
                            mode=mode, pad_multiple=pad)


# ------------------------------------------------------------------------------------------- training
@pytest.mark.parametrize("mode,pad", [("", 0), ("reduce-overhead", 16)])
def test_train_step_with_compile(tmp_path, mode, pad):
    """``TrainConfig.compile``: training steps on two scenes give finite losses and gradients, lower the loss on
    the first scene, compile once; the weights load into an eager model. With ``compile_mode`` reduce-overhead
    and ``compile_pad`` each transformer call marks a step for the CUDA graph trees (on the CPU, and with aot_eager,
    there are no graphs: this checks the plumbing and the padded transformer in training mode)."""
    from miretr_fast.pipeline import load_model, save_weights
    from miretr_fast.train import Trainer
    from test_model import make_batch

    cfg = get_config("tiny")
    cfg.train.lr = 1e-3
    cfg.train.compile, cfg.train.compile_backend = True, "aot_eager"
    cfg.train.compile_mode, cfg.train.compile_pad = mode, pad
    batches = [make_batch(cfg, seed=5), make_batch(cfg, seed=6)]
    torch.manual_seed(0)
    trainer = Trainer(cfg, batches, progress=False, backend="warp")
    transformer = trainer.model.transformer
    assert transformer.is_compiled and transformer.pad_multiple == pad
    assert transformer._graph_steps == (mode == "reduce-overhead")
    losses = []
    for batch in batches + batches[:1]:
        terms = trainer.train_step(batch)
        assert not terms["skipped"] and all(v == v and abs(v) < float("inf") for k, v in terms.items()
                                            if k != "skipped")
        grads = [p.grad for p in trainer.model.transformer.parameters() if p.grad is not None]
        assert grads and all(torch.isfinite(g).all() for g in grads)
        losses.append(terms["loss"])
    assert losses[2] < losses[0], losses
    assert _graphs() == 1 and not counters["graph_break"], (dict(counters["stats"]), dict(counters["graph_break"]))
    save_weights(trainer.model, tmp_path / "w.pt")
    eager, _ = load_model(cfg, tmp_path / "w.pt")
    assert not eager.transformer.is_compiled
    assert eager.state_dict().keys() == MIRETR(get_config("tiny")).state_dict().keys()
    old = get_config("tiny").to_dict()  # a config saved before the compile fields existed still loads
    for key in ("compile", "compile_backend", "compile_mode", "compile_pad"):
        del old["train"][key]
    assert MIRETRConfig.from_dict(old).train.compile is False
