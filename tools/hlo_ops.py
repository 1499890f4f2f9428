"""What XLA made of one learning iteration: op counts in the optimised HLO of the learning chunk.

    python experiments/hlo_ops.py --env pendulum --methods hidden jcpl --seeds 10 [--dump DIR]

On a GPU a gradient update is launch-bound (docs/performance.md), and the profiler names kernels such as
`memcpy32_post` that no line of our code asks for. This compiles `Trainer.learn_chunk`, specialised
to each method as the benchmark does, and counts, in the body of the learning loop (one iteration,
nested loops and branches included once each): copies, dynamic-update-slices, fusions, GEMM calls,
loops, conditionals. Then an estimate of what one gradient update launches: every op that is not
bookkeeping (parameters, tuples, bitcasts, constants, control flow), weighted by how often it runs
(loops by their known trip counts, a conditional's branches by their share of updates, an actor
step's 1 / policy_frequency), divided by the updates per iteration. Then it lists the copies by
shape and source (the op that made them, or the kind of their operand where XLA left no name), the
20 most frequent; on a CPU most are the carries of threefry's rolled loops. `--dump` writes each
module's text.

`--gpu h100` compiles for that GPU on a machine without one (XLA's deviceless compilation, from
the target description in `experiments/gpu_targets/`): it needs the CUDA plugin of the installed
jaxlib (`pip install jax-cuda12-plugin==V jax-cuda12-pjrt==V`, V = jaxlib's version; no CUDA
libraries or driver). Without a device XLA cannot autotune, so GEMM configurations may differ
from a real H100's program; copies, loops and fusion boundaries come from passes that do not
autotune. On 2026-12-18 (JAX 0.10.2, the 2-core CPU) Pendulum's programs compiled this way in
10-34 s.
"""

from __future__ import annotations

import argparse
import collections
import os
import re
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from jcpl_jax.config import RunConfig  # noqa: E402
from jcpl_jax.algorithm import loop  # noqa: E402
from jcpl_jax.running import sweep as sweep_lib  # noqa: E402
from jcpl_jax.running import programs, xla_options  # noqa: E402


OPS = ("copy", "dynamic-update-slice", "fusion", "custom-call", "while", "conditional", "gather", "scatter")
_COMPUTATION = re.compile(r"^(?:ENTRY )?%?([\w.\-]+) \(.*?\{\n(.*?)\n\}", re.S | re.M)
_OP = re.compile(r" ([a-z][\w\-]*)\(")
_CALLED = re.compile(r"(?:body|condition|true_computation|false_computation)=%?([\w.\-]+)")
_BRANCHES = re.compile(r"branch_computations=\{([^}]*)\}")


def computations(text: str) -> dict[str, str]:
    """Optimised HLO text -> {computation name: its instructions}; the entry under "ENTRY"."""
    out = {}
    for m in _COMPUTATION.finditer(text):
        name = "ENTRY" if m.group(0).startswith("ENTRY") else m.group(1)
        out[name] = m.group(2)
    return out


def called(body: str) -> list[str]:
    """The loop bodies and conditions, branches and called computations (a CPU wraps loops in
    `call`s) that an instruction list runs; not fusion bodies: a fusion is one kernel."""
    names = []
    for line in body.splitlines():
        if " while(" in line or " conditional(" in line:
            names += _CALLED.findall(line)
            for group in _BRANCHES.findall(line):
                names += [n.strip().lstrip("%") for n in group.split(",")]
        elif " call(" in line:
            names += re.findall(r"to_apply=%?([\w.\-]+)", line)
    return names


def _outer_loop_body(comps: dict[str, str]) -> str:
    """The body of the first loop the entry computation runs, through any `call`s."""
    todo, seen = ["ENTRY"], set()
    while todo:
        name = todo.pop(0)
        if name in seen or name not in comps:
            continue
        seen.add(name)
        for line in comps[name].splitlines():
            if " while(" in line:
                return re.search(r"body=%?([\w.\-]+)", line).group(1)
        todo += called(comps[name])
    raise ValueError("the learning chunk has no loop")


