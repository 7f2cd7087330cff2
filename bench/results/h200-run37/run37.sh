# session 23, run 37: three bin trainings side by side from the shipped step-5,128 weights (fresh Adam), the
# CUDA tests not yet run on a GPU beside them; then each run's best.pt on val 10000008-15 and the winner's weights
set -u
export PYTHONPATH=/tmp/site
python3 -m pip install -q --no-deps --no-build-isolation -e . > $OUT/install.log 2>&1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee -a $OUT/install.log
git log --oneline -1 >> $OUT/install.log
mode=${MODE:-init}
if [ "$mode" = init ]; then start="INIT=.carry/bin.pt"; else start="RESUME=1"; fi
common="SKIP_INSTALL=1 CONFIG=bin MINUTES=${MIN:-6} GRACE=40 $start STEPS_PER_EPOCH=150 VAL_SCENES=8 NO_PARTS=1"
mkdir -p $OUT/logs
i=0
for spec in "a 3e-5 25" "b 6e-5 26" "c 4e-5 27"; do case " ${RUNS_LIST:-a b c} " in *" ${spec%% *} "*) ;; *) continue;; esac
  set -- $spec
  seed=$3; [ "$mode" = init ] || seed=$((seed + 10))
  (env $common RUN=/tmp/miretr-train/bin-$1 OUT=$OUT/logs/$1 TRAIN_ARGS="--lr $2 --seed $seed" bash tools/gpu_train.sh >/dev/null 2>&1) &
  sleep 20
done
if [ "$mode" = init ]; then
  timeout 200 python3 -m pytest -q -m cuda tests/test_group_norm.py tests/test_train.py tests/test_data_collate.py \
    -p no:cacheprovider -rfE > $OUT/logs/cuda-tests.log 2>&1
  tail -4 $OUT/logs/cuda-tests.log
fi
wait
for r in ${RUNS_LIST:-a b c}; do
  echo "== $r"; grep -E "exported|train exit" $OUT/logs/$r/train.log
  python3 -m miretr_fast.cli evaluate --config bin --split val --scenes 8 --base-seed 10000008 \
    --weights /tmp/miretr-train/bin-$r/weights.pt --device cuda --no-progress \
    --out $OUT/logs/$r/eval-val8.json > $OUT/logs/$r/eval.log 2>&1 &
done
wait
python3 - "$OUT" <<'PY'
import json, os, shutil, subprocess, sys
out = sys.argv[1]
scores = {}
for r in os.environ.get("RUNS_LIST", "a b c").split():
    try:
        s = json.load(open(f"{out}/logs/{r}/eval-val8.json"))["summary"]
        scores[r] = s["MF"]
        print(r, {k: round(v, 4) for k, v in s.items()})
    except Exception as e:
        print(r, "no evaluation", e)
if scores:
    best = max(scores, key=scores.get)
    print("winner", best, scores[best])
    subprocess.run(["split", "-b", "15M", "-d", f"/tmp/miretr-train/bin-{best}/weights.pt",
                    f"{out}/weights-{best}.pt.part-"], check=True)
PY
tar -C $OUT -czf $OUT/logs.tgz logs install.log && rm -rf $OUT/logs $OUT/install.log
ls -la $OUT
