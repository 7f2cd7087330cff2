# session 24, run 38: bin fine-tuning of the shipped step-5,128 weights on the corrected piles (one run, spawned
# CUDA scene workers), the CUDA scene parity test against the regenerated recording beside it; then the run's
# best weights on val 10000008-15 (GPU evaluate) and the weights split into $OUT
set -u
export PYTHONPATH=/tmp/site
python3 -m pip install -q --no-deps --no-build-isolation -e . > $OUT/install.log 2>&1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee -a $OUT/install.log
mode=${MODE:-init}
if [ "$mode" = init ]; then start="INIT=.carry/bin.pt"; seed=28; else start="RESUME=1"; seed=38; fi
mkdir -p $OUT/logs
(env SKIP_INSTALL=1 CONFIG=bin MINUTES=${MIN:-7} GRACE=40 $start STEPS_PER_EPOCH=150 VAL_SCENES=8 NO_PARTS=1 \
   WORKERS=${WORKERS:-3} RUN=/tmp/miretr-train/bin-a OUT=$OUT/logs/a TRAIN_ARGS="--lr ${LR:-3e-5} --seed $seed" \
   bash tools/gpu_train.sh >/dev/null 2>&1) &
if [ "$mode" = init ]; then
  sleep 5
  timeout 240 python3 -m pytest -q -m cuda tests/test_scenes.py tests/test_data_collate.py \
    -p no:cacheprovider -rfE > $OUT/logs/cuda-tests.log 2>&1
  tail -4 $OUT/logs/cuda-tests.log
fi
wait
grep -E "exported|train exit|step" $OUT/logs/a/train.log | tail -5
python3 -m miretr_fast.cli evaluate --config bin --split val --scenes 8 --base-seed 10000008 \
  --weights /tmp/miretr-train/bin-a/weights.pt --device cuda --no-progress \
  --out $OUT/logs/a/eval-val8.json > $OUT/logs/a/eval.log 2>&1
python3 -c "import json,sys; s=json.load(open('$OUT/logs/a/eval-val8.json'))['summary']; print({k: round(v,4) for k,v in s.items()})"
split -b 15M -d /tmp/miretr-train/bin-a/weights.pt $OUT/weights-a-$mode.pt.part-
tar -C $OUT -czf $OUT/logs-$mode.tgz logs install.log && rm -rf $OUT/logs $OUT/install.log
ls -la $OUT
