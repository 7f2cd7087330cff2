"""Training curves of a run's ``metrics.jsonl`` (written by :class:`~miretr_fast.train.Trainer`) as a PNG,
drawn with numpy alone: nice axis ticks, numpy line rasterisation and a built-in 5x7 bitmap font.

The picture (default 1200 x 800, white) has three panels, all against the optimisation step:

* (a) top, full width: every numeric loss term of the ``train`` records (``loss``, ``circle``, ``nll``,
  ``mask_bce``, ``mask_dice``, and any other numeric key that is not ``epoch``/``step``/``lr``), each in its
  own colour: the raw logged values as a thin pale line, their trailing running mean as a bold line;
* (b) bottom left: ``train_loss`` and ``val_loss`` of the ``epoch`` records, with a marker per epoch;
* (c) bottom right: ``val_MR``, ``val_MP`` and ``val_MF`` of the ``epoch`` records, in percent (0..100).

Records are taken by ``kind``; other kinds are ignored. A file may hold several appended (resumed) runs:
each panel's records are ordered by step and, where two records of one kind share a step (a resumed run
that redid steps), the later one in the file wins. Non-finite or non-numeric values are skipped point by
point. A panel with nothing to draw keeps its frame and says so in the middle (e.g. no ``epoch`` records
yet, or a run without validation); only when no panel has a single finite point does :func:`render_curves`
raise ``ValueError`` (empty file, nothing to plot).
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from miretr_fast.data.render_png import write_png

from .trainer import LOSS_KEYS

WIDTH, HEIGHT = 1200, 800
FONT_SCALE = 2  # the 5x7 font drawn 2x: 10 x 14 pixel glyphs on a 12 pixel advance

WHITE = (255, 255, 255)
BLACK = (0, 0, 0)
AXIS = (60, 60, 60)
GRID = (228, 228, 228)
NOTE = (150, 150, 150)

# One colour per series, unique over the three panels (tab10-like), so a colour names its line.
COLOURS: dict[str, tuple[int, int, int]] = {
    "loss": (31, 119, 180),
    "circle": (255, 127, 14),
    "nll": (44, 160, 44),
    "mask_bce": (214, 39, 40),
    "mask_dice": (148, 103, 189),
    "train_loss": (20, 60, 150),
    "val_loss": (200, 20, 90),
    "val_MR": (23, 170, 190),
    "val_MP": (160, 160, 20),
    "val_MF": (227, 90, 180),
}
_EXTRA_COLOURS = [(140, 86, 75), (127, 127, 127), (0, 100, 60), (110, 60, 0), (70, 70, 200), (190, 100, 60)]
PALE = 0.35  # the raw train values: this much of the colour, the rest white

NON_LOSS_KEYS = frozenset({"kind", "epoch", "step", "lr", "steps", "steps_per_s", "time", "skipped"})
METRIC_KEYS = ("val_MR", "val_MP", "val_MF")

# 5x7 bitmap font: per character 7 rows, top to bottom, as two hex digits each; bit 4 is the leftmost column.
# A character cell is 9 rows: capitals and digits use rows 0-6, lowercase has its x-height in rows 2-6, and
# the DESCENDERS are drawn 2 rows lower (rows 2-8), their glyphs starting at the x-height.
FONT: dict[str, str] = {
    " ": "00000000000000", "?": "0E110102040004", ".": "00000000000C0C", ",": "000000000C0408",
    "-": "0000001F000000", "+": "0004041F040400", "%": "18190204081303", "/": "00010204081000",
    "_": "0000000000001F", ":": "000C0C000C0C00", "(": "02040808080402", ")": "08040202020408",
    "=": "00001F001F0000",
    "0": "0E11131519110E", "1": "040C040404040E", "2": "0E11010204081F", "3": "1F02040201110E",
    "4": "02060A121F0202", "5": "1F101E0101110E", "6": "0608101E11110E", "7": "1F010204080808",
    "8": "0E11110E11110E", "9": "0E11110F01020C",
    "A": "0E1111111F1111", "B": "1E11111E11111E", "C": "0E11101010110E", "D": "1C12111111121C",
    "E": "1F10101E10101F", "F": "1F10101E101010", "G": "0E11101711110F", "H": "1111111F111111",
    "I": "0E04040404040E", "J": "0702020202120C", "K": "11121418141211", "L": "1010101010101F",
    "M": "111B1515111111", "N": "11111915131111", "O": "0E11111111110E", "P": "1E11111E101010",
    "Q": "0E11111115120D", "R": "1E11111E141211", "S": "0F10100E01011E", "T": "1F040404040404",
    "U": "1111111111110E", "V": "11111111110A04", "W": "1111111515150A", "X": "11110A040A1111",
    "Y": "1111110A040404", "Z": "1F01020408101F",
    "a": "00000E010F110F", "b": "1010161911111E", "c": "00000E1010110E", "d": "01010D1311110F",
    "e": "00000E111F100E", "f": "0609081C080808", "g": "0F1111110F010E", "h": "10101619111111",
    "i": "04000C0404040E", "j": "0200060202120C", "k": "10101214181412", "l": "0C04040404040E",
    "m": "00001A15151111", "n": "00001619111111", "o": "00000E1111110E", "p": "1E1111111E1010",
    "q": "0F1111110F0101", "r": "00001619101010", "s": "00000E100E011E", "t": "08081C08080906",
    "u": "0000111111130D", "v": "00001111110A04", "w": "0000111115150A", "x": "0000110A040A11",
    "y": "111111110F010E", "z": "00001F0204081F",
}
DESCENDERS = frozenset("gpqy")
CELL_ROWS = 9
_GLYPHS: dict[str, np.ndarray] = {}


# ----------------------------------------------------------------------------------------------- reading

def load_metrics(path) -> list[dict]:
    """The records of a ``metrics.jsonl``: one JSON object per non-blank line, in file order.

    Raises ``ValueError`` for a missing file, or naming the (1-based) line number of a line that is not
    JSON or not a JSON object. An empty file gives ``[]`` (:func:`render_curves` then refuses it).
    """
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"{p}: no such metrics file")
    records: list[dict] = []
    with open(p, encoding="utf-8") as f:
        for number, line in enumerate(f, 1):
            if not line.strip():
                continue
            try:
                record = json.loads(line)
            except json.JSONDecodeError as e:
                raise ValueError(f"{p}: line {number}: not valid JSON ({e.msg} at column {e.colno})") from None
            if not isinstance(record, dict):
                raise ValueError(f"{p}: line {number}: expected a JSON object, got {type(record).__name__}")
            records.append(record)
    return records


def _number(v) -> float:
    """``v`` as a float, NaN where it is not a finite number (bools, strings and None included)."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return math.nan
    return float(v) if math.isfinite(v) else math.nan


