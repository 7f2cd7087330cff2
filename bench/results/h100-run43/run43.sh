# session 26, run 43: graph tests on CUDA, then the training step: torch, warp, torch/warp+eager-graphs side by side
set -u
export PYTHONPATH=/tmp/site PYTHONUNBUFFERED=1
WARMUP=1 WARMUP_LIMIT=150 NO_PROFILE=1 TESTS="tests/test_transformer_graphs.py tests/test_backbone_graphs.py" \
  TEST_ARGS="-x --tb=short" TEST_LIMIT=${TL:-150} BENCHES="${BENCHES:-train%torch-cuda+warp-cuda+eager-graphs:270}" \
  bash bench/run_gpu.sh
grep -E "^E |Error|error" $OUT/cuda-tests.log | head -20
