# session 26, run 44 (warm machine of run 43): the inductor compile test (stop at the first failure), then the
# training step again: torch vs warp+eager-graphs vs warp+graphs+backbone (inductor) side by side
set -u
export PYTHONPATH=/tmp/site PYTHONUNBUFFERED=1 MIRETR_BENCH_DEVICES=cuda
python3 -m pip install -q --no-deps --no-build-isolation -e . > $OUT/install.log 2>&1
timeout 200 python3 -m pytest -x -q -m cuda tests/test_compile.py -p no:cacheprovider --tb=short > $OUT/cuda-test-compile.log 2>&1
grep -E "^E |passed|failed|Error" $OUT/cuda-test-compile.log | head -30
timeout 330 python3 -m pytest bench/bench_train.py -o python_files='bench_*.py' -p no:cacheprovider -q \
  -k "torch-cuda or warp+eager-graphs or warp+graphs+backbone" --benchmark-json=$OUT/b_train.json > $OUT/bench-train.log 2>&1
tail -1 $OUT/bench-train.log