def iteration_ops(text: str) -> tuple[collections.Counter, list[str]]:
    """Op counts and copies (shape, source) of the outer loop's body: one learning iteration, the
    loops and branches it runs counted once each."""
    comps = computations(text)
    counts, copies, seen, todo = collections.Counter(), [], set(), [_outer_loop_body(comps)]
    while todo:
        name = todo.pop()
        if name in seen or name not in comps:
            continue
        seen.add(name)
        for line in comps[name].splitlines():
            op = _OP.search(line.split("=", 1)[-1])
            if op and op.group(1) in OPS:
                counts[op.group(1)] += 1
                if (op.group(1) == "fusion" and "gemm" in line) or (op.group(1) == "custom-call" and "cublas" in line):
                    counts["gemm"] += 1
                if op.group(1) == "copy":
                    copies.append(_describe(line))
        todo += called(comps[name])
    return counts, copies


_BOOKKEEPING = {"parameter", "get-tuple-element", "tuple", "bitcast", "constant", "while", "conditional",
                "call", "after-all", "partition-id", "replica-id", "opt-barrier"}


def launches_per_iteration(text: str, actor_share: float) -> collections.Counter:
    """Ops that launch work in one learning iteration, each weighted by how often it runs: a loop's
    body by its known trip count (1 if XLA left none: counted under "unknown_trip"), a two-way
    conditional's first branch by `actor_share` (the actor step's) and its second by the rest, an
    n-way one's branches by 1 / n each."""
    comps = computations(text)
    memo: dict[str, collections.Counter] = {}

    def walk(name: str) -> collections.Counter:
        if name in memo:
            return memo[name]
        c = collections.Counter()
        for line in comps.get(name, "").splitlines():
            op = _OP.search(line.split("=", 1)[-1])
            op = op.group(1) if op else None
            if op == "while":
                trips = re.search(r'known_trip_count":\{"n":"(\d+)"', line)
                n = int(trips.group(1)) if trips else 1
                c["unknown_trip"] += trips is None
                c.update({k: n * v for k, v in walk(re.search(r"body=%?([\w.\-]+)", line).group(1)).items()})
                c.update({k: (n + 1) * v for k, v in walk(re.search(r"condition=%?([\w.\-]+)", line).group(1)).items()})
            elif op == "conditional":
                if "branch_computations" in line:
                    names = [b.strip().lstrip("%") for b in _BRANCHES.search(line).group(1).split(",")]
                    shares = [1 / len(names)] * len(names)
                else:
                    names = [re.search(rf"{side}_computation=%?([\w.\-]+)", line).group(1) for side in ("true", "false")]
                    shares = [actor_share, 1 - actor_share]
                for branch, share in zip(names, shares):
                    c.update({k: share * v for k, v in walk(branch).items()})
            elif op == "call":
                c.update(walk(re.search(r"to_apply=%?([\w.\-]+)", line).group(1)))
            elif op and op not in _BOOKKEEPING:
                c["launches"] += 1
                c[op] += 1
        memo[name] = c
        return c

    return walk(_outer_loop_body(comps))


def _describe(line: str) -> str:
    shape = re.search(r"= (\S+) copy", line)
    source = re.search(r'op_name="([^"]*)"', line)
    operand = re.search(r"copy\(%?([a-z\-_]+)", line)  # the operand's kind: get-tuple-element, constant...
    where = source.group(1).split("/while/body/")[-1] if source else f"of a {operand.group(1) if operand else '?'}"
    return f"{shape.group(1) if shape else '?'} {where}".strip()


def gpu_sharding(name: str) -> jax.sharding.Sharding:
    """The one device of a described GPU (`experiments/gpu_targets/NAME.txtpb`), for deviceless
    compilation."""
    from jax.experimental import topologies

    path = os.path.join(os.path.dirname(__file__), "gpu_targets", f"{name}.txtpb")
    if not os.path.exists(path):
        known = sorted(f[:-6] for f in os.listdir(os.path.dirname(path)) if f.endswith(".txtpb"))
        raise SystemExit(f"--gpu {name}: no target description {path} (known: {', '.join(known)})")
    try:
        topology = topologies.get_topology_desc(platform="cuda", target_config=open(path).read(), topology="1x1x1")
    except Exception as e:  # noqa: BLE001 - the plugin is absent or does not match jaxlib
        raise SystemExit(f"--gpu {name} needs JAX's CUDA plugin for jaxlib {jax.lib.__version__}: pip install "
                         f"jax-cuda12-plugin=={jax.lib.__version__} jax-cuda12-pjrt=={jax.lib.__version__} ({e})")
    return jax.sharding.SingleDeviceSharding(topology.devices[0])


