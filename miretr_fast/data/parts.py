"""Procedural industrial parts: 14 families with random parameters, watertight, 3-10 cm across.

Each family builder draws its shape parameters from a numpy ``Generator``; :func:`make_part` then centres the
mesh at its bounding-box centre and scales it to a diameter drawn uniformly from ``diameter_range`` (metres).

``symmetric`` is True when the part maps onto itself under some non-trivial proper rotation (continuous, as
a washer, or discrete, as a gear or a 180-degree flip of an elbow): such parts are scored with ADD-S. Planar
profiles are made without any mirror line (unequal legs, off-axis lobes) for the non-symmetric families,
because an extruded profile with a mirror line is symmetric under the 180-degree flip about that line.

Families are split so that val and test families are never seen in training (the paper's open-set setting):
see :data:`SPLITS`.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from . import meshing as mk


@dataclass
class Part:
    """One part instance (model frame, metres).

    Attributes:
        family: family name (a key of :data:`FAMILIES`).
        vertices: (V, 3) float64; faces: (F, 3) int64, outward normals, watertight.
        symmetric: rotational symmetry flag (ADD-S in the metrics).
        diameter: largest distance between two points of the part (m).
        params: the drawn shape parameters (before scaling), for reproducibility and debugging.
    """

    family: str
    vertices: np.ndarray
    faces: np.ndarray
    symmetric: bool
    diameter: float
    params: dict = field(default_factory=dict)

    def trimesh(self):
        import trimesh  # noqa: PLC0415

        return trimesh.Trimesh(self.vertices, self.faces, process=False)

    @property
    def area(self) -> float:
        return float(face_areas(self.vertices, self.faces).sum())


def face_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    tri = vertices[faces]
    return 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)


def sample_surface(vertices: np.ndarray, faces: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 3) float64 points uniform on the surface (area-weighted faces, uniform barycentrics)."""
    areas = face_areas(vertices, faces)
    face = rng.choice(len(faces), size=n, p=areas / areas.sum())
    r1 = np.sqrt(rng.random(n))
    r2 = rng.random(n)
    tri = vertices[faces[face]]
    return (1 - r1)[:, None] * tri[:, 0] + (r1 * (1 - r2))[:, None] * tri[:, 1] + (r1 * r2)[:, None] * tri[:, 2]


def diameter(vertices: np.ndarray, chunk: int = 1024) -> float:
    """Largest pairwise distance between vertices (brute force in chunks; exact)."""
    v = np.asarray(vertices, dtype=np.float64)
    best = 0.0
    for a in range(0, len(v), chunk):
        d = v[a:a + chunk, None, :] - v[None, :, :]
        best = max(best, float((d * d).sum(-1).max()))
    return float(np.sqrt(best))


# --------------------------------------------------------------------------- family builders (unit scale)

def _circle(r: float, m: int) -> np.ndarray:
    return np.full(m, float(r))


def _spur_gear(rng):
    teeth = int(rng.integers(10, 25))
    height = rng.uniform(0.12, 0.2)
    thick = rng.uniform(0.2, 0.5)
    bore = rng.uniform(0.2, 0.4)
    # per tooth: root, rise, tip, tip, fall, root ... 8 samples
    wave = np.array([0.0, 0.0, 0.5, 1.0, 1.0, 0.5, 0.0, 0.0])
    outer = 1.0 + height * np.tile(wave, teeth)
    m = len(outer)
    return mk.loft([(-thick / 2, outer), (thick / 2, outer)],
                   bore=[(-thick / 2, _circle(bore, m)), (thick / 2, _circle(bore, m))]), dict(
        teeth=teeth, tooth_height=height, thickness=thick, bore=bore)


def _hex_bolt(rng):
    m = 36
    length = rng.uniform(3.0, 8.0)
    head = rng.uniform(1.6, 2.0)
    head_h = rng.uniform(0.6, 1.0)
    secs = [(-0.15, _circle(0.8, m)), (0.0, _circle(1.0, m)), (length, _circle(1.0, m)),
            (length, mk.hexagon_radii(head, m)), (length + head_h, mk.hexagon_radii(head, m))]
    return mk.loft(secs), dict(length=length, head=head, head_height=head_h)


def _washer(rng):
    m = 48
    inner = rng.uniform(0.35, 0.6)
    thick = rng.uniform(0.08, 0.16)
    return mk.loft([(0, _circle(1, m)), (thick, _circle(1, m))],
                   bore=[(0, _circle(inner, m)), (thick, _circle(inner, m))]), dict(inner=inner, thickness=thick)


