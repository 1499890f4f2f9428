#!/usr/bin/env bash
# The GPU work left for issues 14 and 15, one stage per device call (each fits the call's 10 min
# on one H100 by the 2026-12-13 grid's timings: Ant compiles in ~80 s and trains 50 runs in 60 s,
# a classic env trains 50 runs in ~40 s, measures take ~37 s per env). Logs and results
# (checkpoints left out: they cannot leave the machine) under $OUT.
#   bash tools/device_runs.sh STAGE     (after the device's wheel install line)
# The working tree and .whl must fit the device's 64 MiB carry: since results/ reached 26 MB
# (2026-12-15) that needs the wheels nothing imports moved out of .whl first:
#   mkdir -p ../whl-extra && mv .whl/mujoco_studio* .whl/pyopengl* .whl/flask* .whl/websockets* ../whl-extra/
# Since 2026-12-20 the tracked tree (34.6 MB; 46.6 MB after that day's results) and .whl (32.1 MB)
# together pass the 64 MiB limit. The wheels unzipped into one folder (trimesh, which mjx imports,
# included; the device has no unzip, python's zipfile does it) without pandas' and mjx's test data,
# xz-compressed, are 13.2 MB (19.3 MB with the test data; both used on the device 2026-12-20; with the
# 46.6 MB tree that leaves ~7 MB of the 64 MiB for new results):
#   rm -rf /tmp/sitepack && for w in .whl/*.whl ../whl-extra/trimesh-*.whl; do python3 -m zipfile -e "$w" /tmp/sitepack; done
#   rm -rf /tmp/sitepack/pandas/tests /tmp/sitepack/mujoco/mjx/test_data /tmp/sitepack/arch/tests
#   mkdir -p .site && tar cJf .site/site.tar.xz -C /tmp sitepack && echo /.site/ >> .git/info/exclude
# then carry [".site"] instead and start each call with
#   tar xJf .site/site.tar.xz -C /tmp && export PYTHONPATH=/tmp/sitepack:$PWD || exit;
# The rejax peer needs more wheels than the project's: gymnax imports gymnasium, absent there:
#   bash ../shared/device/wheels.sh rejax==0.1.3 gymnax==0.0.9 distrax==0.1.9 tfp-nightly dm-tree gast \
#     decorator gymnasium==1.2.2 farama-notifications==0.0.4
# With the site archive, those and six as a second archive, without tfp's numpy substrate and tests
# (2.8 MB; 64.5 MB with the 48.5 MB tree of 2026-12-21; `import rejax` checked on the CPU):
#   pip download --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
#     --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 -d /tmp/rejaxwhl \
#     rejax==0.1.3 gymnax==0.0.9 distrax==0.1.9 tfp-nightly dm-tree gast decorator gymnasium==1.2.2 \
#     farama-notifications==0.0.4 six
#   for w in /tmp/rejaxwhl/*.whl; do python3 -m zipfile -e "$w" /tmp/rejaxsite/sitepack; done
#   rm -rf /tmp/rejaxsite/sitepack/tensorflow_probability/substrates/numpy; find /tmp/rejaxsite -name "*_test.py" -delete
#   tar cJf .site/rejax.tar.xz -C /tmp/rejaxsite sitepack
# and add `tar xJf .site/rejax.tar.xz -C /tmp &&` to the call's prefix (for `bench`).
# Stages, in the order they are worth running:
#   bench       issue 14: jcpl and hidden against the bare update at S = 10 and 50 with kernel counts,
#               then rejax's SAC on MJX Ant beside our hidden sweep at S = 1, 10, 50 (PEER_SEEDS="50": only
#               that; on an H100 on 2026-12-22 the 540 s call ended in rejax's S = 50 run)
#   grouped     issue 14: MountainCar's learning chunk (6 updates per iteration) with the actor steps at
#               static places (2026-12-18) and with a lax.cond per update as before, hidden and jcpl at
#               S = 10, kernels counted (~170 s): the deviceless H100 HLO predicted ~169 -> ~89 launches
#               per update for hidden, ~195 -> ~116 for jcpl
#   cmdbuf      issue 14: the same benchmark at S = 10 under XLA's default command buffers, then with
#               conditionals (the actor step's lax.cond) as CUDA-graph nodes, then with loops (WHILE)
#               inside the graphs too: does the launch-bound update get faster?
#   compileopts issue 14: cold compile seconds of Ant's programs under XLA's defaults and with GEMM
#               autotuning off (--xla_gpu_autotune_level=0), then jcpl's update rate under each: does
#               autotuning cost compile time that the small matmuls never pay back? (--phases: XLA's
#               own trace events say how much of each compile autotuning is)
#   gemm-backend issue 14: cold compile of the grid's Pendulum programs and jcpl's update rate with GEMMs
#               as Triton fusions (XLA's default) and as cuBLAS calls (--xla_gpu_enable_triton_gemm=false)
#   compile-parallel issue 14: cold compile seconds of Ant's programs with XLA's LLVM code generation as
#               XLA's defaults have it and forced over 16 threads, with where each compile went (--phases:
#               HLO passes, autotuning, LLVM, PTX->CUBIN). Deviceless on the 2-core CPU the defaults
#               already compiled the learning chunk's 347 modules on a thread pool (2026-12-18); on an
#               H200 (2026-12-21) forcing 16 threads changed nothing (README "Performance")
#   threefry    issue 14: JAX's threefry lowered to XLA ops everywhere (JCPL_THREEFRY_KERNEL=off), as one GPU
#               kernel per call in the one-shot programs only (the default since the H200 measured it on
#               2026-12-20: same bits, Pendulum's compile 22.1 -> 16.6 s, Ant's 58.5 -> 48.6 s) or everywhere:
#               the same bits (same_bits.py), cold compile of Pendulum's and Ant's programs each way, jcpl's
#               update rate (~320 s on an H200)
#   concurrent  issue 14: the three classic envs' grid sweeps (15 000 steps) trained one after the other,
#               then side by side from one host thread each: does the launch-bound GPU fill its gaps?
#   hlo         issue 14: op counts (copies, dynamic-update-slices, fusions) in the GPU-optimised HLO of
#               the learning loop's body, hidden and jcpl at S = 10, with the modules' text
#   controls    issue 15 item 3: Ant with CARL's literal masses and the Ant that ignores its context
#   ablations   issue 15 item 2: the variants beside the paper's methods, all four envs (or in two calls:
#               ablations-classic, ablations-ant; or one env E per call: ablations-E). Runs that go NaN/Inf
#               are recorded and left out of the measures (reproduce's --nonfinite record)
#   seeds100    issue 15 item 4: 100 seeds on the three classic envs in one process (env k+1 compiles
#               while env k trains), into runs/ so that a call cut at the limit resumes from its
#               checkpoints when called again on the warm machine. Needs two calls: on an H200 one
#               env's 500 runs train in ~200-215 s (2026-12-15), so one 475 s call held two envs
#   seeds100-E  the same for one classic env E (cartpole, pendulum, mountaincar), into results/
#   budget10x-classic  issue 15 item 5 on the three classic envs in one process (~3 calls on one warm
#               H200 by the 30 000-step grid's train times x 10: 350 + 385 + 545 s; each call resumes the last)
#   budget10x-E issue 15 item 5: 300 000 steps on env E (one call holds a classic env; Ant needs two
#               calls on one warm machine: the second resumes from the checkpoints in runs/)
set -u
STAGE=${1:?stage: bench, grouped, cmdbuf, compileopts, threefry, controls, ablations, seeds100-ENV or budget10x-ENV}
LIMIT=${LIMIT:-585}  # seconds the whole script may take
ROOT=results         # where the grids write (budget10x: runs/)
export JCPL_COMPILE_CACHE=/tmp/jcpl-xla-cache
nvidia-smi --query-gpu=name,driver_version --format=csv,noheader | tee "$OUT/device.txt"
python3 -c "import jax; print('jax', jax.__version__, jax.devices())" | tee -a "$OUT/device.txt"
left() { echo $(( LIMIT - SECONDS > 10 ? LIMIT - SECONDS : 10 )); }

