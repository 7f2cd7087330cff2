"""Public pose kernels of candidate selection: transform, inlier counting, ADD/ADD-S, iterative refinement.

Poses are batched: ``R`` (C, 3, 3) and ``t`` (C, 3), float32/float64, acting as ``x -> R @ x + t``.
Only :func:`transform_points` is differentiable; the others return counts, masks and metrics (no gradient).
"""
from __future__ import annotations

import torch

from . import _validate as check
from ._dispatch import dispatch
from .procrustes import correspondences, correspondences_deferred

# ADD/ADD-S use |T_a p - T_b q| = |R_b^T (T_a p - t_b) - q|, which needs rotations: R^T R = I to this tolerance.
ROTATION_TOL = 1e-3


def _poses(rot: object, trans: object, rot_name: str = "R", trans_name: str = "t", finite: bool = True):
    rot = check.float_tensor(rot, rot_name, (None, 3, 3), finite=finite)
    trans = check.float_tensor(trans, trans_name, (rot.shape[0], 3), finite=finite)
    check.same_dtype(rot.dtype, **{trans_name: trans})
    check.same_device(rot.device, **{trans_name: trans})
    return rot, trans


def _rotations(rot: torch.Tensor, name: str) -> None:
    if rot.shape[0] == 0 or not check.values_checked():
        return
    eye = torch.eye(3, dtype=rot.dtype, device=rot.device)
    err = (rot.transpose(1, 2) @ rot - eye).abs().amax()
    det = (rot[:, 0] * torch.linalg.cross(rot[:, 1], rot[:, 2], dim=-1)).sum(-1).amin()  # no batched LU
    err_h, det_h = torch.stack([err, det]).tolist()  # one device-to-host read
    if not err_h <= ROTATION_TOL or not det_h > 0:
        err = err_h
        raise ValueError(f"{name} must hold rotation matrices (R^T R = I, det R = +1), max |R^T R - I| = {float(err):.3g}")


def _model_points(points: object, dtype: torch.dtype, device: torch.device, finite: bool = True) -> torch.Tensor:
    points = check.float_tensor(points, "model_points", (None, 3), finite=finite)
    check.same_dtype(dtype, model_points=points)
    check.same_device(device, model_points=points)
    if points.shape[0] == 0:
        raise ValueError("model_points must hold at least one point")
    return points


def _finite(**tensors: torch.Tensor) -> None:
    for name, x in tensors.items():
        check.float_tensor(x, name, tuple(x.shape))


def _flag(x: object, name: str) -> bool:
    if not isinstance(x, bool):
        raise TypeError(f"{name} must be a bool, got {type(x).__name__}")
    return x


def transform_points(R: torch.Tensor, t: torch.Tensor, points: torch.Tensor, *, backend: str | None = None):
    """Apply C poses to points: ``out[c, p] = R[c] @ points[p] + t[c]``.

    Args:
        R: (C, 3, 3), t: (C, 3) float32/float64 (any matrices, not only rotations).
        points: (P, 3) shared by all poses, or (C, P, 3) one set per pose; same dtype and device.
    Returns:
        (C, P, 3). Differentiable in R, t and points.
    """
    R, t = _poses(R, t, finite=False)
    points = check.tensor(points, "points")
    shape = (None, 3) if points.dim() == 2 else (R.shape[0], None, 3)
    points = check.float_tensor(points, "points", shape, finite=False)
    check.same_dtype(R.dtype, points=points)
    check.same_device(R.device, points=points)
    impl = dispatch(backend, R.device, "poses", "transform_points")
    entry = check.device_checked_entry(impl)
    if entry is not None:
        return entry(R, t, points)  # the backend checks finiteness on the device, one host read
    _finite(R=R, t=t, points=points)
    return impl(R, t, points)


def count_inliers(R, t, src, ref, tau, return_mask: bool = False, *, backend: str | None = None):
    """Inliers of every pose over one shared correspondence set: ``|R[c] @ src[p] + t[c] - ref[p]| < tau``
    (computed as residual^2 < tau^2).

    Args:
        R: (C, 3, 3), t: (C, 3); src, ref: (P, 3) correspondences; all float32/float64 of one dtype and device.
        tau: inlier radius, finite > 0.
        return_mask: also return the (C, P) bool inlier mask.
    Returns:
        (C,) int64 counts [, (C, P) bool mask]. Not differentiable.
    """
    R, t = _poses(R, t, finite=False)
    src = check.float_tensor(src, "src", (None, 3), finite=False)
    ref = check.float_tensor(ref, "ref", tuple(src.shape), finite=False)
    check.same_dtype(R.dtype, src=src, ref=ref)
    check.same_device(R.device, src=src, ref=ref)
    tau = check.positive_float(tau, "tau")
    return_mask = _flag(return_mask, "return_mask")
    impl = dispatch(backend, R.device, "poses", "count_inliers")
    entry = check.device_checked_entry(impl)
    if entry is not None:
        return entry(R, t, src, ref, tau, return_mask)  # finiteness checked inside the kernel
    _finite(R=R, t=t, src=src, ref=ref)
    return impl(R, t, src, ref, tau, return_mask)


