#!/usr/bin/env bash
# One call on the GPU machine: install, run the CUDA tests, profile per-call overhead, then the benchmarks,
# one JSON per benchmark file, each under its own time limit, so a cut-short run still returns what finished.
#   bash bench/run_gpu.sh                                   # everything, default limits
#   BENCHES="grid_subsample:30 procrustes:60" bash bench/run_gpu.sh
#   TESTS="tests/test_a.py" bash bench/run_gpu.sh           # subset of CUDA tests
#   TEST_ARGS="-x --tb=short" ...                           # extra pytest flags (pytest prints failures at its end:
#                                                           # a TEST_LIMIT that cuts it loses them; -x stops early)
#   SWEEP=1 BENCHES="pyramid:25" bash bench/run_gpu.sh       # also the one-table sweep of all Sinkhorn kernels
#   SWEEP=1 SWEEP_ARGS="--sizes 256 --families torch,staged" ...  # a subset of the sweep
#   NO_PROFILE=1 TESTS=tests/test_poses.py BENCHES=poses:40 bash bench/run_gpu.sh   # without the overhead profile
#   WARMUP=1 NO_PROFILE=1 TESTS="tests/test_transformer_graphs.py tests/test_backbone_graphs.py" TEST_ARGS="-x" \
#     TEST_LIMIT=200 BENCHES="train%torch-cuda+warp-cuda+eager-graphs:300" bash bench/run_gpu.sh
#                                                           # the graph tests, then the training step's eager and
#                                                           # CUDA-graph cases, after building every Warp kernel
#   PROFILES="radius:100000 radius@64:100000 hashgrid@64:100000 knn:50000 register add inliers+s:100000" ...
#                                                           # tools/profile_stages.py, one file each
#   PROFILE_ARGS="--syncs" ...                              # extra profile_stages.py flags (--syncs: sync sites)
#   REGISTER_AB="torch,warp,warp-no-grad" ...               # bench_pipeline's interleaved per-stage register table
#   HOSTLINES="radius:100000" ...  # tools/profile_host_lines.py: throughput, latency, peer, per-line host time
# Warp must be importable (on the GPU machine: `source .device/pN/install.sh` first). Results land in $OUT:
# info.txt (versions, device, overhead profile), cuda-tests.log and benches.tgz (b_<name>.json, re-packed after
# every benchmark so a run cut short still returns what finished; the GPU machine returns at most 8 files).
# Render with: mkdir r && tar xzf OUT/benches.tgz -C r && python -m bench.report r/b_*.json
set -uo pipefail
OUT=${OUT:-/tmp/miretr-gpu-out}
mkdir -p "$OUT"
RES=$(mktemp -d)
export PYTHONUNBUFFERED=1
export MIRETR_BENCH_DEVICES=${MIRETR_BENCH_DEVICES:-cuda}
python3 -m pip install -q --no-deps --no-build-isolation -e . >"$OUT/info.txt" 2>&1 || { cat "$OUT/info.txt"; exit 1; }
if ls .whl/keopscore* >/dev/null 2>&1; then
  python3 -m pip install -q --no-deps --no-build-isolation .whl/pybind11* .whl/keopscore* .whl/pykeops* >>"$OUT/info.txt" 2>&1 \
    && echo "pykeops installed" >>"$OUT/info.txt"
fi
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader >>"$OUT/info.txt"
python3 -m miretr_fast.cli info >>"$OUT/info.txt" 2>&1
if [ -n "${WARMUP:-}" ]; then  # WARMUP=1: build every Warp kernel module first (minutes on a fresh machine)
  echo "== warm-up" | tee -a "$OUT/info.txt"
  timeout "${WARMUP_LIMIT:-300}" python3 -m miretr_fast.cli info --warmup 2>&1 | tail -2 | tee -a "$OUT/info.txt"
fi
echo "== CUDA tests"
timeout "${TEST_LIMIT:-150}" python3 -m pytest -q -m cuda ${TESTS:-tests} -p no:cacheprovider --continue-on-collection-errors -rfE ${TEST_ARGS:-} \
  >"$OUT/cuda-tests.log" 2>&1
