"""Register every instance of a model cloud in a scene cloud with a MIRETR model, end to end.

``register(model, model_points, scene_points)`` -> :class:`Registration` (poses model -> scene, scores,
inlier counts, per-stage timings). Stages: ``pyramid`` (voxel grid + KPConv neighbour pyramid),
``backbone`` (KPConv-FPN), ``transformer`` (rest of the forward: partition, kNN, geodesics, embeddings,
transformer, superpoint matching), ``candidates``, ``ot`` (scores, Sinkhorn, mutual top-k), ``selection``.

:func:`attach` (run on import of :mod:`miretr_fast.pipeline`) adds it as ``MIRETR.register(model_points,
scene_points, **kw)``. :func:`load_model` builds a model from shipped or given weights.
"""
from __future__ import annotations

import time
import warnings
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import torch

import miretr_fast
from miretr_fast import ops
from miretr_fast.model import MIRETR, MIRETRConfig, get_config

from .candidates import instance_candidates, predicted_masks
from .config import PipelineConfig
from .matching import candidate_scores, optimal_transport, point_correspondences
from .selection import Instances, select_instances

WEIGHTS_DIR = Path(__file__).resolve().parent.parent / "weights"
STAGES = ("pyramid", "backbone", "transformer", "candidates", "ot", "selection")
DEFAULT_NEIGHBOR_LIMITS = (40, 40, 40, 40)  # DataConfig.neighbor_limits, what the models are trained with


class UntrainedModelWarning(UserWarning):
    """The model has random weights: its registrations are not meaningful."""


def untrained_message(config_name: str) -> str:
    return f"no trained weights for config {config_name}: results are from an untrained model"


# ---------------------------------------------------------------------------------------------- weights
def save_weights(model: MIRETR, path) -> None:
    """Write ``{"config": dict, "state_dict": fp16}`` (the format of ``miretr_fast/weights/<config>.pt``)."""
    sd = {k: (v.half() if v.is_floating_point() else v).cpu() for k, v in model.state_dict().items()}
    torch.save({"config": model.config.to_dict(), "state_dict": sd}, Path(path))


def shipped_weights(config_name: str) -> Path | None:
    """``miretr_fast/weights/<config>.pt`` if the package holds it."""
    p = WEIGHTS_DIR / f"{config_name}.pt"
    return p if p.is_file() else None


def load_model(config: str | MIRETRConfig = "bin", weights=None, device="cpu", seed: int = 0,
               warn: bool = True) -> tuple[MIRETR, dict]:
    """A MIRETR model in eval mode on ``device`` and ``info`` (``trained``, ``weights``, ``message``).

    ``weights``: a path to a ``.pt`` file (this package's format, or a ``miretr-fast train`` checkpoint with
    ``model`` and ``config``); None = the shipped ``miretr_fast/weights/<config>.pt`` when present. Without
    weights the model is randomly initialised with ``seed`` and a :class:`UntrainedModelWarning` is issued
    (``warn``)."""
    cfg = get_config(config) if isinstance(config, str) else config
    path = Path(weights) if weights is not None else shipped_weights(cfg.name)
    state = None
    if path is not None:
        if not path.is_file():
            raise FileNotFoundError(f"weights file {path} does not exist")
        try:
            ckpt = torch.load(path, map_location="cpu", weights_only=False)
        except Exception as e:  # noqa: BLE001 - any unpickling failure is a bad file for the user
            raise ValueError(f"{path}: not a weights file ({type(e).__name__}: {e})") from None
        if not isinstance(ckpt, dict) or not ({"state_dict", "model"} & set(ckpt)):
            raise ValueError(f"{path}: expected a dict with 'state_dict' (or a training checkpoint with 'model')")
        if isinstance(ckpt.get("config"), dict):
            cfg = MIRETRConfig.from_dict(ckpt["config"])
        state = ckpt.get("state_dict", ckpt.get("model"))
    torch.manual_seed(int(seed))
    model = MIRETR(cfg)
    if state is not None:
        model.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in state.items()})
    model = model.to(device).eval()
    info = {"trained": state is not None, "weights": str(path) if state is not None else None,
            "config": cfg.name, "message": None if state is not None else untrained_message(cfg.name)}
    if state is None and warn:
        warnings.warn(info["message"], UntrainedModelWarning, stacklevel=2)
    return model, info


