#!/usr/bin/env bash
# Two trainings at once on one GPU-machine call (tools/gpu_train.sh twice, side by side): the model is small
# enough that one training leaves the GPU mostly idle (launch bound), so two processes share it at little cost
# each. Results land in $OUT/complete and $OUT/bin (weights parts, metrics.jsonl, train.log: 8 files in all,
# the most a call returns).
#
#   INIT_COMPLETE=checkpoints/a.pt INIT_BIN=checkpoints/b.pt MINUTES=7.5 bash tools/gpu_train_pair.sh
set -uo pipefail
OUT=${OUT:-/tmp/miretr-train-out}
[ -n "${SKIP_INSTALL:-}" ] || python3 -m pip install -q --no-deps --no-build-isolation -e . >/dev/null 2>&1
export SKIP_INSTALL=1
(OUT=$OUT/complete CONFIG=complete INIT=${INIT_COMPLETE:-} TRAIN_ARGS=${TRAIN_ARGS_COMPLETE:-} \
  bash tools/gpu_train.sh >/dev/null 2>&1) &
first=$!
sleep "${STAGGER:-20}"  # the first process compiles most shared kernels (Warp's cache renames atomically)
OUT=$OUT/bin CONFIG=bin INIT=${INIT_BIN:-} TRAIN_ARGS=${TRAIN_ARGS_BIN:-} bash tools/gpu_train.sh
wait "$first"
echo "== complete"
tail -3 "$OUT/complete/train.log"
