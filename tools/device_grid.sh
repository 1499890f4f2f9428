#!/usr/bin/env bash
# One device call: the paper's grid in one command from a cold start (an empty compilation
# cache), then again with the cache the first run left (warm), for as long as the call has left.
# Results go to /tmp (the committed results/paper stays); logs, timings and the cold run's
# results (checkpoints left out) come back under $OUT.
#   bash tools/device_grid.sh            (after the device's wheel install line)
# RUNS picks the runs, in order (default "cold warm"): "cold-nice" is a cold run (the cache emptied
# first) with the compile threads at nice 10 (JCPL_COMPILE_NICE), against "cold" for the slowdown
# of a sweep's training beside the next env's compiles (MountainCar 51.0 s cold, 32.9 s warm, H100
# 2026-12-22); "warm" runs with the cache the run before it left. A run may name its envs after a
# colon, comma-separated: "warm:mountaincar" trains MountainCar alone, "warm:mountaincar,ant" with
# Ant's programs loading beside it, "warm:pendulum,mountaincar" with Pendulum's measures in the
# workers beside it (the A/B of why MountainCar trains in 23 s alone and 29 s in the warm grid on an
# H200, 2026-12-22: RUNS="cold warm:mountaincar warm:mountaincar,ant warm:pendulum,mountaincar").
# "cold-tuned" is a cold run that keeps the GEMM autotuner's results (JAX keeps XLA's per-fusion
# autotune cache in the compile cache's xla_gpu_per_fusion_autotune_cache_dir): everything compiles
# again but nothing autotunes on the GPU, for whether autotuning is what slows the training beside
# the next env's compiles ("cold-tuned:mountaincar,ant" after a cold run).
set -u
LIMIT=${LIMIT:-575}  # seconds the whole script may take
export JCPL_COMPILE_CACHE=/tmp/jcpl-cache-grid
nvidia-smi --query-gpu=name,driver_version --format=csv,noheader | tee "$OUT/device.txt"
python3 -c "import jax; print('jax', jax.__version__, jax.devices())" | tee -a "$OUT/device.txt"
for spec in ${RUNS:-cold warm}; do
  run=${spec%%:*}
  envs=(); [ "$spec" != "$run" ] && envs=(--envs ${spec#*:}) && envs=(${envs[@]//,/ })
  tag=${spec//[:,]/_}
  left=$(( LIMIT - SECONDS - 5 ))
  [ "$left" -gt 60 ] || break
  case "$run" in
    cold-tuned) [ -d "$JCPL_COMPILE_CACHE" ] && find "$JCPL_COMPILE_CACHE" -mindepth 1 -maxdepth 1 \
                  ! -name xla_gpu_per_fusion_autotune_cache_dir -exec rm -rf {} + ;;
    cold*) rm -rf "$JCPL_COMPILE_CACHE" ;;
  esac
  nice=0; [ "$run" = cold-nice ] && nice=10
  rm -rf "/tmp/$tag"
  ( time JCPL_COMPILE_NICE=$nice timeout "$left" python3 -m jcpl_jax.reproduce "${envs[@]}" --out "/tmp/$tag" ) \
    > "$OUT/grid_$tag.log" 2>&1
  echo "== $spec"; grep -A24 "stage timings" "$OUT/grid_$tag.log"; tail -3 "$OUT/grid_$tag.log"
  cp "/tmp/$tag/timings.json" "$OUT/${tag}_timings.json" 2>/dev/null
  cp "/tmp/$tag/timeline.json" "$OUT/${tag}_timeline.json" 2>/dev/null  # what ran beside each chunk
  cp "/tmp/$tag/timeline.png" "$OUT/${tag}_timeline.png" 2>/dev/null
  echo "autotune cache entries: $(ls "$JCPL_COMPILE_CACHE/xla_gpu_per_fusion_autotune_cache_dir" 2>/dev/null | wc -l)"
done
[ -d /tmp/cold ] && tar czf "$OUT/cold.tgz" --exclude=checkpoint -C /tmp cold