def best_device() -> torch.device:
    """CUDA when torch and Warp both see it, else CPU."""
    if torch.cuda.is_available() and ops.backend_available("warp", "cuda"):
        return torch.device("cuda")
    return torch.device("cpu")


# ---------------------------------------------------------------------------------------------- timing
class StageTimer:
    """Wall-clock seconds per stage, synchronising CUDA at the boundaries; when not ``enabled`` it records
    nothing and never synchronises."""

    def __init__(self, device: torch.device, enabled: bool = True):
        self.device, self.times, self.enabled = torch.device(device), {}, bool(enabled)

    def now(self) -> float:
        if self.enabled and self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        return time.perf_counter()

    @contextmanager
    def stage(self, name: str):
        if not self.enabled:
            yield
            return
        t = self.now()
        yield
        self.times[name] = self.times.get(name, 0.0) + self.now() - t


@dataclass
class Registration:
    """The instances found: ``poses`` (K, 4, 4) float64 CPU model -> scene, best first; ``scores`` (K,) =
    model-point inlier fraction; ``inliers`` (K,) model points with a scene point within r_m; ``votes`` (K,)
    global-vote inliers; ``timings`` seconds per stage (:data:`STAGES`) with ``time_stages``, else only the
    ``total`` wall time of the call; ``instances`` the device-side
    :class:`Instances`; ``outputs`` (with ``return_outputs``) the model outputs and predicted masks."""

    poses: torch.Tensor
    scores: torch.Tensor
    inliers: torch.Tensor
    votes: torch.Tensor
    timings: dict
    instances: Instances
    outputs: dict | None = field(default=None, repr=False)

    def __len__(self) -> int:
        return int(self.poses.shape[0])

    def to_dict(self) -> dict:
        return {"instances": [{"pose": p.tolist(), "score": float(s), "inliers": int(i), "votes": int(v)}
                              for p, s, i, v in zip(self.poses, self.scores, self.inliers, self.votes)],
                "timings": dict(self.timings), "candidates": dict(self.instances.num_candidates)}


def _cloud(x, name: str, device) -> torch.Tensor:
    t = torch.as_tensor(x)
    if t.dim() != 2 or t.shape[1] != 3:
        raise ValueError(f"{name} must be an (N, 3) array of points, got shape {tuple(t.shape)}")
    if t.shape[0] == 0:
        raise ValueError(f"{name} is empty")
    if not t.is_floating_point():
        raise TypeError(f"{name} must hold floating-point coordinates, got {t.dtype}")
    t = t.to(device=device, dtype=torch.float32)
    if not bool(torch.isfinite(t).all()):
        raise ValueError(f"{name} contains NaN or infinite coordinates")
    return t


