"""Small numpy/torch geometry helpers of the scene generator: voxel barycenters, nearest neighbours,
random rotations, rigid transforms."""
from __future__ import annotations

import math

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


# ----------------------------------------------------------------- host-independent rotations
# The bin pile is built from these: every value below comes from IEEE-754 basic operations (+ - * / sqrt) in a
# fixed order on Python floats or elementwise numpy ufuncs, never from BLAS/LAPACK (matmul, dot, norm, eigh)
# or numpy/libm transcendentals, whose results differ in the last bits between CPUs (SIMD and FMA code paths
# chosen at run time). So the same seed gives bit-identical poses on every machine.

_PIO2_HI = 1.57079632673412561417e+00  # pi/2 in two parts (fdlibm's pio2_1, pio2_1t): k * _PIO2_HI is exact
_PIO2_LO = 6.07710050650619224932e-11
_SIN_C = [(-1) ** i / float(math.factorial(2 * i + 1)) for i in range(9)]  # Taylor terms up to r^17
_COS_C = [(-1) ** i / float(math.factorial(2 * i)) for i in range(10)]  # up to r^18


def sincos(x: float) -> tuple[float, float]:
    """(sin x, cos x) for |x| < 1e6, accurate to ~1 ulp, bit-identical on every machine (basic float ops only:
    Cody-Waite reduction to [-pi/4, pi/4], Taylor polynomials by Horner's rule)."""
    x = float(x)
    k = int(round(x * (2.0 / math.pi)))
    r = (x - k * _PIO2_HI) - k * _PIO2_LO
    r2 = r * r
    s = _SIN_C[-1]
    for c in reversed(_SIN_C[:-1]):
        s = s * r2 + c
    s = s * r
    co = _COS_C[-1]
    for c in reversed(_COS_C[:-1]):
        co = co * r2 + c
    return ((s, co), (co, -s), (-s, -co), (-co, s))[k % 4]


def _unit3(v) -> tuple[float, float, float]:
    x, y, z = (float(t) for t in v)
    n = math.sqrt((x * x + y * y) + z * z)
    return x / n, y / n, z / n


def matmul3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """3x3 product a @ b summed in a fixed order (no BLAS), float64."""
    a, b = np.asarray(a, dtype=np.float64).tolist(), np.asarray(b, dtype=np.float64).tolist()
    return np.array([[(a[i][0] * b[0][j] + a[i][1] * b[1][j]) + a[i][2] * b[2][j] for j in range(3)]
                     for i in range(3)])