def _by_step(records: list[dict], kind: str) -> list[dict]:
    """The records of ``kind`` with a finite numeric ``step``, sorted by step; on a repeated step the later
    record of the file wins (a resumed run that redid steps)."""
    last: dict[float, dict] = {}
    for r in records:
        if r.get("kind") == kind and math.isfinite(_number(r.get("step"))):
            last[_number(r["step"])] = r
    return [last[s] for s in sorted(last)]


def _series(records: list[dict], key: str, scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """(steps (N,), values (N,)) float64 of ``key`` over ``records``, finite points only."""
    xy = np.array([(_number(r["step"]), _number(r.get(key)) * scale) for r in records], dtype=np.float64)
    xy = xy.reshape(-1, 2)
    keep = np.isfinite(xy).all(1)
    return xy[keep, 0], xy[keep, 1]


def loss_terms(train: list[dict]) -> list[str]:
    """The numeric loss keys of the ``train`` records: those of ``LOSS_KEYS`` present, in that order, then
    any other numeric key (not ``epoch``/``step``/``lr``/...), sorted."""
    found = {k for r in train for k, v in r.items()
             if k not in NON_LOSS_KEYS and not isinstance(v, bool) and isinstance(v, (int, float))}
    return [k for k in LOSS_KEYS if k in found] + sorted(found - set(LOSS_KEYS))


def colour_of(key: str, extra_index: int = 0) -> tuple[int, int, int]:
    """The RGB colour of series ``key`` (``COLOURS``; an unknown key gets the ``extra_index``-th spare)."""
    return COLOURS.get(key, _EXTRA_COLOURS[extra_index % len(_EXTRA_COLOURS)])


def pale(colour) -> tuple[int, int, int]:
    """``colour`` mixed with white: the raw-value lines of panel (a)."""
    return tuple(int(round(PALE * c + (1 - PALE) * 255)) for c in colour)


def running_mean(y: np.ndarray, window: int) -> np.ndarray:
    """Trailing mean of (N,) ``y`` over the last ``window`` points (fewer at the start), (N,) float64."""
    y = np.asarray(y, dtype=np.float64)
    c = np.concatenate([[0.0], np.cumsum(y)])
    hi = np.arange(1, len(y) + 1)
    lo = np.maximum(hi - max(int(window), 1), 0)
    return (c[hi] - c[lo]) / (hi - lo)


# ----------------------------------------------------------------------------------------------- axes

def nice_ticks(lo: float, hi: float, max_intervals: int = 5) -> np.ndarray:
    """Evenly spaced (K,) float64 ticks, a step of 1, 2 or 5 times a power of ten, with at most
    ``max_intervals`` intervals, ``ticks[0] <= lo`` and ``ticks[-1] >= hi`` (both multiples of the step).

    ``nice_ticks(0, 1) == [0, .2, .4, .6, .8, 1]``; ``nice_ticks(3.2, 5.9) == [3, 4, 5, 6]``. A degenerate
    range (``lo == hi``) is widened around its value first.
    """
    lo, hi = float(min(lo, hi)), float(max(lo, hi))
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise ValueError(f"tick range must be finite, got {lo}..{hi}")
    if hi - lo <= 1e-12 * max(abs(lo), abs(hi), 1e-300):
        pad = abs(lo) * 0.1 if lo != 0 else 1.0
        lo, hi = lo - pad, hi + pad
    n = max(int(max_intervals), 1)
    raw = (hi - lo) / n
    mag = 10.0 ** math.floor(math.log10(raw))
    for f in (1.0, 2.0, 5.0, 10.0, 20.0):
        step = f * mag
        k0, k1 = math.floor(lo / step + 1e-9), math.ceil(hi / step - 1e-9)
        if k1 - k0 <= n:
            break
    return np.array([float(f"{k * step:.12g}") for k in range(k0, k1 + 1)])


def format_tick(value: float, step: float) -> str:
    """Tick label of ``value`` on an axis of tick spacing ``step``: as few decimals as the step needs,
    ``k`` for thousands on large axes, scientific notation for tiny steps."""
    if abs(value) < step * 1e-6:
        return "0"
    if step >= 1000 and abs(value) >= 10000:
        return f"{value / 1000:g}k"
    if step >= 1:
        return f"{value:.0f}"
    if step >= 1e-4:
        return f"{value:.{math.ceil(-math.log10(step) - 1e-9)}f}"
    return f"{value:.2g}"


# ----------------------------------------------------------------------------------------------- pixels

def _glyph(ch: str) -> np.ndarray:
    """(CELL_ROWS, 5) bool bitmap of ``ch`` in its character cell (``?`` for a character the font lacks)."""
    if ch not in _GLYPHS:
        rows = FONT.get(ch, FONT["?"])
        bits = [int(rows[i:i + 2], 16) for i in range(0, 14, 2)]
        cell = np.zeros((CELL_ROWS, 5), dtype=bool)
        top = 2 if ch in DESCENDERS else 0
        cell[top:top + 7] = [[(b >> (4 - j)) & 1 for j in range(5)] for b in bits]
        _GLYPHS[ch] = cell
    return _GLYPHS[ch]


def text_size(text: str, scale: int = FONT_SCALE) -> tuple[int, int]:
    """(width, height) in pixels of ``text`` drawn at ``scale``: 6 columns a character (the last one blank),
    ``CELL_ROWS`` rows (descenders included)."""
    return max(len(text) * 6 * scale - scale, 0), CELL_ROWS * scale


def draw_text(img: np.ndarray, x: int, y: int, text: str, colour=BLACK, scale: int = FONT_SCALE,
              align: str = "left") -> None:
    """Draw ``text`` into (H, W, 3) uint8 ``img`` in place, its top at row ``y``; ``x`` is its left edge,
    centre or right edge for ``align`` ``left``/``center``/``right``. Pixels off the image are dropped."""
    w, h = text_size(text, scale)
    x = int(x - {"left": 0, "center": w // 2, "right": w}[align])
    bitmap = np.zeros((h, len(text) * 6 * scale), dtype=bool)
    for i, ch in enumerate(text):
        bitmap[:, i * 6 * scale:(i * 6 + 5) * scale] = np.kron(_glyph(ch), np.ones((scale, scale), dtype=bool))
    ys, xs = np.nonzero(bitmap)
    _put(img, xs + x, ys + int(y), colour)


def _put(img: np.ndarray, px: np.ndarray, py: np.ndarray, colour, clip=None) -> None:
    """Set the pixels (px, py) (int arrays) of ``img`` to ``colour``, keeping those inside ``clip``
    ``(x0, y0, x1, y1)`` (inclusive; default the whole image)."""
    x0, y0, x1, y1 = clip if clip is not None else (0, 0, img.shape[1] - 1, img.shape[0] - 1)
    keep = (px >= x0) & (px <= x1) & (py >= y0) & (py <= y1)
    img[py[keep], px[keep]] = colour


def fill_rect(img: np.ndarray, x0: int, y0: int, x1: int, y1: int, colour) -> None:
    """Fill the pixels x0..x1, y0..y1 (inclusive, clipped to the image) of ``img`` with ``colour``."""
    h, w = img.shape[:2]
    img[max(y0, 0):min(y1, h - 1) + 1, max(x0, 0):min(x1, w - 1) + 1] = colour


def line_pixels(xs: np.ndarray, ys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The pixels of the polyline through the (N,) float pixel coordinates ``xs``, ``ys``: each segment
    sampled at one point per pixel of its longer extent (a DDA, vectorised over segments) and rounded.
    Returns (px, py), (M,) int64 each; a single point gives itself."""
    xs, ys = np.asarray(xs, dtype=np.float64), np.asarray(ys, dtype=np.float64)
    if len(xs) < 2:
        return np.rint(xs).astype(np.int64), np.rint(ys).astype(np.int64)
    dx, dy = np.diff(xs), np.diff(ys)
    n = np.ceil(np.maximum(np.abs(dx), np.abs(dy))).astype(np.int64) + 1  # samples per segment, ends included
    seg = np.repeat(np.arange(len(dx)), n)
    start = np.repeat(np.cumsum(n) - n, n)
    t = (np.arange(len(seg)) - start) / np.maximum(n[seg] - 1, 1)
    return np.rint(xs[seg] + t * dx[seg]).astype(np.int64), np.rint(ys[seg] + t * dy[seg]).astype(np.int64)


def draw_line(img: np.ndarray, xs, ys, colour, thickness: int = 1, clip=None) -> None:
    """Draw the polyline (N,) ``xs``, ``ys`` (pixel coordinates) into ``img`` with a square brush of
    ``thickness`` pixels, clipped to ``clip`` ``(x0, y0, x1, y1)``."""
    px, py = line_pixels(xs, ys)
    for ox in range(-((thickness - 1) // 2), thickness // 2 + 1):
        for oy in range(-((thickness - 1) // 2), thickness // 2 + 1):
            _put(img, px + ox, py + oy, colour, clip)


# ----------------------------------------------------------------------------------------------- panels

@dataclass
class Layer:
    """One drawn line of a panel: (N,) float64 data coordinates ``xs`` (steps) and ``ys``, an RGB colour, the
    brush ``thickness`` in pixels (0: no line) and the side of a square ``marker`` at each point (0: none)."""

    xs: np.ndarray
    ys: np.ndarray
    colour: tuple
    thickness: int = 1
    marker: int = 0


def draw_panel(img: np.ndarray, box: tuple[int, int, int, int], title: str, layers: list[Layer],
               legend: list[tuple[str, tuple]], x_ticks: np.ndarray, y_range: tuple[float, float] | None,
               y_ticks: np.ndarray | None = None, y_suffix: str = "",
               note: str = "nothing to plot") -> None:
    """Draw one panel into (H, W, 3) uint8 ``img`` inside ``box`` ``(x0, y0, x1, y1)``: its title, a legend
    row (wrapped as needed), grid, axes with ticks and labels (x: ``step`` at the (K,) ``x_ticks``, whose ends
    are the x range), then the ``layers``, clipped to the plot area and its frame (a value on the edge of the
    range stays visible). ``y_range`` None (no data) draws the frame and ``note`` in the middle instead.
    ``y_ticks`` fixes the y ticks (else nice ticks over ``y_range``); ``y_suffix`` follows each y label."""
    bx0, by0, bx1, by1 = box
    s = FONT_SCALE
    text_h = CELL_ROWS * s
    line_h = text_h + 4
    draw_text(img, bx0 + 8, by0 + 8, title, BLACK)
    # legend: swatch + label entries, left to right, wrapping
    lx, ly = bx0 + 8, by0 + 8 + line_h + 4
    for label, colour in legend:
        w = 28 + 8 + text_size(label)[0] + 22
        if lx + w > bx1 - 8 and lx > bx0 + 8:
            lx, ly = bx0 + 8, ly + line_h
        fill_rect(img, lx, ly + 5, lx + 27, ly + 8, colour)  # centred on the capitals
        draw_text(img, lx + 36, ly, label, AXIS)
        lx += w
    top = ly + line_h + 6
    blank_y = y_ticks is None and y_range is None  # no data and no fixed ticks: a bare frame, no y labels
    if y_ticks is None:
        y_ticks = nice_ticks(*(y_range or (0.0, 1.0)), max_intervals=5)
    y_step = float(y_ticks[1] - y_ticks[0]) if len(y_ticks) > 1 else 1.0
    x_step = float(x_ticks[1] - x_ticks[0]) if len(x_ticks) > 1 else 1.0
    y_labels = ["" if blank_y else format_tick(v, y_step) + y_suffix for v in y_ticks]
    left = bx0 + 14 + max(text_size(t)[0] for t in y_labels) + 8
    x_labels = [format_tick(v, x_step) for v in x_ticks]
    right = bx1 - max(12, text_size(x_labels[-1])[0] // 2 + 8)  # room for the last x label
    bottom = by1 - 9 - text_h - 4 - text_h - 6
    if right - left < 20 or bottom - top < 20:
        raise ValueError(f"panel box {box} too small to draw into")
    xlo, xhi, ylo, yhi = x_ticks[0], x_ticks[-1], y_ticks[0], y_ticks[-1]

    def to_px(x, y):
        return (left + (np.asarray(x) - xlo) / (xhi - xlo) * (right - left),
                bottom - (np.asarray(y) - ylo) / (yhi - ylo) * (bottom - top))

    for v, label in zip(x_ticks, x_labels):
        px = int(round(to_px(v, ylo)[0]))
        fill_rect(img, px, top, px, bottom, GRID)
        fill_rect(img, px, bottom, px, bottom + 5, AXIS)
        draw_text(img, px, bottom + 9, label, AXIS, align="center")
    for v, label in zip(y_ticks if not blank_y else (), y_labels):
        py = int(round(to_px(xlo, v)[1]))
        fill_rect(img, left, py, right, py, GRID)
        fill_rect(img, left - 5, py, left, py, AXIS)
        draw_text(img, left - 9, py - 7 * s // 2, label, AXIS, align="right")
    draw_text(img, (left + right) // 2, bottom + 9 + text_h + 4, "step", AXIS, align="center")
    for x0, y0, x1, y1 in ((left, top, right, top), (left, bottom, right, bottom),
                           (left, top, left, bottom), (right, top, right, bottom)):
        fill_rect(img, x0, y0, x1, y1, AXIS)
    clip = (left - 3, top - 3, right + 3, bottom + 3)
    if y_range is None:
        draw_text(img, (left + right) // 2, (top + bottom) // 2 - 7, note, NOTE, align="center")
        return
    for layer in layers:
        px, py = to_px(layer.xs, layer.ys)
        if layer.thickness and len(px) > 1:
            draw_line(img, px, py, layer.colour, layer.thickness, clip)
        for x, y in zip(px, py) if layer.marker else ():
            draw_line(img, [x], [y], layer.colour, layer.marker, clip)  # one point: a square


def _range(arrays) -> tuple[float, float] | None:
    """(min, max) over the (N,) arrays, None when they are all empty."""
    vals = [a for a in arrays if len(a)]
    if not vals:
        return None
    return float(min(a.min() for a in vals)), float(max(a.max() for a in vals))


def render_curves(records: list[dict], path, title: str = "", width: int = WIDTH, height: int = HEIGHT) -> None:
    """Write the training curves of ``records`` (as :func:`load_metrics` returns them) to the PNG ``path``
    (``width`` x ``height`` RGB, white): panels (a) train loss terms, (b) train/val loss at epoch ends,
    (c) val MR/MP/MF in percent, all against the step; ``title`` (if any) on top.

    Raises ``ValueError`` when there is nothing to plot (no finite train loss term and no finite epoch
    value); a panel without data (e.g. no epoch records, no validation) is drawn empty with a note.
    """
    if not records:
        raise ValueError("nothing to plot: no records (empty metrics file?)")
    train, epochs = _by_step(records, "train"), _by_step(records, "epoch")
    terms = loss_terms(train)
    raw = {k: _series(train, k) for k in terms}
    ep = {k: _series(epochs, k) for k in ("train_loss", "val_loss")}
    met = {k: _series(epochs, k, 100.0) for k in METRIC_KEYS}
    y_a, y_b, y_c = (_range(ys for _, ys in d.values()) for d in (raw, ep, met))
    if y_a is None and y_b is None and y_c is None:
        raise ValueError(f"nothing to plot: {len(train)} train and {len(epochs)} epoch records but no finite "
                         "loss or metric value")
    x_ticks = nice_ticks(*_range([xs for d in (raw, ep, met) for xs, _ in d.values()]), max_intervals=5)
    x_fine = nice_ticks(x_ticks[0], x_ticks[-1], max_intervals=10)  # the wide panel: same range, more ticks
    if x_fine[0] != x_ticks[0] or x_fine[-1] != x_ticks[-1]:
        x_fine = x_ticks

    img = np.full((height, width, 3), 255, dtype=np.uint8)
    head = 0
    if title:
        draw_text(img, width // 2, 10, title, BLACK, scale=3, align="center")
        head = 10 + CELL_ROWS * 3 + 4
    mid = head + (height - head) // 2

    colours = {k: colour_of(k, i) for i, k in enumerate(k for k in terms if k not in COLOURS)}
    colours.update({k: colour_of(k) for k in terms if k in COLOURS})
    window = max(1, min(50, max((len(xs) for xs, _ in raw.values()), default=0) // 15))
    layers = [Layer(xs, ys, pale(colours[k])) for k, (xs, ys) in raw.items()]
    layers += [Layer(xs, running_mean(ys, window), colours[k], thickness=2) for k, (xs, ys) in raw.items()]
    draw_panel(img, (0, head, width - 1, mid - 1),
               f"(a) training loss terms: raw (pale), running mean of {window} logs (bold)", layers,
               [(k, colours[k]) for k in terms if len(raw[k][0])], x_fine, y_a,
               note="no train records" if not train else "no finite loss term")

    half = width // 2
    draw_panel(img, (0, mid, half - 1, height - 1), "(b) loss at epoch ends",
               [Layer(xs, ys, COLOURS[k], thickness=2, marker=6) for k, (xs, ys) in ep.items()],
               [(k, COLOURS[k]) for k, (xs, _) in ep.items() if len(xs)], x_ticks, y_b,
               note="no epoch records" if not epochs else "no finite loss")
    draw_panel(img, (half, mid, width - 1, height - 1), "(c) validation MR / MP / MF",
               [Layer(xs, ys, COLOURS[k], thickness=2, marker=6) for k, (xs, ys) in met.items()],
               [(k[4:], COLOURS[k]) for k, (xs, _) in met.items() if len(xs)], x_ticks,
               (0.0, 100.0) if y_c is not None else None, y_ticks=np.arange(0.0, 101.0, 20.0), y_suffix="%",
               note="no epoch records" if not epochs else "no validation metrics")
    write_png(path, img)