def placed(args, sharding: jax.sharding.Sharding):
    """`args` (arrays or shapes) as abstract values on `sharding`'s device, for a deviceless compile."""
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(jnp.shape(x), jnp.result_type(x), sharding=sharding), args)


def compiled_text(config: RunConfig, label: str, seeds: int, gpu: str | None = None) -> tuple[str, programs.Trainer]:
    method = sweep_lib.specialised(sweep_lib.make_sweep(config, [label], [0]))
    trainer = programs.Trainer(config, static_method=method)
    sweep = sweep_lib.for_trainer(config, [label], list(range(seeds)), trainer)
    state = trainer.abstract_state(sweep_lib.init_inputs(trainer, sweep))
    args = (state, jnp.int32(0), jnp.int32(trainer.budget.chunk_iters))
    if gpu is None:
        return xla_options.compile(trainer.learn_chunk, *args).as_text(), trainer
    args = placed(args, gpu_sharding(gpu))
    return trainer.learn_chunk.lower(*args).compile().as_text(), trainer  # a GPU's options: XLA's defaults


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="pendulum")
    p.add_argument("--methods", nargs="+", default=["hidden", "jcpl"])
    p.add_argument("--seeds", type=int, default=10)
    p.add_argument("--dump", default=None, help="folder for each module's optimised HLO text")
    p.add_argument("--gpu", default=None, help="compile for this GPU without one (experiments/gpu_targets/)")
    p.add_argument("--per-update-cond", action="store_true",
                   help="a lax.cond around every update's actor steps (the layout before 2026-12-18)")
    args = p.parse_args()
    if args.gpu:  # the host runs the programs' tracing; the CUDA plugin only compiles
        jax.config.update("jax_platforms", "cpu")
    loop.GROUPED_UPDATES = not args.per_update_cond
    config = RunConfig(env=args.env)
    rows, listings, launches = [], {}, {}
    for label in args.methods:
        t0 = time.perf_counter()
        text, trainer = compiled_text(config, label, args.seeds, args.gpu)
        compile_s = time.perf_counter() - t0
        weighted = launches_per_iteration(text, 1 / config.sac.policy_frequency)
        launches[label] = (compile_s, collections.Counter({k: v / trainer.budget.updates_per_iter for k, v in weighted.items()}))
        if args.dump:
            os.makedirs(args.dump, exist_ok=True)
            with open(os.path.join(args.dump, f"learn_chunk_{args.env}_{label}.txt"), "w") as f:
                f.write(text)
        counts, copies = iteration_ops(text)
        rows.append((label, counts))
        listings[label] = collections.Counter(copies)
    cols = OPS + ("gemm",)
    backend = f"deviceless {args.gpu}" if args.gpu else jax.default_backend()
    layout = "a cond per update" if args.per_update_cond else "grouped where u % freq == 0"
    print(f"learning loop body, {args.env}, S = {args.seeds}, backend {backend}, jax {jax.__version__}, {layout}")
    print("| method | " + " | ".join(cols) + " |")
    print("| --- |" + " ---: |" * len(cols))
    for label, counts in rows:
        print(f"| {label} | " + " | ".join(str(counts[c]) for c in cols) + " |")
    print("\nper gradient update, weighted by how often each op runs (estimate):")
    print("| method | compile s | launches | fusion | copy | custom-call | unknown trip counts |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: |")
    for label, (compile_s, w) in launches.items():
        print(f"| {label} | {compile_s:.1f} | {w['launches']:.1f} | {w['fusion']:.1f} | {w['copy']:.1f} | "
              f"{w['custom-call']:.1f} | {w['unknown_trip']:.0f} |")
    for label, copies in listings.items():
        print(f"\ncopies in {label}'s iteration (shape, source):")
        for what, n in copies.most_common(20):
            print(f"  {n:3d} x {what}")


if __name__ == "__main__":
    main()
