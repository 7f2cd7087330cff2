"""Training: a step lowers the loss on a fixed batch, checkpoint round trip and resume, JSONL metrics, and a
two-process DistributedDataParallel smoke test on gloo (CPU)."""
from __future__ import annotations

import json
import os
import socket

import pytest
import torch
import torch.multiprocessing as mp

from miretr_fast.model import MIRETRLoss, get_config
from miretr_fast.train import Trainer
from test_model import make_batch


def _cfg(lr=1e-3):
    cfg = get_config("tiny")
    cfg.train.lr = lr
    return cfg


@pytest.fixture(scope="module")
def batch():
    return make_batch(get_config("tiny"), seed=5)


def _eval_loss(model, batch):
    model.eval()
    with torch.no_grad():
        out = model(batch, generator=torch.Generator().manual_seed(0))
        return float(MIRETRLoss(model.config.loss)(out)["loss"])


def test_training_steps_lower_the_loss(batch):
    torch.manual_seed(0)
    trainer = Trainer(_cfg(), [batch], progress=False)
    before = _eval_loss(trainer.model, batch)
    for _ in range(3):
        terms = trainer.train_step(batch)
        assert not terms["skipped"] and all(v == v for k, v in terms.items() if k != "skipped")
    after = _eval_loss(trainer.model, batch)
    assert after < before, (before, after)
    assert trainer.step == 3


@pytest.mark.parametrize("fused", [True, False])
def test_non_finite_step_is_skipped(batch, monkeypatch, fused):
    """A NaN loss leaves the weights and the Adam state as they were and reports ``skipped``; the next finite
    step updates them. Fused Adam (CPU and CUDA) skips on the device, after the backward; otherwise the step
    reads the loss first."""
    torch.manual_seed(0)
    trainer = Trainer(_cfg(), [batch], progress=False)
    if not fused:
        trainer.optimizer = torch.optim.Adam(trainer.model.parameters(), lr=1e-3, foreach=False)
        trainer._skip_on_device = False
    assert trainer._skip_on_device == fused
    trainer.train_step(batch)
    before = {k: v.clone() for k, v in trainer.model.state_dict().items()}
    state = {id(p): {k: v.clone() for k, v in st.items()} for p, st in trainer.optimizer.state.items()}
    loss_fn = trainer.loss_fn

    def nan_loss(out):
        terms = loss_fn(out)
        terms["loss"] = terms["loss"] * float("nan")
        return terms

    monkeypatch.setattr(trainer, "loss_fn", nan_loss)
    terms = trainer.train_step(batch)
    assert terms["skipped"] and terms["loss"] != terms["loss"]
    for k, v in trainer.model.state_dict().items():
        assert torch.equal(v, before[k]), k
    for p, st in trainer.optimizer.state.items():
        for k, v in st.items():
            assert torch.equal(v, state[id(p)][k]), k
    monkeypatch.setattr(trainer, "loss_fn", loss_fn)
    terms = trainer.train_step(batch)
    assert not terms["skipped"]
    assert any(not torch.equal(v, before[k]) for k, v in trainer.model.state_dict().items())
    assert all(int(st["step"]) == 2 for st in trainer.optimizer.state.values())


def test_train_step_restores_training_mode_and_clips_gradients(batch):
    """A submodule left in eval mode (dropout off) is put back in training mode, and after the step the
    gradients Adam used have a total norm of at most ``max_grad_norm``."""
    cfg = _cfg()
    cfg.train.max_grad_norm = 1e-3
    trainer = Trainer(cfg, [batch], progress=False)
    trainer.model.transformer.eval()
    assert not trainer.model.transformer.training
    terms = trainer.train_step(batch)
    assert not terms["skipped"]
    assert all(m.training for m in trainer.model.modules())
    grads = [p.grad for p in trainer.model.parameters() if p.grad is not None]
    assert len(grads) > 10
    total = torch.linalg.vector_norm(torch.stack([torch.linalg.vector_norm(g) for g in grads]))
    assert float(total) <= 1e-3 * (1 + 1e-4), float(total)


