"""Training loop for MIRETR: Adam + ExponentialLR (the paper's schedule), gradient clipping, seeds, optional
bf16 autocast on CUDA, an opt-in ``torch.compile`` of the transformer (``TrainConfig.compile``), opt-in CUDA-graph
replay of the backbone and the transformer (``TrainConfig.graph_backbone`` / ``graph_transformer``), a text
progress bar, checkpoints with resume, per-epoch validation, JSONL metrics, and DistributedDataParallel when
launched by ``torchrun`` (NCCL on CUDA, gloo on CPU).

Validation reports the loss terms on the validation split, plus whatever ``val_metrics_fn`` returns (``miretr-fast
train`` passes :class:`~miretr_fast.train.validation.RegistrationValidation`: MP / MR of the inference pipeline,
and ``val_MF`` from their means).
"""
from __future__ import annotations

import json
import math
import os
import random
import sys
import time
from pathlib import Path
from typing import Callable, Iterable

import numpy as np
import torch
import torch.distributed as dist

from miretr_fast.data.collate import move_batch
from miretr_fast.model import MIRETR, MIRETRConfig, MIRETRLoss
from .validation import add_f1

LOSS_KEYS = ("loss", "circle", "nll", "mask_bce", "mask_dice")


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def init_distributed(device: torch.device | None = None) -> tuple[int, int]:
    """Initialise torch.distributed from torchrun's environment (``WORLD_SIZE`` > 1); returns (rank, world).
    Backend: NCCL for CUDA devices, gloo otherwise. A no-op (0, 1) outside torchrun."""
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return 0, 1
    backend = "nccl" if device is not None and device.type == "cuda" else "gloo"
    dist.init_process_group(backend=backend)
    return dist.get_rank(), dist.get_world_size()


class ProgressBar:
    """One-line text progress bar: ``[###...] step/total  loss terms  it/s``."""

    def __init__(self, total: int, prefix: str, stream=sys.stderr, enabled: bool = True, width: int = 24):
        self.total, self.prefix, self.stream, self.enabled, self.width = total, prefix, stream, enabled, width
        self.t0 = time.perf_counter()

    def update(self, step: int, terms: dict) -> None:
        if not self.enabled:
            return
        frac = step / max(self.total, 1)
        bar = "#" * int(frac * self.width) + "." * (self.width - int(frac * self.width))
        rate = step / max(time.perf_counter() - self.t0, 1e-9)
        txt = " ".join(f"{k}={v:.3f}" for k, v in terms.items())
        self.stream.write(f"\r{self.prefix} [{bar}] {step}/{self.total} {txt} {rate:.2f} it/s")
        self.stream.flush()

    def close(self) -> None:
        if self.enabled:
            self.stream.write("\n")
            self.stream.flush()


def selection_score(summary: dict) -> tuple[float, float]:
    """The key ``best.pt`` minimises: (-val_MF, val_loss); without registration metrics (0, val_loss), without
    validation (0, train_loss). MF is what the weights are for; with a few validation scenes it ties often, and
    the loss then decides."""
    loss = summary.get("val_loss", summary.get("train_loss", math.inf))
    mf = summary.get("val_MF")
    return (-float(mf) if mf is not None and math.isfinite(mf) else 0.0, float(loss))


