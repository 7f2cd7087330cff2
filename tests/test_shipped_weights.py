"""The shipped weights (miretr_fast/weights/<config>.pt): format, size, and that they register a held-out scene."""
from __future__ import annotations

import json

import pytest
import torch

from miretr_fast.model import MIRETR, get_config
from miretr_fast.pipeline import load_model
from miretr_fast.pipeline.register import shipped_weights


@pytest.mark.parametrize("config", ["complete", "bin"])
def test_shipped_weights_format_and_size(config):
    path = shipped_weights(config)
    assert path is not None, f"miretr_fast/weights/{config}.pt is not in the package"
    assert path.stat().st_size <= 25_000_000
    raw = torch.load(path, map_location="cpu", weights_only=False)
    assert raw["config"]["name"] == config
    floats = [v for v in raw["state_dict"].values() if v.is_floating_point()]
    assert floats and all(v.dtype == torch.float16 for v in floats)
    assert set(raw["state_dict"]) == set(MIRETR(get_config(config)).state_dict())
    model, info = load_model(config, device="cpu", warn=False)
    assert info["trained"] and all(torch.isfinite(p).all() for p in model.parameters())


def test_complete_weights_register_a_held_out_scene(tmp_path):
    """Seed 20000000 of the test families (an elbow part, 12 instances): the weights find most instances and
    report no wrong pose (11 of 12, all correct, when shipped)."""
    from miretr_fast.cli import main

    out = tmp_path / "eval.json"
    assert main(["evaluate", "--config", "complete", "--split", "test", "--scenes", "1", "--device", "cpu",
                 "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["trained"]
    scene = result["scenes"][0]
    assert scene["gt"] == 12
    assert scene["recall"] >= 0.75 and scene["precision"] >= 0.9, scene


def test_bin_weights_register_a_held_out_scene(tmp_path):
    """Seed 20000007 of the test families (a flange, 11 instances in a bin): with the bin config's pipeline
    settings the shipped weights register all 11 and report no wrong pose (the held-out MF over 20 test scenes
    is 63 %, README; this scene is one of the good ones, so a regression in the weights, the pipeline or the
    scene generator shows here)."""
    from miretr_fast.cli import main

    out = tmp_path / "eval.json"
    assert main(["evaluate", "--config", "bin", "--split", "test", "--scenes", "1", "--base-seed", "20000007",
                 "--device", "cpu", "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["trained"]
    scene = result["scenes"][0]
    assert scene["gt"] == 11
    assert scene["recall"] >= 0.8 and scene["precision"] >= 0.8, scene


@pytest.mark.parametrize("config", ["robi"])
def test_configs_without_shipped_weights_say_so(config):
    assert shipped_weights(config) is None
    with pytest.warns(UserWarning, match=f"no trained weights for config {config}"):
        load_model(config, device="cpu")
