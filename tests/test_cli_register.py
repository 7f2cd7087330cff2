"""``miretr-fast register`` and ``evaluate``: a good run (JSON, overlays, the untrained warning) and bad files
(nonexistent, wrong extension, empty cloud, wrong shape, unreadable, wrong units) -> a clear message, exit
code 2, no traceback."""
from __future__ import annotations

import json

import numpy as np
import pytest

from miretr_fast.cli import main


def _box(n, rng):
    sides = np.array([0.05, 0.03, 0.02])
    p = (rng.random((n, 3)) - 0.5) * sides
    f = rng.integers(0, 3, n)
    p[np.arange(n), f] = np.where(rng.random(n) < 0.5, -0.5, 0.5) * sides[f]
    return p


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("reg")
    rng = np.random.default_rng(0)
    model = _box(600, rng)
    scene = np.concatenate([_box(600, rng) + [0.08 * c, 0, 0] for c in range(2)])
    np.save(d / "model.npy", model)
    np.savetxt(d / "scene.xyz", scene)
    np.savez(d / "scene.npz", points=scene)
    np.save(d / "empty.npy", np.zeros((0, 3)))
    np.save(d / "flat.npy", np.zeros((10, 2)))
    np.save(d / "model_mm.npy", model * 1000)
    (d / "broken.ply").write_text("this is not a ply file\n")
    (d / "part.step").write_text("x")
    import trimesh

    trimesh.creation.box(extents=(0.05, 0.03, 0.02)).export(d / "part.stl")
    return d


def _run(capsys, *argv):
    rc = main(list(argv))
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def test_register_writes_json_and_overlays(files, capsys, tmp_path):
    out, png, ply = tmp_path / "poses.json", tmp_path / "o.png", tmp_path / "o.ply"
    for scene in ("scene.xyz", "scene.npz"):
        rc, stdout, err = _run(capsys, "register", "--model", str(files / "model.npy"), "--scene",
                               str(files / scene), "--config", "tiny", "--out", str(out), "--overlay", str(png))
        assert rc == 0, err
        assert "no trained weights for config tiny: results are from an untrained model" in err
        data = json.loads(out.read_text())
        assert data["trained"] is False and data["config"] == "tiny"
        assert stdout.count("  #") == len(data["instances"])
        for item in data["instances"]:
            assert np.asarray(item["pose"]).shape == (4, 4) and 0 <= item["score"] <= 1
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    rc, _, err = _run(capsys, "register", "--model", str(files / "part.stl"), "--scene", str(files / "scene.xyz"),
                      "--config", "tiny", "--out", str(out), "--overlay", str(ply), "--backend", "torch")
    assert rc == 0, err
    assert ply.read_bytes().startswith(b"ply\nformat binary_little_endian 1.0\n")


@pytest.mark.parametrize("model,scene,message", [
    ("missing.npy", "scene.xyz", "does not exist"),
    ("part.step", "scene.xyz", "unsupported extension '.step'"),
    ("model.npy", "model.npy.gz", "unsupported extension '.gz'"),
    ("empty.npy", "scene.xyz", "holds no points"),
    ("model.npy", "empty.npy", "holds no points"),
    ("flat.npy", "scene.xyz", r"expected an \(N, 3\) array of points, got shape \(10, 2\)"),
    ("broken.ply", "scene.xyz", "cannot read it"),
    ("model_mm.npy", "scene.xyz", "millimetres"),
])
def test_register_bad_files(files, capsys, tmp_path, model, scene, message):
    import re

    rc, _, err = _run(capsys, "register", "--model", str(files / model), "--scene", str(files / scene),
                      "--config", "tiny", "--out", str(tmp_path / "p.json"))
    assert rc == 2
    assert err.startswith("miretr-fast register: error:") and re.search(message, err), err
    assert "Traceback" not in err and not (tmp_path / "p.json").exists()


def test_register_bad_weights_and_scale(files, capsys, tmp_path):
    rc, _, err = _run(capsys, "register", "--model", str(files / "model.npy"), "--scene",
                      str(files / "scene.xyz"), "--config", "tiny", "--weights", str(tmp_path / "none.pt"))
    assert rc == 2 and "does not exist" in err
    rc, _, err = _run(capsys, "register", "--model", str(files / "model.npy"), "--scene",
                      str(files / "scene.xyz"), "--config", "tiny", "--scale", "0")
    assert rc == 2 and "--scale must be > 0" in err


def test_register_scale_converts_millimetres(files, capsys, tmp_path):
    scene_mm = tmp_path / "scene_mm.npy"
    np.save(scene_mm, np.loadtxt(files / "scene.xyz") * 1000)
    out = tmp_path / "p.json"
    rc, _, err = _run(capsys, "register", "--model", str(files / "model_mm.npy"), "--scene", str(scene_mm),
                      "--config", "tiny", "--scale", "0.001", "--out", str(out))
    assert rc == 0, err
    data = json.loads(out.read_text())
    for item in data["instances"]:  # translations come back in the input units (mm): inside the scene
        assert np.abs(np.asarray(item["pose"])[:3, 3]).max() < 200


def test_evaluate_runs_and_writes_json(capsys, tmp_path):
    out = tmp_path / "e.json"
    rc, stdout, err = _run(capsys, "evaluate", "--config", "tiny", "--protocol", "complete", "--scenes", "1",
                           "--out", str(out), "--no-progress")
    assert rc == 0, err
    data = json.loads(out.read_text())
    for key in ("MR", "MP", "MF", "IR", "mIoU"):
        assert 0.0 <= data["summary"][key] <= 1.0
    assert set(data["mean_timings"]) == {"pyramid", "backbone", "transformer", "candidates", "ot", "selection"}
    assert "MR" in stdout and "mIoU" in stdout
    assert data["backend"] == "warp"  # the default: the CPU selection's pose ops on Warp too (see --help)
