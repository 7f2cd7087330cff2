"""Named MIRETR configurations (dataclasses).

``robi`` and ``scan2cad`` carry the values of the authors' released configs (released-code-notes sections 2-6,
paper appendix); ``bin`` and ``complete`` are this project's synthetic protocols (parts 3-10 cm, 2 mm voxel,
see :class:`miretr_fast.data.config.DataConfig`), scaled from ROBI's values in units of the voxel size.
``tiny`` is for tests only: the same architecture with small widths.

All lengths are metres. Stage voxel ``v_l = voxel_size * 2**l``; conv radius ``radius_factor * v_l``; KPConv
sigma ``sigma_factor * v_l``. ``voxel_size`` must equal the one the data pipeline builds its pyramid with.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field


@dataclass
class BackboneConfig:
    """KPConv-FPN (notes section 3). Widths: init_dim -> 2x (stage 0), 4x, 8x, 16x; decoder to ``output_dim``."""

    num_stages: int = 4
    input_dim: int = 1  # input features are all ones
    init_dim: int = 64  # KPConv 1 -> 64; stage widths 128 / 256 / 512 / 1024
    output_dim: int = 256  # stage-1 fine features
    kernel_size: int = 15
    radius_factor: float = 2.5
    sigma_factor: float = 2.0
    group_norm: int = 32


@dataclass
class TransformerConfig:
    """Instance-aware geometric transformer (notes section 4, paper section 4.1 and appendix)."""

    input_dim: int = 1024
    hidden_dim: int = 256
    output_dim: int = 256
    num_heads: int = 4
    ffn_dim: int = 512
    dropout: float = 0.1
    num_modules: int = 3  # N_t, each = [geometric encoding, cross-attention, instance masking]
    num_neighbors: int = 32  # k of the superpoint kNN graph, self included (ROBI 32, Scan2CAD 16)
    sigma_d: float = 0.02  # distance embedding scale
    sigma_a: float = 15.0  # angle embedding scale (degrees)
    angle_k: int = 3
    # the geodesic embedding scale is sigma_d / 2 (paper: sigma_geo = 0.01 m ROBI, 0.1 m Scan2CAD)
    geodesic_radius: float = 0.012  # longest kNN-graph edge the geodesic search follows
    geodesic_steps: int = 32
    mask_threshold: float = 0.5  # tau of eq. (mask) in training and inside the transformer


@dataclass
class MatchingConfig:
    num_correspondences: int = 128  # N_c superpoint correspondences at test time
    patch_size: int = 64  # points per superpoint patch (point_to_node_max_point)
    max_candidate_points: int = 256  # finematch_max_point
    sinkhorn_iters: int = 100
    dustbin_init: float = 1.0
    inference_mask_threshold: float = 0.5  # ROBI 0.5, Scan2CAD 0.6


@dataclass
class LossConfig:
    positive_margin: float = 0.1
    negative_margin: float = 1.4
    positive_optimal: float = 0.1
    negative_optimal: float = 1.4
    log_scale: float = 24.0
    positive_overlap: float = 0.1  # circle-loss positives and GT correspondences for the fine level
    min_overlap: float = 0.05  # node pairs with less overlap are not kept as GT pairs
    overlap_radius: float = 0.0015  # point radius of the patch overlap ratio (v)
    point_match_radius: float = 0.003  # GT point correspondences (paper tau; authors 2 v)
    instance_radius: float = 0.012  # a scene superpoint belongs to an instance within this distance (8 v)
    num_gt_correspondences: int = 128  # N_g sampled GT superpoint correspondences per step
    weight_circle: float = 1.0
    weight_nll: float = 1.0
    weight_mask: float = 1.0


@dataclass
class TrainConfig:
    lr: float = 1e-4
    weight_decay: float = 1e-6
    lr_gamma: float = 0.95  # ExponentialLR per epoch
    epochs: int = 60
    steps_per_epoch: int | None = None  # None = the dataset's length
    val_steps: int = 20
    max_grad_norm: float | None = 10.0
    seed: int = 7351
    amp: bool = False  # bf16 autocast on CUDA for the backbone and transformer (losses stay float32)
    num_workers: int = 0
    # torch.compile the transformer's layers (InstanceAwareGeometricTransformer.compile_forward) with this
    # torch.compile backend ("inductor"; "aot_eager" traces without generating code, for debugging and tests)
    compile: bool = False
    compile_backend: str = "inductor"
    # torch.compile mode ("" = the default; "reduce-overhead" replays CUDA graphs, best with compile_pad) and the
    # multiple the transformer's superpoint counts are padded to (0 = none; superpoint_padding)
    compile_mode: str = ""
    compile_pad: int = 0
    # replay the backbone's forward and backward as CUDA graphs over bucketed padded pyramids
    # (KPConvFPN.replay_cuda_graphs; single process; on the CPU the padded layout runs eagerly)
    graph_backbone: bool = False
    # the same for the transformer's eager layers, superpoints padded to multiples of 64
    # (InstanceAwareGeometricTransformer.replay_cuda_graphs; exclusive with compile; not with amp)
    graph_transformer: bool = False


@dataclass
class MIRETRConfig:
    name: str = "robi"
    voxel_size: float = 0.0015
    backbone: BackboneConfig = field(default_factory=BackboneConfig)
    transformer: TransformerConfig = field(default_factory=TransformerConfig)
    matching: MatchingConfig = field(default_factory=MatchingConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    def stage_voxel(self, stage: int) -> float:
        return self.voxel_size * 2 ** stage

    def stage_radius(self, stage: int) -> float:
        return self.backbone.radius_factor * self.stage_voxel(stage)

    def stage_sigma(self, stage: int) -> float:
        return self.backbone.sigma_factor * self.stage_voxel(stage)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "MIRETRConfig":
        d = dict(d)
        subs = {"backbone": BackboneConfig, "transformer": TransformerConfig, "matching": MatchingConfig,
                "loss": LossConfig, "train": TrainConfig}
        for key, sub in subs.items():
            if key in d and isinstance(d[key], dict):
                d[key] = sub(**d[key])
        return cls(**d)


def _robi() -> MIRETRConfig:
    v = 0.0015
    return MIRETRConfig(
        name="robi", voxel_size=v,
        transformer=TransformerConfig(num_neighbors=32, sigma_d=0.02, geodesic_radius=0.012,
                                      mask_threshold=0.5),
        matching=MatchingConfig(inference_mask_threshold=0.5),
        loss=LossConfig(overlap_radius=v, point_match_radius=2 * v, instance_radius=8 * v),
        train=TrainConfig(epochs=60),
    )


def _scan2cad() -> MIRETRConfig:
    v = 0.025
    return MIRETRConfig(
        name="scan2cad", voxel_size=v,
        transformer=TransformerConfig(num_neighbors=16, sigma_d=0.2, geodesic_radius=0.15,
                                      mask_threshold=0.5),
        matching=MatchingConfig(inference_mask_threshold=0.6),
        loss=LossConfig(overlap_radius=v, point_match_radius=2 * v, instance_radius=8 * v),
        train=TrainConfig(epochs=60),
    )


def _synthetic(name: str, num_neighbors: int, epochs: int) -> MIRETRConfig:
    # 2 mm voxel (DataConfig), superpoints at 16 mm; ROBI's scales rescaled by 2 / 1.5 and rounded.
    v = 0.002
    return MIRETRConfig(
        name=name, voxel_size=v,
        transformer=TransformerConfig(num_neighbors=num_neighbors, sigma_d=0.025,
                                      geodesic_radius=8 * v, mask_threshold=0.5),
        matching=MatchingConfig(inference_mask_threshold=0.5),
        loss=LossConfig(overlap_radius=v, point_match_radius=2 * v, instance_radius=8 * v),
        train=TrainConfig(epochs=epochs),
    )


def _tiny() -> MIRETRConfig:
    cfg = _synthetic("tiny", num_neighbors=8, epochs=1)
    cfg.backbone = BackboneConfig(init_dim=8, output_dim=16, group_norm=2)
    cfg.transformer = dataclasses.replace(cfg.transformer, input_dim=16 * 8, hidden_dim=16, output_dim=16,
                                          num_heads=2, ffn_dim=32, num_modules=2)
    cfg.matching = dataclasses.replace(cfg.matching, num_correspondences=16, patch_size=16,
                                       max_candidate_points=32, sinkhorn_iters=10)
    cfg.loss = dataclasses.replace(cfg.loss, num_gt_correspondences=16)
    return cfg


CONFIGS = {
    "robi": _robi,
    "scan2cad": _scan2cad,
    "bin": lambda: _synthetic("bin", num_neighbors=32, epochs=40),
    "complete": lambda: _synthetic("complete", num_neighbors=16, epochs=40),
    "tiny": _tiny,
}


def get_config(name: str) -> MIRETRConfig:
    """A fresh copy of the named config: ``robi``, ``scan2cad``, ``bin``, ``complete`` or ``tiny`` (tests)."""
    if name not in CONFIGS:
        raise ValueError(f"unknown config {name!r}; expected one of {sorted(CONFIGS)}")
    return CONFIGS[name]()
