#!/usr/bin/env bash
# One call on the GPU machine: install, precompile the CUDA kernels, run the CUDA tests and the benchmarks,
# write everything under $OUT (cuda-tests.log, bench.json, RESULTS.md, info.txt).
#   bash bench/run_gpu.sh [-k EXPR]     (EXPR selects benchmarks, pytest -k syntax)
#   TESTS="tests/test_a.py ..." BENCH="bench/bench_a.py ..." bash bench/run_gpu.sh   (subsets)
# Warp must be importable (on the GPU machine: `source .device/pN/install.sh` first).
set -uo pipefail
OUT=${OUT:-/tmp/miretr-gpu-out}
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1
export MIRETR_BENCH_DEVICES=${MIRETR_BENCH_DEVICES:-cuda}
python3 -m pip install -q --no-deps --no-build-isolation -e . >"$OUT/install.log" 2>&1 || { cat "$OUT/install.log"; exit 1; }
if ls .whl/keopscore* >/dev/null 2>&1; then
  python3 -m pip install -q --no-deps --no-build-isolation .whl/pybind11* .whl/keopscore* .whl/pykeops* >>"$OUT/install.log" 2>&1 \
    && echo "pykeops installed" || echo "pykeops install failed (see install.log)"
fi
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$OUT/info.txt"
( time python3 -m miretr_fast.cli info --warmup ) 2>&1 | tee -a "$OUT/info.txt"
echo "== CUDA tests"
python3 -m pytest -q -m cuda ${TESTS:-tests} -p no:cacheprovider --continue-on-collection-errors -rfE 2>&1 | tee "$OUT/cuda-tests.log" | tail -25
echo "== benchmarks"
python3 -m pytest ${BENCH:-bench} -o python_files='bench_*.py' -p no:cacheprovider -q --benchmark-json="$OUT/bench.json" \
  --benchmark-columns=median,min "$@" 2>&1 | tail -40 | tee "$OUT/bench.log"
python3 -m bench.report "$OUT/bench.json" > "$OUT/RESULTS.md" && echo "wrote $OUT/RESULTS.md"