def cloud_diameter(points: torch.Tensor, max_points: int = 4096) -> float:
    """Largest distance between two points (on an evenly strided subset above ``max_points``)."""
    p = points[:: max(1, points.shape[0] // max_points)].double()
    return float(torch.cdist(p, p).max())


BACKEND_STAGES = ("pyramid", "model", "ot", "selection")


def superpoint_matching_settings(cfg: PipelineConfig, mcfg: MIRETRConfig) -> dict:
    """The model batch's ``matching`` entry for the pipeline settings: N_c (the pipeline's, else the model
    config's) and the per-scene-superpoint cap."""
    num = cfg.num_correspondences if cfg.num_correspondences is not None else mcfg.matching.num_correspondences
    return {"num_correspondences": int(num), "per_ref": cfg.superpoint_per_ref}


def stage_backends(backend, device) -> dict:
    """Backend per stage group (``pyramid``, ``model`` = backbone + transformer, ``ot``, ``selection``).

    ``backend``: a name for every stage, a dict of names (missing stages: the current default), None (the
    current default everywhere), or ``"auto"``: warp everywhere on CUDA; on the CPU warp except the selection,
    whose pose ops run on the torch reference (small batched 3x3 work: compiling their Warp kernels from a
    cold cache costs more than they ever save on one CPU thread). The selection's one neighbour search (the
    pruning's nearest scene points) takes the pyramid's backend in :func:`register`."""
    device = torch.device(device)
    if backend == "auto":
        return {s: ("torch" if s == "selection" and device.type == "cpu" else "warp") for s in BACKEND_STAGES}
    if backend is None or isinstance(backend, str):
        name = backend or miretr_fast.get_backend()
        if name not in miretr_fast.BACKENDS:
            raise ValueError(f"unknown backend {name!r}; expected 'auto' or one of {list(miretr_fast.BACKENDS)}")
        return {s: name for s in BACKEND_STAGES}
    if isinstance(backend, dict):
        unknown = set(backend) - set(BACKEND_STAGES)
        if unknown:
            raise ValueError(f"unknown backend stages {sorted(unknown)}; expected {BACKEND_STAGES}")
        return {s: backend.get(s) or miretr_fast.get_backend() for s in BACKEND_STAGES}
    raise TypeError(f"backend must be None, a name, 'auto' or a dict, got {type(backend).__name__}")


#: ``register`` runs under ``torch.inference_mode`` (no autograd bookkeeping per op: less host time per op,
#: which bounds a CUDA registration); False: under ``torch.no_grad``. The returned tensors are then inference
#: tensors: read them freely, but ``.clone()`` one before using it in autograd.
INFERENCE_MODE = True


def register(model: MIRETR, model_points, scene_points, config: PipelineConfig | None = None, device=None,
             backend: str | None = None, voxelize: bool = True, diameter: float | None = None,
             neighbor_limits=DEFAULT_NEIGHBOR_LIMITS, return_outputs: bool = False,
             time_stages: bool = False) -> Registration:
    """Register every instance of ``model_points`` (M, 3) in ``scene_points`` (N, 3) (metres, the model
    config's units). Runs without autograd (:data:`INFERENCE_MODE`).

    Args:
        model: a :class:`~miretr_fast.model.MIRETR` (put in eval mode here).
        config: pipeline settings (default: :meth:`PipelineConfig.for_model` of the model's config).
        device: where everything runs (default: the model's device).
        backend: op backend: a name, ``"auto"`` or a dict per stage group (:func:`stage_backends`).
        voxelize: grid-subsample both clouds at the config voxel first (off for clouds that already are, like
            the synthetic scenes, so the pyramid equals the training collate's).
        diameter: the model's diameter for NMS (default: that of ``model_points``).
        neighbor_limits: KPConv neighbour limits per stage (the training data's by default).
        time_stages: time every stage of :data:`STAGES` into ``Registration.timings``; on CUDA that
            synchronises the device at each stage boundary (~12 times), so it is off by default and the
            timings hold only the ``total``.
    """
    start = time.perf_counter()
    with torch.inference_mode() if INFERENCE_MODE else torch.no_grad():
        reg = _register(model, model_points, scene_points, config, device, backend, voxelize, diameter,
                        neighbor_limits, return_outputs, time_stages)
    if not time_stages:
        reg.timings = {"total": time.perf_counter() - start}  # the results are on the host: nothing in flight
    return reg


def _register(model, model_points, scene_points, config, device, backend, voxelize, diameter, neighbor_limits,
              return_outputs, time_stages) -> Registration:
    mcfg = model.config
    cfg = config or PipelineConfig.for_model(mcfg)
    device = torch.device(device) if device is not None else next(model.parameters()).device
    model.eval()
    src0 = _cloud(model_points, "model_points", device)
    ref0 = _cloud(scene_points, "scene_points", device)
    timer = StageTimer(device, time_stages)
    v = float(mcfg.voxel_size)
    be = stage_backends(backend, device)
    # _cloud checked the user's clouds (shape, dtype, finite): the ops below need not read them again
    with miretr_fast.use_backend(be["pyramid"]), ops.trusted_inputs():
        with timer.stage("pyramid"):
            pts = torch.cat([ref0, src0])
            lens = torch.tensor([ref0.shape[0], src0.shape[0]], device=device)
            if voxelize:
                pts, lens = ops.grid_subsample(pts, lens, v)
            pyr = ops.precompute_pyramid(pts, lens, mcfg.backbone.num_stages, v, mcfg.backbone.radius_factor * v,
                                         list(neighbor_limits))
    if diameter is None:
        diameter = cloud_diameter(pts[int(lens[0]):])

    with miretr_fast.use_backend(be["model"]):
        batch = {"pyramid": pyr, "matching": superpoint_matching_settings(cfg, mcfg)}
        if time_stages:
            out = _timed_forward(model, batch, timer)
        else:
            out = model(batch)

    # the op inputs below are the model's outputs: no value re-checks (each a host synchronisation on CUDA)
    with ops.trusted_inputs():
        with miretr_fast.use_backend(be["ot"]):
            with timer.stage("candidates"):
                masks = predicted_masks(out, cfg.mask_threshold)
                ref_anchor, src_anchor = out["corr_ref"], out["corr_src"]  # at the pipeline's matching settings
                cand = instance_candidates(out, ref_anchor, src_anchor, masks,
                                           mcfg.matching.max_candidate_points, cfg.seed)
            with timer.stage("ot"):
                scores = candidate_scores(out["ref_feats"], out["src_feats"], cand)
                log_assignment = optimal_transport(model.optimal_transport, scores, cand)
                corr = point_correspondences(log_assignment, cand, out["ref_points"], out["src_points"], cfg.topk,
                                             cfg.confidence)
        with miretr_fast.use_backend(be["selection"]):
            with timer.stage("selection"):
                keys = corr.ref_index * out["src_points"].shape[0] + corr.src_index
                inst = select_instances(corr.src, corr.ref, corr.scores.to(corr.src.dtype), corr.lengths,
                                        out["src_points"], out["ref_points"], diameter, cfg, keys=keys,
                                        neighbor_backend=be["pyramid"])
    outputs = None
    if return_outputs:
        outputs = {"model": out, "masks": masks, "candidates": cand, "correspondences": corr, "pyramid": pyr,
                   "diameter": diameter}
    return Registration(inst.poses.double().cpu(), inst.scores.cpu(), inst.inliers.cpu(), inst.votes.cpu(),
                        {s: timer.times.get(s, 0.0) for s in STAGES}, inst, outputs)


def _timed_forward(model: MIRETR, batch: dict, timer: StageTimer) -> dict:
    """``model(batch)``, its backbone and the rest (``transformer``) timed into ``timer``."""
    marks = {}
    pre = model.backbone.register_forward_pre_hook(lambda *a: marks.__setitem__("b0", timer.now()))
    post = model.backbone.register_forward_hook(lambda *a: marks.__setitem__("b1", timer.now()))
    try:
        t0 = timer.now()
        out = model(batch)
        t1 = timer.now()
    finally:
        pre.remove()
        post.remove()
    timer.times["backbone"] = marks["b1"] - marks["b0"]
    timer.times["transformer"] = (t1 - t0) - timer.times["backbone"]
    return out


def _register_method(self: MIRETR, model_points, scene_points, **kwargs) -> Registration:
    """``MIRETR.register(model_points, scene_points, **kw)``: :func:`miretr_fast.pipeline.register.register`."""
    return register(self, model_points, scene_points, **kwargs)


def attach() -> None:
    """Add :func:`register` as the method ``MIRETR.register`` (idempotent; keeps one the model defines)."""
    if getattr(MIRETR, "register", None) in (None, _register_method):
        MIRETR.register = _register_method
