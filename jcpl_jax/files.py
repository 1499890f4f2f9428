"""Files on disk, each written atomically (a temporary name, then a rename), the critical sections
a stopping command waits for, and each folder's manifest of checksums that its readers verify:
the ground floor every wing that writes or reads results stands on.

`disable_writes` makes every writer a no-op (the processes of a multi-host job other than process 0).
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import tempfile
import threading
from typing import Any

import numpy as np


_WRITES = {"enabled": True}


def disable_writes() -> None:
    """Makes every writer below a no-op: the processes of a multi-host job other than process 0."""
    _WRITES["enabled"] = False


def writes_enabled() -> bool:
    return _WRITES["enabled"]


# ---- critical sections: writes a signal must not cut (guard.RunGuard waits for them) -------------

_CRITICAL = threading.Condition()
_BUSY = [0]  # critical sections in progress
_STOPPING = [False]  # the process is exiting: no new critical section starts (but the exiting thread's)
_FINAL = threading.local()


@contextlib.contextmanager
def critical():
    """A checkpoint or file write in progress: a stopping command waits for it to end. Once the
    command is stopping (`stop_writes`), a new critical section waits forever (the process exits),
    except in the thread that writes the last statuses (`enable_final_writes`)."""
    depth = getattr(_FINAL, "depth", 0)  # nested in this thread's own critical section: no wait
    with _CRITICAL:
        while depth == 0 and _STOPPING[0] and not getattr(_FINAL, "allowed", False):
            _CRITICAL.wait()
        _BUSY[0] += 1
    _FINAL.depth = depth + 1
    try:
        yield
    finally:
        _FINAL.depth = depth
        with _CRITICAL:
            _BUSY[0] -= 1
            _CRITICAL.notify_all()


def stop_writes(wait: bool = True) -> None:
    """Lets no new critical section start, then waits for those in progress (the process is exiting);
    `wait=False` for one that will never end (a checkpoint waiting for a lost process)."""
    with _CRITICAL:
        _STOPPING[0] = True
        while wait and _BUSY[0] > 0:
            _CRITICAL.wait()


def enable_final_writes() -> None:
    """Lets the calling thread (the exiting watchdog) write the last statuses after `stop_writes`."""
    _FINAL.allowed = True


def _umask() -> int:
    """The process's umask (Linux reads it without changing it; elsewhere set and restored)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except OSError:
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def atomic_write(path: str, data: bytes) -> None:
    """Writes `data` to `path` so that a crash leaves either the old file or the new one. The file
    gets the mode `open` would give it (0666 less the umask), not the temporary file's 0600, so
    that collaborators the umask admits can read results."""
    if not _WRITES["enabled"]:
        return
    from jcpl_jax import faults

    folder = os.path.dirname(os.path.abspath(path))
    with critical():
        fd, tmp = tempfile.mkstemp(prefix=".tmp-", dir=folder)
        try:
            os.fchmod(fd, 0o666 & ~_umask())
            with os.fdopen(fd, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
            faults.point("file-write:" + os.path.basename(path))
            os.replace(tmp, path)
        except BaseException:
            if os.path.exists(tmp):
                os.unlink(tmp)
            raise


def write_json(path: str, obj: Any) -> None:
    """Strict JSON (RFC 8259, which has no NaN or Infinity): a value that is not finite is written
    as null; `read_json` reads files of either kind."""
    atomic_write(path, (json.dumps(strict(obj), indent=2, allow_nan=False) + "\n").encode())


def strict(obj: Any) -> Any:
    """`obj` with numpy values as Python ones and every non-finite float as None."""
    if isinstance(obj, dict):
        return {k: strict(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [strict(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return strict(obj.tolist())
    if isinstance(obj, (np.floating, np.integer, np.bool_)):
        return strict(obj.item())
    if isinstance(obj, float) and not np.isfinite(obj):
        return None
    return obj


def read_json(path: str) -> Any:
    with open(path) as f:
        return json.load(f)


def write_npz(path: str, **arrays) -> None:
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    atomic_write(path, buf.getvalue())


def remove_temporaries(folder: str) -> list[str]:
    """Deletes the temporary files an atomic write killed before its rename left in `folder`."""
    if not os.path.isdir(folder):
        return []
    gone = sorted(f for f in os.listdir(folder) if f.startswith(".tmp-"))
    for f in gone:
        os.unlink(os.path.join(folder, f))
    return gone


def check_writable(folder: str) -> None:
    """Raises OSError unless a file can be created in `folder` (root ignores permission bits)."""
    fd, tmp = tempfile.mkstemp(prefix=".write-test-", dir=folder)
    os.close(fd)
    os.unlink(tmp)


# ---- the manifest: every results file's checksum, written last -----------------------------------

MANIFEST = "manifest.json"
CHECKED = ("config.json", "summary.json", "curves.npz", "scores.npz", "latents.npz", "tables.md",
           os.path.join("references", "random.npz"), os.path.join("references", "default.npz"))


class DamagedFile(ValueError):
    """A results file whose bytes are not those its folder's manifest recorded."""


def _sha256(path: str) -> str:
    import hashlib

    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def drop_manifest(out: str) -> None:
    """Before a command rewrites results files: a folder mid-rewrite has no manifest (not a stale one)."""
    if writes_enabled() and os.path.exists(os.path.join(out, MANIFEST)):
        os.unlink(os.path.join(out, MANIFEST))


def write_manifest(out: str) -> dict:
    """<out>/manifest.json: the sha256 of every results file the folder holds (CHECKED), written
    atomically after them; returns it."""
    held = {name: _sha256(os.path.join(out, name)) for name in CHECKED if os.path.isfile(os.path.join(out, name))}
    manifest = {"algorithm": "sha256", "files": held}
    write_json(os.path.join(out, MANIFEST), manifest)
    return manifest


def verify(out: str, names=None) -> None:
    """Raises DamagedFile naming the first results file of `out` (of `names`, the files the caller
    reads; default all) that is missing or whose bytes differ from the manifest's record (a
    folder without a manifest, older or mid-rewrite, passes)."""
    path = os.path.join(out, MANIFEST)
    if not os.path.exists(path):
        return
    try:
        recorded = read_json(path)["files"]
    except (ValueError, KeyError, TypeError):
        raise DamagedFile(f"{path} is damaged: it is not the manifest this package writes") from None
    for name, digest in recorded.items():
        if names is not None and name not in names:
            continue
        where = os.path.join(out, name)
        if not os.path.isfile(where):
            raise DamagedFile(f"{where} is missing: {MANIFEST} records it")
        if _sha256(where) != digest:
            raise DamagedFile(f"{where} is damaged: its bytes are not those {MANIFEST} recorded when it was written")