def test_checkpoint_round_trip_and_resume(batch, tmp_path):
    cfg = _cfg()
    cfg.train.epochs = 1
    trainer = Trainer(cfg, [batch], val_data=[batch], out_dir=tmp_path, progress=False)
    summary = trainer.fit(epochs=1, log_every=1)
    assert {"train_loss", "val_loss", "val_circle", "val_nll", "val_mask_bce", "val_mask_dice"} <= summary.keys()
    assert (tmp_path / "last.pt").exists() and (tmp_path / "best.pt").exists()
    records = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [r["kind"] for r in records] == ["train", "epoch"] and records[0]["step"] == 1
    lr_after_epoch = trainer.optimizer.param_groups[0]["lr"]
    assert lr_after_epoch == pytest.approx(cfg.train.lr * cfg.train.lr_gamma)

    torch.manual_seed(123)  # a different initialisation, overwritten by the checkpoint
    other = Trainer(_cfg(), [batch], out_dir=tmp_path / "resumed", progress=False)
    other.load_checkpoint(tmp_path / "last.pt")
    assert (other.epoch, other.step) == (1, 1)
    a, b = trainer.model.state_dict(), other.model.state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert other.optimizer.param_groups[0]["lr"] == pytest.approx(lr_after_epoch)
    sa, sb = trainer.optimizer.state_dict()["state"], other.optimizer.state_dict()["state"]
    assert sa.keys() == sb.keys() and all(torch.equal(sa[k]["exp_avg"], sb[k]["exp_avg"]) for k in sa)
    ckpt = torch.load(tmp_path / "last.pt", weights_only=False)
    assert ckpt["config"]["name"] == "tiny" and ckpt["scheduler"]["last_epoch"] == 1
    other.fit(epochs=2)  # resumes at epoch 1 and runs one more
    assert (other.epoch, other.step) == (2, 2)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ddp_worker(rank: int, world: int, port: int, out_dir: str, compiled: bool = False) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world),
                      LOCAL_RANK=str(rank))
    torch.set_num_threads(1)
    import torch.distributed as dist

    cfg = get_config("tiny")
    cfg.train.compile, cfg.train.compile_backend = compiled, "aot_eager"  # dynamo + AOTAutograd, no codegen
    torch.manual_seed(0)  # DDP broadcasts rank 0's weights anyway
    batches = [make_batch(cfg, seed=10 + rank)]  # each rank its own scene
    trainer = Trainer(cfg, batches, val_data=batches, out_dir=out_dir, progress=False)
    assert trainer.world == world and dist.get_backend() == "gloo"
    assert trainer.model.transformer.is_compiled == compiled
    init = {k: v.clone() for k, v in trainer.model.state_dict().items()}
    trainer.fit(epochs=2)
    torch.save({"params": trainer.model.state_dict(), "init": init}, os.path.join(out_dir, f"rank{rank}.pt"))
    dist.destroy_process_group()


@pytest.mark.parametrize("compiled", [False, True], ids=["eager", "compiled-transformer"])
def test_ddp_two_processes_gloo(tmp_path, compiled):
    port = _free_port()
    mp.spawn(_ddp_worker, args=(2, port, str(tmp_path), compiled), nprocs=2, join=True)
    r0 = torch.load(tmp_path / "rank0.pt", weights_only=False)
    r1 = torch.load(tmp_path / "rank1.pt", weights_only=False)
    p0, p1 = r0["params"], r1["params"]
    assert all(torch.equal(p0[k], p1[k]) for k in p0), "ranks diverged"
    changed = [k for k in p0 if p0[k].is_floating_point() and not torch.equal(p0[k], r0["init"][k])]
    assert changed, "no parameter was updated"
    records = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    epochs = [r for r in records if r["kind"] == "epoch"]
    assert len(epochs) == 2 and all("val_loss" in r for r in epochs)  # rank 0 logs only


