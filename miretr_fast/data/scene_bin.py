"""Bin protocol: 5-30 copies (fewer when the tote is full) stacked in a tote and seen by a depth camera above it
(Warp ray casting).

1. Settling (:func:`stack_parts`, on the host, before and independent of any device work): copies are dropped
   one by one onto a height field of the pile (max z per cell, dilated by one cell). A copy rests where its
   lowest point per cell clears the pile plus a small gap, so copies never interpenetrate (a conservative
   "simple stacking"); of ``drop_candidates`` random xy positions inside the bin it takes the one where it
   comes to lie lowest, so copies fill the gaps of the pile instead of growing a tower, and a copy that would
   end above ``max_pile_height`` is left out (the bin is full). Most copies lie on their flattest side
   (smallest principal axis up, tilted up to 20 degrees), the rest take any orientation. Every number of the
   pile (orientations, drop positions, cell indices, drop heights) comes from basic IEEE float64 operations in
   a fixed order (no BLAS/LAPACK, no SIMD transcendentals: see :mod:`.geometry`), so the discrete choices
   (which cells a copy covers, the max over the pile, the lowest drop) and the poses are bit-identical on
   every machine; the random draws never depend on computed results. The camera rises above the pile where
   the pile would come within ``camera_clearance`` of it.
2. Rendering (:func:`render_depth`): one Warp BVH over the posed copies, the floor and four walls; one ray
   per pixel of a pinhole camera looking straight down. The kernel returns only the hit face; hit points are
   recomputed in float64 on the host from that face, and depth noise is drawn with numpy from the scene
   seed (before the cast), so CPU and CUDA give the same scene. The only device-dependent step is which face a
   ray grazing a triangle edge reports (float32 rounding differs between CPU and CUDA builds): a pixel right at
   a silhouette can land on the other surface, so two devices agree on the points up to such rare pixels.
3. Hits are voxelized per instance (labels: copy index, -1 for floor and walls) on a grid whose layers are
   centred on the floor plane.
"""
from __future__ import annotations

import math

import numpy as np

from .config import DataConfig
from .geometry import (axis_angle, make_pose, matmul3, nearest, random_rotation, rotate_columns, rotation_between,
                       sincos, symmetric_eig3, transform_exact, voxel_downsample)
from .parts import Part, random_part, sample_surface
from .sampling import sample_cloud, scene_rng
from .scene import Scene


