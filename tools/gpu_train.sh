#!/usr/bin/env bash
# One GPU-machine call of MIRETR training that survives the call's hard time limit and the file limits of the
# way back (at most 8 files of 16 MiB): trains CONFIG for MINUTES (stopping with a validated checkpoint),
# then writes to $OUT the fp16 weights split into 15 MiB parts (NO_PARTS=1: only to $RUN/weights.pt), metrics.jsonl
# and a log.
#
#   CONFIG=complete MINUTES=8 bash tools/gpu_train.sh              # from scratch
#   CONFIG=complete INIT=runs/complete/weights.pt bash tools/gpu_train.sh   # continue from earlier weights
#   CONFIG=complete RESUME=1 bash tools/gpu_train.sh    # the next call on the same warm machine: resume last.pt
#   RUN=/tmp/miretr-train/bin-b OUT=$OUT/b CONFIG=bin ... bash tools/gpu_train.sh &   # a second run beside the first
#
# Join the parts here with `cat OUT/weights.pt.part-* > miretr_fast/weights/<config>.pt` (the shipped format of
# miretr_fast.pipeline.save_weights). Extra train flags go in TRAIN_ARGS. Warp must be importable (on the GPU
# machine: `source .device/pN/install.sh` first). Scenes are generated, ray cast and collated on the GPU: in the
# training process (WORKERS=0, the default) or in WORKERS spawned processes on the same GPU (WORKER_DEVICE=cuda);
# the GPU machine's Warp has no CPU compiler, so CPU workers would fall back to the slow torch reference.
set -uo pipefail
OUT=${OUT:-/tmp/miretr-train-out}
CONFIG=${CONFIG:-complete}
MINUTES=${MINUTES:-8}
RUN=${RUN:-/tmp/miretr-train/$CONFIG}  # RUN=DIR: two trainings of one config side by side need their own
mkdir -p "$OUT" "$RUN"
export PYTHONUNBUFFERED=1
[ -n "${SKIP_INSTALL:-}" ] || python3 -m pip install -q --no-deps --no-build-isolation -e . >"$OUT/train.log" 2>&1 || { cat "$OUT/train.log"; exit 1; }
nvidia-smi --query-gpu=name --format=csv,noheader >>"$OUT/train.log" 2>&1
init=()
[ -n "${INIT:-}" ] && init=(--init-weights "$INIT")
# RESUME=1 on a warm machine: go on from the previous call's last.pt (model, Adam state, schedule, step, best)
[ -n "${RESUME:-}" ] && [ -f "$RUN/last.pt" ] && init=(--resume "$RUN/last.pt")
# metrics.jsonl reaches $OUT every 15 s, so a call cut short still returns the curves so far
( while sleep 15; do cp "$RUN/metrics.jsonl" "$OUT/" 2>/dev/null; done ) &
copier=$!
# a hard stop GRACE seconds after the time limit (a slow last validation must not eat the export below)
timeout --signal=INT --kill-after=20 "$(python3 -c "print(int(${MINUTES} * 60 + ${GRACE:-75}))")" \
python3 -m miretr_fast.cli train --config "$CONFIG" --device "${DEVICE:-cuda}" --backend warp --no-progress \
  --workers "${WORKERS:-0}" --worker-device "${WORKER_DEVICE:-cuda}" \
  --time-limit "$MINUTES" --steps-per-epoch "${STEPS_PER_EPOCH:-250}" --val-scenes "${VAL_SCENES:-6}" \
  --train-scenes "${TRAIN_SCENES:-100000}" --epochs "${EPOCHS:-1000}" --out "$RUN" "${init[@]}" ${TRAIN_ARGS:-} \
  >>"$OUT/train.log" 2>&1
echo "train exit $?" >>"$OUT/train.log"
kill "$copier" 2>/dev/null
cp "$RUN/metrics.jsonl" "$OUT/" 2>/dev/null
python3 - "$RUN" "$CONFIG" <<'PY' >>"$OUT/train.log" 2>&1
import os
import sys
from pathlib import Path

import torch

from miretr_fast.model import MIRETR, MIRETRConfig
from miretr_fast.pipeline import save_weights

run, config = Path(sys.argv[1]), sys.argv[2]
# best.pt: the highest validation MF so far (Trainer.selection_score); EXPORT=last picks the newest epoch
choice = os.environ.get("EXPORT", "best")
ckpt = run / "best.pt" if choice == "best" and (run / "best.pt").exists() else run / "last.pt"
state = torch.load(ckpt, map_location="cpu", weights_only=False)
model = MIRETR(MIRETRConfig.from_dict(state["config"]))
model.load_state_dict(state["model"])
save_weights(model, run / "weights.pt")
print(f"exported {ckpt} (epoch {state['epoch']}, step {state['step']}) -> {run / 'weights.pt'}")
PY
[ -f "$RUN/weights.pt" ] && [ -z "${NO_PARTS:-}" ] && split -b 15M -d "$RUN/weights.pt" "$OUT/weights.pt.part-"
ls -la "$OUT" >>"$OUT/train.log"
tail -5 "$OUT/train.log"
