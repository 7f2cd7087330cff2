"""Validation MR / MP / MF during training: the registration validator's scoring, the trainer's MF, and
``miretr-fast train`` end to end with registration metrics in its JSONL log."""
from __future__ import annotations

import importlib
import json
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from miretr_fast import metrics
from miretr_fast.data.collate import collate
from miretr_fast.data.dataset import make_scene, scene_to_item
from miretr_fast.model import MIRETR, get_config
from miretr_fast.train import RegistrationValidation, Trainer
from miretr_fast.train.validation import add_f1


@pytest.fixture(scope="module")
def scene_batch():
    scene = make_scene("complete", "val", 3, num_instances=4)
    return collate([scene_to_item(scene)], backend="warp"), scene


def _fake_register(poses_fn):
    def fake(model, model_points, scene_points, cfg, **kw):
        return SimpleNamespace(poses=torch.as_tensor(poses_fn(), dtype=torch.float64))
    return fake


def test_validator_scores_gt_poses_as_perfect(scene_batch, monkeypatch):
    batch, scene = scene_batch
    reg = importlib.import_module("miretr_fast.pipeline.register")  # the package re-exports a same-named function

    gt = scene.poses
    monkeypatch.setattr(reg, "register", _fake_register(lambda: gt))
    out = RegistrationValidation()(MIRETR(get_config("tiny")), batch)
    assert out == {"MP": 1.0, "MR": 1.0}


def test_validator_half_found_and_a_wrong_pose(scene_batch, monkeypatch):
    batch, scene = scene_batch
    reg = importlib.import_module("miretr_fast.pipeline.register")  # the package re-exports a same-named function

    gt = scene.poses
    wrong = gt[0].copy()
    wrong[:3, 3] += 10 * scene.diameter  # far away: registers nothing
    monkeypatch.setattr(reg, "register", _fake_register(lambda: np.concatenate([gt[:2], wrong[None]])))
    out = RegistrationValidation()(MIRETR(get_config("tiny")), batch)
    assert out["MR"] == pytest.approx(2 / len(gt)) and out["MP"] == pytest.approx(2 / 3)


def test_validator_runs_the_pipeline(scene_batch):
    batch, _ = scene_batch
    torch.manual_seed(0)
    out = RegistrationValidation(num_correspondences=8)(MIRETR(get_config("tiny")), batch)
    assert set(out) == {"MP", "MR"} and all(0.0 <= v <= 1.0 for v in out.values())


def test_trainer_adds_mf_from_mean_precision_and_recall(scene_batch):
    batch, _ = scene_batch
    cfg = get_config("tiny")
    calls = iter([{"MP": 1.0, "MR": 0.5}, {"MP": 0.0, "MR": 0.5}])
    trainer = Trainer(cfg, [batch], val_data=[batch, batch], progress=False,
                      val_metrics_fn=lambda model, b: next(calls))
    val = trainer.validate()
    assert val["val_MP"] == pytest.approx(0.5) and val["val_MR"] == pytest.approx(0.5)
    assert val["val_MF"] == pytest.approx(metrics.f1(0.5, 0.5))
    assert add_f1({"val_loss": 1.0}) == {"val_loss": 1.0}


def test_train_command_logs_registration_metrics(tmp_path):
    from miretr_fast.cli import main

    rc = main(["train", "--config", "tiny", "--protocol", "complete", "--epochs", "1", "--steps-per-epoch", "1",
               "--train-scenes", "1", "--val-scenes", "1", "--out", str(tmp_path), "--no-progress"])
    assert rc == 0
    records = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    epoch = [r for r in records if r["kind"] == "epoch"][-1]
    assert {"val_MP", "val_MR", "val_MF", "val_loss"} <= epoch.keys()
    assert epoch["val_MF"] == pytest.approx(metrics.f1(epoch["val_MP"], epoch["val_MR"]))
    assert (tmp_path / "last.pt").exists()


def test_train_command_init_weights_and_time_limit(tmp_path, capsys):
    from miretr_fast.cli import main
    from miretr_fast.model import MIRETR, get_config
    from miretr_fast.pipeline import save_weights

    torch.manual_seed(3)
    start = MIRETR(get_config("tiny"))
    save_weights(start, tmp_path / "init.pt")
    args = ["train", "--config", "tiny", "--protocol", "complete", "--epochs", "1", "--steps-per-epoch", "1",
            "--train-scenes", "1", "--val-scenes", "0", "--no-progress", "--out", str(tmp_path / "a")]
    assert main(args + ["--init-weights", str(tmp_path / "init.pt"), "--time-limit", "0"]) == 0
    assert "initialised from" in capsys.readouterr().out
    assert not (tmp_path / "a" / "last.pt").exists()  # a zero time limit trains nothing
    assert main(args + ["--init-weights", str(tmp_path / "init.pt"), "--resume", str(tmp_path / "init.pt")]) != 0
    assert "exclusive" in capsys.readouterr().err


def test_train_command_workers_collate_with_warp_on_cpu(tmp_path, monkeypatch):
    """DataLoader workers collate on the CPU with Warp's CPU kernels when they are available (the torch reference's
    brute-force neighbour search is ~60x slower there), and training through forked workers completes."""
    from miretr_fast.cli import main
    from miretr_fast.data import collate as collate_module

    backends = []
    original = collate_module.Collate

    def recording(config, device=None, backend=None, **kwargs):
        backends.append((str(device), backend))
        return original(config, device=device, backend=backend, **kwargs)

    monkeypatch.setattr(collate_module, "Collate", recording)
    rc = main(["train", "--config", "tiny", "--protocol", "complete", "--epochs", "1", "--steps-per-epoch", "1",
               "--train-scenes", "1", "--val-scenes", "0", "--workers", "1", "--no-progress", "--device", "cpu",
               "--out", str(tmp_path)])
    assert rc == 0 and (tmp_path / "last.pt").exists()
    assert backends == [("cpu", "warp")]
