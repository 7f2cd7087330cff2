"""The MIRETR inference pipeline: instance candidates, point matching, candidate selection, registration of
users' files. Built on :mod:`miretr_fast.ops` and :mod:`miretr_fast.model` only."""
from .config import PipelineConfig
from .selection import Instances, greedy_nms, model_point_inliers, select_instances

__all__ = ["PipelineConfig", "Instances", "greedy_nms", "model_point_inliers", "select_instances"]