def _box(lo, hi) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned box mesh (8 vertices, 12 outward triangles)."""
    x0, y0, z0 = lo
    x1, y1, z1 = hi
    v = np.array([[x0, y0, z0], [x1, y0, z0], [x1, y1, z0], [x0, y1, z0],
                  [x0, y0, z1], [x1, y0, z1], [x1, y1, z1], [x0, y1, z1]], dtype=np.float64)
    f = np.array([[0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4],
                  [1, 2, 6], [1, 6, 5], [2, 3, 7], [2, 7, 6], [3, 0, 4], [3, 4, 7]], dtype=np.int64)
    return v, f


def bin_meshes(config: DataConfig) -> list[tuple[np.ndarray, np.ndarray]]:
    """Floor slab (top at z = 0) and four walls around the interior, centred at the origin."""
    ax, ay = config.bin_interior[0] / 2, config.bin_interior[1] / 2
    t, h = config.bin_wall_thickness, config.bin_wall_height
    return [
        _box((-ax - t, -ay - t, -t), (ax + t, ay + t, 0.0)),
        _box((-ax - t, -ay - t, 0.0), (-ax, ay + t, h)),
        _box((ax, -ay - t, 0.0), (ax + t, ay + t, h)),
        _box((-ax, -ay - t, 0.0), (ax, -ay, h)),
        _box((-ax, ay, 0.0), (ax, ay + t, h)),
    ]


def _dilate(h: np.ndarray) -> np.ndarray:
    """3x3 max filter (edge cells see only existing neighbours)."""
    p = np.pad(h, 1, mode="edge")
    out = h.copy()
    for dx in (0, 1, 2):
        for dy in (0, 1, 2):
            out = np.maximum(out, p[dx:dx + h.shape[0], dy:dy + h.shape[1]])
    return out


def _flattest_axis(cols: tuple[np.ndarray, np.ndarray, np.ndarray]) -> np.ndarray:
    """Smallest-variance axis (3,) of the points with these x, y, z columns (host-independent: pairwise sums of
    elementwise products and a Jacobi eigensolver instead of BLAS and LAPACK)."""
    n = len(cols[0])
    centred = [c - float(np.sum(c)) / n for c in cols]
    cov = [[float(np.sum(centred[i] * centred[j])) for j in range(3)] for i in range(3)]
    return symmetric_eig3(cov)[1][:, 0]


def _orientation(flat_axis: np.ndarray, config: DataConfig, rng: np.random.Generator) -> np.ndarray:
    if rng.random() >= config.flat_probability:
        return random_rotation(rng)
    up = flat_axis * (1 if rng.random() < 0.5 else -1)  # smallest-variance axis: the flattest side down
    r = rotation_between(up, np.array([0.0, 0.0, 1.0]))
    yaw = axis_angle(np.array([0.0, 0.0, 1.0]), rng.uniform(0, 2 * np.pi))
    s, c = sincos(rng.uniform(0, 2 * np.pi))
    tilt = axis_angle(np.array([c, s, 0.0]), rng.uniform(0, 20) * (math.pi / 180.0))
    return matmul3(matmul3(tilt, yaw), r)


def _footprint(px: np.ndarray, py: np.ndarray, pz: np.ndarray, c: float) -> np.ndarray:
    """Lowest z (A, B) per cell of a copy's own grid (cell (0, 0) at its min x, min y; cells without samples:
    +inf)."""
    ix = np.floor((px - float(px.min())) / c).astype(np.int64)
    iy = np.floor((py - float(py.min())) / c).astype(np.int64)
    a, b = int(ix.max()) + 1, int(iy.max()) + 1
    zmin = np.full(a * b, np.inf)
    np.minimum.at(zmin, ix * b + iy, pz)
    return zmin.reshape(a, b)


def _settle(px, py, pz, ox: float, oy: float, height: np.ndarray, dilated: np.ndarray, config: DataConfig,
            limit: float = math.inf) -> float | None:
    """Rest height oz of a copy (rotated sample columns px, py, pz) shifted by (ox, oy): its lowest point per
    bin cell clears the pile's dilated height field (``dilated`` = ``_dilate(height)``) plus ``stack_gap``.
    Raises ``height`` where the copy lies and returns oz; None (the field unchanged) if the copy's top would
    end above ``limit``."""
    c, (lx, ly) = config.stack_cell, config.bin_interior
    nx, ny = height.shape
    ix = np.clip(np.floor((px + ox + lx / 2) / c).astype(np.int64), 0, nx - 1)
    iy = np.clip(np.floor((py + oy + ly / 2) / c).astype(np.int64), 0, ny - 1)
    cell = ix * ny + iy
    zmin = np.full(nx * ny, np.inf)
    zmax = np.full(nx * ny, -np.inf)
    np.minimum.at(zmin, cell, pz)
    np.maximum.at(zmax, cell, pz)
    used = np.isfinite(zmin)
    oz = float(np.max(dilated.reshape(-1)[used] - zmin[used])) + config.stack_gap
    if float(pz.max()) + oz > limit:
        return None
    flat = height.reshape(-1)
    flat[used] = np.maximum(flat[used], zmax[used] + oz)
    return oz


def stack_parts(part: Part, k: int, config: DataConfig, rng: np.random.Generator) -> np.ndarray:
    """Poses (k', 4, 4) of k' <= k copies settled in the bin without interpenetration.

    Each copy takes one orientation and ``config.drop_candidates`` random cell-aligned xy positions inside
    the walls, and rests at the position where it comes to lie lowest on the pile (its lowest point per cell
    clears the pile's dilated height field plus ``stack_gap``). A copy that would end above
    ``config.max_pile_height`` is left out (a full bin; the first copy always stays). Bit-identical on every
    machine for the same inputs and generator state: no device, BLAS or LAPACK call, and no transcendental
    outside :func:`.geometry.sincos` (see the module docstring); the draws never depend on computed results."""
    if int(config.drop_candidates) != config.drop_candidates or config.drop_candidates < 1:
        raise ValueError(f"drop_candidates must be an integer >= 1, got {config.drop_candidates!r}")
    if not config.max_pile_height > 0:
        raise ValueError(f"max_pile_height must be > 0, got {config.max_pile_height!r}")
    c = config.stack_cell
    lx, ly = config.bin_interior
    nx, ny = int(np.ceil(lx / c)), int(np.ceil(ly / c))
    height = np.zeros((nx, ny))
    # stacking samples: dense enough (< one cell apart) that per-cell extremes bound the surface
    n = int(min(200_000, max(2000, np.ceil(part.area / (0.5 * c) ** 2))))
    samples = np.concatenate([sample_surface(part.vertices, part.faces, n, rng), part.vertices])
    cols = tuple(np.ascontiguousarray(samples[:, i]) for i in range(3))
    flat_axis = _flattest_axis(cols)
    tries = int(config.drop_candidates)
    poses = []
    for _ in range(k):
        rot = _orientation(flat_axis, config, rng)
        px, py, pz = rotate_columns(cols, rot)
        zmin = _footprint(px, py, pz, c)
        a, b = zmin.shape
        # first cell of the copy's grid: >= 1 cell off the wall, its last cell inside the bin
        hi_i = min(nx - a, int(np.floor((lx - (float(px.max()) - float(px.min()))) / c)) - 1)
        hi_j = min(ny - b, int(np.floor((ly - (float(py.max()) - float(py.min()))) / c)) - 1)
        starts_i = rng.integers(1, max(hi_i, 1) + 1, size=tries)
        starts_j = rng.integers(1, max(hi_j, 1) + 1, size=tries)
        dilated = _dilate(height)
        if hi_i < 1 or hi_j < 1:  # wider than the bin: centred (the draws above keep the stream fixed)
            ox, oy = -0.5 * (float(px.min()) + float(px.max())), -0.5 * (float(py.min()) + float(py.max()))
        else:
            # rank the positions on the copy's own grid laid onto bin cell (i, j); the chosen one then settles
            # on the cells its shifted samples really fall in, so rounding at cell edges cannot matter
            used = np.isfinite(zmin)
            rests = [float(np.max(dilated[i:i + a, j:j + b][used] - zmin[used]))
                     for i, j in zip(starts_i, starts_j)]
            best = int(np.argmin(rests))  # the first of equal rests
            i, j = int(starts_i[best]), int(starts_j[best])
            ox, oy = -lx / 2 + i * c - float(px.min()), -ly / 2 + j * c - float(py.min())
        oz = _settle(px, py, pz, ox, oy, height, dilated, config,
                     limit=config.max_pile_height if poses else math.inf)
        if oz is not None:
            poses.append(make_pose(rot, (ox, oy, oz)))
    return np.stack(poses)


def camera_rays(config: DataConfig, rng: np.random.Generator,
                min_height: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Camera pose (4, 4) looking down -z, its origin (3,) and unit ray directions (H*W, 3), float64.

    The camera sits ``config.camera_height`` above the floor, or at ``min_height`` where that is higher (a pile
    that would reach the camera). The focal length makes the image cover the bin's outer footprint at the
    floor from either height."""
    w, h = config.image_size
    t = config.bin_wall_thickness
    jitter = rng.uniform(-config.camera_jitter, config.camera_jitter, size=2)
    height = max(float(config.camera_height), float(min_height))
    origin = np.array([jitter[0], jitter[1], height])
    half = max((config.bin_interior[0] / 2 + t) / (w / 2), (config.bin_interior[1] / 2 + t) / (h / 2))
    f = height / half  # pixels per unit depth
    u, v = np.meshgrid(np.arange(w) + 0.5 - w / 2, np.arange(h) + 0.5 - h / 2)
    d = np.stack([u.reshape(-1) / f, -v.reshape(-1) / f, -np.ones(w * h)], 1)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    cam = np.eye(4)
    cam[:3, :3] = np.diag([1.0, -1.0, -1.0])  # camera x right, y down, z forward (looking down)
    cam[:3, 3] = origin
    return cam, origin, d


def render_depth(vertices: np.ndarray, faces: np.ndarray, origin: np.ndarray, directions: np.ndarray,
                 device: str = "cpu") -> tuple[np.ndarray, np.ndarray]:
    """Ray-cast (Warp) and return (hit face (R,) int64, -1 = miss; ray length t (R,) float64).

    t is recomputed in float64 from the hit face's plane, so it does not depend on the device's rounding."""
    from miretr_fast.bindings.raycast import RayMesh  # noqa: PLC0415

    face = RayMesh(vertices, faces, device=device).cast(origin, directions).cpu().numpy()
    t = np.full(len(face), np.nan)
    hit = face >= 0
    tri = vertices[faces[face[hit]]]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    w, d = tri[:, 0] - origin, directions[hit]
    t[hit] = ((n[:, 0] * w[:, 0] + n[:, 1] * w[:, 1]) + n[:, 2] * w[:, 2]) / ((n[:, 0] * d[:, 0] + n[:, 1] * d[:, 1]) + n[:, 2] * d[:, 2])
    return face, t


def make_bin_scene(split: str, seed: int, config: DataConfig = DataConfig(), device: str = "cpu",
                   num_instances: int | None = None, family: str | None = None) -> Scene:
    """Generate one bin-protocol scene, deterministic in (split, seed, config) and the same on any device.

    ``num_instances`` / ``family`` override the random draws (tests use them to keep scenes small)."""
    rng = scene_rng("bin", split, seed)
    if family is None:
        part = random_part(split, rng, config.diameter_range)
    else:
        from .parts import make_part  # noqa: PLC0415

        part = make_part(family, rng, config.diameter_range)
    lo, hi = config.bin_instances
    k = int(num_instances) if num_instances is not None else int(rng.integers(lo, hi + 1))
    if k < 1:
        raise ValueError(f"num_instances must be >= 1, got {k}")
    model = sample_cloud(part, config, rng)
    poses = stack_parts(part, k, config, rng)
    k = len(poses)  # fewer where the bin is full

    verts, faces, owner = [], [], []
    offset = 0
    pieces = [(transform_exact(p, part.vertices), part.faces, i) for i, p in enumerate(poses)]
    pieces += [(v, f, -1) for v, f in bin_meshes(config)]
    for v, f, lab in pieces:
        verts.append(v)
        faces.append(f + offset)
        owner.append(np.full(len(f), lab, dtype=np.int64))
        offset += len(v)
    verts, faces, owner = np.concatenate(verts), np.concatenate(faces), np.concatenate(owner)

    top = max(float(v[:, 2].max()) for v, _, lab in pieces if lab >= 0)
    cam, origin, dirs = camera_rays(config, rng, min_height=top + config.camera_clearance)
    noise = rng.normal(0.0, config.depth_noise, size=len(dirs)) if config.depth_noise > 0 else np.zeros(len(dirs))
    face, t = render_depth(verts, faces, origin, dirs, device)
    hit = face >= 0
    hits = origin + dirs[hit] * (t[hit] + noise[hit])[:, None]
    # a fixed grid with the floor in the middle of a voxel layer, so depth noise does not split the floor
    # into two layers of voxels
    v = config.voxel_size
    corner = np.floor((hits.min(0) if len(hits) else np.zeros(3)) / v) * v
    corner[2] = -0.5 * v - v * np.ceil(max(0.0, -0.5 * v - corner[2]) / v)
    points, labels = voxel_downsample(hits, v, owner[face[hit]], origin=corner)

    visibility = np.zeros(k, dtype=np.float32)
    for i in range(k):
        own = points[labels == i]
        if len(own):
            posed = transform_exact(poses[i], model)
            # a model point outside the instance's box grown by one voxel has no own point within a voxel:
            # only the rest needs the brute-force distance (same result, far fewer pairs)
            near = np.all((posed > own.min(0) - config.voxel_size) & (posed < own.max(0) + config.voxel_size), 1)
            if near.any():
                d, _ = nearest(posed[near], own)
                visibility[i] = float((d < config.voxel_size).sum() / len(posed))
    return Scene(points=points.astype(np.float32), labels=labels, model_points=model.astype(np.float32),
                 poses=poses, visibility=visibility, symmetric=part.symmetric, diameter=part.diameter,
                 family=part.family, protocol="bin", split=split, seed=int(seed), mesh_vertices=part.vertices,
                 mesh_faces=part.faces, camera=cam)
