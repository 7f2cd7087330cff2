"""Ground truth the losses need, per (scene, model) pair, from the pyramid and the GT poses (notes sections
2, 6; paper appendix). Scene = "ref", model = "src"; poses map model -> scene. All indices are local to the
pair's clouds at the stated stage. Nearest-neighbour searches go through ``miretr_fast.ops.knn`` /
``radius_search``, so they run on the data's device and backend.
"""
from __future__ import annotations

import torch

from miretr_fast import ops


def apply_poses(poses: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """(K, 4, 4) poses applied to (N, 3) points -> (K, N, 3)."""
    return torch.einsum("kij,nj->kni", poses[:, :3, :3], points) + poses[:, None, :3, 3]


def point_to_node(points: torch.Tensor, nodes: torch.Tensor, patch_size: int, backend=None):
    """Point-to-node partition (the authors' variant): each point goes to its nearest node; each node keeps,
    of its ``patch_size`` nearest points, those assigned to it.

    Returns ``point_node`` (Np,) int64, ``patch_idx`` (Nn, patch_size) int64 padded with Np, ``patch_mask``
    (Nn, patch_size) bool."""
    _, nearest = ops.knn(points, nodes, 1, backend=backend)
    point_node = nearest[:, 0]
    _, patch = ops.knn(nodes, points, patch_size, backend=backend)
    n = points.shape[0]
    valid = patch < n
    owner = torch.full_like(patch, -1)
    owner[valid] = point_node[patch[valid]]
    mask = valid & (owner == torch.arange(nodes.shape[0], device=nodes.device)[:, None])
    patch = torch.where(mask, patch, torch.full_like(patch, n))
    return point_node, patch, mask


def node_instance_labels(ref_nodes: torch.Tensor, src_nodes: torch.Tensor, poses: torch.Tensor, radius: float,
                         backend=None) -> torch.Tensor:
    """(Nr,) int64: the instance whose posed model superpoint is nearest to each scene superpoint, if it is
    closer than ``radius`` (the superpoint voxel, 8 v), else -1."""
    moved = apply_poses(poses, src_nodes).reshape(-1, 3)
    d2, idx = ops.knn(ref_nodes, moved, 1, backend=backend)
    label = idx[:, 0] // src_nodes.shape[0]
    return torch.where(d2[:, 0] < radius * radius, label, torch.full_like(label, -1))


def _patch_points(points: torch.Tensor, patch: torch.Tensor) -> torch.Tensor:
    padded = torch.cat([points, points.new_zeros((1, 3))])
    return padded[patch]


def node_correspondences(ref_points, src_points, ref_nodes, src_nodes, ref_patch, ref_mask, src_patch, src_mask,
                         poses, point_radius: float, voxel: float, min_overlap: float = 0.05, chunk: int = 2048):
    """GT superpoint correspondences with overlap ratios, per GT instance, concatenated.

    A pair (scene node i, model node j) is a candidate under pose k when the node distance is below the
    sum of the two patch radii plus ``voxel``; its overlap is the mean of the fractions of scene and posed
    model patch points that have a point of the other patch within ``point_radius``. Pairs with overlap >
    ``min_overlap`` are kept.

    Returns ``corr`` (P, 2) int64 [scene node, model node], ``overlap`` (P,) float, ``instance`` (P,) int64.
    """
    dev = ref_points.device
    ref_pp = _patch_points(ref_points, ref_patch)  # (Nr, S, 3)
    ref_rad = torch.where(ref_mask, (ref_pp - ref_nodes[:, None]).norm(dim=-1), ref_pp.new_zeros(())).amax(1)
    src_pp0 = _patch_points(src_points, src_patch)
    src_rad = torch.where(src_mask, (src_pp0 - src_nodes[:, None]).norm(dim=-1), src_pp0.new_zeros(())).amax(1)
    out_c, out_o, out_k = [], [], []
    for k in range(poses.shape[0]):
        moved_nodes = apply_poses(poses[k:k + 1], src_nodes)[0]
        dist = torch.cdist(ref_nodes.double(), moved_nodes.double(), compute_mode="donot_use_mm_for_euclid_dist")
        ii, jj = torch.nonzero(dist < (ref_rad[:, None] + src_rad[None, :] + voxel).double(), as_tuple=True)
        if ii.numel() == 0:
            continue
        moved_pp = apply_poses(poses[k:k + 1], src_pp0.reshape(-1, 3))[0].reshape(src_pp0.shape)
        for a in range(0, ii.numel(), chunk):
            i, j = ii[a:a + chunk], jj[a:a + chunk]
            rp, sp = ref_pp[i], moved_pp[j]
            rm, sm = ref_mask[i], src_mask[j]
            d2 = ((rp[:, :, None, :] - sp[:, None, :, :]) ** 2).sum(-1)
            close = (d2 < point_radius**2) & rm[:, :, None] & sm[:, None, :]
            ref_ratio = close.any(2).sum(1) / rm.sum(1).clamp(min=1)
            src_ratio = close.any(1).sum(1) / sm.sum(1).clamp(min=1)
            overlap = 0.5 * (ref_ratio + src_ratio)
            keep = overlap > min_overlap
            out_c.append(torch.stack([i[keep], j[keep]], 1))
            out_o.append(overlap[keep].to(ref_points.dtype))
            out_k.append(torch.full((int(keep.sum()),), k, dtype=torch.int64, device=dev))
    if not out_c:
        return (torch.zeros((0, 2), dtype=torch.int64, device=dev), ref_points.new_zeros(0),
                torch.zeros(0, dtype=torch.int64, device=dev))
    return torch.cat(out_c), torch.cat(out_o), torch.cat(out_k)


def point_correspondences(ref_points, src_points, poses, radius: float, limit: int = 4, backend=None):
    """Scene/model point pairs closer than ``radius`` under some GT pose (at most ``limit`` model points per
    scene point and pose, the closest). Returns ``corr`` (C, 2) int64 [scene point, model point] and
    ``instance`` (C,) int64."""
    m = src_points.shape[0]
    out_c, out_k = [], []
    for k in range(poses.shape[0]):
        moved = apply_poses(poses[k:k + 1], src_points)[0]
        nb = ops.radius_search(ref_points, moved, torch.tensor([ref_points.shape[0]], device=ref_points.device),
                               torch.tensor([m], device=ref_points.device), radius, limit, backend=backend)
        i, c = torch.nonzero(nb < m, as_tuple=True)
        out_c.append(torch.stack([i, nb[i, c]], 1))
        out_k.append(torch.full((i.numel(),), k, dtype=torch.int64, device=ref_points.device))
    return torch.cat(out_c), torch.cat(out_k)


def knn_instance_masks(nodes: torch.Tensor, labels: torch.Tensor, k: int, backend=None):
    """kNN graph of the scene superpoints (self included) and its GT instance masks.

    Returns ``knn`` (Nn, k) int64 padded with Nn and ``masks`` (Nn, k) bool: True where the neighbour has the
    anchor's instance label (background anchors: background neighbours), False for padding."""
    _, idx = ops.knn(nodes, nodes, k, backend=backend)
    n = nodes.shape[0]
    padded = torch.cat([labels, labels.new_full((1,), -2)])
    masks = (padded[idx] == labels[:, None]) & (idx < n)
    return idx, masks
