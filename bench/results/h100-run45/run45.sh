# session 26, run 45: where the graph-replayed training step's time goes (warp+eager-graphs of bench_train)
set -u
export PYTHONPATH=/tmp/site PYTHONUNBUFFERED=1
python3 -m pip install -q --no-deps --no-build-isolation -e . > $OUT/install.log 2>&1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee -a $OUT/install.log
timeout 150 python3 -m miretr_fast.cli info --warmup 2>&1 | tail -1
timeout 200 python3 tools/profile_stages.py --stage train --graphs --repeats 5 --rows 60 > $OUT/profile-train-warp-graphs.txt 2>&1
grep -m1 wall $OUT/profile-train-warp-graphs.txt; tail -3 $OUT/profile-train-warp-graphs.txt | cut -c1-200
timeout 150 python3 tools/profile_train_phases.py --graphs --repeats 10 --ops 8 > $OUT/phases-warp-graphs.txt 2>&1
tail -25 $OUT/phases-warp-graphs.txt | cut -c1-250
