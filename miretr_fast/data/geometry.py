"""Small numpy/torch geometry helpers of the scene generator: voxel barycenters, nearest neighbours,
random rotations, rigid transforms."""
from __future__ import annotations

import numpy as np
import torch


def voxel_downsample(points: np.ndarray, voxel: float, labels: np.ndarray | None = None, origin=None):
    """Barycenter per occupied voxel, grouped separately per label (points of two instances never merge).

    Same voxel rule as :func:`miretr_fast.ops.grid_subsample` (origin ``floor(min / v) * v``, output sorted
    by (label, z, y, x)). Args: points (N, 3) float, labels (N,) int or None, origin: (3,) grid corner below
    every point, or None for the data-driven corner. Returns (M, 3) float64 and (M,) int64 labels (all -1
    when ``labels`` is None).
    """
    points = np.asarray(points, dtype=np.float64)
    if labels is None:
        labels = np.full(len(points), -1, dtype=np.int64)
    labels = np.asarray(labels, dtype=np.int64)
    if len(points) == 0:
        return np.zeros((0, 3)), np.zeros(0, dtype=np.int64)
    if origin is None:
        origin = np.floor(points.min(0) / voxel) * voxel
    idx = np.floor((points - origin) / voxel).astype(np.int64)
    dims = idx.max(0) + 1
    lab = labels - labels.min()
    key = ((lab * dims[2] + idx[:, 2]) * dims[1] + idx[:, 1]) * dims[0] + idx[:, 0]
    uniq, inverse = np.unique(key, return_inverse=True)
    count = np.bincount(inverse, minlength=len(uniq)).astype(np.float64)
    out = np.stack([np.bincount(inverse, weights=points[:, d], minlength=len(uniq)) for d in range(3)], 1)
    out_labels = np.zeros(len(uniq), dtype=np.int64)
    out_labels[inverse] = labels
    return out / count[:, None], out_labels


def nearest(queries: np.ndarray, support: np.ndarray, chunk: int = 4096) -> tuple[np.ndarray, np.ndarray]:
    """Euclidean distance (Nq,) float64 and index (Nq,) int64 of each query's nearest support point
    (brute force in float64 from coordinate differences; inf / -1 when ``support`` is empty)."""
    q = torch.as_tensor(np.asarray(queries, dtype=np.float64))
    s = torch.as_tensor(np.asarray(support, dtype=np.float64))
    if len(s) == 0:
        return np.full(len(q), np.inf), np.full(len(q), -1, dtype=np.int64)
    dist, idx = [], []
    step = max(1, chunk * 4096 // max(len(s), 1))
    for a in range(0, len(q), step):
        d = torch.cdist(q[a:a + step], s, compute_mode="donot_use_mm_for_euclid_dist")
        m, i = d.min(1)
        dist.append(m)
        idx.append(i)
    if not dist:
        return np.zeros(0), np.zeros(0, dtype=np.int64)
    return torch.cat(dist).numpy(), torch.cat(idx).numpy()


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """Uniform random rotation (3, 3) float64 (normalised Gaussian quaternion)."""
    q = rng.normal(size=4)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation matrix (3, 3) about a unit ``axis`` by ``angle`` radians (Rodrigues)."""
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * (k @ k)


def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """A rotation taking unit vector ``a`` onto unit vector ``b``."""
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    v = np.cross(a, b)
    s, c = np.linalg.norm(v), float(np.dot(a, b))
    if s < 1e-12:
        if c > 0:
            return np.eye(3)
        perp = np.array([1.0, 0, 0]) if abs(a[0]) < 0.9 else np.array([0, 1.0, 0])
        return axis_angle(np.cross(a, perp), np.pi)
    return axis_angle(v / s, np.arctan2(s, c))


def make_pose(rotation: np.ndarray, translation) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3] = rotation
    pose[:3, 3] = translation
    return pose


def transform(pose: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a (4, 4) rigid transform to (N, 3) points."""
    return points @ pose[:3, :3].T + pose[:3, 3]
