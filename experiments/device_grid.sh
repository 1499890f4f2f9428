#!/usr/bin/env bash
# One device call: the paper's grid in one command from a cold start (no compilation cache), the
# update benchmark (jcpl and hidden against the bare update, kernels per update), then the grid
# again with the warm persistent cache for as long as the call has left. Logs and the results
# (checkpoints left out) under $OUT.
#   bash experiments/device_grid.sh            (after the device's wheel install line)
set -u
LIMIT=${LIMIT:-585}  # seconds the whole script may take
export JCPL_COMPILE_CACHE=/tmp/jcpl-xla-cache   # empty on a fresh machine: the first run is cold
rm -rf "$JCPL_COMPILE_CACHE" results/paper
nvidia-smi --query-gpu=name,driver_version --format=csv,noheader | tee "$OUT/device.txt"
python3 -c "import jax; print('jax', jax.__version__, jax.devices())" | tee -a "$OUT/device.txt"
( time python3 -m jcpl_jax.reproduce --out results/paper ) > "$OUT/grid_cold.log" 2>&1
grep -A40 "stage timings" "$OUT/grid_cold.log"; tail -3 "$OUT/grid_cold.log"
tar czf "$OUT/paper.tgz" --exclude=checkpoint results/paper
timeout $(( LIMIT - SECONDS - 200 > 30 ? LIMIT - SECONDS - 200 : 30 )) python3 experiments/benchmark.py \
  --env pendulum --seeds 10 50 --updates 200 --chunks 1 --methods hidden jcpl --profile --no-env-ceiling \
  --out "$OUT/bench_after.json" > "$OUT/bench_after.log" 2>&1
grep -v warp "$OUT/bench_after.log" | tail -16
LEFT=$(( LIMIT - SECONDS - 5 ))
if [ "$LEFT" -gt 60 ]; then
  ( time timeout "$LEFT" python3 -m jcpl_jax.reproduce --out /tmp/warm ) > "$OUT/grid_warm.log" 2>&1
  grep -A40 "stage timings" "$OUT/grid_warm.log"; tail -3 "$OUT/grid_warm.log"
fi
