"""Reading users' files and writing results: meshes (.stl/.obj/.ply/.off, sampled to points), point clouds
(.ply/.npy/.npz/.xyz/.txt), a unit check against the model config, PLY and PNG overlays, JSON."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

MESH_EXTS = (".stl", ".obj", ".ply", ".off")
CLOUD_EXTS = (".ply", ".npy", ".npz", ".xyz", ".txt")


class InputError(ValueError):
    """A user's file cannot be used (missing, wrong format, empty, wrong shape)."""


def _check_path(path, exts, what: str) -> Path:
    p = Path(path)
    if p.suffix.lower() not in exts:
        raise InputError(f"{what} {p}: unsupported extension {p.suffix or '(none)'!r}; expected one of "
                         f"{', '.join(exts)}")
    if not p.exists():
        raise InputError(f"{what} {p}: file does not exist")
    if not p.is_file():
        raise InputError(f"{what} {p}: not a file")
    return p


def _as_cloud(arr, p: Path, what: str) -> np.ndarray:
    a = np.asarray(arr)
    if a.dtype.kind not in "fiu":
        raise InputError(f"{what} {p}: expected numbers, got an array of dtype {a.dtype}")
    if a.ndim != 2 or a.shape[1] < 3 or (a.shape[1] != 3 and p.suffix.lower() in (".npy", ".npz")):
        raise InputError(f"{what} {p}: expected an (N, 3) array of points, got shape {tuple(a.shape)}")
    a = a[:, :3].astype(np.float64)
    if len(a) == 0:
        raise InputError(f"{what} {p}: the file holds no points")
    if not np.isfinite(a).all():
        raise InputError(f"{what} {p}: contains NaN or infinite coordinates")
    return a


def _sample_mesh(mesh, spacing: float, seed: int, max_points: int = 400_000) -> np.ndarray:
    import trimesh

    area = float(mesh.area)
    n = int(np.clip(area / (spacing * spacing), 2000, max_points)) if area > 0 else 0
    if n == 0:
        return np.zeros((0, 3))
    pts, _ = trimesh.sample.sample_surface(mesh, n, seed=seed)
    return np.asarray(pts, dtype=np.float64)


def read_cloud(path, what: str = "scene", spacing: float = 0.002 / 3, seed: int = 0,
               exts=CLOUD_EXTS) -> np.ndarray:
    """(N, 3) float64 points of a file: .npy ((N, 3) array), .npz (key ``points``, else its only array),
    .xyz/.txt (whitespace columns x y z ...), .ply (vertices; a PLY with faces and ``what == "model"`` is
    sampled like a mesh), meshes (.stl/.obj/.off, sampled about ``spacing`` apart)."""
    p = _check_path(path, exts, what)
    ext = p.suffix.lower()
    try:
        if ext == ".npy":
            arr = np.load(p, allow_pickle=False)
        elif ext == ".npz":
            with np.load(p, allow_pickle=False) as z:
                if "points" in z.files:
                    arr = z["points"]
                elif len(z.files) == 1:
                    arr = z[z.files[0]]
                else:
                    raise InputError(f"{what} {p}: no 'points' array among {z.files}")
        elif ext in (".xyz", ".txt"):
            arr = np.loadtxt(p, ndmin=2, comments="#")
            if arr.size == 0:
                arr = np.zeros((0, 3))
        else:
            import trimesh

            geom = trimesh.load(p, process=False)
            if isinstance(geom, trimesh.Scene):
                geom = geom.to_geometry() if hasattr(geom, "to_geometry") else geom.dump(concatenate=True)
            faces = getattr(geom, "faces", None)
            if faces is not None and len(faces) and (what == "model" or ext != ".ply"):
                arr = _sample_mesh(geom, spacing, seed)
            else:
                arr = np.asarray(getattr(geom, "vertices", np.zeros((0, 3))))
    except InputError:
        raise
    except Exception as e:  # noqa: BLE001 - any parse failure is a bad file, reported without a traceback
        raise InputError(f"{what} {p}: cannot read it ({type(e).__name__}: {e})") from None
    return _as_cloud(arr, p, what)