def _hex_nut(rng):
    m = 36
    bore = rng.uniform(0.45, 0.6)
    height = rng.uniform(0.5, 0.9)
    hexr = mk.hexagon_radii(1.0, m)
    return mk.loft([(0, hexr), (height, hexr)], bore=[(0, _circle(bore, m)), (height, _circle(bore, m))]), dict(
        bore=bore, height=height)


def _pipe(rng):
    m = 40
    inner = rng.uniform(0.7, 0.88)
    length = rng.uniform(2.0, 6.0)
    return mk.loft([(0, _circle(1, m)), (length, _circle(1, m))],
                   bore=[(0, _circle(inner, m)), (length, _circle(inner, m))]), dict(inner=inner, length=length)


def _flange(rng):
    m = 48
    disk = rng.uniform(0.12, 0.25)
    hub = rng.uniform(0.4, 0.6)
    hub_h = rng.uniform(0.3, 0.6)
    bore = rng.uniform(0.2, hub - 0.1)
    top = disk + hub_h
    secs = [(0, _circle(1, m)), (disk, _circle(1, m)), (disk, _circle(hub, m)), (top, _circle(hub, m))]
    return mk.loft(secs, bore=[(0, _circle(bore, m)), (top, _circle(bore, m))]), dict(
        disk=disk, hub=hub, hub_height=hub_h, bore=bore)


def _cam_disk(rng):
    m = 72
    theta = np.arange(m) * (2 * np.pi / m)
    ecc = rng.uniform(0.15, 0.3)
    a1, a2 = rng.uniform(0.25, 0.45), rng.uniform(0.1, 0.2)
    t1, t2 = rng.uniform(0.6, 1.4), rng.uniform(3.2, 4.4)  # off-axis lobes: no mirror line

    def bump(t0, width):
        d = np.angle(np.exp(1j * (theta - t0)))
        return np.exp(-(d / width) ** 2)

    outer = 1.0 + ecc * np.cos(theta) + a1 * bump(t1, 0.35) + a2 * bump(t2, 0.25)
    thick = rng.uniform(0.2, 0.4)
    bore = rng.uniform(0.15, 0.25)
    return mk.loft([(-thick / 2, outer), (thick / 2, outer)],
                   bore=[(-thick / 2, _circle(bore, m)), (thick / 2, _circle(bore, m))]), dict(
        eccentricity=ecc, lobes=(a1, a2), lobe_angles=(t1, t2), thickness=thick, bore=bore)


def _l_bracket(rng):
    t = rng.uniform(0.1, 0.2)
    b = rng.uniform(0.45, 0.75)  # unequal legs: no mirror line
    poly = np.array([[0, 0], [1, 0], [1, t], [t, t], [t, b], [0, b]])
    width = rng.uniform(0.3, 0.8)
    return mk.extrude_polygon(poly, width), dict(thickness=t, short_leg=b, width=width)


def _z_bracket(rng):
    t = rng.uniform(0.08, 0.15)
    h = 1.0
    f1, f2 = rng.uniform(0.5, 0.7), rng.uniform(0.25, 0.4)  # unequal flanges: no point symmetry
    poly = np.array([[-f2, 0], [t, 0], [t, h - t], [t + f1, h - t], [t + f1, h], [0, h], [0, t], [-f2, t]])
    width = rng.uniform(0.3, 0.7)
    return mk.extrude_polygon(poly, width), dict(thickness=t, flanges=(f1, f2), width=width)


def _u_channel(rng):
    t = rng.uniform(0.08, 0.15)
    w = 1.0
    h1, h2 = rng.uniform(0.55, 0.8), rng.uniform(0.3, 0.45)  # unequal walls
    poly = np.array([[0, 0], [w, 0], [w, h2], [w - t, h2], [w - t, t], [t, t], [t, h1], [0, h1]])
    length = rng.uniform(0.4, 1.2)
    return mk.extrude_polygon(poly, length), dict(thickness=t, walls=(h1, h2), length=length)


def _step_block(rng):
    x1 = rng.uniform(0.2, 0.35)
    x2 = x1 + rng.uniform(0.25, 0.4)
    h1 = rng.uniform(0.6, 0.8)
    h2 = h1 * rng.uniform(0.5, 0.7)
    h3 = h2 * rng.uniform(0.3, 0.6)
    poly = np.array([[0, 0], [1, 0], [1, h3], [x2, h3], [x2, h2], [x1, h2], [x1, h1], [0, h1]])
    width = rng.uniform(0.3, 0.6)
    return mk.extrude_polygon(poly, width), dict(steps=(x1, x2), heights=(h1, h2, h3), width=width)


