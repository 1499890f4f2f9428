#!/usr/bin/env bash
# The paper's grid in one command on the GPU machine, from a cold start and again with a warm
# persistent compilation cache; logs and the results (checkpoints left out) under $OUT.
#   bash experiments/device_grid.sh            (after the device's wheel install line)
set -u
export JCPL_COMPILE_CACHE=/tmp/jcpl-xla-cache   # empty on a fresh machine: the first run is cold
rm -rf "$JCPL_COMPILE_CACHE" results/paper
nvidia-smi --query-gpu=name,driver_version --format=csv,noheader | tee "$OUT/device.txt"
python3 -c "import jax; print('jax', jax.__version__, jax.devices())" | tee -a "$OUT/device.txt"
( time python3 -m jcpl_jax.reproduce --out results/paper ) > "$OUT/grid_cold.log" 2>&1
tail -30 "$OUT/grid_cold.log"
tar czf "$OUT/paper.tgz" --exclude=checkpoint results/paper
if [ "${WARM:-1}" = 1 ]; then
  ( time timeout "${WARM_LIMIT:-250}" python3 -m jcpl_jax.reproduce --out /tmp/warm ) > "$OUT/grid_warm.log" 2>&1
  tail -16 "$OUT/grid_warm.log"
fi
