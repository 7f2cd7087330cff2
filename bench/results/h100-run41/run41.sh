# session 25, run 40 (one call after the Warp parts): CUDA tests of the backbone graphs, the training-step
# bench (torch, warp, the graph modes), the compiled transformer's CUDA test, the phase profile with graphs
set -u
export PYTHONPATH=/tmp/site PYTHONUNBUFFERED=1 MIRETR_BENCH_DEVICES=cuda
python3 -m pip install -q --no-deps --no-build-isolation -e . > $OUT/install.log 2>&1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee -a $OUT/install.log
git log --oneline -1 > $OUT/commit.txt
timeout ${T1:-100} python3 -m pytest -q -m cuda tests/test_backbone_graphs.py -p no:cacheprovider -rfE --tb=short \
  > $OUT/cuda-tests-backbone.log 2>&1; tail -3 $OUT/cuda-tests-backbone.log
timeout ${T2:-230} python3 -m pytest bench/bench_train.py -o python_files='bench_*.py' -p no:cacheprovider -q \
  -k "${KEXPR:-torch-cuda or warp-cuda or warp+backbone-graphs or warp+graphs+backbone}" \
  --benchmark-json=$OUT/b_train.json > $OUT/bench-train.log 2>&1; tail -2 $OUT/bench-train.log
python3 -m bench.report $OUT/b_train.json 2>/dev/null | tail -8
timeout ${T3:-200} python3 -m pytest -q -m cuda tests/test_compile.py -p no:cacheprovider -rfE --tb=short \
  > $OUT/cuda-tests-compile.log 2>&1; tail -3 $OUT/cuda-tests-compile.log
timeout ${T4:-150} python3 tools/profile_train_phases.py --graphs --repeats 10 > $OUT/phases-warp-graphs.txt 2>&1
tail -16 $OUT/phases-warp-graphs.txt
