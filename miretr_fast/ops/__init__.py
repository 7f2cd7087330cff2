"""The public op API: validation + dispatch to a backend ("torch" reference or "warp" kernels).

Model and pipeline code calls these functions only, never a kernel directly, so switching the backend
(:func:`set_backend`, :func:`use_backend`, or per call ``backend=``) swaps every kernel at once.
"""
from ._dispatch import (BACKENDS, BackendError, backend_available, get_backend, prepare_graph_capture,
                        resolve_backend, set_backend, use_backend)
from ._validate import trusted_inputs
from .attention import masked_local_attention
from .geodesic import geodesic_distances
from .grid_subsample import grid_subsample
from .group_norm import group_norm
from .neighbors import knn, radius_count, radius_search  # noqa: I001
from .partition import point_to_node_partition
from .pyramid import Pyramid, calibrate_neighbor_limits, precompute_pyramid
from .kpconv import kpconv, max_pool, nearest_upsample
from .matching import mutual_topk
from .poses import add_metric, count_inliers, pairwise_add, refine_poses, transform_points
from .procrustes import weighted_procrustes
from .sinkhorn import log_sinkhorn

__all__ = [
    "BACKENDS",
    "BackendError",
    "backend_available",
    "get_backend",
    "prepare_graph_capture",
    "resolve_backend",
    "set_backend",
    "use_backend",
    "trusted_inputs",
    "grid_subsample",
    "group_norm",
    "radius_search", "radius_count", "knn", "point_to_node_partition",
    "Pyramid", "precompute_pyramid", "calibrate_neighbor_limits",
    "masked_local_attention",
    "geodesic_distances",
    "kpconv",
    "max_pool",
    "nearest_upsample",
    "weighted_procrustes",
    "transform_points",
    "count_inliers",
    "pairwise_add",
    "refine_poses",
    "add_metric",
    "log_sinkhorn",
    "mutual_topk",
]
