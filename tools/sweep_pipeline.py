"""Sweep the registration pipeline's inference settings on generated scenes, running the model once per scene.

    python tools/sweep_pipeline.py --config complete --weights checkpoints/complete-s4.pt --split val \
        --scenes 8 --nc 128 192 256 --cache runs/sweep/cache --json runs/sweep/val8.json \
        --setting default --setting topk=5 --setting confidence=0.02,topk=5 ...

Per scene, :func:`miretr_fast.pipeline.register.register` runs exactly as ``miretr-fast evaluate`` runs it
(``voxelize=False``, the scene's diameter, the default :meth:`PipelineConfig.for_model` settings) and its OT
log assignment is captured on the way (as ``tools/diagnose_recall.py`` does). For every other N_c of ``--nc``
the superpoint matching, candidates and OT are re-run on the same model outputs with the pipeline's own
functions (``superpoint_matching``, ``instance_candidates``, ``candidate_scores``,
``optimal_transport``; the model forward does not depend on N_c). Candidates + log assignments are cached per
scene and N_c (``--cache``). Then every ``--setting`` (comma-separated ``key=value`` overrides of the default
:class:`PipelineConfig`; ``num_correspondences`` picks one of the cached N_c) re-runs only
``point_correspondences`` + ``select_instances`` and is scored with ``metrics.RegistrationMeter`` as evaluate
scores it. A setting equal to the one the passes ran with (the defaults when they were cached) is checked
against the poses ``register`` returned.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

import miretr_fast
from miretr_fast import metrics, ops
from miretr_fast.data.config import DataConfig
from miretr_fast.pipeline import PipelineConfig
import miretr_fast.pipeline.register  # noqa: F401  (the module, not the function of the package)
from miretr_fast.model import superpoint_matching
from miretr_fast.pipeline.candidates import Candidates, instance_candidates, predicted_masks
from miretr_fast.pipeline.matching import candidate_scores, optimal_transport, point_correspondences
from miretr_fast.pipeline.selection import select_instances

register_module = sys.modules["miretr_fast.pipeline.register"]
sys.path.insert(0, str(Path(__file__).resolve().parent))
from diagnose_recall import open_scenes, register_capturing_ot, scene_arguments  # noqa: E402  (shared with the audit)
CAND_KEYS = ("ref_anchor", "src_anchor", "ref_idx", "ref_masks", "src_idx", "src_masks")


def _cand_dict(cand):
    return {k: getattr(cand, k).cpu() for k in CAND_KEYS}


def model_pass(model, item, pcfg, ncs, backend, device, check=False):
    """register() as evaluate runs it (capturing candidates + log assignment at the default N_c), then the
    candidates + OT of the other N_c on the same model outputs. Returns a cacheable dict."""
    t0 = time.perf_counter()
    res, captured = register_capturing_ot(model, item, pcfg, backend, device)
    out = res.outputs["model"]
    default_nc = pcfg.num_correspondences or model.config.matching.num_correspondences
    per_nc = {int(default_nc): {"cand": _cand_dict(captured["cand"]),
                                "log_assignment": captured["log_assignment"].cpu(),
                                "seconds": res.timings["candidates"] + res.timings["ot"]}}
    be = register_module.stage_backends(backend, device)
    masks = predicted_masks(out, pcfg.mask_threshold)
    todo = [int(n) for n in ncs if int(n) != int(default_nc)] + ([int(default_nc)] if check else [])
    for nc in todo:
        t = time.perf_counter()
        # the candidates + ot stages of register(), at another N_c
        with ops.trusted_inputs(), miretr_fast.use_backend(be["ot"]):
            ra, sa, _ = superpoint_matching(out["ref_node_feats"], out["src_node_feats"], int(nc),
                                            out["ref_node_masks"], out["src_node_masks"],
                                            per_ref=pcfg.superpoint_per_ref)
            cand = instance_candidates(out, ra, sa, masks, model.config.matching.max_candidate_points, pcfg.seed)
            la = optimal_transport(model.optimal_transport, candidate_scores(out["ref_feats"], out["src_feats"],
                                                                             cand), cand)
        if int(nc) in per_nc:  # check: the replicated stages give register()'s candidates and log assignment
            ref = per_nc[int(nc)]
            ok = all(torch.equal(ref["cand"][k], getattr(cand, k).cpu()) for k in CAND_KEYS) and \
                torch.allclose(ref["log_assignment"], la.cpu(), atol=1e-5)
            print(f"check N_c {nc}: replicated candidates + OT {'equal' if ok else 'DIFFER'} to register()'s",
                  file=sys.stderr, flush=True)
            continue
        per_nc[int(nc)] = {"cand": _cand_dict(cand), "log_assignment": la.cpu(), "seconds": time.perf_counter() - t}
    return {"ref_points": out["ref_points"].cpu(), "src_points": out["src_points"].cpu(), "per_nc": per_nc,
            "default_nc": int(default_nc), "register_poses": res.poses.cpu(), "register_config": repr(pcfg),
            "timings": res.timings,
            "num_scene_superpoints": int(out["ref_node_masks"].sum()),
            "num_model_superpoints": int(out["src_node_masks"].sum()),
            "seconds": time.perf_counter() - t0}


def parse_setting(text: str) -> dict:
    if text in ("", "default"):
        return {}
    over = {}
    for kv in text.split(","):
        k, v = kv.split("=", 1)
        cur = getattr(PipelineConfig(), k)
        over[k] = None if v == "None" else (type(cur)(v) if cur is not None else int(v))
    return over


def run_setting(cached, item, pcfg, data_cfg, backend):
    """point matching + selection of one scene under ``pcfg``; returns (poses (K, 4, 4) float64, inlier ratio)."""
    nc = pcfg.num_correspondences or cached["default_nc"]
    if nc not in cached["per_nc"]:
        raise KeyError(f"N_c={nc} not computed (run with --nc ... {nc})")
    entry = cached["per_nc"][nc]
    cand = Candidates(**entry["cand"])
    ref_points, src_points = cached["ref_points"], cached["src_points"]
    be = register_module.stage_backends(backend, "cpu")
    with ops.trusted_inputs():
        with miretr_fast.use_backend(be["ot"]):
            corr = point_correspondences(entry["log_assignment"], cand, ref_points, src_points, pcfg.topk,
                                         pcfg.confidence)
        with miretr_fast.use_backend(be["selection"]):
            keys = corr.ref_index * src_points.shape[0] + corr.src_index
            inst = select_instances(corr.src, corr.ref, corr.scores.to(corr.src.dtype), corr.lengths, src_points,
                                    ref_points, float(item["diameter"]), pcfg, keys=keys)
    ir = metrics.inlier_ratio(inst.corr_src, inst.corr_ref, item["poses"], data_cfg.ir_radius)
    return inst.poses.double().cpu(), ir, dict(inst.num_candidates)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    scene_arguments(ap, "val", 8)
    ap.add_argument("--nc", type=int, nargs="+", default=[], help="N_c values to build candidates + OT for")
    ap.add_argument("--setting", action="append", default=[], help="'default' or key=value[,key=value...]")
    ap.add_argument("--json", default=None)
    ap.add_argument("--check", action="store_true", help="scene 0: re-run the default N_c's candidates + OT "
                    "the replicated way and compare with register()'s")
    ap.add_argument("--passes-only", action="store_true", help="only compute / cache the model passes")
    args = ap.parse_args(argv)

    data_cfg = DataConfig()
    model, info, protocol, ds, cache = open_scenes(args, args.scenes)
    base_cfg = PipelineConfig.for_model(model.config)
    items, passes = [], []
    for i in range(args.scenes):
        item = ds[i]
        path = cache / f"{args.config}_{protocol}_{args.split}_{int(item['seed'])}.pt" if cache else None
        cached = torch.load(path, weights_only=False) if path is not None and path.exists() else None
        missing = [nc for nc in args.nc if cached is None or nc not in cached["per_nc"]]
        if cached is None or missing:
            cached = model_pass(model, item, base_cfg, args.nc, args.backend, "cpu", check=args.check and i == 0)
            if path is not None:
                path.parent.mkdir(parents=True, exist_ok=True)
                torch.save(cached, path)
            print(f"scene {i} ({item['family']}, {len(item['poses'])} GT, {cached['num_scene_superpoints']} scene / "
                  f"{cached['num_model_superpoints']} model superpoints): pass {cached['seconds']:.0f} s, "
                  + ", ".join(f"N_c {k}: {v['seconds']:.0f} s" for k, v in cached["per_nc"].items()),
                  file=sys.stderr, flush=True)
        items.append(item)
        passes.append(cached)
    if args.passes_only:
        return 0

    results = []
    for text in args.setting or ["default"]:
        over = parse_setting(text)
        pcfg = base_cfg.replace(**over)
        meter = metrics.RegistrationMeter(data_cfg.rte_threshold)
        scenes, t0 = [], time.perf_counter()
        for i, (item, cached) in enumerate(zip(items, passes)):
            poses, ir, counts = run_setting(cached, item, pcfg, data_cfg, args.backend)
            p, r = meter.update(poses.numpy(), item["poses"], item["model_points"], bool(item["symmetric"]),
                                float(item["diameter"]), ir)
            same = None
            if repr(pcfg) == cached.get("register_config"):  # the settings register() ran with
                rp = cached["register_poses"]
                same = bool(rp.shape == poses.shape and torch.allclose(rp, poses, atol=1e-4))
            scenes.append({"index": i, "seed": int(item["seed"]), "gt": int(len(item["poses"])),
                           "found": int(poses.shape[0]), "precision": p, "recall": r, "IR": ir, "counts": counts,
                           "same_as_register": same})
        s = meter.summary()
        res = {"setting": text, "overrides": over, "summary": s, "scenes": scenes,
               "seconds": time.perf_counter() - t0}
        results.append(res)
        flag = ""
        if all(x["same_as_register"] is not None for x in scenes):
            flag = "  (= register)" if all(x["same_as_register"] for x in scenes) else "  (WARNING: differs from register)"
        print(f"{text:<48} MR {s['MR'] * 100:5.1f}  MP {s['MP'] * 100:5.1f}  MF {s['MF'] * 100:5.1f}  "
              f"IR {s.get('IR', 0) * 100:5.1f}  found {sum(x['found'] for x in scenes):>3}/"
              f"{sum(x['gt'] for x in scenes)}  R/scene " + " ".join(f"{x['recall']:.2f}" for x in scenes)
              + f"  [{res['seconds']:.0f} s]{flag}", flush=True)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps({"config": args.config, "split": args.split, "scenes": args.scenes,
                                               "weights": info["weights"], "base": str(base_cfg),
                                               "superpoints": [c["num_scene_superpoints"] for c in passes],
                                               "results": results}, indent=1, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
