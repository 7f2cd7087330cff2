"""Registration metrics during training: MP / MR (and MF from them) on the validation scenes.

:class:`RegistrationValidation` is a ``val_metrics_fn`` for :class:`~miretr_fast.train.Trainer`: for every
scene-model pair of a collated validation batch it runs the full inference pipeline
(:func:`miretr_fast.pipeline.register.register`, candidates + optimal transport + selection) on the pair's raw
clouds and scores the poses with :func:`miretr_fast.metrics.registration_matches` (the rules of ``miretr-fast
evaluate``). It returns the per-scene precision and recall, which the trainer averages over the scenes, as
:class:`~miretr_fast.metrics.RegistrationMeter` does; the trainer then adds ``val_MF`` from the means.
"""
from __future__ import annotations

from miretr_fast import metrics
from miretr_fast.data.config import DataConfig


class RegistrationValidation:
    """``fn(model, batch) -> {"MP": mean precision, "MR": mean recall}`` over the batch's pairs.

    Args:
        data_config: the data settings (RTE threshold of the metrics).
        num_correspondences: superpoint correspondences N_c for the pipeline (default: the model config's).
        backend: op backend for the pipeline (default: the current one).
    """

    def __init__(self, data_config: DataConfig = DataConfig(), num_correspondences: int | None = None,
                 backend: str | None = None):
        self.data_config = data_config
        self.num_correspondences = num_correspondences
        self.backend = backend

    def __call__(self, model, batch: dict) -> dict:
        from miretr_fast.pipeline import PipelineConfig
        from miretr_fast.pipeline.register import register

        pyr = batch["pyramid"]
        points, lengths = pyr.points[0], pyr.lengths[0].tolist()
        cfg = PipelineConfig.for_model(model.config, num_correspondences=self.num_correspondences)
        meter = metrics.RegistrationMeter(self.data_config.rte_threshold)
        offset = 0
        for b, (poses, model_points) in enumerate(zip(batch["poses"], batch["model_points"])):
            scene = points[offset:offset + lengths[2 * b]]
            offset += lengths[2 * b] + lengths[2 * b + 1]
            diameter = float(batch["diameter"][b])
            res = register(model, model_points, scene, cfg, backend=self.backend, voxelize=False,
                           diameter=diameter)
            meter.update(res.poses.numpy(), poses.detach().cpu().double().numpy(),
                         model_points.detach().cpu().double().numpy(), bool(batch["symmetric"][b]), diameter)
        summary = meter.summary()
        return {"MP": summary["MP"], "MR": summary["MR"]}


def add_f1(summary: dict, prefix: str = "val_") -> dict:
    """Adds ``{prefix}MF`` (F1 of the mean precision and recall) where ``{prefix}MP`` and ``{prefix}MR`` exist."""
    mp, mr = summary.get(prefix + "MP"), summary.get(prefix + "MR")
    if mp is not None and mr is not None:
        summary[prefix + "MF"] = metrics.f1(mp, mr)
    return summary


__all__ = ["RegistrationValidation", "add_f1"]
