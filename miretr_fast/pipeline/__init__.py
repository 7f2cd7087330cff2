"""The MIRETR inference pipeline: instance candidates, point matching, candidate selection, registration of
users' files. Built on :mod:`miretr_fast.ops` and :mod:`miretr_fast.model` only.

Importing it adds ``MIRETR.register(model_points, scene_points)`` (:func:`attach`)."""
from .candidates import Candidates, instance_candidates, predicted_masks
from .config import PipelineConfig
from .matching import PointCorrespondences, candidate_scores, mutual_topk, optimal_transport, point_correspondences
from .register import (STAGES, Registration, UntrainedModelWarning, attach, best_device, load_model, register,
                       save_weights, shipped_weights, untrained_message)
from .selection import Instances, greedy_nms, model_point_inliers, select_instances

attach()

__all__ = [
    "Candidates", "instance_candidates", "predicted_masks", "PipelineConfig", "PointCorrespondences",
    "candidate_scores", "mutual_topk", "optimal_transport", "point_correspondences", "STAGES", "Registration",
    "UntrainedModelWarning", "attach", "best_device", "load_model", "register", "save_weights",
    "shipped_weights", "untrained_message", "Instances", "greedy_nms", "model_point_inliers",
    "select_instances",
]
