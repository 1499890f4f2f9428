"""Throughput against the hardware limit, on whatever device JAX sees.

    python experiments/benchmark.py --env pendulum --seeds 1 10 50 --out bench.json

Measures, each after a warm-up call (compile time reported apart):
1. env ceiling: env-steps/s of the vectorised env alone (random actions, auto-reset) against the
   number of instances;
2. update ceiling: a bare SAC update (the same networks and batch, random data, no env, no
   encoder) vmapped over S seeds: gradient updates/s summed over the sweep;
3. the real training program (a learning chunk, warm-up excluded) for each method and S:
   env-steps/s and gradient-updates/s per run and summed over the sweep, and the ratio of the
   summed updates/s to the bare update's at the same S;
4. peak device memory (where the backend reports it);
5. with --profile: device kernels launched per gradient update, counted in a profiler trace of one
   more call (JAX's perfetto export; on a GPU, the kernels of the device's streams);
6. with --peer rejax: rejax's SAC (an optional dependency: rejax 0.1.3, gymnax 0.0.9, distrax and a
   tensorflow-probability that imports under this JAX) on MJX Ant at the paper's budget (one env,
   UTD 1, no evaluation), vmapped over S seeds, beside our `hidden` sweep of the same budget:
   compile seconds, run seconds, agent env-steps per second, wall time including compilation;
   each measurement in a fresh process of its own (after the backend's start), so that neither
   side gets the other's first compile in the process for free.
Prints one table and writes JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from jcpl_jax import envs  # noqa: E402
from jcpl_jax.config import RunConfig  # noqa: E402
from jcpl_jax.algorithm import agent as agent_lib  # noqa: E402
from jcpl_jax.algorithm import loop, methods  # noqa: E402
from jcpl_jax.algorithm.buffer import Transition  # noqa: E402
from jcpl_jax.running import sweep as sweep_lib  # noqa: E402
from jcpl_jax.running import driver, programs, xla_options  # noqa: E402


def _timed(fn, *args, repeats=3):
    """(compile seconds, median run seconds) of a jitted fn; outputs blocked on."""
    t0 = time.perf_counter()
    compiled = xla_options.compile(fn, *args)  # the options the real programs compile with
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(compiled(*args))  # warm-up run
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - t0)
    return compile_s, float(np.median(times))


def kernels_per_call(call) -> tuple[dict, dict]:
    """Device events in a profiler trace of one `call()` (after one untraced call): counts by
    (process, thread), and the stream lines' kernels by name with XLA's numeric suffixes dropped
    (`loop_add_fusion_12` -> `loop_add_fusion`), so two programs' kernels can be compared."""
    import collections
    import re
    import glob
    import gzip
    import tempfile

    jax.block_until_ready(call())
    folder = tempfile.mkdtemp(prefix="jcpl-profile-")
    with jax.profiler.trace(folder, create_perfetto_trace=True):
        jax.block_until_ready(call())
    path = glob.glob(os.path.join(folder, "**", "perfetto_trace.json.gz"), recursive=True)[0]
    with gzip.open(path) as f:
        trace = json.load(f)
    events = trace["traceEvents"] if isinstance(trace, dict) else trace
    names = {}
    for e in events:
        if e.get("ph") == "M" and e.get("name") in ("process_name", "thread_name"):
            names[(e["name"], e["pid"], e.get("tid"))] = e["args"]["name"]
    counts, kernels = collections.Counter(), collections.Counter()
    for e in events:
        if e.get("ph") != "X":
            continue
        process = names.get(("process_name", e["pid"], None), names.get(("process_name", e["pid"], 0), str(e["pid"])))
        if "device" not in process.lower() and "gpu" not in process.lower():
            continue
        thread = names.get(("thread_name", e["pid"], e.get("tid")), str(e.get("tid")))
        counts[f"{process} | {thread}"] += 1
        if "stream" in thread.lower() and "xla" not in thread.lower():
            kernels[re.sub(r"(_\d+)+$", "", str(e.get("name", "?")))[:80]] += 1
    return dict(counts), dict(kernels.most_common(60))


def _device_kernels(counts: dict) -> int:
    """The kernels of a trace: events on the GPU's stream lines (not the XLA-op summary lines)."""
    streams = {k: v for k, v in counts.items() if "stream" in k.lower() and "xla" not in k.lower()}
    return sum(streams.values()) if streams else sum(counts.values())


