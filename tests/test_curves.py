"""Training curves (``miretr_fast.train.curves``, ``miretr-fast curves``): metrics.jsonl parsing, nice ticks,
rasterisation, the 5x7 font, and the PNG itself decoded here with zlib (size, colours of every line)."""
from __future__ import annotations

import json
import math
import struct
import zlib

import numpy as np
import pytest

from miretr_fast.cli import main
from miretr_fast.train import curves
from miretr_fast.train.curves import (COLOURS, format_tick, line_pixels, load_metrics, nice_ticks, pale,
                                      render_curves, running_mean)


def decode_png(path) -> np.ndarray:
    """(H, W, 3) uint8 of an 8-bit RGB PNG as write_png writes it (filter 0 rows), checking its chunks."""
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    pos, chunks = 8, []
    while pos < len(data):
        (n,) = struct.unpack(">I", data[pos:pos + 4])
        tag, body = data[pos + 4:pos + 8], data[pos + 8:pos + 8 + n]
        (crc,) = struct.unpack(">I", data[pos + 8 + n:pos + 12 + n])
        assert crc == zlib.crc32(tag + body) & 0xFFFFFFFF, tag
        chunks.append((tag, body))
        pos += 12 + n
    assert chunks[0][0] == b"IHDR" and chunks[-1][0] == b"IEND"
    w, h, depth, colour_type = struct.unpack(">IIBB", chunks[0][1][:10])
    assert (depth, colour_type) == (8, 2)
    raw = np.frombuffer(zlib.decompress(b"".join(b for t, b in chunks if t == b"IDAT")), dtype=np.uint8)
    rows = raw.reshape(h, 1 + 3 * w)
    assert (rows[:, 0] == 0).all()
    return rows[:, 1:].reshape(h, w, 3)


def count(img: np.ndarray, colour) -> int:
    return int((img == np.array(colour, dtype=np.uint8)).all(-1).sum())


def synthetic_run(epochs: int = 3, steps: int = 100, val: bool = True) -> list[dict]:
    """Train records every 5 steps (noisy terms, well apart), an epoch record every ``steps`` steps."""
    records = []
    for e in range(epochs):
        for s in range(e * steps + 5, (e + 1) * steps + 1, 5):
            f = 1.0 / (1 + s / 100)
            records.append({"kind": "train", "epoch": e, "step": s, "lr": 1e-3, "loss": 6 * f + 1 + 0.2 * math.sin(s),
                            "circle": 4.0 + 0.2 * math.cos(s), "nll": 3 * f + 0.2 * math.sin(2 * s),
                            "mask_bce": 2.0 + 0.2 * math.sin(3 * s), "mask_dice": 1.0 + 0.2 * math.cos(2 * s),
                            "skipped": False})
        rec = {"kind": "epoch", "epoch": e + 1, "step": (e + 1) * steps, "steps": steps, "steps_per_s": 3.0,
               "train_loss": 5.0 - e, "train_circle": 4.0}
        if val:
            rec.update({"val_loss": 6.0 - 0.5 * e, "val_MR": 0.1 + 0.05 * e, "val_MP": 0.5 + 0.1 * e,
                        "val_MF": 0.3 + 0.05 * e})
        records.append(rec)
    return records


def write_jsonl(path, records) -> None:
    path.write_text("".join(json.dumps(r) + "\n" for r in records))


# ------------------------------------------------------------------------------------------- load_metrics

def test_load_metrics_parses_records_skipping_blank_lines(tmp_path):
    p = tmp_path / "metrics.jsonl"
    p.write_text('{"kind": "train", "step": 10, "loss": 1.5}\n\n{"kind": "epoch", "step": 10, "val_loss": NaN}\n')
    records = load_metrics(p)
    assert len(records) == 2 and records[0] == {"kind": "train", "step": 10, "loss": 1.5}
    assert records[1]["kind"] == "epoch" and math.isnan(records[1]["val_loss"])
    (tmp_path / "empty.jsonl").write_text("")
    assert load_metrics(tmp_path / "empty.jsonl") == []


def test_load_metrics_names_the_bad_line(tmp_path):
    p = tmp_path / "metrics.jsonl"
    p.write_text('{"kind": "train", "step": 10}\n\n{"kind": "train", "st\n')
    with pytest.raises(ValueError, match=r"line 3: not valid JSON"):
        load_metrics(p)
    p.write_text('{"kind": "train", "step": 10}\n[1, 2]\n')
    with pytest.raises(ValueError, match=r"line 2: expected a JSON object, got list"):
        load_metrics(p)
    with pytest.raises(ValueError, match="no such metrics file"):
        load_metrics(tmp_path / "missing.jsonl")


# ------------------------------------------------------------------------------------------- axes, pixels

