# session 25, run 41: the compiled transformer's inductor CUDA test (stop at the first failure, its message),
# then the training step after the device-side skip (torch vs warp+graphs+backbone, side by side)
set -u
export PYTHONPATH=/tmp/site PYTHONUNBUFFERED=1 MIRETR_BENCH_DEVICES=cuda
python3 -m pip install -q --no-deps --no-build-isolation -e . > $OUT/install.log 2>&1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee -a $OUT/install.log
git log --oneline -1 > $OUT/commit.txt
timeout ${T1:-90} python3 -m pytest -x -q -m cuda "tests/test_compile.py::test_cuda_compiled_transformer_matches_eager[inductor]" \
  -p no:cacheprovider --tb=short > $OUT/cuda-test-compile.log 2>&1
grep -E "^E |passed|failed" $OUT/cuda-test-compile.log | head -12
timeout ${T2:-150} python3 -m pytest bench/bench_train.py -o python_files='bench_*.py' -p no:cacheprovider -q \
  -k "${KEXPR:-torch-cuda or warp+graphs+backbone}" --benchmark-json=$OUT/b_train.json > $OUT/bench-train.log 2>&1
tail -1 $OUT/bench-train.log
python3 -m bench.report $OUT/b_train.json 2>/dev/null | tail -4
