"""tools/profile_train_phases.py on the CPU (config tiny): every phase of a training step appears once, with
host time and aten ops, and the phase rows add up to the total row; ``--ops`` names each phase's most dispatched
ops, and ``--kernel-paths`` leaves the CPU paths switched back on."""
from __future__ import annotations

import importlib.util
import re
from pathlib import Path

import pytest

from miretr_fast.bindings import kpconv, sinkhorn

TOOL = Path(__file__).resolve().parent.parent / "tools" / "profile_train_phases.py"


def _tool():
    spec = importlib.util.spec_from_file_location("profile_train_phases", TOOL)
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    return tool


def test_profile_train_phases_table(capsys):
    assert (kpconv.CPU_BLAS, sinkhorn.CPU_SCALED) == (True, True)
    assert _tool().main(["--device", "cpu", "--config", "tiny", "--repeats", "1", "--ops", "3", "--kernel-paths"]) == 0
    assert (kpconv.CPU_BLAS, sinkhorn.CPU_SCALED) == (True, True)
    out = capsys.readouterr().out
    op_rows = dict(re.findall(r"^\| ([^|]+?) \| ((?:aten\.\w+ \d+(?:, )?)+) \|$", out, re.M))
    assert {"forward.backbone", "backward"} <= op_rows.keys(), out
    backward_ops = re.findall(r"(aten\.\w+) (\d+)", op_rows["backward"])
    assert len(backward_ops) == 3
    counts = [int(n) for _, n in backward_ops]
    assert counts == sorted(counts, reverse=True) and counts[0] > 10
    rows = dict((m.group(1), (float(m.group(2)), int(m.group(4))))
                for m in re.finditer(r"^\| ([^|]+?) \| ([\d.]+) \| ([\d.]+) \| (\d+) \|$", out, re.M))
    phases = {"forward.backbone", "forward.transformer", "forward.optimal_transport", "losses", "backward",
              "clip_grad_norm", "adam"}
    assert phases <= rows.keys(), rows.keys()
    total_host, total_ops = rows.pop("total")
    assert abs(sum(h for h, _ in rows.values()) - total_host) < 0.05 + 1e-3 * total_host
    assert sum(n for _, n in rows.values()) == total_ops
    assert rows["backward"][1] > 100 and rows["forward.backbone"][1] > 10 and rows["backward"][0] > 0


def test_profile_train_phases_rejects_negative_ops():
    with pytest.raises(ValueError, match="--ops"):
        _tool().main(["--device", "cpu", "--config", "tiny", "--ops", "-1"])