class Trainer:
    """Trains ``MIRETR(config)`` on batches of one scene/model pair (the collate's output, batch size 1).

    Args:
        config: the model config (``config.train`` holds the optimisation settings).
        train_data: an iterable of batches (e.g. a ``DataLoader``); re-iterated every epoch.
        val_data: optional iterable of validation batches.
        out_dir: where ``metrics.jsonl``, ``last.pt`` and ``best.pt`` go (rank 0 only).
        device: torch device; backend: op backend name ("torch" / "warp") or None for the current default.
        val_metrics_fn: optional ``fn(model, batch) -> dict`` of extra validation numbers (e.g. MR/MP/MF).
        progress: show the progress bar (rank 0).
    """

    def __init__(self, config: MIRETRConfig, train_data: Iterable, val_data: Iterable | None = None,
                 out_dir: str | os.PathLike | None = None, device: str | torch.device = "cpu",
                 backend: str | None = None, val_metrics_fn: Callable | None = None, progress: bool = True,
                 model: MIRETR | None = None):
        self.config, self.tc = config, config.train
        self.device = torch.device(device)
        self.backend = backend
        self.rank, self.world = init_distributed(self.device)
        seed_everything(self.tc.seed + self.rank)
        self.model = (model if model is not None else MIRETR(config)).to(self.device)
        if (self.tc.graph_backbone or self.tc.graph_transformer) and self.world > 1:
            raise ValueError("train.graph_backbone / graph_transformer run in one process (their graphs are not "
                             "set up for DDP)")
        if self.tc.graph_transformer and (self.tc.compile or self.tc.amp):
            raise ValueError("train.graph_transformer excludes compile and amp")
        if self.tc.graph_backbone and self.tc.compile and self.tc.compile_mode == "reduce-overhead":
            # two CUDA-graph systems in one step: inductor's graph trees failed their live-tensor check
            # beside the backbone's recordings (run 44, H100; run 41 passed): use graph_transformer instead
            raise ValueError("train.graph_backbone excludes compile_mode 'reduce-overhead' (use graph_transformer "
                             "for the transformer's CUDA graphs)")
        if self.tc.compile:  # the layers only: the state_dict keys stay those of an eager model
            tc = self.tc
            self.model.transformer.compile_forward(backend=tc.compile_backend, mode=tc.compile_mode or None,
                                                   pad_multiple=tc.compile_pad)
        if self.tc.graph_backbone:
            self.model.backbone.replay_cuda_graphs()
        if self.tc.graph_transformer:
            self.model.transformer.replay_cuda_graphs()
        self.net = self.model
        if self.world > 1:
            ids = [self.device.index] if self.device.type == "cuda" else None
            self.net = torch.nn.parallel.DistributedDataParallel(self.model, device_ids=ids,
                                                                 find_unused_parameters=True)
        self.loss_fn = MIRETRLoss(config.loss)
        # fused: on CUDA one kernel for all parameters instead of a multi-tensor launch per operation; on the CPU
        # one pass per parameter instead of ~10 (bin model, 11.9M parameters, 2-core EPYC: ~50-70 ms per step
        # against ~210-810 ms for the per-parameter loop, measured side by side under load)
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=self.tc.lr, weight_decay=self.tc.weight_decay,
                                          fused=self.device.type in ("cuda", "cpu") or None)
        # a fused Adam takes the skip of a non-finite step on the device (train_step)
        self._skip_on_device = bool(self.optimizer.defaults.get("fused"))
        self.scheduler = torch.optim.lr_scheduler.ExponentialLR(self.optimizer, gamma=self.tc.lr_gamma)
        self.train_data, self.val_data, self.val_metrics_fn = train_data, val_data, val_metrics_fn
        self.out_dir = Path(out_dir) if out_dir is not None else None
        if self.out_dir is not None and self.rank == 0:
            self.out_dir.mkdir(parents=True, exist_ok=True)
        self.epoch, self.step, self.best = 0, 0, (math.inf, math.inf)
        self.progress = progress and self.rank == 0
        self.amp = bool(self.tc.amp) and self.device.type == "cuda"
        # walked once here, not every step: ``net.train()`` and ``model.parameters()`` recurse over ~330 modules
        # (``net.train()`` alone took ~3 ms per bin step under cProfile, run 35; the step is host-bound on CUDA)
        self._all_modules = list(self.net.modules())
        self._params = list(self.model.parameters())  # clipping skips those without a gradient

    # ------------------------------------------------------------------ logging / checkpoints
    def log(self, record: dict) -> None:
        if self.out_dir is None or self.rank != 0:
            return
        with open(self.out_dir / "metrics.jsonl", "a") as f:
            f.write(json.dumps(record) + "\n")

    def state_dict(self) -> dict:
        return {"model": self.model.state_dict(), "optimizer": self.optimizer.state_dict(),
                "scheduler": self.scheduler.state_dict(), "epoch": self.epoch, "step": self.step,
                "best": self.best, "config": self.config.to_dict()}

    def save_checkpoint(self, path) -> None:
        if self.rank == 0:
            path = Path(path)
            tmp = path.with_suffix(path.suffix + ".tmp")
            torch.save(self.state_dict(), tmp)
            os.replace(tmp, path)

    def load_checkpoint(self, path) -> None:
        ckpt = torch.load(path, map_location=self.device, weights_only=False)
        self.model.load_state_dict(ckpt["model"])
        self.optimizer.load_state_dict(ckpt["optimizer"])
        self.scheduler.load_state_dict(ckpt["scheduler"])
        self.epoch, self.step = int(ckpt["epoch"]), int(ckpt["step"])
        best = ckpt.get("best", math.inf)
        # checkpoints before the MF criterion hold a plain validation loss: any new score replaces it
        self.best = tuple(best) if isinstance(best, (tuple, list)) else (math.inf, float(best))

    # ------------------------------------------------------------------ steps
    def _forward(self, batch) -> dict:
        import miretr_fast

        batch = move_batch(batch, self.device)
        with miretr_fast.use_backend(self.backend or miretr_fast.get_backend()):
            with torch.autocast("cuda", dtype=torch.bfloat16, enabled=self.amp):
                out = self.net(batch, superpoint_matches=False)  # no loss reads them (a host read)
            return self.loss_fn(out)

    def train_step(self, batch) -> dict:
        """One optimisation step; returns the loss terms as floats (``skipped`` True on a non-finite loss)."""
        if not all(m.training for m in self._all_modules):
            self.net.train()
        terms = self._forward(batch)
        loss = terms["loss"]
        # the step's one device-to-host read: every loss term, and whether the loss is finite (on all ranks)
        values = torch.stack([terms[k].detach().float() for k in LOSS_KEYS])
        finite = torch.isfinite(values[:1])
        if self.world > 1:  # all ranks skip together so DDP stays in step
            flag = finite.float().to(self.device)
            dist.all_reduce(flag, op=dist.ReduceOp.MIN)
            finite = flag > 0
        self.optimizer.zero_grad(set_to_none=True)
        if self._skip_on_device:
            # the fused Adam skips a non-finite step itself (its found_inf input, as under a GradScaler), so the
            # read waits for the step's end: no synchronisation between the forward and the backward
            loss.backward()
            self._clip_gradients()
            self.optimizer.found_inf = (~finite).to(torch.float32).reshape(())
            self.optimizer.step()
            host = torch.cat([values, finite.to(values)]).tolist()
            ok = host[-1] > 0
        else:
            host = torch.cat([values, finite.to(values)]).tolist()
            ok = host[-1] > 0
            if ok:
                loss.backward()
                self._clip_gradients()
                self.optimizer.step()
        self.step += 1
        out = dict(zip(LOSS_KEYS, host[:-1]))
        out["skipped"] = not ok
        return out

    def _clip_gradients(self) -> None:
        if self.tc.max_grad_norm:
            torch.nn.utils.clip_grad_norm_(self._params, self.tc.max_grad_norm,
                                           foreach=self.device.type == "cuda" or None)

    @torch.no_grad()
    def validate(self) -> dict:
        """Mean loss terms over the validation data (all ranks reduced), plus ``val_metrics_fn`` means."""
        self.net.eval()
        sums: dict[str, float] = {}
        count = 0
        for batch in self.val_data or []:
            terms = {k: float(v) for k, v in self._forward(batch).items() if k in LOSS_KEYS}
            if self.val_metrics_fn is not None:
                terms.update(self.val_metrics_fn(self.model, move_batch(batch, self.device)))
            for k, v in terms.items():
                sums[k] = sums.get(k, 0.0) + v
            count += 1
        keys = sorted(sums)
        vec = torch.tensor([sums[k] for k in keys] + [count], dtype=torch.float64)
        if self.world > 1:
            vec = vec.to(self.device)
            dist.all_reduce(vec)
            vec = vec.cpu()
        n = max(float(vec[-1]), 1.0)
        return add_f1({f"val_{k}": float(vec[i]) / n for i, k in enumerate(keys)})

    def fit(self, epochs: int | None = None, steps_per_epoch: int | None = None, log_every: int = 10,
            time_limit: float | None = None) -> dict:
        """Train up to ``epochs`` (default ``config.train.epochs``) epochs, resuming at ``self.epoch``;
        validates, logs and checkpoints after each epoch: ``last.pt``, and ``best.pt`` by :func:`selection_score`
        (the highest validation MF, ties broken by the lower validation loss).

        ``time_limit`` (seconds of wall time for this call): no new epoch starts once it has passed, and a running
        epoch ends early (then validates and checkpoints as usual), so a job with a hard deadline keeps its work.
        """
        epochs = self.tc.epochs if epochs is None else int(epochs)
        steps_per_epoch = steps_per_epoch or self.tc.steps_per_epoch
        deadline = time.perf_counter() + time_limit if time_limit is not None else math.inf
        summary: dict = {}
        while self.epoch < epochs and time.perf_counter() < deadline:
            sampler = getattr(self.train_data, "sampler", None)
            if hasattr(sampler, "set_epoch"):
                sampler.set_epoch(self.epoch)
            try:
                total = steps_per_epoch or len(self.train_data)
            except TypeError:
                total = steps_per_epoch or 0
            bar = ProgressBar(total, f"epoch {self.epoch + 1}/{epochs}", enabled=self.progress)
            means: dict[str, float] = {}
            n = 0
            t0 = time.perf_counter()
            for i, batch in enumerate(self.train_data):
                if steps_per_epoch and i >= steps_per_epoch or time.perf_counter() >= deadline:
                    break
                terms = self.train_step(batch)
                n += 1
                for k in LOSS_KEYS:
                    means[k] = means.get(k, 0.0) + (terms[k] - means.get(k, 0.0)) / n
                bar.update(n, {k: means[k] for k in LOSS_KEYS})
                if self.step % log_every == 0:
                    self.log({"kind": "train", "epoch": self.epoch, "step": self.step,
                              "lr": self.optimizer.param_groups[0]["lr"], **terms})
            bar.close()
            elapsed = time.perf_counter() - t0
            self.scheduler.step()
            self.epoch += 1
            summary = {"kind": "epoch", "epoch": self.epoch, "step": self.step, "steps": n,
                       "steps_per_s": n / max(elapsed, 1e-9), "train_seconds": elapsed, **{f"train_{k}": v for k, v in means.items()}}
            if self.val_data is not None:
                t_val = time.perf_counter()
                summary.update(self.validate())
                summary["val_seconds"] = time.perf_counter() - t_val
            self.log(summary)
            if self.rank == 0 and self.progress:
                print(" ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in summary.items()),
                      file=sys.stderr)
            if self.out_dir is not None:
                score = selection_score(summary)
                if score < self.best:
                    self.best = score
                    self.save_checkpoint(self.out_dir / "best.pt")
                self.save_checkpoint(self.out_dir / "last.pt")
        return summary
