"""``miretr-fast register --model PART --scene SCENE``: register every instance of a part in a user's scene."""
from __future__ import annotations

import argparse
import sys


def register(sub) -> None:
    p = sub.add_parser("register", help="find every instance of a model (mesh or cloud) in a scene cloud")
    p.add_argument("--model", required=True, help="the part: mesh .stl/.obj/.ply/.off (sampled) or cloud "
                                                  ".ply/.npy/.npz/.xyz")
    p.add_argument("--scene", required=True, help="the scene cloud: .ply/.npy/.npz/.xyz/.txt (N x 3, metres)")
    p.add_argument("--config", default="bin", help="model config (bin, complete; robi, scan2cad, tiny)")
    p.add_argument("--weights", default=None, help="weights .pt (default: the shipped weights of --config)")
    p.add_argument("--device", default=None, help="cpu or cuda (default: cuda if available)")
    p.add_argument("--backend", choices=["auto", "torch", "warp"], default="auto",
                   help="op backend (default auto: warp, except the selection's pose ops on the CPU: torch)")
    p.add_argument("--scale", type=float, default=1.0, help="multiply both clouds by this to get metres "
                                                            "(e.g. 0.001 for millimetres); poses are written "
                                                            "in the input units")
    p.add_argument("--out", default="poses.json", help="JSON output (default poses.json)")
    p.add_argument("--overlay", default=None, help="also write the registered models over the scene: .png or .ply")
    p.add_argument("--seed", type=int, default=0, help="seed of candidate sampling and of an untrained model")
    p.set_defaults(func=run)


def format_pose(T) -> str:
    R, t = T[:3, :3], T[:3, 3]
    rows = "; ".join(" ".join(f"{v:+.4f}" for v in r) for r in R)
    return f"t=[{t[0]:+.5f} {t[1]:+.5f} {t[2]:+.5f}]  R=[{rows}]"


def run(args: argparse.Namespace) -> int:
    import torch

    from miretr_fast.model import get_config
    from miretr_fast.pipeline import PipelineConfig, best_device, load_model
    from miretr_fast.pipeline import io
    from miretr_fast.pipeline.register import register as register_points

    if not args.scale > 0:
        raise ValueError(f"--scale must be > 0, got {args.scale}")
    cfg = get_config(args.config)
    model_pts = io.read_model(args.model, spacing=cfg.voxel_size / 3 / args.scale)
    scene_pts = io.read_scene(args.scene)
    model_m, scene_m = model_pts * args.scale, scene_pts * args.scale
    diameter = io.check_units(model_m, scene_m, cfg.voxel_size, cfg.name)
    device = torch.device(args.device) if args.device else best_device()
    model, info = load_model(cfg, args.weights, device, seed=args.seed, warn=False)
    if not info["trained"]:
        print(f"warning: {info['message']}", file=sys.stderr)
    res = register_points(model, model_m, scene_m, PipelineConfig.for_model(model.config, seed=args.seed),
                          device=device, backend=args.backend, voxelize=True, diameter=diameter,
                          time_stages=True)
    poses = res.poses.numpy().copy()
    poses[:, :3, 3] /= args.scale
    print(f"{len(res)} instance(s) of {args.model} in {args.scene} ({len(scene_pts)} scene points, device "
          f"{device}, backend {args.backend})")
    for k, (T, s, n) in enumerate(zip(poses, res.scores.tolist(), res.inliers.tolist())):
        print(f"  #{k + 1}  score {s:.3f}  inliers {n:5d}  {format_pose(T)}")
    print("  times: " + "  ".join(f"{k} {v:.2f}s" for k, v in res.timings.items()))
    out = res.to_dict()
    for item, T in zip(out["instances"], poses):
        item["pose"] = T.tolist()
    out.update({"model": str(args.model), "scene": str(args.scene), "config": cfg.name, "scale": args.scale,
                "trained": info["trained"], "weights": info["weights"], "device": str(device),
                "backend": args.backend})
    if args.out:
        io.write_json(args.out, out)
        print(f"wrote {args.out}")
    if args.overlay:
        io.save_overlay(args.overlay, scene_pts, model_pts, poses)
        print(f"wrote {args.overlay}")
    return 0