@pytest.mark.parametrize("lo, hi, n, expected", [
    (0, 1, 5, [0, 0.2, 0.4, 0.6, 0.8, 1.0]),
    (3.2, 5.9, 5, [3, 4, 5, 6]),
    (10, 852, 5, [0, 200, 400, 600, 800, 1000]),
    (10, 852, 10, [0, 100, 200, 300, 400, 500, 600, 700, 800, 900]),
    (0.013, 0.087, 5, [0, 0.02, 0.04, 0.06, 0.08, 0.1]),
    (-3, 7, 5, [-5, 0, 5, 10]),  # step 2 would need 6 intervals (-4..8)
    (-3, 7, 6, [-4, -2, 0, 2, 4, 6, 8]),
])
def test_nice_ticks_hand_cases(lo, hi, n, expected):
    np.testing.assert_allclose(nice_ticks(lo, hi, n), expected, rtol=0, atol=1e-12)


def test_nice_ticks_cover_the_range_with_round_steps():
    rng = np.random.default_rng(0)
    for _ in range(200):
        lo, hi = np.sort(rng.uniform(-1, 1, 2) * 10.0 ** rng.integers(-4, 6))
        n = int(rng.integers(2, 11))
        t = nice_ticks(lo, hi, n)
        step = t[1] - t[0]
        assert t[0] <= lo and t[-1] >= hi and 1 <= len(t) - 1 <= n
        np.testing.assert_allclose(np.diff(t), step, rtol=1e-9)
        mantissa = step / 10.0 ** math.floor(math.log10(step) + 1e-9)
        assert any(math.isclose(mantissa, m, rel_tol=1e-9) for m in (1, 2, 5)), step
    t = nice_ticks(5.0, 5.0)  # degenerate: widened around the value
    assert t[0] < 5.0 < t[-1]
    with pytest.raises(ValueError, match="finite"):
        nice_ticks(0.0, math.inf)


def test_format_tick():
    assert format_tick(0.2 + 1e-12, 0.2) == "0.2"
    assert format_tick(0.05, 0.01) == "0.05"
    assert format_tick(1e-17, 0.2) == "0"
    assert format_tick(800.0, 200.0) == "800"
    assert format_tick(20000.0, 5000.0) == "20k"
    assert format_tick(3e-5, 1e-5) == "3e-05"


def test_running_mean_and_line_pixels():
    np.testing.assert_allclose(running_mean([1.0, 2.0, 3.0, 4.0], 2), [1.0, 1.5, 2.5, 3.5])
    np.testing.assert_allclose(running_mean([1.0, 3.0], 10), [1.0, 2.0])
    px, py = line_pixels([0.0, 4.0], [0.0, 0.0])
    assert list(px) == [0, 1, 2, 3, 4] and list(py) == [0] * 5
    rng = np.random.default_rng(1)
    xs, ys = rng.uniform(0, 300, 20), rng.uniform(0, 300, 20)
    px, py = line_pixels(xs, ys)
    assert (np.abs(np.diff(px)) <= 1).all() and (np.abs(np.diff(py)) <= 1).all()  # 8-connected, no gaps
    assert (px[0], py[0]) == (round(xs[0]), round(ys[0])) and (px[-1], py[-1]) == (round(xs[-1]), round(ys[-1]))


def test_font_has_every_promised_character_with_distinct_glyphs():
    chars = "0123456789ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz.-%/_:()="
    glyphs = {}
    for ch in chars:
        assert ch in curves.FONT and len(curves.FONT[ch]) == 14, ch
        g = curves._glyph(ch)
        assert g.shape == (curves.CELL_ROWS, 5) and g.any(), ch
        glyphs.setdefault(g.tobytes(), []).append(ch)
    assert all(len(v) == 1 for v in glyphs.values()), [v for v in glyphs.values() if len(v) > 1]
    img = np.full((20, 40, 3), 255, dtype=np.uint8)
    curves.draw_text(img, 1, 1, "I", (0, 0, 0), scale=1)
    np.testing.assert_array_equal((img[1:8, 1:6, 0] == 0).astype(int),
                                  [[0, 1, 1, 1, 0]] + [[0, 0, 1, 0, 0]] * 5 + [[0, 1, 1, 1, 0]])
    assert curves.text_size("ab", 2) == (22, 18)


# ------------------------------------------------------------------------------------------- the PNG