def read_model(path, spacing: float = 0.002 / 3, seed: int = 0) -> np.ndarray:
    """Model points: a mesh (.stl/.obj/.ply/.off) sampled on its surface, or a cloud (.ply/.npy/.npz/.xyz)."""
    return read_cloud(path, "model", spacing, seed, exts=tuple(dict.fromkeys(MESH_EXTS + CLOUD_EXTS)))


def read_scene(path) -> np.ndarray:
    return read_cloud(path, "scene")


def diameter(points: np.ndarray, max_points: int = 2048) -> float:
    """Largest distance between two points (on an evenly strided subset above ``max_points``)."""
    p = np.asarray(points, dtype=np.float64)[:: max(1, len(points) // max_points)]
    return float(np.sqrt(((p[:, None, :] - p[None, :, :]) ** 2).sum(-1).max()))


def check_units(model_points: np.ndarray, scene_points: np.ndarray, voxel_size: float, config_name: str,
                min_voxels: float = 5.0, max_voxels: float = 1000.0) -> float:
    """The model's diameter, after checking it spans [min_voxels, max_voxels] voxels of the config (its parts
    span 15-50); raises :class:`InputError` naming the likely unit problem and the ``--scale`` fix."""
    d = diameter(model_points)
    n = d / voxel_size
    hint = (f"the model is {d:.4g} units across = {n:.3g} voxels of config {config_name!r} "
            f"(voxel {voxel_size} m; its parts span about 15-50 voxels)")
    if n > max_voxels:
        guess = 0.001 if n > 5000 else 0.01
        raise InputError(f"{hint}: the files look like they are in millimetres or centimetres, not metres; "
                         f"pass --scale {guess} (or convert them)")
    if n < min_voxels:
        raise InputError(f"{hint}: the model is too small for this config; check the units (metres expected) "
                         "or pass --scale")
    ext = np.ptp(scene_points, axis=0).max()
    if ext < 0.5 * d:
        raise InputError(f"the scene is only {ext:.4g} units across, smaller than the model ({d:.4g}); "
                         "are the two files in the same units?")
    return d


def write_ply(path, points: np.ndarray, colors: np.ndarray | None = None) -> None:
    """Binary little-endian PLY of (N, 3) points and optional (N, 3) uint8 colours."""
    pts = np.asarray(points, dtype=np.float32)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {len(pts)}",
              "property float x", "property float y", "property float z"]
    if colors is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
        header += ["property uchar red", "property uchar green", "property uchar blue"]
    rec = np.empty(len(pts), dtype=fields)
    rec["x"], rec["y"], rec["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    if colors is not None:
        c = np.asarray(colors, dtype=np.uint8)
        rec["red"], rec["green"], rec["blue"] = c[:, 0], c[:, 1], c[:, 2]
    Path(path).write_bytes(("\n".join(header + ["end_header"]) + "\n").encode() + rec.tobytes())


def overlay(scene_points: np.ndarray, model_points: np.ndarray, poses: np.ndarray):
    """Scene points (label -1) and each posed model (label k): ``(points, labels)`` for the pictures."""
    pts = [np.asarray(scene_points, dtype=np.float64)]
    labels = [np.full(len(scene_points), -1, dtype=np.int64)]
    m = np.asarray(model_points, dtype=np.float64)
    for k, T in enumerate(np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)):
        pts.append(m @ T[:3, :3].T + T[:3, 3])
        labels.append(np.full(len(m), k, dtype=np.int64))
    return np.concatenate(pts), np.concatenate(labels)


def save_overlay(path, scene_points, model_points, poses, width: int = 640) -> None:
    """Write the overlay as .png (top-down picture, one colour per registered model) or .ply (coloured)."""
    from miretr_fast.data.render_png import _palette, render_scene, write_png

    pts, labels = overlay(scene_points, model_points, poses)
    p = Path(path)
    if p.suffix.lower() == ".png":
        write_png(p, render_scene(pts, labels, width))
    elif p.suffix.lower() == ".ply":
        pal = (_palette(max(int(labels.max()) + 1, 1)) * 255).astype(np.uint8)
        cols = np.where(labels[:, None] >= 0, pal[np.maximum(labels, 0)], np.uint8(150))
        write_ply(p, pts, cols)
    else:
        raise InputError(f"overlay {p}: unsupported extension {p.suffix!r}; expected .png or .ply")


def write_json(path, obj) -> None:
    Path(path).write_text(json.dumps(obj, indent=1))
