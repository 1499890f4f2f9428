#!/usr/bin/env bash
# GPU jobs of the science measures, in order, on one device call (wheels from tools/device_wheels.sh;
# after their install line):
#   JOBS="paper ant300k-g0 antnull-g0" LIMIT=580 bash tools/device_science.sh
# Each job is one `reproduce` into /tmp/science/<job>; a job cut by the limit leaves its checkpoints
# there, and the same JOBS on the same warm machine resumes it. A finished job's folder comes back
# as $OUT/<job>.tgz (checkpoints left out), with its log.
#   paper         the paper's grid (four envs, 30 000 steps, 10 seeds, interventions on)
#   ant300k-gN    Ant at 300 000 steps, seeds 4N .. 4N+3: hidden, jcpl, predictive (two-phase),
#                 predictive-concurrent, explicit-normalised, default
#   antnull-gN    the null: the same on ant-ignore-context (the physics ignores the mass), jcpl and default
#   ant300k-F-N, antnull-F-N   the same with N seeds from seed F (a bigger group: agents share a step's
#                 fixed cost, so 24 agents train in ~1.5x the time of 8)
#   antwhy-F-N    Ant at the paper's 30 000 steps, jcpl and default, N seeds from seed F, under five
#                 encoder variants at once (one process each, sharing the GPU): base (the paper's),
#                 h50, h100 (--context-list-size), norm (--encoder-norm warmup), delta-norm (also
#                 --encoder-input delta); one folder per variant in $OUT/<job>.tgz
#   bench-bodies  experiments/benchmark.py, hidden and jcpl at S = 10 (the env alone at 256 instances,
#                 the bare update at S = 10): Pendulum on its paper feature and on g x l, then
#                 HalfCheetah, Hopper, Walker2d, JSON and table to $OUT/bench-<env>.*
#   bench-ENV     the same for one env (an MJX body's benchmark takes 4-5 minutes)
set -u
LIMIT=${LIMIT:-580}
export JCPL_COMPILE_CACHE=/tmp/jcpl-cache-science PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,driver_version --format=csv,noheader > "$OUT/device.txt"
ANT_METHODS="hidden jcpl predictive predictive-concurrent explicit-normalised default"
for job in ${JOBS:-paper}; do
  if [ "${job%%-*}" = bench ]; then
    specs=("${job#bench-}")
    [ "$job" = bench-bodies ] && specs=("pendulum" "pendulum --context-features g l" "halfcheetah" "hopper" "walker2d")
    for spec in "${specs[@]}"; do
      name=$(echo "$spec" | tr -s ' ' '-' | sed 's/-context-features-/-/')
      left=$(( LIMIT - SECONDS - 20 )); [ "$left" -gt 60 ] || { echo "== bench $name: no time left"; break; }
      # shellcheck disable=SC2086  # the spec's flags are words
      timeout -k 10 "$left" python3 experiments/benchmark.py --env $spec --methods hidden jcpl --seeds 10 \
        --instances 256 --out "$OUT/bench-$name.json" > "$OUT/bench-$name.txt" 2>&1
      echo "== bench $name: exit $?"; tail -6 "$OUT/bench-$name.txt"
    done
    continue
  fi
  if [ "${job%%-*}" = antwhy ]; then
    n=${job##*-}; first=${job%-*}; first=${first##*-}
    left=$(( LIMIT - SECONDS - 40 ))
    declare -A variant=([base]="" [h50]="--context-list-size 50" [h100]="--context-list-size 100"
                        [norm]="--encoder-norm warmup" [delta-norm]="--encoder-input delta --encoder-norm warmup")
    for v in "${!variant[@]}"; do
      # shellcheck disable=SC2086  # the variant's flags are words
      ( XLA_PYTHON_CLIENT_MEM_FRACTION=0.18 timeout -k 30 "$left" python3 -m jcpl_jax.reproduce --envs ant \
          --methods jcpl default --seeds "$n" --first-seed "$first" ${variant[$v]} --out "/tmp/science/$job/$v" \
          > "$OUT/$job-$v.log" 2>&1; echo "== $job $v: exit $?" ) &
    done
    wait; tail -n 3 "$OUT/$job"-*.log
    tar czf "$OUT/$job.tgz" --exclude=checkpoint -C /tmp/science "$job"
    continue
  fi
  case "$job" in
    paper) args=() ;;
    *-g*) g=${job##*-g}; first=$((4 * g)); n=4 ;;
    *-*-*) n=${job##*-}; first=${job%-*}; first=${first##*-} ;;
  esac
  case "$job" in
    paper) ;;
    ant300k-*) args=(--envs ant --steps 300000 --checkpoint-every 30000 --seeds "$n"
                     --first-seed "$first" --methods $ANT_METHODS) ;;
    antnull-*) args=(--envs ant-ignore-context --steps 300000 --checkpoint-every 30000
                     --seeds "$n" --first-seed "$first" --methods jcpl default) ;;
    *) echo "unknown job $job"; exit 2 ;;
  esac
  left=$(( LIMIT - SECONDS - 40 ))
  [ "$left" -gt 60 ] || { echo "== $job: no time left"; break; }
  ( time timeout -k 30 "$left" python3 -m jcpl_jax.reproduce "${args[@]}" --out "/tmp/science/$job" ) \
    >> "$OUT/$job.log" 2>&1
  echo "== $job: exit $?"; tail -4 "$OUT/$job.log"
  [ -f "/tmp/science/$job/summary.md" ] && tar czf "$OUT/$job.tgz" --exclude=checkpoint -C /tmp/science "$job"
done
ls -la "$OUT"