def test_png_has_the_size_and_every_line_colour(tmp_path):
    out = tmp_path / "curves.png"
    render_curves(synthetic_run(), out, title="synthetic run")
    img = decode_png(out)
    assert img.shape == (800, 1200, 3)
    white = (img == 255).all(-1)
    assert white[0, 0] and 0.5 < white.mean() < 0.99  # white background, far from blank
    for key in ("loss", "circle", "nll", "mask_bce", "mask_dice"):
        assert count(img, COLOURS[key]) > 1500, key  # the bold running mean across the wide panel
        assert count(img, pale(COLOURS[key])) > 300, key  # the raw values
    for key in ("train_loss", "val_loss", "val_MR", "val_MP", "val_MF"):
        assert count(img, COLOURS[key]) > 600, key  # far more than its legend swatch (28 x 4 pixels)
    assert (img == 0).all(-1).sum() > 500  # black title / panel titles


def test_png_size_follows_arguments_and_extra_terms_get_colours(tmp_path):
    records = [dict(r, aux=0.5) if r["kind"] == "train" else r for r in synthetic_run(epochs=1)]
    assert curves.loss_terms([r for r in records if r["kind"] == "train"]) == [
        "loss", "circle", "nll", "mask_bce", "mask_dice", "aux"]
    out = tmp_path / "small.png"
    render_curves(records, out, width=900, height=600)
    img = decode_png(out)
    assert img.shape == (600, 900, 3) and count(img, curves.colour_of("aux", 0)) > 500


def test_nonfinite_values_are_skipped_and_later_records_win_a_repeated_step(tmp_path):
    records = synthetic_run(epochs=2)
    records[3] = dict(records[3], loss=math.nan, skipped=True)
    records[4] = dict(records[4], nll=math.inf)
    records.append({"kind": "epoch", "epoch": 2, "step": 200, "val_loss": "n/a", "val_MR": None})
    out = tmp_path / "nan.png"
    render_curves(records, out)  # inf in a range would fail nice_ticks
    assert decode_png(out).shape == (800, 1200, 3)
    first = {"kind": "train", "step": 10, "loss": 100.0}
    again = {"kind": "train", "step": 10, "loss": 1.0}
    kept = curves._by_step([first, {"kind": "train", "step": 5, "loss": 2.0}, again], "train")
    assert [r["step"] for r in kept] == [5, 10] and kept[1]["loss"] == 1.0


def test_without_epoch_records_only_the_train_panel_has_lines(tmp_path):
    """The chosen behaviour: no epoch records (or no validation) is a PNG whose (b)/(c) panels are empty
    frames with a note; only nothing finite at all is a ValueError."""
    train_only = [r for r in synthetic_run() if r["kind"] == "train"]
    out = tmp_path / "train-only.png"
    render_curves(train_only, out)
    img = decode_png(out)
    assert count(img, COLOURS["loss"]) > 1500
    for key in ("train_loss", "val_loss", "val_MR", "val_MP", "val_MF"):
        assert count(img, COLOURS[key]) == 0, key
    no_val = synthetic_run(val=False)
    render_curves(no_val, out)
    img = decode_png(out)
    assert count(img, COLOURS["train_loss"]) > 600 and count(img, COLOURS["val_loss"]) == 0
    assert count(img, COLOURS["val_MF"]) == 0


def test_nothing_to_plot_is_a_value_error(tmp_path):
    with pytest.raises(ValueError, match="nothing to plot: no records"):
        render_curves([], tmp_path / "x.png")
    with pytest.raises(ValueError, match="nothing to plot"):
        render_curves([{"kind": "train", "step": 1, "loss": math.nan}, {"kind": "other", "step": 2, "x": 1.0}],
                      tmp_path / "x.png")
    assert not (tmp_path / "x.png").exists()


# ------------------------------------------------------------------------------------------- the command

def test_cli_curves_writes_the_png(tmp_path, capsys, monkeypatch):
    metrics, out = tmp_path / "metrics.jsonl", tmp_path / "out" / "run.png"
    out.parent.mkdir()
    write_jsonl(metrics, synthetic_run())
    assert main(["curves", str(metrics), "--out", str(out), "--title", "my run"]) == 0
    assert f"wrote {out}" in capsys.readouterr().out
    assert decode_png(out).shape == (800, 1200, 3)
    monkeypatch.chdir(tmp_path)
    assert main(["curves", "metrics.jsonl"]) == 0  # default --out and title
    assert "wrote curves.png" in capsys.readouterr().out
    assert decode_png(tmp_path / "curves.png").shape[:2] == (800, 1200)


def test_cli_curves_reports_bad_input(tmp_path, capsys):
    metrics = tmp_path / "metrics.jsonl"
    metrics.write_text('{"kind": "train", "step": 1, "loss": 1.0}\nnot json\n')
    assert main(["curves", str(metrics), "--out", str(tmp_path / "x.png")]) == 2
    err = capsys.readouterr().err
    assert "line 2" in err and "Traceback" not in err
    metrics.write_text("")
    assert main(["curves", str(metrics), "--out", str(tmp_path / "x.png")]) == 2
    assert "nothing to plot" in capsys.readouterr().err