def _arc(center, radius, a0, a1, n):
    a = np.linspace(a0, a1, n)
    return np.stack([center[0] + radius * np.cos(a), center[1] + radius * np.sin(a), np.zeros(n)], 1)


def _line(p0, p1, n):
    s = np.linspace(0, 1, n)[:, None]
    return (1 - s) * np.asarray(p0, float) + s * np.asarray(p1, float)


def _elbow(rng):
    bend = rng.uniform(1.5, 2.5)
    angle = np.deg2rad(rng.uniform(60, 120))
    inner = rng.uniform(0.7, 0.85)
    path = _arc((0, 0), bend, 0, angle, 24)
    return mk.sweep(path, 1.0, inner), dict(bend_radius=bend, angle=angle, inner=inner)


def _s_pipe(rng):
    bend = rng.uniform(1.8, 3.0)
    angle = np.deg2rad(rng.uniform(45, 80))
    inner = rng.uniform(0.7, 0.85)
    first = _arc((0, 0), bend, -np.pi / 2, -np.pi / 2 + angle, 16)
    # second arc: mirrored curvature, tangent-continuous, point-symmetric about the junction
    junction = first[-1]
    c2 = 2 * junction[:2] - np.zeros(2)
    second = _arc(c2, bend, np.pi / 2 + angle, np.pi / 2, 16)[1:]
    return mk.sweep(np.concatenate([first, second]), 1.0, inner), dict(bend_radius=bend, angle=angle, inner=inner)


def _hook_bolt(rng):
    length = rng.uniform(4.0, 7.0)
    hook = rng.uniform(1.5, 2.5)
    angle = np.deg2rad(rng.uniform(200, 290))
    shaft = _line((0, -length, 0), (0, 0, 0), 8)[:-1]
    curl = _arc((hook, 0), hook, np.pi, np.pi - angle, 32)
    return mk.sweep(np.concatenate([shaft, curl]), 1.0, None, m=20), dict(length=length, hook=hook, angle=angle)


FAMILIES: dict[str, tuple[Callable, bool]] = {
    "spur_gear": (_spur_gear, True),
    "hex_bolt": (_hex_bolt, True),
    "washer": (_washer, True),
    "pipe": (_pipe, True),
    "cam_disk": (_cam_disk, False),
    "l_bracket": (_l_bracket, False),
    "step_block": (_step_block, False),
    "s_pipe": (_s_pipe, True),
    "hex_nut": (_hex_nut, True),
    "z_bracket": (_z_bracket, False),
    "flange": (_flange, True),
    "elbow": (_elbow, True),
    "hook_bolt": (_hook_bolt, False),
    "u_channel": (_u_channel, False),
}
"""family name -> (builder(rng) -> ((vertices, faces), params), symmetric)."""

SPLITS: dict[str, tuple[str, ...]] = {
    "train": ("spur_gear", "hex_bolt", "washer", "pipe", "cam_disk", "l_bracket", "step_block", "s_pipe"),
    "val": ("hex_nut", "z_bracket"),
    "test": ("flange", "elbow", "hook_bolt", "u_channel"),
}


def make_part(family: str, rng: np.random.Generator, diameter_range=(0.03, 0.10)) -> Part:
    """Draw one part of ``family``, centred at its bounding-box centre, scaled to a random diameter."""
    if family not in FAMILIES:
        raise ValueError(f"family must be one of {sorted(FAMILIES)}, got {family!r}")
    builder, symmetric = FAMILIES[family]
    (verts, faces), params = builder(rng)
    verts = verts - 0.5 * (verts.min(0) + verts.max(0))
    target = rng.uniform(*diameter_range)
    verts = verts * (target / diameter(verts))
    return Part(family, verts, faces, symmetric, diameter(verts), params)


def random_part(split: str, rng: np.random.Generator, diameter_range=(0.03, 0.10)) -> Part:
    """A part of a family drawn uniformly from ``split``'s families."""
    if split not in SPLITS:
        raise ValueError(f"split must be one of {sorted(SPLITS)}, got {split!r}")
    families = SPLITS[split]
    return make_part(families[int(rng.integers(len(families)))], rng, diameter_range)