def print_kernel_names(rows: list[dict], ceilings: dict) -> None:
    """Per gradient update, each kernel name's count in every profiled program at the smallest S,
    the names whose counts differ between programs first: where one method's extra kernels go."""
    s = min(ceilings)
    per = {"bare": (ceilings[s], ceilings[s]["kernels_per_update"])}
    for r in rows:
        if r["seeds"] == s:
            per[r["method"]] = (r, r["kernels_per_update"])
    tables = {}
    for label, (r, per_update) in per.items():
        total = sum(r["kernel_names"].values()) or 1
        tables[label] = {k: v / total * per_update for k, v in r["kernel_names"].items()}
    names = sorted({k for t in tables.values() for k in t},
                   key=lambda k: -(max(t.get(k, 0) for t in tables.values()) - min(t.get(k, 0) for t in tables.values())))
    print(f"\n| kernel (S={s}, per update) | " + " | ".join(tables) + " |")
    print("| --- |" + " ---: |" * len(tables))
    for k in names[:30]:
        print(f"| `{k}` | " + " | ".join(f"{t.get(k, 0):.1f}" for t in tables.values()) + " |")


def _peak_memory() -> int | None:
    stats = jax.devices()[0].memory_stats() or {}
    return stats.get("peak_bytes_in_use")


def env_ceiling(config: RunConfig, instances: list[int], steps: int) -> list[dict]:
    env = envs.from_config(config)
    rows = []
    for n in instances:
        train = jnp.asarray(env.contexts.train, jnp.float32)  # (K,) or (K, d)
        ctx = train[jnp.arange(n) % len(train)]

        @jax.jit
        def rollout(key):
            state = jax.vmap(env.reset)(jax.random.split(key, n), ctx)

            def body(state, key):
                ka, kr = jax.random.split(key)
                a = jax.random.uniform(ka, (n, env.action_size), minval=-1, maxval=1)
                state, reached = jax.vmap(lambda s, a, c, k: envs.step_auto_reset(env, s, a, c, k))(
                    state, a, ctx, jax.random.split(kr, n))
                return state, reached.reward
            return jnp.sum(jax.lax.scan(body, state, jax.random.split(key, steps))[1])

        compile_s, run_s = _timed(rollout, jax.random.PRNGKey(0))
        rows.append({"instances": n, "env_steps_per_s": n * steps / run_s, "compile_s": compile_s})
    return rows


