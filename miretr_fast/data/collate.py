"""Collate (scene, model) pairs into a stacked batch with its preprocessing pyramid and ground truth.

Clouds are stacked pair by pair: ``[scene_0, model_0, scene_1, model_1, ...]`` (lengths (2B,) per stage),
as GeoTransformer stacks ref then src. The pyramid comes from :func:`miretr_fast.ops.precompute_pyramid`
(radius ``radius_factor * v`` at stage 0, voxel and radius doubling per stage). The ground truth of each pair
uses stage 1 points (2 v, the fine-matching level) and the last stage's superpoints (8 v), as the authors do.
"""
from __future__ import annotations

import torch

from miretr_fast import ops
from . import ground_truth as gt
from .config import DataConfig


def pair_ground_truth(ref_m, src_m, ref_c, src_c, poses, config: DataConfig, backend=None) -> dict:
    """Ground truth of one pair from its stage-1 points and superpoints (see :mod:`.ground_truth`)."""
    v = config.voxel_size
    _, ref_patch, ref_mask = gt.point_to_node(ref_m, ref_c, config.patch_size, backend)
    _, src_patch, src_mask = gt.point_to_node(src_m, src_c, config.patch_size, backend)
    labels = gt.node_instance_labels(ref_c, src_c, poses, config.superpoint_voxel, backend)
    corr, overlap, inst = gt.node_correspondences(ref_m, src_m, ref_c, src_c, ref_patch, ref_mask, src_patch,
                                                  src_mask, poses, point_radius=v, voxel=v)
    pcorr, pinst = gt.point_correspondences(ref_m, src_m, poses, config.matching_radius, backend=backend)
    knn, masks = gt.knn_instance_masks(ref_c, labels, config.superpoint_knn, backend)
    return {
        "ref_patch": ref_patch, "ref_patch_mask": ref_mask, "src_patch": src_patch, "src_patch_mask": src_mask,
        "node_labels": labels, "node_corr": corr, "node_corr_overlap": overlap, "node_corr_instance": inst,
        "point_corr": pcorr, "point_corr_instance": pinst, "node_knn": knn, "node_knn_mask": masks,
    }


def collate(batch: list[dict], config: DataConfig = DataConfig(), device=None, backend=None) -> dict:
    """Stack items of :class:`~miretr_fast.data.dataset.SyntheticSceneDataset` and build pyramid + GT.

    Returns a dict with ``pyramid`` (the :func:`ops.precompute_pyramid` result), ``stage_lengths`` (its
    ``lengths`` as host ints: one list per stage, one int per cloud), ``features`` (N0, 1) ones,
    ``poses`` / ``symmetric`` / ``diameter`` / ``labels`` (stage-0 scene labels) / ``model_points`` as lists
    of per-pair tensors, and ``gt``: one dict per pair (keys of :func:`pair_ground_truth`).
    """
    if not batch:
        raise ValueError("batch must contain at least one scene")
    dev = torch.device(device) if device is not None else batch[0]["points"].device
    clouds, lengths = [], []
    for item in batch:
        clouds += [item["points"], item["model_points"]]
        lengths += [len(item["points"]), len(item["model_points"])]
    points = torch.cat(clouds).to(dev, torch.float32)
    lengths = torch.tensor(lengths, dtype=torch.int64, device=dev)
    v = config.voxel_size
    pyramid = ops.precompute_pyramid(points, lengths, config.num_stages, v, config.radius_factor * v,
                                     list(config.neighbor_limits), backend=backend)
    # every stage's cloud sizes as host ints, in one read here (the data side) so that the model need not
    # read them back from the device in the training step (a synchronisation there)
    stage_lengths = [[int(v) for v in row] for row in torch.stack(pyramid.lengths).tolist()]
    stage_m = list(torch.split(pyramid.points[1], stage_lengths[1]))
    stage_c = list(torch.split(pyramid.points[-1], stage_lengths[-1]))
    gts = []
    for b, item in enumerate(batch):
        poses = item["poses"].to(dev, torch.float32)
        gts.append(pair_ground_truth(stage_m[2 * b], stage_m[2 * b + 1], stage_c[2 * b], stage_c[2 * b + 1],
                                     poses, config, backend))
    return {
        "pyramid": pyramid,
        "stage_lengths": stage_lengths,
        "features": torch.ones((points.shape[0], 1), device=dev),
        "poses": [item["poses"].to(dev) for item in batch],
        "labels": [item["labels"].to(dev) for item in batch],
        "model_points": [item["model_points"].to(dev) for item in batch],
        "symmetric": torch.tensor([item["symmetric"] for item in batch], device=dev),
        "diameter": torch.tensor([item["diameter"] for item in batch], device=dev),
        "gt": gts,
    }


def move_batch(batch, device):
    """``batch`` (nested dicts / lists / tuples of tensors and :class:`ops.Pyramid`) with every tensor on
    ``device``; other values unchanged."""
    if torch.is_tensor(batch):
        return batch.to(device)
    if isinstance(batch, dict):
        return {k: move_batch(v, device) for k, v in batch.items()}
    if isinstance(batch, (list, tuple)):
        return type(batch)(move_batch(v, device) for v in batch)
    if hasattr(batch, "to") and hasattr(batch, "points"):  # ops.Pyramid
        return batch.to(device)
    return batch


class Collate:
    """Picklable collate for a ``DataLoader``: ``DataLoader(ds, collate_fn=Collate(config, device))``."""

    def __init__(self, config: DataConfig = DataConfig(), device=None, backend=None):
        self.config, self.device, self.backend = config, device, backend

    def __call__(self, batch: list[dict]) -> dict:
        return collate(batch, self.config, self.device, self.backend)


class HostCollate(Collate):
    """Collate on ``device`` (a DataLoader worker's GPU, say), then hand the batch over on the CPU: a worker
    process returns it through shared CPU memory, not CUDA IPC, and the trainer moves it to its device."""

    def __call__(self, batch: list[dict]) -> dict:
        return move_batch(super().__call__(batch), "cpu")
