"""Inference settings of the registration pipeline (paper sections 4.2-4.3; released-code-notes section 5).

Lengths are metres. Defaults follow the authors' ROBI values expressed in voxels of the model config
(``v = MIRETRConfig.voxel_size``): acceptance radius r_m = 3 v, NMS threshold tau_s = 0.3 (ADD / diameter),
pruning tau_3 = 0.1 (of the best instance's model-point inliers), >= 30 correspondences and > 30 inliers per
candidate, mutual top-3 point matching with confidence > 0.05.

Deviations from the authors, measured with ``tools/diagnose_recall.py`` and ``miretr-fast evaluate`` (val split
first, then test; numbers in the commit message):

* ``superpoint_per_ref = 1``: the N_c superpoint correspondences are the top N_c of each scene superpoint's best
  model superpoint, not the global top-N_c over all pairs (the authors' ``CoarseMatching``; ``None`` restores
  it). The paper only says N_c = 128 matches are "sampled". With a small model (8-100 superpoints) and many
  copies, the global top-128 went to 2-7 of the copies (complete test scenes: 51 of 92 GT instances touched,
  3 of 12 in scene 0) because the copies' best scores differ by ~0.01; one per scene superpoint touches 85.
* configs whose instances are whole (``complete``, like Scan2CAD's inserted CAD models): tau_3 = 0.8, the
  authors' Scan2CAD pruning factor (ROBI's 0.1 stays for ``robi``; ``bin`` has its own, below): a right pose of a whole
  instance has ~all model points on the scene, the wrong ones (flips, shifted copies) 35-79 % of the best.
  Since that pruning removes the wrong poses, the candidate inlier filter is relaxed from 30 to 15 inliers
  (per 256-point candidate) for these configs: the model's fine correspondences have a low inlier ratio, and
  30 dropped ~1/4 of the instances whose candidate poses were right.
* ``complete`` only (:data:`CONFIG_OVERRIDES`): point-matching confidence > 0.02 instead of 0.05, and
  N_c = 256 superpoint correspondences instead of the model config's 128. Swept with ``tools/sweep_pipeline.py``
  on the first 8 val scenes (seeds 10000000..10000007, weights ``complete-s4``, warp backend, one factor at a
  time from the defaults above, then combined), MR / MP / MF in %::

      previous defaults (confidence 0.05, topk 3, N_c 128, 30 corr., 15 inliers, 5 refits)  54.0 / 87.5 / 66.8
      N_c 192                                        63.6 / 87.5 / 73.7
      N_c 256                                        68.4 / 87.5 / 76.8
      confidence 0.02                                77.4 / 100  / 87.3
      confidence 0.1                                 17.2 / 50.0 / 25.6
      topk 5                                         62.9 / 100  / 77.2
      min_correspondences 20                         56.0 / 100  / 71.8
      min_correspondences 40                         54.0 / 87.5 / 66.8
      min_inliers 10                                 59.2 / 100  / 74.4
      min_inliers 20                                 51.7 / 87.5 / 65.0
      refine_iters 3 or 10                           54.0 / 87.5 / 66.8
      confidence 0.02 + N_c 192                      88.4 / 100  / 93.9
      confidence 0.02 + N_c 256       (adopted)      90.2 / 100  / 94.9
      confidence 0.02 + N_c 256 + topk 5             93.4 / 100  / 96.6
      confidence 0.02 + N_c 256 + min_inliers 10     90.2 / 100  / 94.9

  The fine correspondences of this model have low inlier ratios, so at 0.05 few candidates keep > 15 inliers
  (val scene 5: 10 of 128; scene 7: 10 of 126 have >= 30 correspondences, none passes, nothing is found; at
  0.02: 62 and 95). N_c = 256 reaches instances that the best 128 scene superpoints miss (the val scenes have
  126-971 scene superpoints, so N_c matters; scenes with fewer than N_c take them all). topk 5 and min_inliers
  10 add < 3 points on top of the adopted pair and stay at 3 / 15. MP counts every pose that lies on a GT
  instance as correct, so duplicates are not penalised: 197 poses are kept for the 77 GT instances (86
  before), which the duplicate suppression below brings to 68. Cost: the OT runs on up to twice the
  candidates (CPU: ~15 -> ~30 s per scene); the CPU demo sets its own N_c (32). Confirmed once on test (10
  scenes, numbers in the commit message).
  ``num_correspondences=None`` passed to :meth:`PipelineConfig.for_model` keeps the per-config default
  (``evaluate`` and ``demo`` pass None without ``--correspondences``); pass 128 for the paper's N_c.
* ``bin`` (:data:`CONFIG_OVERRIDES`, sessions 16 and 23): confidence > 0.01, N_c = 256, >= 10 correspondences
  and > 10 inliers per candidate, duplicate suppression at ADD-S < 0.3 diameter (session 16; its tau_3 was
  0.4), mutual top-6 point matching and tau_3 = 0.6 (session 23, below). With the authors'
  values the bin weights (step 2,091) found nothing: ``tools/diagnose_recall.py`` on two val scenes showed 9
  GT instances with a right candidate pose, but candidates carry a median of 11 point correspondences at
  confidence 0.05, so the 30-correspondence / 30-inlier filters removed every candidate. Swept with
  ``tools/sweep_pipeline.py`` on the first 8 bin val scenes (seeds 10000000..10000007, 130 GT instances),
  MR / MP / MF in % (all outputs in ``bench/results/cpu-epyc-2core-s16``)::

      the authors' values (above)                                    5.8 /  13.5 /  8.2
      confidence 0.01, N_c 256, 10 / 10                             54.6 /  26.9 / 36.1
      + tau_3 0.4                                                   50.0 /  41.6 / 45.4
      + tau_3 0.4, duplicates at 0.3 diameter        (adopted)      49.4 /  60.9 / 54.5
      + tau_3 0.3 or 0.5, duplicates at 0.3 or 0.4                  50.1-46.7 / 57.5-74.8 / 54.3-56.7
      duplicates at 0.5                                             43.7 /  66.6 / 52.8
      N_c 384 or 512 instead of 256; 20 / 15 instead of 10 / 10     lower MF (more FP, fewer found)

  The weak point matching leaves many more poses than instances (281 poses for 130 GT instances at 10 / 10;
  107 with the adopted tau_3 and duplicate threshold). 0.3 can merge real neighbours (in 60 bin scenes, 14 pairs
  of distinct instances lie closer than 0.2 diameter, see below); the measured recall includes that. Test,
  measured once after the choice (``miretr-fast evaluate --config bin --split test --scenes 10``, CPU,
  warp): MR 32.2 %, MP 46.7 %, MF 38.1 % with the weights of the sweep (2,091 steps); the weights shipped
  since session 20 (3,141 steps) give MR 34.5 %, MP 50.2 %, MF 40.9 % at the same settings. Swept again with
  those weights on the same 8 val scenes, 6 / 6 instead of 10 / 10 scored MF 61.5 against 57.7 %, but 42.7
  against 48.0 % on val scenes 10000008-15, so 10 / 10 stays (bench/results/cpu-epyc-2core-s20).
  Session 23, after the bin piles were corrected (``miretr_fast.data.scene_bin``), with the step-5,128 weights
  on val scenes 10000000..10000031 (512 GT instances; halves 0-15 / 16-31 in brackets; all outputs in
  ``bench/results/cpu-epyc-2core-s23``): mutual top-6 instead of 3, and tau_3 = 0.6 instead of 0.4, from the
  middle of a plateau (topk 5-10 x tau_3 0.5-0.7: MF 67.5-71.2 %), MR / MP / MF in %::

      the session-16 settings (topk 3, tau_3 0.4)          57.6 / 62.5 / 59.9   (60.5 / 59.1)
      topk 5 / 6 / 8                                       65.2 / 64.9 / 65.1,  66.0 / 67.1 / 66.5,  68.2 / 66.8 / 67.5
      tau_3 0.5                                            56.0 / 68.5 / 61.6
      topk 5, tau_3 0.5                                    63.8 / 71.7 / 67.5   (68.1 / 66.6)
      topk 6, tau_3 0.6                        (adopted)   63.5 / 78.4 / 70.2   (69.5 / 70.7)
      topk 6 or 8, tau_3 0.55 / 0.7; topk 10, tau_3 0.5   MF 69.2-71.2 (MR 61.6-66.9, MP 72.7-84.3)
      confidence 0.02 (with or without topk 5, tau_3 0.5)  lower MF; duplicates at 0.4, 8 / 8: within 2.2 MF

  More matches per point give more candidates with enough inliers (recall), the stricter pruning removes the
  extra wrong poses (precision). The former piles (same weights, same 32 seeds) pointed the same way, more
  weakly: topk 5 53.1 %, topk 5 + tau_3 0.5 + confidence 0.02 54.0 % against 50.4 %.
* duplicate suppression (``duplicate_threshold = 0.1``, every config; ``None`` / 0 restores the authors'
  output): after the pruning, a kept instance whose posed model lies within ADD-S < 0.1 * diameter of a
  better-ranked one (by model-point inliers) is dropped (selection step 8). The authors' NMS compares poses by
  ADD (tau_s = 0.3), so two poses of one symmetric part that differ by a symmetry rotation (a hex nut turned by
  60 deg: ADD ~ 0.5 diameter) both survive, and the paper's metric (no one-to-one assignment) does not count
  the repeats; ADD-S of such a pair is ~0, while distinct instances are far apart in ADD-S. 0.1 is the
  metric's own ADD-S equality threshold. Same 8 complete val scenes as above (adopted settings; poses kept /
  GT instances, MR / MP / MF in %)::

      off (the authors)        197 / 77   90.2 / 100 / 94.9
      0.05                      76 / 77   90.2 / 100 / 94.9
      0.1         (adopted)     68 / 77   90.2 / 100 / 94.9   (68 GT instances registered: one pose each)
      0.2                       68 / 77   90.2 / 100 / 94.9

  bin val (5 scenes, ``bin-s4``, model-limited): 3 poses for 80 GT instances, MR / MP / MF 0 at every
  threshold; nothing changes.
  Real neighbours are not merged in our scenes: the smallest ADD-S / diameter between two distinct GT
  instances is 0.66 on those 8 complete val scenes, 0.20 on 20 bin val scenes (357 instances) and 0.14 on 40
  bin train scenes (710 instances, with piled washers and gears); none is below 0.1, 14 are below 0.2, so
  0.2 would risk merging neighbours. Limitation: two washers stacked flat and concentric are 0.04-0.06
  diameter apart in ADD-S (thickness 0.05-0.08 diameter; 0.11-0.13 when shifted sideways by 0.3 diameter)
  and would be merged; the metric's ADD-S <= 0.1 cannot tell them apart either, and our piles do not make
  them. Cost: one (K, K) ADD-S on 256 model points for the K pruned instances.
  Test, measured once after the choice (``miretr-fast evaluate --config complete --split test --scenes 10``,
  CPU, warp): MR 88.9 -> 88.9 %, MP 90.3 -> 98.9 %, MF 89.6 -> 93.6 %; 80 poses for 92 GT instances (79
  registered). MP rises: some dropped repeats registered no GT instance (wrong poses lying on an instance
  already found).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass


COMPLETE_INSTANCE_CONFIGS = ("complete", "scan2cad")  # configs whose instances are seen whole (see for_model)
# per-config settings swept on the val split (module docstring); scan2cad is not measured and keeps the defaults
CONFIG_OVERRIDES = {
    "complete": {"confidence": 0.02, "num_correspondences": 256},
    "bin": {"confidence": 0.01, "num_correspondences": 256, "min_correspondences": 10, "min_inliers": 10,
            "topk": 6, "prune_factor": 0.6, "duplicate_threshold": 0.3},
}


@dataclass
class PipelineConfig:
    """Every constant of the inference pipeline; :meth:`for_model` derives one from a model config."""

    acceptance_radius: float = 0.006  # r_m: inlier radius of correspondences and of model-point pruning (3 v)
    topk: int = 3  # mutual top-k of the point matching
    confidence: float = 0.05  # exp(log assignment) threshold of a point correspondence
    min_correspondences: int = 30  # a candidate needs at least this many point correspondences
    min_inliers: int = 30  # a candidate's pose must keep more than this many inliers
    refine_iters: int = 5  # inlier refits of each candidate (the authors: 1 + 4)
    cluster_refine_iters: int = 4  # inlier refits of each merged cluster
    nms_threshold: float = 0.3  # tau_s: poses closer than tau_s * diameter (ADD) are one instance
    prune_factor: float = 0.1  # tau_3: keep instances with > tau_3 * max model-point inliers
    max_scene_points: int = 15000  # scene points the pruning counts against (randomly subsampled above this)
    mask_threshold: float = 0.5  # predicted instance-mask threshold at test time
    seed: int = 0  # candidate point sampling and scene subsampling
    num_correspondences: int | None = None  # N_c superpoint correspondences (None: the model config's, 128)
    superpoint_per_ref: int | None = 1  # at most this many of the N_c per scene superpoint (None: global top-N_c)
    duplicate_threshold: float | None = 0.1  # kept instances closer than this * diameter (ADD-S) to a better one
    # are the same placement (symmetric variants) and dropped; None / 0: off (the authors' pipeline)

    def replace(self, **kw) -> "PipelineConfig":
        return dataclasses.replace(self, **kw)

    @classmethod
    def for_model(cls, model_config, **overrides) -> "PipelineConfig":
        """The defaults scaled to ``model_config`` (its voxel size, candidate size, inference mask threshold).

        The candidate thresholds (30 correspondences / inliers for 256-point candidates) shrink in proportion
        for configs with smaller candidates (the ``tiny`` test config: 32 points -> 4). Configs of
        :data:`COMPLETE_INSTANCE_CONFIGS` get tau_3 = 0.8 and 15 inliers, and :data:`CONFIG_OVERRIDES` holds
        the ``complete`` config's confidence 0.02 and N_c 256 (module docstring). An override
        ``num_correspondences=None`` keeps the config's default N_c."""
        v = float(model_config.voxel_size)
        mc = model_config.matching
        scale = min(1.0, mc.max_candidate_points / 256.0)
        n = max(3, int(round(30 * scale)))
        kw = dict(acceptance_radius=3.0 * v, min_correspondences=n, min_inliers=n,
                  mask_threshold=float(mc.inference_mask_threshold))
        if model_config.name in COMPLETE_INSTANCE_CONFIGS:
            kw.update(prune_factor=0.8, min_inliers=max(3, int(round(15 * scale))))
        kw.update(CONFIG_OVERRIDES.get(model_config.name, {}))
        if overrides.get("num_correspondences", 0) is None:  # "not given" (evaluate / demo without the flag)
            overrides = {k: v for k, v in overrides.items() if k != "num_correspondences"}
        kw.update(overrides)
        return cls(**kw)