tail -8 "$OUT/cuda-tests.log"
if [ -z "${NO_PROFILE:-}" ]; then  # NO_PROFILE=1 skips the per-call overhead profile (up to 60 s)
  echo "== overhead profile" | tee -a "$OUT/info.txt"
  timeout 60 python3 -m bench.profile_overhead cuda >>"$OUT/info.txt" 2>&1
fi
if [ -n "${SWEEP:-}" ]; then  # every Sinkhorn kernel family side by side (bench/sweep_sinkhorn.py)
  echo "== sinkhorn sweep"
  timeout "${SWEEP_LIMIT:-120}" python3 -m bench.sweep_sinkhorn ${SWEEP_ARGS:-} >"$OUT/sinkhorn-sweep.md" 2>&1
  tail -20 "$OUT/sinkhorn-sweep.md"
fi
for item in ${HOSTLINES:-}; do  # HOSTLINES="radius:100000 knn:50000": tools/profile_host_lines.py (per-line host time)
  stage=${item%%:*}; points=${item#*:}
  ls .whl/line_profiler* >/dev/null 2>&1 && python3 -m pip install -q --no-deps .whl/line_profiler* >>"$OUT/info.txt" 2>&1
  timeout 120 python3 tools/profile_host_lines.py --stage "$stage" --points "$points" >"$OUT/host-lines-$stage-$points.txt" 2>&1
  grep -m3 "us/call" "$OUT/host-lines-$stage-$points.txt"
done
for prof in ${PROFILES:-}; do  # PROFILES="radius:100000 knn:50000 register add inliers+s:100000": profile_stages.py
  stage=${prof%%:*}; points=""; [[ $prof == *:* ]] && points="--points ${prof#*:}"
  extra=""; [[ $stage == *+s ]] && { stage=${stage%+s}; extra="--streamed"; }  # inliers+s: the streamed kernel
  [[ $stage == *@* ]] && { extra="--limit ${stage#*@}"; stage=${stage%@*}; }  # radius@64: neighbour limit 64
  file="$OUT/profile-${stage}${extra:+-${extra//[^a-z0-9]/}}${points:+-${prof#*:}}.txt"
  timeout 120 python3 tools/profile_stages.py --stage "$stage" $points $extra --repeats 10 --rows 25 ${PROFILE_ARGS:-} >"$file" 2>&1
  grep -m1 "wall" "$file"
done
if [ -n "${REGISTER_AB:-}" ]; then  # REGISTER_AB="torch,warp,warp-no-grad": interleaved per-stage register table
  echo "== register, interleaved"
  timeout "${REGISTER_AB_LIMIT:-150}" python3 -m bench.bench_pipeline --device cuda --backends "$REGISTER_AB" \
    --repeats "${REGISTER_AB_ROUNDS:-10}" >"$OUT/register-ab.md" 2>&1
  cat "$OUT/register-ab.md"
fi
echo "== benchmarks"
for item in ${BENCHES:-sinkhorn%B128:60 procrustes:60 poses:60 matching:30 pyramid:25 neighbors.test_radius_search%100000:60 neighbors.test_knn%32:90 grid_subsample:30 data:30 train:60 kpconv:40 attention:90 geodesic:30 pipeline:90}; do
  # item = FILE[.TEST][%KEXPR]:SECONDS, e.g. neighbors.test_knn%32:60 (a + in KEXPR reads as ' or ')
  spec=${item%:*}; limit=${item##*:}; kexpr=""
  [[ $spec == *%* ]] && { kexpr=${spec#*%}; spec=${spec%%\%*}; }
  kexpr=${kexpr//+/ or }  # sinkhorn%torch+staged -> -k "torch or staged"
  file=${spec%%.*}; test=""; [[ $spec == *.* ]] && test="::${spec#*.}"
  name="${spec//./_}${kexpr:+_${kexpr//[^A-Za-z0-9]/_}}"
  timeout "$limit" python3 -m pytest "bench/bench_$file.py$test" -o python_files='bench_*.py' -p no:cacheprovider -q \
    --benchmark-json="$RES/b_$name.json" ${kexpr:+-k "$kexpr"} 2>&1 | tail -1 | sed "s/^/$spec: /"
  tar czf "$OUT/benches.tgz" -C "$RES" .
done
