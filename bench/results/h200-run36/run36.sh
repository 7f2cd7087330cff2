# session 21's second GPU call (run 36): CUDA tests, the training-step benchmark, the phase profile, a short
# bin training run (spawned CUDA workers if their test passed), evaluation of its weights against its start
set -u
export PYTHONPATH=/tmp/site
git log --oneline -1 > $OUT/commit.txt
NO_PROFILE=1 TEST_LIMIT=100 TESTS="tests/test_group_norm.py tests/test_train.py tests/test_data_collate.py tests/test_model.py" BENCHES="train:110" bash bench/run_gpu.sh
timeout 40 python3 tools/profile_train_phases.py --backend warp > $OUT/phases-warp.txt 2>&1; tail -14 $OUT/phases-warp.txt
W=0; grep -q "passed" $OUT/cuda-tests.log && ! grep -qE "(FAILED|ERROR).*spawned" $OUT/cuda-tests.log && W=4
echo "workers $W"
WORKERS=$W SKIP_INSTALL=1 CONFIG=bin MINUTES=${MIN:-3} GRACE=40 INIT=.carry/bin-4872.pt STEPS_PER_EPOCH=150 VAL_SCENES=8 TRAIN_ARGS="--lr 4e-5 --seed 23" bash tools/gpu_train.sh
for w in new:/tmp/miretr-train/bin/weights.pt base:.carry/bin-4872.pt; do n=${w%%:*}; p=${w#*:}
  timeout 60 python3 -m miretr_fast.cli evaluate --config bin --split val --scenes 8 --base-seed 10000008 --weights $p --device cuda --no-progress --out $OUT/eval-val8-$n.json 2>&1 | grep MF
  timeout 60 python3 -m miretr_fast.cli evaluate --config bin --split test --scenes 10 --weights $p --device cuda --no-progress --out $OUT/eval-test-$n.json 2>&1 | grep MF
done
