"""Named fault-injection points, for the reliability tests: `JCPL_FAULT=<point>:<SIGNAL>` makes the
process send itself SIGNAL (SIGTERM, SIGINT or SIGKILL) the first time it reaches <point>;
`JCPL_FAULT=<point>:<ERRNO>` (ENOSPC, EROFS) raises that OSError there instead (a full disk, a
read-only folder), and `JCPL_FAULT=<point>:SLEEP<s>` waits s seconds there (a slow process of a
job). `<point>#<n>` acts on the n-th time the point is reached (default: the first).
`<SIGNAL>x2` sends the signal twice back to back, as `timeout` does (to its child, then to the
child's whole process group): one request to stop, delivered twice.

Points: `compile` (waiting for a compilation), `warmup` (the warm-up program running),
`checkpoint-write` (orbax writing, before it is waited for), `chunk` (between two learning chunks),
`evaluation` (the evaluation program running), `measures` (host-side measures), `run-folder`
(judging what a run folder or results root holds, before anything is written there), and
`file-write:<name>` (a file written, before its rename: `file-write:scores.npz`). Unset, a point
costs one dictionary lookup.

One fault names runs instead of a point: `JCPL_FAULT=nonfinite-run:<i>,<j>` makes runs i and j
of every sweep (`sweep.make_sweep`'s order) train at NaN contexts (physics and context feature),
so that they go non-finite in their first episodes (`runs`).
"""

from __future__ import annotations

import errno
import os
import signal
import time

_HITS: dict[str, int] = {}


def runs(name: str) -> list[int]:
    """The run indices of `JCPL_FAULT=<name>:<i>,<j>,...` ([] when it names another fault or none)."""
    where, _, which = os.environ.get("JCPL_FAULT", "").rpartition(":")
    return [int(i) for i in which.split(",")] if where == name else []


def point(name: str) -> None:
    spec = os.environ.get("JCPL_FAULT")
    if not spec:
        return
    where, _, sig = spec.rpartition(":")
    where, _, nth = where.partition("#")
    if where != name:
        return
    _HITS[name] = _HITS.get(name, 0) + 1
    if _HITS[name] != int(nth or 1):
        return
    if sig.startswith("SLEEP"):
        time.sleep(float(sig[len("SLEEP"):]))
        return
    if sig.startswith("E"):
        code = getattr(errno, sig)
        raise OSError(code, os.strerror(code))
    sig, _, times = sig.partition("x")
    for _ in range(int(times or 1)):
        os.kill(os.getpid(), getattr(signal, sig))
