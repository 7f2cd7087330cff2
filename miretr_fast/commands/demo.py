"""``miretr-fast demo``: generate a bin scene of a held-out (test-split) part family, register it, score it
against the ground truth, print per-stage timings, and write a PNG of the registered models over the scene."""
from __future__ import annotations

import argparse
import sys
import time

CPU_CORRESPONDENCES = 32


def register(sub) -> None:
    p = sub.add_parser("demo", help="register a generated bin scene of an unseen part family and draw it")
    p.add_argument("--config", default="bin", help="model config (default bin)")
    p.add_argument("--weights", default=None, help="weights .pt (default: the shipped weights of --config)")
    p.add_argument("--seed", type=int, default=0, help="scene seed (test split)")
    p.add_argument("--family", default=None, help="test family (flange, elbow, hook_bolt, u_channel; "
                                                  "default: drawn by the seed)")
    p.add_argument("--instances", type=int, default=8, help="copies of the part in the bin (default 8)")
    p.add_argument("--device", default=None, help="cpu or cuda (default: cuda if available)")
    p.add_argument("--backend", choices=["auto", "torch", "warp"], default="auto",
                   help="op backend (default auto: warp, except the selection's pose ops on the CPU: torch)")
    p.add_argument("--correspondences", type=int, default=None,
                   help="N_c superpoint correspondences = candidates (default: the config's 128 on CUDA, "
                        f"{CPU_CORRESPONDENCES} on the CPU to finish within 2 minutes)")
    p.add_argument("--out", default="miretr_demo.png", help="picture (default ./miretr_demo.png)")
    p.add_argument("--json", default=None, help="also write the results as JSON")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import numpy as np
    import torch

    from miretr_fast import metrics
    from miretr_fast.data.config import DataConfig
    from miretr_fast.data.dataset import make_scene
    from miretr_fast.data.parts import SPLITS
    from miretr_fast.pipeline import PipelineConfig, best_device, load_model
    from miretr_fast.pipeline import io
    from miretr_fast.pipeline.register import register as register_points

    t_start = time.perf_counter()
    if args.family is not None and args.family not in SPLITS["test"]:
        raise ValueError(f"--family must be a held-out test family {SPLITS['test']}, got {args.family!r}")
    if args.instances < 1:
        raise ValueError(f"--instances must be >= 1, got {args.instances}")
    data_cfg = DataConfig()
    device = torch.device(args.device) if args.device else best_device()
    t = time.perf_counter()
    scene = make_scene("bin", "test", args.seed, data_cfg, device=str(device), num_instances=args.instances,
                       family=args.family)
    t_scene = time.perf_counter() - t
    print(f"scene: bin, test split, seed {args.seed}: {scene.num_instances} x {scene.family} "
          f"({scene.diameter * 1000:.0f} mm{', symmetric' if scene.symmetric else ''}), "
          f"{len(scene.points)} scene points, {len(scene.model_points)} model points  [{t_scene:.1f} s]")

    t = time.perf_counter()
    model, info = load_model(args.config, args.weights, device, seed=0, warn=False)
    if abs(model.config.voxel_size - data_cfg.voxel_size) > 1e-12:
        raise ValueError(f"config {model.config.name!r} has voxel {model.config.voxel_size} m, the bin scenes "
                         f"{data_cfg.voxel_size} m")
    t_load = time.perf_counter() - t
    print(f"model: {model.config.name}, "
          + (f"weights {info['weights']}" if info["trained"] else "random initialisation (seed 0)")
          + f", device {device}, backend {args.backend}  [{t_load:.1f} s]")
    if not info["trained"]:
        print(f"warning: {info['message']}", file=sys.stderr)

    n_c = args.correspondences or (CPU_CORRESPONDENCES if device.type == "cpu" else None)
    pcfg = PipelineConfig.for_model(model.config, num_correspondences=n_c)
    print(f"{n_c or model.config.matching.num_correspondences} superpoint correspondences (candidates)"
          + (f"; the paper uses {model.config.matching.num_correspondences}: --correspondences "
             f"{model.config.matching.num_correspondences}" if n_c else ""))
    res = register_points(model, scene.model_points, scene.points, pcfg,
                          device=device, backend=args.backend, voxelize=False, diameter=scene.diameter,
                          time_stages=True)
    poses = res.poses.numpy()
    match = metrics.registration_matches(poses, scene.poses, scene.model_points, bool(scene.symmetric),
                                         float(scene.diameter), data_cfg.rte_threshold)
    precision, recall = metrics.precision_recall(match)
    print(f"{len(res)} instance(s) found, {scene.num_instances} in the bin:")
    for k, T in enumerate(poses):
        hit = np.flatnonzero(match[k])
        if hit.size:
            g = scene.poses[hit[0]]
            err = (f"RRE {float(metrics.rre(T[:3, :3], g[:3, :3])):.1f} deg, "
                   f"RTE {float(metrics.rte(T[:3, 3], g[:3, 3])) * 1000:.1f} mm")
            verdict = f"correct (GT instance {hit[0]}, {err})"
        else:
            verdict = "wrong (matches no GT instance)"
        print(f"  #{k + 1}  score {float(res.scores[k]):.3f}  inliers {int(res.inliers[k]):5d}  {verdict}")
    mf = metrics.f1(precision, recall)
    print(f"MR {recall * 100:.1f} %  MP {precision * 100:.1f} %  MF {mf * 100:.1f} %  "
          f"(RRE <= 15 deg and RTE <= {data_cfg.rte_threshold * 1000:.0f} mm"
          + (", ADD-S <= 0.1 diameter for this symmetric part)" if scene.symmetric else ")"))
    total = sum(res.timings.values())
    print("times: " + "  ".join(f"{k} {v:.2f}s" for k, v in res.timings.items()) + f"  = {total:.2f}s")
    io.save_overlay(args.out, scene.points, scene.model_points, poses)
    print(f"wrote {args.out} (scene grey, each registered model in its own colour); "
          f"total {time.perf_counter() - t_start:.1f} s")
    if args.json:
        out = res.to_dict()
        out.update({"MR": recall, "MP": precision, "MF": mf, "correct": match.any(1).tolist(),
                    "gt_poses": scene.poses.tolist(), "family": scene.family, "seed": args.seed,
                    "trained": info["trained"], "config": model.config.name, "device": str(device),
                    "backend": args.backend})
        io.write_json(args.json, out)
    return 0
