"""The MIRETR model: configs, KPConv-FPN backbone, instance-aware geometric transformer, superpoint matching,
losses. Built on :mod:`miretr_fast.ops` only, so one backend switch moves every hot op."""
from .backbone import KPConvFPN
from .config import (CONFIGS, BackboneConfig, LossConfig, MatchingConfig, MIRETRConfig, TrainConfig,
                     TransformerConfig, get_config)
from .losses import MIRETRLoss, Targets, build_targets, circle_loss, mask_loss, nll_loss, point_match_labels
from .matching import superpoint_matching, superpoint_scores
from .miretr import MIRETR, build_candidates, pyramid_fields
from .transformer import InstanceAwareGeometricTransformer

__all__ = [
    "CONFIGS", "BackboneConfig", "LossConfig", "MatchingConfig", "MIRETRConfig", "TrainConfig",
    "TransformerConfig", "get_config", "KPConvFPN", "InstanceAwareGeometricTransformer", "MIRETR",
    "MIRETRLoss", "Targets", "build_targets", "build_candidates", "circle_loss", "mask_loss", "nll_loss",
    "point_match_labels", "pyramid_fields", "superpoint_matching", "superpoint_scores",
]
