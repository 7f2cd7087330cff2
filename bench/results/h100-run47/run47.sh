# session 26, run 47: GroupNorm kernels with parallel chunk sums + Warp max_pool: CUDA tests, the training step side by side
# (torch vs warp+eager-graphs), then where the host time of the graph step goes (cProfile)
set -u
export PYTHONPATH=/tmp/site PYTHONUNBUFFERED=1 MIRETR_BENCH_DEVICES=cuda
python3 -m pip install -q --no-deps --no-build-isolation -e . > $OUT/install.log 2>&1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee -a $OUT/install.log
timeout 150 python3 -m miretr_fast.cli info --warmup 2>&1 | tail -1
timeout ${TL:-150} python3 -m pytest -x -q -m cuda tests/test_group_norm.py tests/test_max_pool.py tests/test_kpconv.py \
  tests/test_backbone_graphs.py tests/test_transformer_graphs.py -p no:cacheprovider --tb=short > $OUT/cuda-tests.log 2>&1
tail -3 $OUT/cuda-tests.log; grep -E "^E " $OUT/cuda-tests.log | head -10
timeout ${TB:-200} python3 -m pytest bench/bench_train.py -o python_files='bench_*.py' -p no:cacheprovider -q \
  -k "torch-cuda or warp-cuda or warp+eager-graphs" --benchmark-json=$OUT/b_train.json > $OUT/bench-train.log 2>&1
tail -1 $OUT/bench-train.log
python3 -m bench.report $OUT/b_train.json 2>/dev/null | tail -3
timeout ${TP:-100} python3 tools/profile_stages.py --stage train --graphs --repeats 5 --rows 50 > $OUT/profile-train-warp-graphs.txt 2>&1
grep -m1 wall $OUT/profile-train-warp-graphs.txt
