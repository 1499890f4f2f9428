"""What XLA made of one learning iteration: op counts in the optimised HLO of the learning chunk.

    python experiments/hlo_ops.py --env pendulum --methods hidden jcpl --seeds 10 [--dump DIR]

On a GPU a gradient update is launch-bound (PERF_NOTES.md), and the profiler names kernels such as
`memcpy32_post` that no line of our code asks for. This compiles `Trainer.learn_chunk`, specialised
to each method as the benchmark does, and counts, in the body of the learning loop (one iteration,
nested loops and branches included once each): copies, dynamic-update-slices, fusions, GEMM calls,
loops, conditionals. Then it lists the copies by shape and source (the op that made them, or the
kind of their operand where XLA left no name), the 20 most frequent; on a CPU most are the carries
of threefry's rolled loops. `--dump` writes each module's text.
"""

from __future__ import annotations

import argparse
import collections
import os
import re
import sys

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from jcpl_jax import programs, xla_options  # noqa: E402
from jcpl_jax import sweep as sweep_lib  # noqa: E402
from jcpl_jax.config import RunConfig  # noqa: E402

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


def _describe(line: str) -> str:
    shape = re.search(r"= (\S+) copy", line)
    source = re.search(r'op_name="([^"]*)"', line)
    operand = re.search(r"copy\(%?([a-z\-_]+)", line)  # the operand's kind: get-tuple-element, constant...
    where = source.group(1).split("/while/body/")[-1] if source else f"of a {operand.group(1) if operand else '?'}"
    return f"{shape.group(1) if shape else '?'} {where}".strip()


def compiled_text(config: RunConfig, label: str, seeds: int) -> str:
    method = sweep_lib.specialised(sweep_lib.make_sweep(config, [label], [0]))
    trainer = programs.Trainer(config, static_method=method)
    sweep = sweep_lib.for_trainer(config, [label], list(range(seeds)), trainer)
    state = trainer.abstract_state(sweep_lib.init_inputs(trainer, sweep))
    n = jnp.int32(trainer.budget.chunk_iters)
    return xla_options.compile(trainer.learn_chunk, state, jnp.int32(0), n).as_text()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="pendulum")
    p.add_argument("--methods", nargs="+", default=["hidden", "jcpl"])
    p.add_argument("--seeds", type=int, default=10)
    p.add_argument("--dump", default=None, help="folder for each module's optimised HLO text")
    args = p.parse_args()
    config = RunConfig(env=args.env)
    rows, listings = [], {}
    for label in args.methods:
        text = compiled_text(config, label, args.seeds)
        if args.dump:
            os.makedirs(args.dump, exist_ok=True)
            with open(os.path.join(args.dump, f"learn_chunk_{args.env}_{label}.txt"), "w") as f:
                f.write(text)
        counts, copies = iteration_ops(text)
        rows.append((label, counts))
        listings[label] = collections.Counter(copies)
    cols = OPS + ("gemm",)
    print(f"learning loop body, {args.env}, S = {args.seeds}, backend {jax.default_backend()}")
    print("| method | " + " | ".join(cols) + " |")
    print("| --- |" + " ---: |" * len(cols))
    for label, counts in rows:
        print(f"| {label} | " + " | ".join(str(counts[c]) for c in cols) + " |")
    for label, copies in listings.items():
        print(f"\ncopies in {label}'s iteration (shape, source):")
        for what, n in copies.most_common(20):
            print(f"  {n:3d} x {what}")


if __name__ == "__main__":
    main()
