"""tools/gpu_train.sh on the CPU (config tiny, a few seconds of training): two runs side by side in their own
RUN directories, one returning its fp16 weights in parts through OUT, the other (NO_PARTS=1) keeping them in
RUN only; both return their metrics and log."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import torch

from miretr_fast.pipeline import load_model

SCRIPT = Path(__file__).resolve().parent.parent / "tools" / "gpu_train.sh"


def _start(tmp_path: Path, name: str, **extra: str) -> subprocess.Popen:
    env = dict(os.environ, SKIP_INSTALL="1", DEVICE="cpu", CONFIG="tiny", MINUTES="0.05", GRACE="120",
               STEPS_PER_EPOCH="2", EPOCHS="1", VAL_SCENES="1", TRAIN_SCENES="4",
               TRAIN_ARGS="--no-val-metrics --seed 3", RUN=str(tmp_path / f"run-{name}"),
               OUT=str(tmp_path / f"out-{name}"), **extra)
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env['PATH']}"  # its python3 is this interpreter
    return subprocess.Popen(["bash", str(SCRIPT)], cwd=SCRIPT.parent.parent, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def test_gpu_train_script_two_runs_side_by_side(tmp_path):
    runs = {"parts": _start(tmp_path, "parts"), "kept": _start(tmp_path, "kept", NO_PARTS="1")}
    for name, proc in runs.items():
        out, _ = proc.communicate(timeout=600)
        assert proc.returncode == 0, out
        log = (tmp_path / f"out-{name}" / "train.log").read_text()
        assert "train exit 0" in log and "exported" in log, log
        assert (tmp_path / f"out-{name}" / "metrics.jsonl").stat().st_size > 0
        assert (tmp_path / f"run-{name}" / "last.pt").exists()
    parts = sorted((tmp_path / "out-parts").glob("weights.pt.part-*"))
    assert parts, list((tmp_path / "out-parts").iterdir())
    assert b"".join(p.read_bytes() for p in parts) == (tmp_path / "run-parts" / "weights.pt").read_bytes()
    assert not list((tmp_path / "out-kept").glob("weights.pt.part-*"))
    model, info = load_model("tiny", tmp_path / "run-kept" / "weights.pt")
    assert info["trained"] and all(torch.isfinite(p).all() for p in model.parameters())