def pairwise_add(R, t, model_points, symmetric: bool = False, *, backend: str | None = None):
    """ADD (or ADD-S) distance matrix between C poses on a model cloud, for pose NMS.

    Entry (a, b) is ``mean_p |T_a p - T_b p|`` (ADD; symmetric matrix, zero diagonal) or, with
    ``symmetric=True``, ``mean_p min_q |T_a p - T_b q|`` (ADD-S for symmetric objects; not a symmetric
    matrix in general; O(C^2 P^2) work).

    Args:
        R: (C, 3, 3) rotations, t: (C, 3); model_points: (P >= 1, 3); one float dtype and device.
    Returns:
        (C, C) in that dtype. Not differentiable. For float32 ADD the Warp backend expands each pair's squared
        distance (the rotation-axis or the general quadratic form, ``bindings.poses.ADD_AXIS``): within ~3e-6
        relative of the float64 definition, and bitwise symmetric.
    """
    R, t = _poses(R, t, finite=False)
    points = _model_points(model_points, R.dtype, R.device, finite=False)
    symmetric = _flag(symmetric, "symmetric")
    impl = dispatch(backend, R.device, "poses", "pairwise_add")
    entry = check.device_checked_entry(impl)
    if entry is not None:
        return entry(R, t, points, symmetric)  # data checks on the device, one host read
    _finite(R=R, t=t)
    _rotations(R, "R")
    _finite(model_points=points)
    return impl(R, t, points, symmetric)


def add_metric(R_est, t_est, R_gt, t_gt, model_points, symmetric: bool = False, *, backend: str | None = None):
    """ADD / ADD-S error of paired poses: ``mean_p |T_gt p - T_est p|`` or ``mean_p min_q |T_gt p - T_est q|``.

    Args:
        R_est, R_gt: (C, 3, 3) rotations; t_est, t_gt: (C, 3); model_points: (P >= 1, 3).
    Returns:
        (C,) in the input dtype. Not differentiable.
    """
    R_est, t_est = _poses(R_est, t_est, "R_est", "t_est", finite=False)
    R_gt, t_gt = _poses(R_gt, t_gt, "R_gt", "t_gt", finite=False)
    check.check_shape(R_gt, "R_gt", tuple(R_est.shape))
    check.same_dtype(R_est.dtype, R_gt=R_gt)
    check.same_device(R_est.device, R_gt=R_gt)
    points = _model_points(model_points, R_est.dtype, R_est.device, finite=False)
    symmetric = _flag(symmetric, "symmetric")
    impl = dispatch(backend, R_est.device, "poses", "add_metric")
    entry = check.device_checked_entry(impl)
    if entry is not None:
        return entry(R_est, t_est, R_gt, t_gt, points, symmetric)  # data checks on the device
    _finite(R_est=R_est, t_est=t_est, R_gt=R_gt, t_gt=t_gt)
    _rotations(R_est, "R_est")
    _rotations(R_gt, "R_gt")
    _finite(model_points=points)
    return impl(R_est, t_est, R_gt, t_gt, points, symmetric)


def refine_poses(
    R, t, src, ref, weights, lengths, tau, num_iters: int = 5, *, min_inliers: int = 3, backend: str | None = None
):
    """Iterative inlier refinement of every candidate (one launch on the warp backend).

    ``num_iters`` times: the inliers of the current pose (``|R src_i + t - ref_i| < tau`` over the candidate's
    own correspondences) get weight ``weights_i``, the others 0, and the weighted Procrustes fit is redone; a
    candidate with fewer than ``min_inliers`` positive-weight inliers keeps its current pose (a fit on fewer
    than 3 points leaves the rotation undetermined).

    Args:
        R: (C, 3, 3), t: (C, 3) initial poses.
        src, ref, weights, lengths: the candidates' correspondences as in
            :func:`miretr_fast.ops.weighted_procrustes`: stacked (P, 3), (P, 3), (P,) with lengths (C,), or padded
            (C, P, 3), (C, P, 3), (C, P) with ``lengths=None``.
        tau: inlier radius, finite > 0.
        num_iters: number of refits, >= 0 (0 returns the input poses and their inlier counts).
        min_inliers: least number of positive-weight inliers a refit needs, >= 1 (default 3).
    Returns:
        R (C, 3, 3), t (C, 3) and inlier_counts (C,) int64 of the returned poses (points of the segment with
        residual < tau, whatever their weight). Not differentiable.
    """
    src, ref, weights, lengths, stride = correspondences_deferred(src, ref, weights, lengths)
    R, t = _poses(R, t, finite=False)
    num = lengths.numel() if lengths is not None else (src.shape[0] // stride if stride > 0 else 0)
    if R.shape[0] != num:
        raise ValueError(f"R must have one pose per candidate ({num}), got {R.shape[0]}")
    check.same_dtype(src.dtype, R=R, t=t)
    check.same_device(src.device, R=R, t=t)
    tau = check.positive_float(tau, "tau")
    if isinstance(num_iters, bool) or not isinstance(num_iters, int):
        raise TypeError(f"num_iters must be an int, got {type(num_iters).__name__}")
    if num_iters < 0:
        raise ValueError(f"num_iters must be >= 0, got {num_iters}")
    min_inliers = check.positive_int(min_inliers, "min_inliers")
    impl = dispatch(backend, src.device, "poses", "refine_poses")
    entry = check.device_checked_entry(impl)
    if entry is not None:  # data checks on the device, one host read
        return entry(R, t, src, ref, weights, lengths, stride, tau, num_iters, min_inliers)
    if lengths is None:  # padded form: back to the shape correspondences() expects
        c = R.shape[0]
        src, ref, weights = src.view(c, stride, 3), ref.view(c, stride, 3), weights.view(c, stride)
    src, ref, weights, lengths = correspondences(src, ref, weights, lengths)
    _finite(R=R, t=t)
    return impl(R, t, src, ref, weights, lengths, tau, num_iters, min_inliers)
