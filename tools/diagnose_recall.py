"""Where does the registration pipeline lose GT instances? Stage-by-stage recall / false-positive audit.

    python tools/diagnose_recall.py --config complete --weights checkpoints/complete-s4.pt --split test \
        --scenes 5 [--cache runs/diag] [--set nms_threshold=0.3 --set prune_factor=0.1] [--json out.json]

Per scene, the model and the pipeline run exactly as ``miretr-fast evaluate`` runs them
(:func:`miretr_fast.pipeline.register.register`, ``voxelize=False``, the scene's diameter); the OT log
assignment is captured on the way (and cached with ``--cache``, so later runs with other ``--set`` pipeline
settings skip the model and the OT). Then, per stage:

* superpoints: GT instances that own at least one scene superpoint (``node_instance_labels``, the training
  GT), that are hit by at least one of the N_c superpoint correspondences (scene superpoint on the instance),
  and by a *geometrically right* one (the model superpoint posed by that instance's GT pose lies within one
  superpoint voxel of the scene superpoint); predicted-mask mIoU, precision and recall;
* candidates / point matching: correspondences per candidate, their inlier ratio under the GT poses
  (``|T_k p - q| < ir_radius``, the IR metric's radius), GT instances with a candidate whose correspondences are
  mostly (> 50 %) inliers of that instance's pose, and with a candidate whose own pose (weighted Procrustes +
  ``refine_iters`` inlier refits, as in selection steps 2-3, on every candidate with >= 3 correspondences)
  registers the instance by :func:`miretr_fast.metrics.registration_matches` (the evaluation's criterion);
* selection: GT instances with a correct pose and false-positive poses among the survivors of every step of
  :func:`miretr_fast.pipeline.selection.select_instances` (its ``trace``): >= min correspondences, inliers
  after the first fit, after refinement, NMS cluster leaders, merged + refitted clusters, pruning by tau_3;
  plus why instances are lost at NMS (absorbed by a cluster led by another instance's pose or a wrong pose),
  at the merge refit (leader right, refit wrong) and at pruning.

The final poses are checked against those ``register`` returned (same seed: identical), and the scene's
precision / recall come from :func:`miretr_fast.metrics.precision_recall` as in ``evaluate``.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

from miretr_fast import metrics, ops
from miretr_fast.data.config import DataConfig
from miretr_fast.data.dataset import SyntheticSceneDataset
from miretr_fast.data.ground_truth import node_instance_labels
from miretr_fast.pipeline import PipelineConfig, load_model
import miretr_fast.pipeline.register  # noqa: F401  (the module, not the function of the package)
from miretr_fast.pipeline.candidates import Candidates, predicted_masks
from miretr_fast.pipeline.matching import point_correspondences
from miretr_fast.pipeline.selection import select_instances

register_module = sys.modules["miretr_fast.pipeline.register"]

BASE_SEEDS = {"test": 20_000_000, "val": 10_000_000, "train": 0}
SEL_STEPS = ("candidates", "fit", "refined", "nms", "merged", "kept")
OUT_KEYS = ("ref_points", "src_points", "ref_nodes", "src_nodes", "ref_knn", "src_knn", "corr_ref", "corr_src",
            "ref_node_feats", "src_node_feats", "ref_node_masks", "src_node_masks")


# ---------------------------------------------------------------------------------------------- model pass
def register_capturing_ot(model, item, pcfg, backend, device):
    """register() as evaluate runs it on a dataset item, also capturing the instance candidates and the OT log
    assignment: returns (result, {"log_assignment", "cand"})."""
    captured = {}
    original = register_module.optimal_transport

    def capture(layer, scores, cand):
        la = original(layer, scores, cand)
        captured["log_assignment"], captured["cand"] = la, cand
        return la

    register_module.optimal_transport = capture
    try:
        res = register_module.register(model, item["model_points"], item["points"], pcfg, device=device,
                                       backend=backend, voxelize=False, diameter=float(item["diameter"]),
                                       return_outputs=True, time_stages=True)
    finally:
        register_module.optimal_transport = original
    return res, captured


def model_pass(model, item, pcfg, backend, device):
    """register() as evaluate runs it, plus the OT log assignment; returns a cacheable dict."""
    res, captured = register_capturing_ot(model, item, pcfg, backend, device)
    out = res.outputs["model"]
    cand = captured["cand"]
    return {
        "out": {k: out[k].cpu() for k in OUT_KEYS},
        "mask_logits": out["mask_logits"][-1].float().cpu(),
        "cand": {k: getattr(cand, k).cpu() for k in ("ref_anchor", "src_anchor", "ref_idx", "ref_masks",
                                                       "src_idx", "src_masks")},
        "log_assignment": captured["log_assignment"].cpu(),
        "register_poses": res.poses.cpu(),
        "timings": res.timings,
        "pcfg_model": {k: getattr(pcfg, k) for k in ("mask_threshold", "seed", "num_correspondences")},
    }


# ---------------------------------------------------------------------------------------------- helpers
def _pose(R, t):
    T = torch.eye(4, dtype=torch.float64).repeat(R.shape[0], 1, 1)
    T[:, :3, :3] = R.double().cpu()
    T[:, :3, 3] = t.double().cpu()
    return T.numpy()


def _matches(poses, item, data_cfg):
    return metrics.registration_matches(poses, item["poses"].numpy(), item["model_points"].numpy(),
                                        bool(item["symmetric"]), float(item["diameter"]),
                                        data_cfg.rte_threshold)


def candidate_poses(corr, num_cand, diameter, cfg):
    """Selection steps 2-3 without the filters, on every candidate with >= 3 correspondences (diameter units,
    as select_instances works)."""
    lengths = corr.lengths
    ok = lengths >= 3
    ids = torch.nonzero(ok).flatten()
    if ids.numel() == 0:
        return ids, np.zeros((0, 4, 4))
    sel = ok[corr.candidate]
    s = 1.0 / diameter
    src, ref, w = corr.src[sel] * s, corr.ref[sel] * s, corr.scores[sel].to(corr.src.dtype)
    ln = lengths[ok]
    R, t = ops.weighted_procrustes(src, ref, w, ln, backend="torch")
    R, t, _ = ops.refine_poses(R, t, src, ref, w, ln, cfg.acceptance_radius * s, cfg.refine_iters,
                               backend="torch")
    return ids, _pose(R, t / s)


def analyse(item, cached, pcfg, data_cfg, check_register=True, backend="torch"):
    out = cached["out"]
    gt = item["poses"].double()
    K = gt.shape[0]
    diam = float(item["diameter"])
    r_ir = data_cfg.ir_radius
    rep = {"seed": int(item["seed"]), "family": item["family"], "symmetric": bool(item["symmetric"]), "gt": K}

    # ---- superpoints
    labels = node_instance_labels(out["ref_nodes"], out["src_nodes"], gt.float(), data_cfg.superpoint_voxel)
    rep["gt_with_superpoints"] = int(torch.unique(labels[labels >= 0]).numel())
    cr, cs = cached["cand"]["ref_anchor"], cached["cand"]["src_anchor"]  # the N_c the candidates came from
    cl = labels[cr]
    rep["sp_corr"] = int(cr.numel())
    rep["sp_corr_on_instance"] = int((cl >= 0).sum())
    rep["gt_hit_by_sp_corr"] = int(torch.unique(cl[cl >= 0]).numel())
    on = cl >= 0
    posed = torch.einsum("pij,pj->pi", gt[cl.clamp(min=0), :3, :3].float(), out["src_nodes"][cs]) \
        + gt[cl.clamp(min=0), :3, 3].float()
    right = on & ((posed - out["ref_nodes"][cr]).norm(dim=1) < data_cfg.superpoint_voxel)
    rep["sp_corr_right"] = int(right.sum())
    rep["gt_hit_by_right_sp_corr"] = int(torch.unique(cl[right]).numel())
    per_inst = torch.bincount(cl[on], minlength=K)
    rep["sp_corr_per_instance"] = per_inst.tolist()

    # ---- masks (as evaluate._gt_masks, and at the correspondences' anchors)
    knn = out["ref_knn"]
    n = labels.numel()
    pred = (torch.sigmoid(cached["mask_logits"]) > pcfg.mask_threshold) & (knn < n)
    padded = torch.cat([labels, labels.new_full((1,), -2)])
    valid = (knn < n) & (labels[:, None] >= 0)
    gtm = (padded[knn] == labels[:, None]) & valid
    rep["mask_mIoU"] = metrics.mask_miou(pred, gtm, valid)
    pa, ga = pred[cr] & valid[cr], gtm[cr]
    tp = (pa & ga).sum().item()
    rep["mask_precision_at_anchors"] = tp / max(1, pa.sum().item())
    rep["mask_recall_at_anchors"] = tp / max(1, ga.sum().item())

    # ---- point matching
    cand = Candidates(**cached["cand"])
    la = cached["log_assignment"]
    corr = point_correspondences(la, cand, out["ref_points"], out["src_points"], pcfg.topk, pcfg.confidence)
    P = len(cand)
    lengths = corr.lengths
    src64, ref64 = corr.src.double(), corr.ref.double()
    moved = torch.einsum("kij,qj->kqi", gt[:, :3, :3], src64) + gt[:, None, :3, 3]
    inl = (moved - ref64[None]).norm(dim=-1) < r_ir  # (K, Q)
    seg = corr.candidate
    per_cand_k = torch.zeros(K, P, dtype=torch.float64).index_add_(1, seg, inl.double())  # (K, P) inlier counts
    frac = per_cand_k / lengths.clamp(min=1).double()
    best_frac, best_k = frac.max(0) if K else (torch.zeros(P), torch.zeros(P, dtype=torch.long))
    rep["corr_total"] = int(lengths.sum())
    rep["corr_per_cand_mean"] = float(lengths.double().mean()) if P else 0.0
    rep["corr_per_cand_median"] = float(lengths.double().median()) if P else 0.0
    rep["cand_with_min_corr"] = int((lengths >= pcfg.min_correspondences).sum())
    rep["corr_inlier_ratio_any_gt"] = float(inl.any(0).double().mean()) if inl.shape[1] else 0.0
    rep["cand_best_gt_inlier_frac_mean"] = float(best_frac[lengths > 0].mean()) if (lengths > 0).any() else 0.0
    mostly = (best_frac > 0.5) & (lengths > 0)
    rep["cand_mostly_inliers"] = int(mostly.sum())
    rep["gt_with_mostly_inlier_cand"] = int(torch.unique(best_k[mostly]).numel())
    mostly_enough = mostly & (lengths >= pcfg.min_correspondences)
    rep["gt_with_mostly_inlier_cand_enough_corr"] = int(torch.unique(best_k[mostly_enough]).numel())
    # GT inliers of the candidates of each instance (best pose): how many correspondences a right candidate has
    rep["gt_inliers_of_mostly_inlier_cands_median"] = (
        float(per_cand_k.max(0).values[mostly].median()) if mostly.any() else 0.0)

    ids, cposes = candidate_poses(corr, P, diam, pcfg)
    cm = _matches(cposes, item, data_cfg) if len(cposes) else np.zeros((0, K), bool)
    rep["cand_pose_correct"] = int(cm.any(1).sum())
    rep["gt_with_correct_cand_pose"] = int(cm.any(0).sum())
    enough = (lengths[ids] >= pcfg.min_correspondences).numpy()
    rep["gt_with_correct_cand_pose_enough_corr"] = int(cm[enough].any(0).sum()) if enough.any() else 0
    cand_correct = np.zeros(P, bool)
    cand_correct[ids.numpy()] = cm.any(1)

    # ---- selection, with the trace
    trace = {}
    keys = corr.ref_index * out["src_points"].shape[0] + corr.src_index
    inst = select_instances(corr.src, corr.ref, corr.scores.to(corr.src.dtype), corr.lengths, out["src_points"],
                            out["ref_points"], diam, pcfg, keys=keys, backend=backend, trace=trace)
    final = inst.poses.double().cpu().numpy()
    if check_register and "register_poses" in cached:
        rp = cached["register_poses"].numpy()
        rep["same_as_register"] = bool(rp.shape == final.shape and np.allclose(rp, final, atol=1e-4))
    steps = {}
    step_matches = {}
    for step in ("fit", "refined", "nms", "merged", "kept"):
        if step not in trace:
            steps[step] = {"poses": 0, "gt_correct": 0, "false_pos": 0}
            continue
        m = _matches(_pose(trace[step]["R"], trace[step]["t"]), item, data_cfg)
        step_matches[step] = m
        steps[step] = {"poses": int(m.shape[0]), "gt_correct": int(m.any(0).sum()),
                       "false_pos": int((~m.any(1)).sum())}
    ec = lengths >= pcfg.min_correspondences
    steps = {"candidates": {"poses": P, "gt_correct": rep["gt_with_correct_cand_pose"],
                            "false_pos": int(len(cposes) - cm.any(1).sum())},
             "enough_corr": {"poses": int(ec.sum()), "gt_correct": rep["gt_with_correct_cand_pose_enough_corr"],
                             "false_pos": int((ec.numpy()[ids.numpy()] & ~cm.any(1)).sum())},
             **steps}
    rep["steps"] = steps

    # why lost at NMS / merge / prune
    if "nms" in trace:
        cluster = trace["nms"]["cluster"].numpy()  # of each refined candidate
        mr = step_matches["refined"]  # (n_refined, K)
        ml = step_matches["nms"]  # (n_clusters, K)
        lost_nms = np.nonzero(mr.any(0) & ~ml.any(0))[0]
        absorbed_by_other, absorbed_by_fp = 0, 0
        for k in lost_nms:
            leaders = {int(cluster[i]) for i in np.nonzero(mr[:, k])[0]}
            if any(ml[c].any() for c in leaders):
                absorbed_by_other += 1
            else:
                absorbed_by_fp += 1
        rep["lost_at_nms"] = int(lost_nms.size)
        rep["lost_at_nms_absorbed_by_other_instance"] = absorbed_by_other
        rep["lost_at_nms_absorbed_by_wrong_pose"] = absorbed_by_fp
        mm = step_matches["merged"]
        rep["merge_refit_broke"] = int((ml.any(1) & ~mm.any(1)).sum())
        rep["merge_refit_fixed"] = int((~ml.any(1) & mm.any(1)).sum())
        # clusters mixing correct poses of 2+ instances (NMS radius too large)
        mixed = 0
        for c in range(ml.shape[0]):
            members = np.nonzero(cluster == c)[0]
            if (mr[members].any(0)).sum() >= 2:
                mixed += 1
        rep["clusters_mixing_instances"] = mixed
        inl_m = trace["merged"]["inliers"].numpy()
        rep["merged_inliers_correct"] = sorted(inl_m[mm.any(1)].tolist(), reverse=True)
        rep["merged_inliers_false"] = sorted(inl_m[~mm.any(1)].tolist(), reverse=True)
        rep["prune_threshold"] = float(pcfg.prune_factor * inl_m.max())
        # duplicates: correct clusters of an instance already found by another correct cluster
        mk = step_matches["kept"]
        rep["kept_duplicates"] = int(mk.any(1).sum() - mk.any(0).sum())
        rep["leader_votes_correct"] = sorted(trace["nms"]["votes"].numpy()[ml.any(1)].tolist(), reverse=True)
        rep["leader_votes_false"] = sorted(trace["nms"]["votes"].numpy()[~ml.any(1)].tolist(), reverse=True)
    m = _matches(final, item, data_cfg) if len(final) else np.zeros((0, K), bool)
    p, r = metrics.precision_recall(m)
    rep["found"], rep["precision"], rep["recall"] = int(len(final)), p, r
    rep["num_candidates"] = inst.num_candidates
    return rep


# ---------------------------------------------------------------------------------------------- report
ROWS = [
    ("GT instances", "gt"),
    ("  own >= 1 scene superpoint", "gt_with_superpoints"),
    ("  hit by a superpoint corr (scene side)", "gt_hit_by_sp_corr"),
    ("  hit by a geometrically right sp corr", "gt_hit_by_right_sp_corr"),
    ("  have a candidate mostly GT inliers", "gt_with_mostly_inlier_cand"),
    ("    ... with >= min correspondences", "gt_with_mostly_inlier_cand_enough_corr"),
    ("  have a candidate with a correct pose", "gt_with_correct_cand_pose"),
]


def print_report(reps, file=sys.stdout):
    tot = lambda k: sum(r.get(k, 0) for r in reps)  # noqa: E731
    w = 44
    hdr = f"{'':{w}}" + "".join(f"{i:>6}" for i in range(len(reps))) + f"{'total':>8}"
    print(hdr, file=file)
    print(f"{'family':{w}}" + "".join(f"{r['family'][:5]:>6}" for r in reps), file=file)
    for name, k in ROWS:
        print(f"{name:{w}}" + "".join(f"{r.get(k, 0):>6}" for r in reps) + f"{tot(k):>8}", file=file)
    print("selection: GT instances with a correct pose among the survivors / false-positive poses", file=file)
    for step in ("candidates", "enough_corr", "fit", "refined", "nms", "merged", "kept"):
        g = [r["steps"][step]["gt_correct"] for r in reps]
        f = [r["steps"][step]["false_pos"] for r in reps]
        n = [r["steps"][step]["poses"] for r in reps]
        print(f"  {step:<12} poses {sum(n):>5}  GT correct" + "".join(f"{x:>4}" for x in g) + f" = {sum(g):>4}"
              + f"   FP" + "".join(f"{x:>4}" for x in f) + f" = {sum(f):>4}", file=file)
    for k in ("lost_at_nms", "lost_at_nms_absorbed_by_other_instance", "lost_at_nms_absorbed_by_wrong_pose",
              "clusters_mixing_instances", "merge_refit_broke", "merge_refit_fixed", "kept_duplicates"):
        print(f"  {k:<42}" + "".join(f"{r.get(k, 0):>4}" for r in reps) + f" = {tot(k)}", file=file)
    print("point matching", file=file)
    for k in ("sp_corr", "sp_corr_on_instance", "sp_corr_right", "corr_total", "corr_per_cand_mean",
              "corr_per_cand_median", "cand_with_min_corr", "corr_inlier_ratio_any_gt",
              "cand_best_gt_inlier_frac_mean", "cand_mostly_inliers", "gt_inliers_of_mostly_inlier_cands_median",
              "cand_pose_correct", "mask_mIoU", "mask_precision_at_anchors", "mask_recall_at_anchors"):
        vals = [r.get(k, 0) for r in reps]
        fmt = (lambda x: f"{x:>7.2f}") if any(isinstance(v, float) for v in vals) else (lambda x: f"{x:>7}")
        print(f"  {k:<42}" + "".join(fmt(v) for v in vals), file=file)
    mp = float(np.mean([r["precision"] for r in reps]))
    mr = float(np.mean([r["recall"] for r in reps]))
    print(f"final: found {tot('found')}  MR {mr * 100:.1f} %  MP {mp * 100:.1f} %  MF {metrics.f1(mp, mr) * 100:.1f} %"
          + ("" if all(r.get("same_as_register", True) for r in reps) else "  (WARNING: differs from register)"),
          file=file)


def scene_arguments(ap: argparse.ArgumentParser, split: str, scenes: int) -> None:
    """The command-line options this tool shares with tools/sweep_pipeline.py."""
    ap.add_argument("--config", default="complete")
    ap.add_argument("--weights", default=None)
    ap.add_argument("--protocol", default=None, help="scene protocol (default: the config name)")
    ap.add_argument("--split", default=split, choices=list(BASE_SEEDS))
    ap.add_argument("--scenes", type=int, default=scenes)
    ap.add_argument("--backend", default="warp")
    ap.add_argument("--cache", default=None, help="directory of cached model passes (read / written)")


def open_scenes(args, count: int):
    """(model, weights info, scene protocol, the first ``count`` scenes of the split, cache dir or None) for
    the parsed :func:`scene_arguments`; gradients off."""
    torch.set_grad_enabled(False)
    model, info = load_model(args.config, args.weights, "cpu", warn=False)
    protocol = args.protocol or (args.config if args.config in ("bin", "complete") else "bin")
    ds = SyntheticSceneDataset(protocol, args.split, count, base_seed=BASE_SEEDS[args.split], config=DataConfig())
    return model, info, protocol, ds, Path(args.cache) if args.cache else None


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    scene_arguments(ap, "test", 5)
    ap.add_argument("--first", type=int, default=0, help="first scene index")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="PipelineConfig override (repeatable; superpoint_per_ref, num_correspondences and "
                         "mask_threshold change the model pass and get their own cache files)")
    ap.add_argument("--json", default=None, help="write the per-scene reports here")
    args = ap.parse_args(argv)

    data_cfg = DataConfig()
    model, info, protocol, ds, cache = open_scenes(args, args.first + args.scenes)
    over = {}
    for kv in args.set:
        k, v = kv.split("=", 1)
        cur = getattr(PipelineConfig(), k)
        over[k] = None if v == "None" else (type(cur)(v) if cur is not None else int(v))
    pcfg = PipelineConfig.for_model(model.config, **over)
    reps = []
    for i in range(args.first, args.first + args.scenes):
        item = ds[i]
        tag = f"spr{pcfg.superpoint_per_ref}_nc{pcfg.num_correspondences}_m{pcfg.mask_threshold}"
        path = cache / f"{args.config}_{protocol}_{args.split}_{int(item['seed'])}_{tag}.pt" if cache else None
        if path is not None and path.exists():
            cached = torch.load(path, weights_only=False)
        else:
            cached = model_pass(model, item, pcfg, args.backend, "cpu")
            if path is not None:
                path.parent.mkdir(parents=True, exist_ok=True)
                torch.save(cached, path)
        post_over = set(over) - {"superpoint_per_ref", "num_correspondences", "mask_threshold", "seed"}
        rep = analyse(item, cached, pcfg, data_cfg, check_register=not post_over, backend=args.backend)
        rep["index"] = i
        reps.append(rep)
        print(f"scene {i} ({rep['family']}, {rep['gt']} GT): found {rep['found']} P {rep['precision']:.2f} "
              f"R {rep['recall']:.2f}", file=sys.stderr, flush=True)
    print(f"{protocol} {args.split} scenes {args.first}..{args.first + args.scenes - 1}, weights {info['weights']}, "
          f"pipeline {pcfg}")
    print_report(reps)
    if args.json:
        Path(args.json).write_text(json.dumps(reps, indent=1, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