grid() {  # grid NAME ARGS...: one reproduce command into $ROOT/NAME, cut (SIGTERM: checkpoint, status) at the limit
  local name=$1; shift
  local file=${name//\//-}  # seeds100/cartpole -> seeds100-cartpole: $OUT holds no folders
  ( time timeout -s TERM "$(left)" python3 -m jcpl_jax.reproduce --out "$ROOT/$name" "$@" ) \
    >> "$OUT/$file.log" 2>&1
  grep -A40 "stage timings" "$OUT/$file.log"; tail -3 "$OUT/$file.log"
  tar czf "$OUT/$file.tgz" --exclude=checkpoint "$ROOT/$name"
}

case "$STAGE" in
  bench)
    timeout "$(( $(left) / 2 ))" python3 experiments/benchmark.py --env pendulum --seeds 10 50 --updates 200 \
      --chunks 1 --methods hidden jcpl --profile --no-env-ceiling --out "$OUT/bench.json" > "$OUT/bench.log" 2>&1
    grep -v warp "$OUT/bench.log" | tail -16
    timeout "$(left)" python3 experiments/benchmark.py --env ant --skip-sac --peer rejax --peer-seeds ${PEER_SEEDS:-1 10 50} \
      --no-env-ceiling --out "$OUT/peer.json" > "$OUT/peer.log" 2>&1
    grep -v warp "$OUT/peer.log" | tail -12 ;;
  grouped)  # the bare update beside each follows the same layout (benchmark.update_ceiling)
    k=2
    for flags in "" "--per-update-cond"; do
      tag=${flags:+cond}; tag=${tag:-grouped}
      timeout "$(( $(left) / k ))" python3 experiments/benchmark.py --env mountaincar --seeds 10 --updates 200 \
        --chunks 1 --methods hidden jcpl --profile --no-env-ceiling $flags --out "$OUT/grouped-$tag.json" \
        > "$OUT/grouped-$tag.log" 2>&1
      grep -v warp "$OUT/grouped-$tag.log" | grep -E "^\||ratio|ceiling" | head -24
      k=1
    done ;;
  cmdbuf)  # XLA's default command buffers; conditionals (the actor step's lax.cond, whose predicate a GPU
           # copies to the host once per update) as CUDA-graph nodes; then loops (WHILE) in the graphs too
    cmd="FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,CONDITIONAL"
    k=3
    for flags in "" "--xla_gpu_enable_command_buffer=$cmd" "--xla_gpu_enable_command_buffer=$cmd,WHILE"; do
      case "$flags" in "") tag=default ;; *WHILE) tag=while ;; *) tag=cond ;; esac
      echo "== XLA_FLAGS=$flags" | tee "$OUT/cmdbuf-$tag.log"
      XLA_FLAGS="$flags" timeout "$(( $(left) / k ))" python3 experiments/benchmark.py --env pendulum --seeds 10 \
        --updates 200 --chunks 1 --methods hidden jcpl --profile --no-env-ceiling --out "$OUT/cmdbuf-$tag.json" \
        >> "$OUT/cmdbuf-$tag.log" 2>&1
      grep -v warp "$OUT/cmdbuf-$tag.log" | grep -E "^\||ratio|ceiling" | head -48
      k=$(( k - 1 ))
    done ;;
  compileopts)
    for flags in "" "--xla_gpu_autotune_level=0"; do
      tag=${flags:+noautotune}; tag=${tag:-default}
      echo "== XLA_FLAGS=$flags" | tee "$OUT/compile-$tag.log"
      XLA_FLAGS="$flags" timeout "$(( $(left) / 3 ))" python3 tools/compile_times.py --envs ant \
        --methods hidden --seeds 10 --phases >> "$OUT/compile-$tag.log" 2>&1
      grep -E "^\|" "$OUT/compile-$tag.log"
      XLA_FLAGS="$flags" timeout "$(( $(left) / 2 ))" python3 experiments/benchmark.py --env pendulum --seeds 10 \
        --updates 200 --chunks 1 --methods jcpl --no-env-ceiling --out "$OUT/bench-$tag.json" >> "$OUT/compile-$tag.log" 2>&1
      grep -v warp "$OUT/compile-$tag.log" | grep -E "^\| (jcpl|hidden|bare)" | head -8
    done ;;
  gemm-backend)  # GEMMs as XLA's Triton fusions (the default, autotuned at compile time) or cuBLAS calls:
                 # cold compile of the grid's Pendulum programs, then jcpl's update rate, under each
    for flags in "" "--xla_gpu_enable_triton_gemm=false"; do
      tag=${flags:+cublas}; tag=${tag:-default}
      echo "== XLA_FLAGS=$flags" | tee "$OUT/gemm-$tag.log"
      XLA_FLAGS="$flags" timeout "$(( $(left) / 3 ))" python3 tools/compile_times.py --envs pendulum \
        --sets traced >> "$OUT/gemm-$tag.log" 2>&1
      grep -E "methods traced" "$OUT/gemm-$tag.log"
      XLA_FLAGS="$flags" timeout "$(( $(left) / 2 ))" python3 experiments/benchmark.py --env pendulum --seeds 10 \
        --updates 200 --chunks 1 --methods jcpl --no-env-ceiling --out "$OUT/gemm-$tag.json" >> "$OUT/gemm-$tag.log" 2>&1
      grep -v warp "$OUT/gemm-$tag.log" | grep -E "^\| (jcpl|hidden|bare)|ratio|ceiling" | head -8
    done ;;
  compile-parallel)  # XLA's LLVM code generation as its defaults split it and forced over 16 threads:
                     # cold compile seconds of each env's programs and where they went, under each
                     # (COMPILE_ENVS="pendulum ant" fits a short call: Pendulum's pair first)
    compile_envs=(${COMPILE_ENVS:-ant})
    k=$(( 2 * ${#compile_envs[@]} ))  # calls left: each gets its share of the time left
    for env in "${compile_envs[@]}"; do
      # (2026-12-21, H200: JAX 0.11.2's XLA rejects --xla_gpu_enable_llvm_module_compilation_parallelism;
      # forced threads alone compiled as the defaults do: Pendulum 15.3 -> 15.6 s, Ant 56.9 -> 54.6 s)
      for flags in "" "--xla_gpu_force_compilation_parallelism=16"; do
        tag=parallel-default; [ -n "$flags" ] && tag=parallel-force16  # apart from compileopts' files
        tag=$tag-$env
        echo "== XLA_FLAGS=$flags" | tee "$OUT/compile-$tag.log"
        XLA_FLAGS="$flags" timeout "$(( $(left) / k ))" python3 tools/compile_times.py --envs "$env" \
          --methods hidden --seeds 10 --sets specialised --phases >> "$OUT/compile-$tag.log" 2>&1
        grep -E "hidden alone|^\| [A-Za-z]" "$OUT/compile-$tag.log" | head -30
        k=$(( k - 1 ))
      done
    done ;;
  threefry)  # JAX's threefry as one GPU kernel per call (jax_threefry_gpu_kernel_lowering) instead of XLA ops:
             # in the one-shot programs only (the default: init, evaluator), nowhere (JCPL_THREEFRY_KERNEL=off)
             # and in every program (JAX's own flag): the same bits? cold compile s of Pendulum's and Ant's
             # programs each way, then jcpl's update rate with XLA's ops and with the kernel
    timeout "$(( $(left) / 5 ))" python3 tools/same_bits.py JCPL_THREEFRY_KERNEL=off --env pendulum \
      > "$OUT/threefry-bits.log" 2>&1
    tail -4 "$OUT/threefry-bits.log"
    k=5
    for v in off one-shot all; do
      echo "== threefry kernel: $v" | tee "$OUT/threefry-$v.log"
      env $( [ $v = off ] && echo JCPL_THREEFRY_KERNEL=off ) \
        $( [ $v = all ] && echo JAX_THREEFRY_GPU_KERNEL_LOWERING=true ) \
        timeout "$(( $(left) / k ))" python3 tools/compile_times.py --envs pendulum ant --methods jcpl \
        --seeds 10 --sets specialised >> "$OUT/threefry-$v.log" 2>&1
      grep -E "^\| (pendulum|ant) " "$OUT/threefry-$v.log"
      k=$(( k - 1 ))
    done
    for v in false true; do
      JAX_THREEFRY_GPU_KERNEL_LOWERING=$v timeout "$(( $(left) / k ))" python3 experiments/benchmark.py \
        --env pendulum --seeds 10 --updates 200 --chunks 1 --methods jcpl --no-env-ceiling \
        --out "$OUT/threefry-update-$v.json" > "$OUT/threefry-update-$v.log" 2>&1
      echo "== jcpl's update, threefry kernel $v"
      grep -v warp "$OUT/threefry-update-$v.log" | grep -E "^\| (jcpl|bare)|ratio|ceiling" | head -8
      k=1
    done ;;
  concurrent)
    timeout "$(left)" python3 tools/concurrent_envs.py --envs cartpole pendulum mountaincar --seeds 10 \
      --steps 15000 > "$OUT/concurrent.log" 2>&1
    grep -v warp "$OUT/concurrent.log" | tail -12 ;;
  hlo)
    timeout "$(left)" python3 tools/hlo_ops.py --env pendulum --methods hidden jcpl --seeds 10 \
      --dump "$OUT/hlo" > "$OUT/hlo.log" 2>&1
    grep -v warp "$OUT/hlo.log" | head -60
    tar czf "$OUT/hlo.tgz" -C "$OUT" hlo && rm -rf "$OUT/hlo" ;;
  controls)  # one process: ant-ignore-context compiles while the absolute-mass Ant trains; its physics never
             # reads the mass, so --ant-mass does not change it
    grid ant-controls --envs ant ant-ignore-context --ant-mass absolute ;;
  ablations)  # all four envs in one process: ~600 s on one H100 by the first edition's per-env timings, so
              # it may not fit one call; ablations-classic and ablations-ant split it into two
    grid ablations2 --ablations encoder-grad predictive-variant explicit-context ;;
  ablations-classic)
    grid ablations2 --envs cartpole pendulum mountaincar --ablations encoder-grad predictive-variant explicit-context ;;
  ablations-cartpole | ablations-pendulum | ablations-mountaincar | ablations-ant)  # one env: its tgz unpacks
    # beside the others' (results/ablations2/ENV); remeasure.py rewrites summary.md
    grid ablations2 --envs "${STAGE#ablations-}" --ablations encoder-grad predictive-variant explicit-context ;;
  seeds100)
    ROOT=runs grid seeds100 --envs cartpole pendulum mountaincar --seeds 100 ;;
  seeds100-*)
    grid "seeds100/${STAGE#seeds100-}" --envs "${STAGE#seeds100-}" --seeds 100 ;;
  budget10x-classic)
    # checkpoints every 100 000 steps: each writes the 300 000-slot replays (~2-12 s), and a call cut at
    # its limit checkpoints at the end of the chunk anyway (SIGTERM)
    ROOT=runs grid budget10x --envs cartpole pendulum mountaincar --steps 300000 --checkpoint-every 100000 ;;
  budget10x-*)  # into runs/ (git-ignored, so a warm machine keeps it between calls): the same stage
                # called again while the machine is warm resumes from the checkpoints (Ant needs two calls)
    # (one out folder for every env, as ablations-E: its tgz's runs/budget10x/ENV unpacks beside the others'
    # in results/budget10x, then `python experiments/remeasure.py results/budget10x` names the figures
    # from there and rewrites summary.md; until 2026-12-20 each env had its own, budget10x/ENV/ENV)
    ROOT=runs grid budget10x --envs "${STAGE#budget10x-}" --steps 300000 --checkpoint-every 100000 ;;
  *) echo "unknown stage $STAGE" >&2; exit 2 ;;
esac
