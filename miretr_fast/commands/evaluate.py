"""``miretr-fast evaluate --config bin --split test``: MR, MP, MF, IR, mIoU and per-stage times over
generated scenes (or a directory of .npz scenes), with a progress bar and JSON output."""
from __future__ import annotations

import argparse
import sys

TEST_BASE_SEED = 20_000_000  # train uses seed*1000.., val 10_000_000..


def register(sub) -> None:
    p = sub.add_parser("evaluate", help="registration metrics (MR/MP/MF, IR, mIoU) and stage times over scenes")
    p.add_argument("--config", default="bin", help="model config (default bin)")
    p.add_argument("--protocol", choices=["bin", "complete"], default=None,
                   help="scene protocol (default: the config's name for bin/complete, else bin)")
    p.add_argument("--split", choices=["train", "val", "test"], default="test", help="part families (default test)")
    p.add_argument("--scenes", type=int, default=20, help="number of scenes (default 20)")
    p.add_argument("--base-seed", type=int, default=None, help=f"first scene seed (default {TEST_BASE_SEED} for "
                                                               "test, 10000000 for val, 0 for train)")
    p.add_argument("--data-dir", default=None, help="evaluate the .npz scenes of this directory instead")
    p.add_argument("--weights", default=None, help="weights .pt (default: the shipped weights of --config)")
    p.add_argument("--device", default=None, help="cpu or cuda (default: cuda if available)")
    p.add_argument("--backend", choices=["auto", "torch", "warp"], default="warp",
                   help="op backend (default warp: over many scenes the pose kernels' one-time compile pays off; "
                        "'auto', the demo's default, runs the CPU selection on the torch reference)")
    p.add_argument("--correspondences", type=int, default=None, help="N_c (default: the config's)")
    p.add_argument("--out", default="evaluation.json", help="JSON output (default evaluation.json)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def _gt_masks(out: dict, poses, radius: float):
    """GT instance masks of the scene superpoints' kNN (same instance label as the anchor, background
    included), as the training targets define them, and the entries scored: the non-padding neighbours of
    anchors on an instance (background anchors would dominate the mean)."""
    import torch

    from miretr_fast.data.ground_truth import node_instance_labels

    labels = node_instance_labels(out["ref_nodes"], out["src_nodes"], poses.to(out["ref_nodes"]), radius)
    knn = out["ref_knn"]
    padded = torch.cat([labels, labels.new_full((1,), -2)])
    valid = (knn < labels.numel()) & (labels[:, None] >= 0)  # rows of superpoints on an instance
    return (padded[knn] == labels[:, None]) & valid, valid


def run(args: argparse.Namespace) -> int:
    import numpy as np
    import torch

    from miretr_fast import metrics
    from miretr_fast.data.config import DataConfig
    from miretr_fast.data.dataset import NpzSceneDataset, SyntheticSceneDataset
    from miretr_fast.pipeline import STAGES, PipelineConfig, best_device, load_model
    from miretr_fast.pipeline import io
    from miretr_fast.pipeline.register import register as register_points
    from miretr_fast.train.trainer import ProgressBar

    if args.scenes < 1:
        raise ValueError(f"--scenes must be >= 1, got {args.scenes}")
    data_cfg = DataConfig()
    device = torch.device(args.device) if args.device else best_device()
    model, info = load_model(args.config, args.weights, device, warn=False)
    if not info["trained"]:
        print(f"warning: {info['message']}", file=sys.stderr)
    if abs(model.config.voxel_size - data_cfg.voxel_size) > 1e-12:
        raise ValueError(f"config {model.config.name!r} has voxel {model.config.voxel_size} m, the scenes "
                         f"{data_cfg.voxel_size} m")
    protocol = args.protocol or (args.config if args.config in ("bin", "complete") else "bin")
    if args.data_dir:
        ds = NpzSceneDataset(args.data_dir)
        n = min(args.scenes, len(ds))
        source = f"{n} scenes of {args.data_dir}"
    else:
        base = args.base_seed if args.base_seed is not None else {"test": TEST_BASE_SEED, "val": 10_000_000,
                                                                  "train": 0}[args.split]
        ds = SyntheticSceneDataset(protocol, args.split, args.scenes, base_seed=base, config=data_cfg,
                                   device=str(device))
        n = args.scenes
        source = f"{n} {protocol} scenes, {args.split} split, seeds {base}..{base + n - 1}"
    pcfg = PipelineConfig.for_model(model.config, num_correspondences=args.correspondences)
    meter = metrics.RegistrationMeter(data_cfg.rte_threshold)
    mious, per_scene = [], []
    times = {s: [] for s in STAGES}
    bar = ProgressBar(n, "evaluate", enabled=not args.no_progress)
    for i in range(n):
        item = ds[i]
        res = register_points(model, item["model_points"], item["points"], pcfg, device=device,
                              backend=args.backend, voxelize=False, diameter=float(item["diameter"]),
                              return_outputs=True, time_stages=True)
        inst = res.instances
        ir = metrics.inlier_ratio(inst.corr_src, inst.corr_ref, item["poses"], data_cfg.ir_radius)
        p, r = meter.update(res.poses.numpy(), item["poses"], item["model_points"], bool(item["symmetric"]),
                            float(item["diameter"]), ir)
        gt, valid = _gt_masks(res.outputs["model"], item["poses"].to(device), data_cfg.superpoint_voxel)
        miou = metrics.mask_miou(res.outputs["masks"], gt, valid)
        mious.append(miou)
        for s in STAGES:
            times[s].append(res.timings[s])
        per_scene.append({"index": i, "seed": int(item["seed"]), "family": item["family"], "gt": int(len(item["poses"])),
                          "found": len(res), "precision": p, "recall": r, "IR": ir, "mIoU": miou,
                          "timings": res.timings})
        s = meter.summary()
        bar.update(i + 1, {"MR": s["MR"], "MP": s["MP"], "MF": s["MF"]})
    bar.close()
    summary = meter.summary()
    summary["mIoU"] = float(np.mean(mious))
    mean_times = {s: float(np.mean(v)) for s, v in times.items()}
    print(f"{source}; model {model.config.name} ({'weights ' + info['weights'] if info['trained'] else 'untrained'}),"
          f" device {device}, backend {args.backend}")
    print(f"MR {summary['MR'] * 100:.1f} %  MP {summary['MP'] * 100:.1f} %  MF {summary['MF'] * 100:.1f} %  "
          f"IR {summary.get('IR', 0.0) * 100:.1f} %  mIoU {summary['mIoU'] * 100:.1f} %")
    print("mean times: " + "  ".join(f"{k} {v:.2f}s" for k, v in mean_times.items())
          + f"  = {sum(mean_times.values()):.2f}s per scene")
    out = {"summary": summary, "mean_timings": mean_times, "scenes": per_scene, "config": model.config.name,
           "trained": info["trained"], "weights": info["weights"], "device": str(device), "backend": args.backend,
           "source": source}
    if args.out:
        io.write_json(args.out, out)
        print(f"wrote {args.out}")
    return 0
