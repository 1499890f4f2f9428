"""Compiled programs kept on disk, so that a process that builds a program an earlier one built
skips tracing and lowering it as well as compiling it.

JAX's persistent compilation cache skips only XLA's compile: its key is the lowered module, so
every process still traces and lowers each program first. On the 2-core CPU that was
most of a tiny train's programs' host time: the learning chunk traced in 3.0 s, lowered in 1.2 s
and loaded from JAX's cache in 0.8 s; its serialized executable loads in 0.5 s. A resume, the
next seed of a sweep, or a test's subprocess builds the same programs again.

An entry is keyed by everything a program is made from, without tracing it: the program's name,
its owner's fingerprint (the `Trainer`'s config, specialised method and devices), its arguments'
shapes, dtypes and shardings, and the process's build: the source of every jcpl_jax module, the
versions of the packages the programs come from, JAX's settings, XLA_FLAGS and the JCPL_*
variables, the devices and the host CPU's features. Anything else that changed a program would
make a stale entry wrong, so the key errs towards misses. Entries are pickles (the executable's
bytes and its argument/result trees): the cache folder must be as trusted as the code.

On the CPU only an executable this process compiled is stored: one that JAX's cache gave back
serializes without all of its code there (its next load fails at dispatch: "Function
divide_sqrt_fusion.1 not found"), so a program JAX's cache holds is stored the first time a
process really compiles it, which after an edit of jcpl_jax that left its HLO alone is never.
On GPUs such an executable serializes whole (`tools/serialize_check.py`, an H100 with JAX 0.11.2)
and is stored too: after an upgrade the program cache fills again from JAX's.

Off unless `enable`d (the commands do it beside JAX's cache, in <compile cache>/programs, and
`--no-compile-cache` turns both off). In a job of several processes each process keeps entries of
its own (its index is in the key): a resume of the job on the same hosts loads them; a process
whose entry is missing (another host's disk) compiles it, as without the cache, and the others
wait for it at the first collective.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.metadata
import os
import pickle
import platform
import sys
import tempfile
import threading

import jax
import numpy as np

SUBDIR = "programs"
_PACKAGES = ("jax", "jaxlib", "flax", "optax", "chex", "brax", "mujoco", "mujoco-mjx", "numpy", "ml_dtypes")
_STATE = {"dir": None}
_THREAD = threading.local()  # .jax_cache_hit: JAX's cache served a compile of this thread
# platforms whose executables serialize whole even when JAX's cache served them (see above)
SERVED_SERIALIZE_WHOLE = frozenset({"gpu", "cuda"})  # a CUDA device's platform is "gpu", its client's "cuda"


def _on_event(event: str, **_) -> None:
    if event == "/jax/compilation_cache/cache_hits":
        _THREAD.jax_cache_hit = True


jax.monitoring.register_event_listener(_on_event)


def enable(directory: str) -> None:
    os.makedirs(directory, exist_ok=True)
    _STATE["dir"] = directory


def disable() -> None:
    _STATE["dir"] = None


def directory() -> str | None:
    """Where entries go, or None when the cache is off."""
    return _STATE["dir"]


def _digest(*parts) -> str:
    h = hashlib.sha256()
    for part in parts:
        h.update(part if isinstance(part, bytes) else repr(part).encode())
        h.update(b"\0")
    return h.hexdigest()


@functools.cache
def _source() -> str:
    root = os.path.dirname(os.path.abspath(__file__))
    files = sorted(os.path.relpath(os.path.join(d, f), root) for d, _, fs in os.walk(root) for f in fs
                   if f.endswith(".py"))
    return _digest(*[(name, open(os.path.join(root, name), "rb").read()) for name in files])


@functools.cache
def _cpu_features() -> str:
    """The host CPU's feature flags (XLA's CPU code uses them)."""
    try:
        with open("/proc/cpuinfo") as f:
            return next((line for line in f if line.startswith(("flags", "Features"))), platform.processor())
    except OSError:
        return platform.processor()


@functools.cache
def _version(name: str) -> str:
    try:
        return importlib.metadata.version(name)
    except importlib.metadata.PackageNotFoundError:
        return "absent"


# the JCPL_* variables that change no program: how a process runs, not what it compiles
_NOT_IN_PROGRAMS = ("JCPL_FAULT", "JCPL_COMPILE_CACHE", "JCPL_COMPILE_NICE", "JCPL_PEER_TIMEOUT_S")


def process_fingerprint() -> str:
    """The process's side of every key (computed per call: settings may change between programs)."""
    settings = {k: v for k, v in jax.config.values.items() if "cache" not in k}
    variables = {k: v for k, v in os.environ.items()
                 if k == "XLA_FLAGS" or (k.startswith("JCPL_") and k not in _NOT_IN_PROGRAMS)}
    devices = [(d.platform, d.device_kind, d.id, d.process_index, d.client.platform_version) for d in jax.devices()]
    return _digest(_source(), sys.version, [(p, _version(p)) for p in _PACKAGES], sorted(settings.items()),
                   sorted(variables.items()), devices, jax.process_index(), _cpu_features())


