"""Watertight triangle-mesh primitives built from numpy only (no boolean engine, no triangulation library).

Two constructions cover every part family:

* :func:`ring_mesh`: a sequence of vertex rings of equal size, each counter-clockwise around the local
  forward direction, joined by quads. Open sequences get fan caps at both ends (the rings must be
  star-shaped about their centroids); a closed sequence joins the last ring back to the first (a tube:
  outer rings bottom to top, then inner rings top to bottom). Lofts (bolts, gears, flanges, nuts) and sweeps
  along a path (elbows, hooks) are both ring meshes.
* :func:`extrude_polygon`: a simple (possibly non-convex) counter-clockwise polygon extruded along z, its
  caps triangulated by ear clipping (brackets, step blocks).

Every builder returns ``(vertices (V, 3) float64, faces (F, 3) int64)`` with outward normals.
"""
from __future__ import annotations

import numpy as np


def ring_mesh(rings: list[np.ndarray], closed: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Join rings (each (M, 3), same M, CCW around the forward direction) into one closed surface."""
    m = rings[0].shape[0]
    r = len(rings)
    verts = [np.asarray(x, dtype=np.float64) for x in rings]
    i = np.arange(m)
    j = (i + 1) % m
    faces = []
    pairs = [(k, k + 1) for k in range(r - 1)] + ([(r - 1, 0)] if closed else [])
    for a, b in pairs:
        a0, a1, b0, b1 = a * m + i, a * m + j, b * m + i, b * m + j
        faces.append(np.stack([a0, a1, b1], 1))
        faces.append(np.stack([a0, b1, b0], 1))
    if not closed:
        c0, c1 = r * m, r * m + 1
        verts.append(rings[0].mean(0, keepdims=True))
        verts.append(rings[-1].mean(0, keepdims=True))
        faces.append(np.stack([np.full(m, c0), j, i], 1))
        last = (r - 1) * m
        faces.append(np.stack([np.full(m, c1), last + i, last + j], 1))
    return np.concatenate(verts, 0), np.concatenate(faces, 0).astype(np.int64)


def polar_ring(radii: np.ndarray, z: float, center=(0.0, 0.0)) -> np.ndarray:
    """(M, 3) ring at height ``z`` with radius ``radii[k]`` at angle 2*pi*k/M (CCW seen from +z)."""
    theta = np.arange(len(radii)) * (2 * np.pi / len(radii))
    return np.stack([center[0] + radii * np.cos(theta), center[1] + radii * np.sin(theta),
                     np.full(len(radii), float(z))], 1)


def hexagon_radii(circumradius: float, m: int) -> np.ndarray:
    """Polar radius of a regular hexagon with corners at angles k*pi/3, sampled at ``m`` angles (m % 6 == 0)."""
    theta = np.arange(m) * (2 * np.pi / m)
    local = np.mod(theta, np.pi / 3) - np.pi / 6
    return circumradius * np.cos(np.pi / 6) / np.cos(local)


def loft(sections: list[tuple[float, np.ndarray]], bore: list[tuple[float, np.ndarray]] | None = None):
    """Stack of polar cross sections ``(z, radii)`` bottom to top; ``bore`` (same z order) makes it a tube."""
    outer = [polar_ring(r, z) for z, r in sections]
    if bore is None:
        return ring_mesh(outer)
    inner = [polar_ring(r, z) for z, r in bore][::-1]
    return ring_mesh(outer + inner, closed=True)


def _frames(path: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Tangents and parallel-transported normal/binormal frames along a polyline (P, 3)."""
    tangent = np.gradient(path, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    ref = np.array([0.0, 0.0, 1.0]) if abs(tangent[0, 2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    n = np.cross(tangent[0], ref)
    n /= np.linalg.norm(n)
    normals = [n]
    for k in range(1, len(path)):
        n = n - tangent[k] * np.dot(n, tangent[k])
        n /= np.linalg.norm(n)
        normals.append(n)
    normals = np.stack(normals)
    return tangent, normals, np.cross(tangent, normals)


def sweep(path: np.ndarray, radius: float, inner_radius: float | None = None, m: int = 24):
    """A rod (or a tube when ``inner_radius`` is given) of circular section swept along ``path`` (P, 3)."""
    tangent, normal, binormal = _frames(np.asarray(path, dtype=np.float64))
    theta = np.arange(m) * (2 * np.pi / m)
    cos, sin = np.cos(theta)[:, None], np.sin(theta)[:, None]

    def rings(r):
        return [p + r * (cos * nk + sin * bk) for p, nk, bk in zip(path, normal, binormal)]

    if inner_radius is None:
        return ring_mesh(rings(radius))
    return ring_mesh(rings(radius) + rings(inner_radius)[::-1], closed=True)


def _inside_triangle(p, a, b, c) -> bool:
    d1 = (b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0])
    d2 = (c[0] - b[0]) * (p[1] - b[1]) - (c[1] - b[1]) * (p[0] - b[0])
    d3 = (a[0] - c[0]) * (p[1] - c[1]) - (a[1] - c[1]) * (p[0] - c[0])
    return d1 >= 0 and d2 >= 0 and d3 >= 0


def ear_clip(poly: np.ndarray) -> np.ndarray:
    """Triangulate a simple CCW polygon (P, 2) by ear clipping; returns (P - 2, 3) vertex indices (CCW)."""
    idx = list(range(len(poly)))
    tris = []
    guard = 0
    while len(idx) > 3:
        guard += 1
        if guard > 10 * len(poly) ** 2:
            raise ValueError("ear_clip: polygon is not simple or not counter-clockwise")
        n = len(idx)
        for k in range(n):
            ia, ib, ic = idx[k - 1], idx[k], idx[(k + 1) % n]
            a, b, c = poly[ia], poly[ib], poly[ic]
            if (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]) <= 1e-15:
                continue  # reflex or degenerate corner
            if any(_inside_triangle(poly[o], a, b, c) for o in idx if o not in (ia, ib, ic)):
                continue
            tris.append((ia, ib, ic))
            idx.pop(k)
            break
    tris.append(tuple(idx))
    return np.asarray(tris, dtype=np.int64)


def extrude_polygon(poly: np.ndarray, height: float):
    """Prism of a simple CCW polygon (P, 2) from z = -height/2 to +height/2."""
    poly = np.asarray(poly, dtype=np.float64)
    p = len(poly)
    bottom = np.concatenate([poly, np.full((p, 1), -height / 2)], 1)
    top = np.concatenate([poly, np.full((p, 1), height / 2)], 1)
    cap = ear_clip(poly)
    i = np.arange(p)
    j = (i + 1) % p
    sides = np.concatenate([np.stack([i, j, p + j], 1), np.stack([i, p + j, p + i], 1)])
    faces = np.concatenate([cap[:, ::-1], cap + p, sides])
    return np.concatenate([bottom, top]), faces.astype(np.int64)