def update_ceiling(config: RunConfig, seeds: int, updates: int, profile: bool = False) -> dict:
    """Bare SAC updates: hidden method (no encoder, no predictor), random batches, vmapped seeds."""
    env = envs.from_config(config)
    agent = agent_lib.AgentDef.for_env(env, config.sac, config.encoder)
    method = methods.make_method("hidden", env.contexts)
    static = methods.specialise(method)
    update = agent_lib.make_update(agent)
    b, h = config.sac.batch_size, config.encoder.context_list_size
    o, a = env.observation_size, env.action_size
    freq = config.sac.policy_frequency
    # the layout the env's programs use (`programs.Trainer`): static groups of freq updates where an
    # iteration's updates are a multiple of freq (MountainCar, Ant), else a lax.cond per update
    grouped = loop.GROUPED_UPDATES and loop.make_budget(config, env.contexts).updates_per_iter % freq == 0
    size = freq if grouped else 1
    updates = updates // size * size

    def one_seed(key):
        state = agent_lib.init(agent, key, method)
        k = jax.random.split(key, 4)
        pool = 16  # distinct random batches, cycled (no data loading in the ceiling)
        data = Transition(obs=jax.random.normal(k[0], (pool, b, o)), action=jax.random.uniform(k[1], (pool, b, a)),
                          reward=jax.random.normal(k[2], (pool, b)), next_obs=jax.random.normal(k[3], (pool, b, o)),
                          terminated=jnp.zeros((pool, b), bool), context=jnp.ones((pool, b) + env.contexts.shape))
        lists = Transition(obs=jnp.zeros((b, h, o)), action=jnp.zeros((b, h, a)), reward=jnp.zeros((b, h)),
                           next_obs=jnp.zeros((b, h, o)), terminated=jnp.zeros((b, h), bool),
                           context=jnp.zeros((b, h) + env.contexts.shape))

        def body(state, g):  # `size` updates
            losses = []
            for k in range(size):
                i = g * size + k
                batch = jax.tree.map(lambda x: x[i % pool], data)
                actor_step = k == freq - 1 if grouped else i % freq == freq - 1
                state, m = update(state, batch, lists, jnp.ones((b,), bool), static, jax.random.fold_in(key, i),
                                  actor_step)
                losses.append(m.critic_loss)
            return state, jnp.stack(losses)
        return jnp.sum(jax.lax.scan(body, state, jnp.arange(updates // size))[1])

    run = jax.jit(jax.vmap(one_seed))
    keys = jax.random.split(jax.random.PRNGKey(0), seeds)
    compile_s, run_s = _timed(run, keys)
    out = {"seeds": seeds, "updates_per_s_sweep": seeds * updates / run_s, "compile_s": compile_s,
           "layout": "grouped" if grouped else "cond per update"}
    if profile:
        compiled = xla_options.compile(run, keys)
        counts, kernels = kernels_per_call(lambda: compiled(keys))
        out.update(trace_counts=counts, kernel_names=kernels, kernels_per_update=_device_kernels(counts) / updates)
    return out


def training(config: RunConfig, label: str, seeds: int, chunks: int, profile: bool = False) -> dict:
    """A learning chunk of the real program (after the warm-up), specialised to `label`."""
    method = sweep_lib.specialised(sweep_lib.make_sweep(config, [label], [0]))
    trainer = programs.Trainer(config, static_method=method)
    sweep = sweep_lib.for_trainer(config, [label], list(range(seeds)), trainer)
    b = trainer.budget
    state = trainer.init(*sweep_lib.init_inputs(trainer, sweep))
    state, _ = trainer.warmup(state)
    t0 = time.perf_counter()
    learn = xla_options.compile(trainer.learn_chunk, state, jnp.int32(0), jnp.int32(b.chunk_iters))
    compile_s = time.perf_counter() - t0
    state, m = learn(state, jnp.int32(0), jnp.int32(b.chunk_iters))
    jax.block_until_ready(m)
    t0 = time.perf_counter()
    for c in range(chunks):
        state, m = learn(state, jnp.int32((c + 1) * b.chunk_iters), jnp.int32(b.chunk_iters))
    jax.block_until_ready(m)
    run_s = time.perf_counter() - t0
    iters = chunks * b.chunk_iters
    extra = {}
    if profile:
        holder = [state]

        def call():
            holder[0], metrics = learn(holder[0], jnp.int32((chunks + 1) * b.chunk_iters), jnp.int32(b.chunk_iters))
            return metrics
        counts, kernels = kernels_per_call(call)
        extra = dict(trace_counts=counts, kernel_names=kernels,
                     kernels_per_update=_device_kernels(counts) / (b.chunk_iters * b.updates_per_iter))
    return {**extra,
        "method": label, "seeds": seeds, "compile_s": compile_s,
        "env_steps_per_s_run": iters * b.num_envs / run_s,
        "updates_per_s_run": iters * b.updates_per_iter / run_s,
        "env_steps_per_s_sweep": seeds * iters * b.num_envs / run_s,
        "updates_per_s_sweep": seeds * iters * b.updates_per_iter / run_s,
        "peak_memory_bytes": _peak_memory(),
    }


def peer_rejax(seeds: int, steps: int, learning_starts: int) -> dict:
    """rejax's SAC on brax's MJX Ant, S seeds vmapped: compile and run seconds (the paper's SAC
    settings where rejax has them: batch 256, 256-256 networks, gamma 0.99, one env, UTD 1)."""
    from rejax import SAC

    t_start = time.perf_counter()  # the wall time counts rejax's set-up (its env, its networks) as ours does
    algo = SAC.create(env="brax/ant", env_params={"backend": "mjx"}, total_timesteps=steps, eval_freq=steps,
                      skip_initial_evaluation=True, num_envs=1, buffer_size=steps, fill_buffer=learning_starts,
                      batch_size=256, learning_rate=3e-4, gamma=0.99, num_epochs=1,
                      agent_kwargs={"hidden_layer_sizes": (256, 256)})
    algo = algo.replace(eval_callback=lambda algo, ts, rng: jnp.zeros(()))  # no evaluation
    train = jax.jit(jax.vmap(algo.train))
    keys = jax.random.split(jax.random.PRNGKey(0), seeds)
    t0 = time.perf_counter()
    compiled = train.lower(keys).compile()
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    jax.block_until_ready(compiled(keys))
    run_s = time.perf_counter() - t0
    return {"who": "rejax SAC", "seeds": seeds, "compile_s": compile_s, "run_s": run_s,
            "env_steps_per_s": seeds * steps / run_s, "wall_s": time.perf_counter() - t_start}


def ours_hidden(seeds: int, steps: int, learning_starts: int) -> dict:
    """Our `hidden` sweep of the same budget on MJX Ant (the paper's 6 instances, one per training
    context), no checkpoints, no evaluation: compile (waited for) and run seconds."""
    from jcpl_jax import api
    from jcpl_jax.config import SACConfig

    config = RunConfig(env="ant", method="hidden", steps=steps, eval_episodes=0,
                       sac=SACConfig(learning_starts=learning_starts))
    t0 = time.perf_counter()
    trainer, sweep = api.make_trainer(config, ["hidden"], list(range(seeds)))
    result = driver.run_sweep(trainer, sweep, progress=False)
    wall = time.perf_counter() - t0
    t = result.timings
    compile_s = t["compile_warmup"] + t["compile_learn"]
    run_s = t["warmup"] + t["learn"]
    return {"who": "jcpl_jax hidden", "seeds": seeds, "compile_s": compile_s, "run_s": run_s,
            "env_steps_per_s": seeds * steps / run_s, "wall_s": wall}


PEERS = {"ours": ours_hidden, "rejax": peer_rejax}


def _peer_fresh(who: str, seeds: int, steps: int, learning_starts: int) -> dict:
    """One peer measurement in a process of its own, so that neither side inherits the other's
    first compile in the process (XLA's and the GPU's one-time set-up; on 2026-12-22 our S = 50
    sweep took 70.4 s first in a process and 59.5 s third) nor its jit caches."""
    cmd = [sys.executable, os.path.abspath(__file__), "--peer-one", who, "--peer-seeds", str(seeds),
           "--peer-steps", str(steps), "--peer-learning-starts", str(learning_starts)]
    done = subprocess.run(cmd, stdout=subprocess.PIPE, text=True, check=False)
    lines = done.stdout.strip().splitlines()
    if done.returncode != 0 or not lines:
        raise RuntimeError(f"the {who} measurement at S = {seeds} failed (exit {done.returncode}); its output is above")
    return json.loads(lines[-1])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="pendulum")
    p.add_argument("--context-features", nargs="+", default=[], metavar="NAME",
                   help="the context features the runs vary (default: the env's paper feature); several: their grid")
    p.add_argument("--methods", nargs="+", default=["hidden", "jcpl"])
    p.add_argument("--seeds", nargs="+", type=int, default=[1, 10, 50])
    p.add_argument("--instances", nargs="+", type=int, default=[1, 16, 256, 1024, 4096])
    p.add_argument("--env-steps", type=int, default=1000, help="scan length of the env ceiling")
    p.add_argument("--updates", type=int, default=1000, help="updates per timing of the update ceiling")
    p.add_argument("--chunks", type=int, default=2, help="timed learning chunks per measurement")
    p.add_argument("--chunk-steps", type=int, default=1000, help="env steps per learning chunk")
    p.add_argument("--profile", action="store_true", help="also count device kernels per update (profiler trace)")
    p.add_argument("--no-env-ceiling", action="store_true", help="skip the env-alone measurement")
    p.add_argument("--peer", choices=["rejax"], default=None, help="also time a peer library's SAC on MJX Ant")
    p.add_argument("--peer-seeds", nargs="+", type=int, default=[1, 10, 50])
    p.add_argument("--peer-steps", type=int, default=30_000, help="env steps per run of the peer comparison")
    p.add_argument("--peer-learning-starts", type=int, default=5000)
    p.add_argument("--peer-one", choices=sorted(PEERS), default=None,
                   help="internal: one peer measurement at the one --peer-seeds, printed as a JSON line")
    p.add_argument("--skip-sac", action="store_true", help="only the peer comparison")
    p.add_argument("--per-update-cond", action="store_true",
                   help="the programs' updates each with a lax.cond around the actor steps (the layout before "
                        "grouped updates; only envs whose updates per iteration are a multiple of the policy frequency "
                        "differ)")
    p.add_argument("--out", default=None, help="JSON file of every number")
    args = p.parse_args(argv)
    loop.GROUPED_UPDATES = not args.per_update_cond
    if args.peer_one:  # `_peer_fresh`'s process
        jax.devices()  # the backend's start is no part of either side's wall time
        print(json.dumps(PEERS[args.peer_one](args.peer_seeds[0], args.peer_steps, args.peer_learning_starts)))
        return 0
    config = RunConfig(env=args.env, log_every=args.chunk_steps, context_features=tuple(args.context_features))
    device = jax.devices()[0]
    info = {"device": getattr(device, "device_kind", str(device)), "backend": jax.default_backend(),
            "jax": jax.__version__, "env": args.env, "context_features": list(args.context_features),
            "num_envs": programs.Trainer(config).budget.num_envs, "host": platform.node(),
            "date": time.strftime("%Y-%m-%d")}
    print(f"# {info['device']} ({info['backend']}), jax {info['jax']}, env {args.env}"
          f"{' (' + ' x '.join(args.context_features) + ')' if args.context_features else ''}, "
          f"{info['num_envs']} instances of the env per run", flush=True)
    if args.profile and info["backend"] != "gpu":  # a CPU trace holds host thunks, no device kernels
        print(f"--profile skipped: it counts GPU kernels per update, and this backend ({info['backend']}) "
              "launches none", flush=True)
        args.profile = False

    peers = []
    if args.peer == "rejax":
        try:
            import rejax  # noqa: F401
        except ImportError as err:
            print(f"--peer rejax skipped: rejax is not importable here ({err}); "
                  "pip install rejax==0.1.3 gymnax==0.0.9", flush=True)
        else:
            for s in args.peer_seeds:
                for who in PEERS:
                    r = _peer_fresh(who, s, args.peer_steps, args.peer_learning_starts)
                    peers.append(r)
                    print(f"peer {r['who']:<16s} S={s:<3d} compile {r['compile_s']:7.1f} s  run {r['run_s']:7.1f} s  "
                          f"{r['env_steps_per_s']:10.0f} env-steps/s  wall {r['wall_s']:7.1f} s", flush=True)
    if args.skip_sac:
        args.methods, args.seeds, args.no_env_ceiling = [], [], True
    ceiling_env = [] if args.no_env_ceiling else env_ceiling(config, args.instances, args.env_steps)
    for r in ceiling_env:
        print(f"env ceiling  {r['instances']:>5d} instances  {r['env_steps_per_s']:>12.0f} env-steps/s", flush=True)
    ceilings = {}
    for s in args.seeds:
        ceilings[s] = update_ceiling(config, s, args.updates, args.profile)
        print(f"update ceiling  S={s:<4d} {ceilings[s]['updates_per_s_sweep']:>10.0f} updates/s (sweep)", flush=True)
    rows = []
    for label in args.methods:
        for s in args.seeds:
            r = training(config, label, s, args.chunks, args.profile)
            r["ratio_to_update_ceiling"] = r["updates_per_s_sweep"] / ceilings[s]["updates_per_s_sweep"]
            rows.append(r)
            print(f"train {label:<10s} S={s:<4d} {r['updates_per_s_sweep']:>10.0f} updates/s (sweep) "
                  f"ratio {r['ratio_to_update_ceiling']:.2f}", flush=True)

    if peers:
        print("\n| MJX Ant, 30 000 env steps per run | S | compile (s) | run (s) | env-steps/s (sweep) | wall incl. compile (s) |")
        print("| --- | ---: | ---: | ---: | ---: | ---: |")
        for r in peers:
            print(f"| {r['who']} | {r['seeds']} | {r['compile_s']:.1f} | {r['run_s']:.1f} | {r['env_steps_per_s']:.0f} | "
                  f"{r['wall_s']:.1f} |")
    if args.profile:
        print("\n| method | S | device kernels per gradient update |\n| --- | ---: | ---: |")
        for s_, c in ceilings.items():
            print(f"| bare update | {s_} | {c['kernels_per_update']:.1f} |")
        for r in rows:
            print(f"| {r['method']} | {r['seeds']} | {r['kernels_per_update']:.1f} |")
        print_kernel_names(rows, ceilings)
    if rows:
        print("\n| method | S | env-steps/s per run | updates/s per run | env-steps/s sweep | updates/s sweep "
              "| bare-update ceiling (sweep) | ratio | compile (s) | peak memory (MB) |")
        print("| --- |" + " ---: |" * 9)
        for r in rows:
            mem = "n/a" if r["peak_memory_bytes"] is None else f"{r['peak_memory_bytes'] / 2**20:.0f}"
            print(f"| {r['method']} | {r['seeds']} | {r['env_steps_per_s_run']:.0f} | {r['updates_per_s_run']:.0f} | "
                  f"{r['env_steps_per_s_sweep']:.0f} | {r['updates_per_s_sweep']:.0f} | "
                  f"{ceilings[r['seeds']]['updates_per_s_sweep']:.0f} | {r['ratio_to_update_ceiling']:.2f} | "
                  f"{r['compile_s']:.1f} | {mem} |")
    if ceiling_env:
        print("\n| env instances | env-steps/s (env alone) |\n| ---: | ---: |")
        for r in ceiling_env:
            print(f"| {r['instances']} | {r['env_steps_per_s']:.0f} |")
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"info": info, "env_ceiling": ceiling_env, "update_ceiling": list(ceilings.values()),
                       "training": rows, "peers": peers}, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
