"""A picture of a scene: a top-down view of its points coloured by instance (grey = background), shaded
by height, written as PNG with zlib (no imaging dependency)."""
from __future__ import annotations

import struct
import zlib
from pathlib import Path

import numpy as np


def write_png(path, image: np.ndarray) -> None:
    """Write an (H, W, 3) uint8 RGB image as an 8-bit PNG."""
    img = np.ascontiguousarray(image, dtype=np.uint8)
    if img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"image must be (H, W, 3) uint8, got shape {img.shape}")
    h, w, _ = img.shape
    raw = b"".join(b"\x00" + img[y].tobytes() for y in range(h))

    def chunk(tag: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)

    png = b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
    png += chunk(b"IDAT", zlib.compress(raw, 9)) + chunk(b"IEND", b"")
    Path(path).write_bytes(png)


def _palette(n: int) -> np.ndarray:
    hue = (np.arange(n) * 0.618033988749895) % 1.0  # golden-ratio hues: neighbours differ
    h6 = hue * 6
    c = np.stack([np.abs(h6 - 3) - 1, 2 - np.abs(h6 - 2), 2 - np.abs(h6 - 4)], 1)
    return np.clip(c, 0, 1) * 0.85 + 0.1


def render_scene(points: np.ndarray, labels: np.ndarray, width: int = 640, dot: int = 2) -> np.ndarray:
    """(H, W, 3) uint8 top-down image of ``points`` (N, 3), colours by ``labels`` (N,), -1 grey."""
    pts = np.asarray(points, dtype=np.float64)
    labels = np.asarray(labels)
    lo, hi = pts.min(0), pts.max(0)
    scale = (width - 2 * dot) / max(hi[0] - lo[0], 1e-9)
    height = int((hi[1] - lo[1]) * scale) + 2 * dot + 1
    img = np.full((height, width, 3), 255, dtype=np.uint8)
    colour = np.where(labels[:, None] >= 0, _palette(max(int(labels.max()) + 1, 1))[np.maximum(labels, 0)], 0.6)
    shade = 0.55 + 0.45 * (pts[:, 2] - lo[2]) / max(hi[2] - lo[2], 1e-9)
    rgb = (np.clip(colour * shade[:, None], 0, 1) * 255).astype(np.uint8)
    order = np.argsort(pts[:, 2], kind="stable")  # paint low to high: the top surface wins
    x = ((pts[order, 0] - lo[0]) * scale).astype(int) + dot
    y = height - 1 - dot - ((pts[order, 1] - lo[1]) * scale).astype(int)
    for dx in range(dot):
        for dy in range(dot):
            img[np.clip(y - dy, 0, height - 1), np.clip(x + dx, 0, width - 1)] = rgb[order]
    return img


def save_scene_png(scene, path, width: int = 640) -> None:
    """Render a :class:`~miretr_fast.data.scene.Scene` and write it to ``path``."""
    write_png(path, render_scene(scene.points, scene.labels, width))
