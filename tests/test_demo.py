"""``miretr-fast demo`` end to end on the tiny config: a held-out bin scene, instances judged against the GT,
MR/MP/MF, per-stage times, the untrained-model warning and a PNG."""
from __future__ import annotations

import json

from miretr_fast.cli import main
from miretr_fast.data.parts import SPLITS


def test_demo_tiny_end_to_end(capsys, tmp_path):
    png, js = tmp_path / "demo.png", tmp_path / "demo.json"
    rc = main(["demo", "--config", "tiny", "--instances", "3", "--family", "elbow", "--out", str(png),
               "--json", str(js)])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    assert "no trained weights for config tiny: results are from an untrained model" in cap.err
    assert "3 x elbow" in cap.out and "MR " in cap.out and "MF " in cap.out
    for stage in ("pyramid", "backbone", "transformer", "candidates", "ot", "selection"):
        assert f"{stage} " in cap.out
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    data = json.loads(js.read_text())
    assert data["family"] in SPLITS["test"] and data["trained"] is False
    assert len(data["correct"]) == len(data["instances"]) and len(data["gt_poses"]) == 3
    assert cap.out.count("  #") == len(data["instances"])
    assert 0.0 <= data["MF"] <= 1.0


def test_demo_rejects_a_training_family(capsys, tmp_path):
    rc = main(["demo", "--config", "tiny", "--family", SPLITS["train"][0], "--out", str(tmp_path / "x.png")])
    err = capsys.readouterr().err
    assert rc == 2 and "held-out test family" in err and "Traceback" not in err