def rotate_columns(points: np.ndarray, rotation: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """x, y, z columns (each (N,) float64) of ``points @ rotation.T`` from elementwise products in a fixed order.

    ``points`` may also be a tuple of three (N,) columns (contiguous columns are faster)."""
    if isinstance(points, tuple):
        c0, c1, c2 = points
    else:
        p = np.asarray(points, dtype=np.float64)
        c0, c1, c2 = np.ascontiguousarray(p[:, 0]), np.ascontiguousarray(p[:, 1]), np.ascontiguousarray(p[:, 2])
    r = np.asarray(rotation, dtype=np.float64).tolist()
    return tuple((c0 * r[j][0] + c1 * r[j][1]) + c2 * r[j][2] for j in range(3))


def transform_exact(pose: np.ndarray, points: np.ndarray) -> np.ndarray:
    """:func:`transform` from basic float operations in a fixed order: the same bits on every machine."""
    x, y, z = rotate_columns(points, pose[:3, :3])
    t = np.asarray(pose[:3, 3], dtype=np.float64).tolist()
    return np.stack([x + t[0], y + t[1], z + t[2]], 1)


def symmetric_eig3(m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eigenvalues (3,) ascending and unit eigenvectors (columns of a (3, 3)) of a symmetric 3x3 matrix.

    Cyclic Jacobi rotations on Python floats (sqrt and basic operations only), so unlike LAPACK's ``eigh`` the
    result, including each eigenvector's sign, is the same on every machine."""
    a = [[float(m[i][j]) for j in range(3)] for i in range(3)]
    v = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
    for _ in range(32):
        off = (a[0][1] * a[0][1] + a[0][2] * a[0][2]) + a[1][2] * a[1][2]
        scale = (a[0][0] * a[0][0] + a[1][1] * a[1][1]) + a[2][2] * a[2][2]
        if off <= 1e-36 * scale or off == 0.0:
            break
        for p, q in ((0, 1), (0, 2), (1, 2)):
            apq = a[p][q]
            if apq == 0.0:
                continue
            theta = (a[q][q] - a[p][p]) / (2.0 * apq)
            if abs(theta) > 1e150:
                t = 0.5 / theta
            else:
                t = (1.0 if theta >= 0 else -1.0) / (abs(theta) + math.sqrt(theta * theta + 1.0))
            c = 1.0 / math.sqrt(t * t + 1.0)
            s = t * c
            a[p][p] -= t * apq
            a[q][q] += t * apq
            a[p][q] = a[q][p] = 0.0
            r = 3 - p - q  # the third index
            arp, arq = a[r][p], a[r][q]
            a[r][p] = a[p][r] = c * arp - s * arq
            a[r][q] = a[q][r] = s * arp + c * arq
            for row in v:
                vp, vq = row[p], row[q]
                row[p] = c * vp - s * vq
                row[q] = s * vp + c * vq
    order = sorted(range(3), key=lambda i: (a[i][i], i))
    w = np.array([a[i][i] for i in order])
    vecs = np.array([[v[r][i] for i in order] for r in range(3)])
    return w, vecs


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """Uniform random rotation (3, 3) float64 (normalised Gaussian quaternion; host-independent arithmetic)."""
    q0, q1, q2, q3 = (float(t) for t in rng.normal(size=4))
    n = math.sqrt(((q0 * q0 + q1 * q1) + q2 * q2) + q3 * q3)
    w, x, y, z = q0 / n, q1 / n, q2 / n, q3 / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def _rodrigues(u: tuple[float, float, float], s: float, c: float) -> np.ndarray:
    """cos I + sin [u]x + (1 - cos) u u^T for a unit axis u."""
    x, y, z = u
    k = 1.0 - c
    return np.array([
        [c + k * x * x, k * x * y - s * z, k * x * z + s * y],
        [k * y * x + s * z, c + k * y * y, k * y * z - s * x],
        [k * z * x - s * y, k * z * y + s * x, c + k * z * z],
    ])


def axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation matrix (3, 3) about ``axis`` (normalised here) by ``angle`` radians (Rodrigues; host-independent)."""
    s, c = sincos(angle)
    return _rodrigues(_unit3(axis), s, c)


def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """A rotation taking unit vector ``a`` onto unit vector ``b`` (host-independent arithmetic)."""
    a, b = _unit3(a), _unit3(b)
    v = (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])
    s = math.sqrt((v[0] * v[0] + v[1] * v[1]) + v[2] * v[2])
    c = (a[0] * b[0] + a[1] * b[1]) + a[2] * b[2]
    if s < 1e-12:
        if c > 0:
            return np.eye(3)
        perp = (1.0, 0.0, 0.0) if abs(a[0]) < 0.9 else (0.0, 1.0, 0.0)
        u = _unit3((a[1] * perp[2] - a[2] * perp[1], a[2] * perp[0] - a[0] * perp[2], a[0] * perp[1] - a[1] * perp[0]))
        return _rodrigues(u, 0.0, -1.0)  # half turn about an axis perpendicular to a
    return _rodrigues((v[0] / s, v[1] / s, v[2] / s), s, c)


def make_pose(rotation: np.ndarray, translation) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3] = rotation
    pose[:3, 3] = translation
    return pose


def transform(pose: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a (4, 4) rigid transform to (N, 3) points."""
    return points @ pose[:3, :3].T + pose[:3, 3]