def fingerprint(*parts) -> str:
    """An owner's fingerprint: reprs, and for arrays their shape, dtype and bytes."""
    def part(x):
        leaves, treedef = jax.tree.flatten(x)
        return str(treedef), [(np.shape(l), str(np.asarray(l).dtype), np.asarray(l).tobytes())
                              if hasattr(l, "shape") else repr(l) for l in leaves]
    return _digest(*[part(p) for p in parts])


def _stable(x) -> str:
    """A node's static data as text that is the same in every process: `repr`, except that
    arrays are described by their bytes and objects whose `repr` is their address (MJX's
    `_NumPyArrayHashWrapper` in `Contact`'s static fields) by their attributes."""
    if isinstance(x, (tuple, list)):
        return f"{type(x).__name__}({','.join(map(_stable, x))})"
    if isinstance(x, dict):
        return "{" + ",".join(f"{_stable(k)}:{_stable(v)}" for k, v in x.items()) + "}"
    if isinstance(x, np.ndarray):
        return f"ndarray{x.shape}{x.dtype}:{hashlib.sha256(np.ascontiguousarray(x).tobytes()).hexdigest()}"
    text = repr(x)
    if " at 0x" not in text:
        return text
    fields = vars(x) if hasattr(x, "__dict__") else {
        s: getattr(x, s) for s in getattr(type(x), "__slots__", ()) if hasattr(x, s)}
    return f"{type(x).__module__}.{type(x).__qualname__}{_stable(dict(sorted(fields.items())))}"


def _structure(treedef) -> str:
    """`str(treedef)` with each node's static data through `_stable`: an Ant state's treedef
    prints MJX's wrappers by address, so with `str` its programs' keys would change with every
    process and trace, and no process would find Ant's learning chunk or warm-up in the cache."""
    data = treedef.node_data()
    if data is None:
        return "*"
    node, static = data
    children = ",".join(_structure(c) for c in treedef.children())
    return f"{node.__module__}.{node.__qualname__}[{_stable(static)}]({children})"


def _abstract(tree):
    leaves, treedef = jax.tree.flatten(tree)
    return _structure(treedef), [(tuple(x.shape), str(x.dtype), bool(getattr(x, "weak_type", False)),
                           str(getattr(x, "sharding", None))) for x in leaves]


def key(name: str, owner: str, args, one_shot: bool, options) -> str:
    return _digest(name, owner, _abstract(args), one_shot, sorted((options or {}).items()), process_fingerprint())


def _path(k: str) -> str | None:
    d = directory()
    return None if d is None else os.path.join(d, k + ".pkl")


def exists(k: str) -> bool:
    path = _path(k)
    return path is not None and os.path.isfile(path)


def get(k: str, build, devices):
    """The program of entry `k`: loaded if the cache holds it, else `build()` -> (compiled, info),
    stored unless JAX's cache served its compile on a platform where that serializes incompletely.
    `devices`: those it runs on, in the order it was compiled for."""
    hit = load(k, devices)
    if hit is not None:
        return hit[0]
    _THREAD.jax_cache_hit = False
    compiled, info = build()
    if not _THREAD.jax_cache_hit or list(devices)[0].platform in SERVED_SERIALIZE_WHOLE:
        store(k, compiled, info)
    return compiled


@functools.cache
def _bind_lapack() -> None:
    """Binds jaxlib's LAPACK kernels, which a CPU program calls for a Cholesky or a linear solve
    (MJX's constraint solver, so every MJX body's programs). JAX binds them when it lowers such an
    op; a process that only loads a serialized executable never does, and the executable's first
    call of one jumps to a null pointer (a segfault; jax-ml/jax#29610)."""
    try:
        from jax._src.lax import linalg
        linalg.initialize_lapack()
    except (ImportError, AttributeError):  # a JAX that binds them another way
        pass


def load(k: str, devices):
    """(compiled, info) of entry `k` for `devices`, or None (no cache, no entry, or one that no
    longer loads, which is deleted)."""
    from jax.experimental import serialize_executable

    path = _path(k)
    if path is None or not os.path.isfile(path):
        return None
    _bind_lapack()
    try:
        with open(path, "rb") as f:
            entry = pickle.load(f)
        compiled = serialize_executable.deserialize_and_load(*entry["executable"], execution_devices=list(devices))
        return compiled, entry["info"]
    except Exception:  # noqa: BLE001 - a truncated or foreign entry: compile afresh
        try:
            os.unlink(path)
        except OSError:
            pass
        return None


def store(k: str, compiled, info=None) -> None:
    """Writes entry `k` (atomically: a reader sees a whole entry or none); a cache that cannot be
    written is skipped."""
    from jax.experimental import serialize_executable

    path, tmp = _path(k), None
    if path is None:
        return
    try:
        blob = pickle.dumps({"executable": serialize_executable.serialize(compiled), "info": info})
        fd, tmp = tempfile.mkstemp(dir=os.path.dirname(path), prefix=".tmp-")
        with os.fdopen(fd, "wb") as f:
            f.write(blob)
        os.replace(tmp, path)
    except Exception:  # noqa: BLE001 - e.g. a full disk or an executable that cannot be serialized
        if tmp is not None and os.path.exists(tmp):
            os.unlink(tmp)