def test_time_limit_stops_before_new_epochs(batch, tmp_path):
    cfg = _cfg()
    trainer = Trainer(cfg, [batch, batch], out_dir=tmp_path, progress=False)
    assert trainer.fit(epochs=3, time_limit=0.0) == {} and trainer.step == 0 and trainer.epoch == 0
    summary = trainer.fit(epochs=1, time_limit=3600.0)
    assert trainer.epoch == 1 and summary["steps"] == 2 and (tmp_path / "last.pt").exists()


def test_selection_score_prefers_mf_then_loss():
    from miretr_fast.train.trainer import selection_score

    assert selection_score({"val_loss": 5.0, "val_MF": 0.4}) < selection_score({"val_loss": 4.0, "val_MF": 0.2})
    assert selection_score({"val_loss": 4.0, "val_MF": 0.2}) < selection_score({"val_loss": 5.0, "val_MF": 0.2})
    assert selection_score({"val_loss": 3.0}) == (0.0, 3.0)
    assert selection_score({"train_loss": 2.0}) == (0.0, 2.0)
    assert selection_score({"val_loss": 3.0, "val_MF": float("nan")}) == (0.0, 3.0)


def test_best_checkpoint_follows_validation_mf(batch, tmp_path):
    """best.pt is the epoch with the highest validation MF even when a later epoch has a lower loss; a resume
    from a checkpoint of the old loss-only criterion accepts the next score."""
    scores = iter([0.5, 0.1])  # MR = MP, so MF is the same number

    def fake_metrics(model, b):
        x = next(scores)
        return {"MR": x, "MP": x}

    trainer = Trainer(_cfg(), [batch], val_data=[batch], out_dir=tmp_path, progress=False,
                      val_metrics_fn=fake_metrics)
    summaries = []
    for _ in range(2):
        summaries.append(trainer.fit(epochs=trainer.epoch + 1, log_every=100))
    best = torch.load(tmp_path / "best.pt", weights_only=False)
    assert best["epoch"] == 1 and best["best"][0] == pytest.approx(-summaries[0]["val_MF"])
    assert summaries[0]["val_MF"] > summaries[1]["val_MF"]
    assert summaries[1]["val_loss"] < summaries[0]["val_loss"]  # so the loss alone would have picked epoch 2

    legacy = torch.load(tmp_path / "last.pt", weights_only=False)
    legacy["best"] = 0.001  # a plain loss, as checkpoints before the MF criterion stored it
    torch.save(legacy, tmp_path / "legacy.pt")
    other = Trainer(_cfg(), [batch], out_dir=tmp_path / "resumed", progress=False)
    other.load_checkpoint(tmp_path / "legacy.pt")
    assert other.best == (float("inf"), 0.001)


def test_worker_device_option():
    from miretr_fast.commands.train import _worker_device

    assert _worker_device("cpu", torch.device("cpu")) == "cpu"
    assert _worker_device("cuda", torch.device("cuda", 1)) == "cuda:1"  # the training GPU
    assert _worker_device("cuda:0", torch.device("cuda", 1)) == "cuda:0"
    with pytest.raises(ValueError, match="CUDA training device"):
        _worker_device("cuda", torch.device("cpu"))
    for bad in ("meta", "gpu0"):
        with pytest.raises(ValueError, match="cpu or cuda"):
            _worker_device(bad, torch.device("cpu"))


@pytest.mark.cuda
def test_cuda_training_with_spawned_cuda_workers(tmp_path):
    """`train --workers 2 --worker-device cuda`: spawned workers make and collate bin scenes on the GPU and
    hand them over on the CPU; three steps train and validate."""
    from miretr_fast.cli import main

    rc = main(["train", "--config", "bin", "--device", "cuda", "--backend", "warp", "--workers", "2",
               "--worker-device", "cuda", "--steps-per-epoch", "3", "--epochs", "1", "--train-scenes", "6",
               "--val-scenes", "1", "--no-val-metrics", "--no-progress", "--out", str(tmp_path)])
    assert rc == 0
    records = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    epoch = [r for r in records if r["kind"] == "epoch"][-1]
    assert epoch["steps"] == 3 and epoch["train_loss"] == epoch["train_loss"] and "val_loss" in epoch
