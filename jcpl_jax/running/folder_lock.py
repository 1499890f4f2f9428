"""One writer per run folder: every command that writes into a folder (train, a resume, evaluate
writing scores, reproduce into its results root, process 0 of a distributed job) holds an
exclusive lock on <folder>/.lock while it writes.

The lock is `flock` on that file, which the kernel releases when its holder dies, however it dies;
the file holds the holder's pid, host, command and start time, so a second writer is refused with
one line naming the holder. A lock left by a holder that is gone (its lock released with its
process, or of another host with a stale heartbeat in the folder's status) is taken over, and the
takeover is said. A process re-entering a folder it already holds (the API inside a command) holds
it once.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import socket
import sys
import time

from jcpl_jax import files

LOCK = ".lock"
_HELD: dict[str, int] = {}  # folder (real path) -> depth, for this process's own re-entry


class FolderBusy(Exception):
    """Another live process writes into the folder."""


def _read(fd: int) -> dict:
    os.lseek(fd, 0, os.SEEK_SET)
    raw = os.read(fd, 1 << 16)
    try:
        return json.loads(raw) if raw.strip() else {}
    except ValueError:
        return {}


def describe(holder: dict) -> str:
    """'pid 123 on host h (command, since t)' of a lock file's holder."""
    if not holder:
        return "another process"
    return (f"pid {holder.get('pid', '?')} on {holder.get('host', '?')} ({holder.get('command', '?')}, "
            f"since {holder.get('since', '?')})")


def _remote_and_live(folder: str, holder: dict) -> bool:
    """The last holder is a process of another host whose run status still beats (flock does not
    reach across hosts on every filesystem)."""
    from jcpl_jax.running import run_folder

    if not holder or holder.get("host") == socket.gethostname():
        return False
    return run_folder.get_status(folder) == "running" and not run_folder.is_stale(folder)


def _command() -> str:
    """This process's command line, as a user typed it (`python -m jcpl_jax.train ...`)."""
    first = sys.argv[0] if sys.argv else "python"
    parts = os.path.normpath(first).split(os.sep)
    if len(parts) >= 2 and parts[-2] == "jcpl_jax" and parts[-1].endswith(".py"):
        first = f"python -m jcpl_jax.{parts[-1][:-3]}"
    return " ".join([first] + sys.argv[1:])


@contextlib.contextmanager
def held(folder: str, command: str | None = None):
    """Holds `folder`'s lock for the block; raises FolderBusy naming the holder where another live
    process holds it. A no-op for the processes of a job that write nothing (`files.writes_enabled`)."""
    if not files.writes_enabled():
        yield
        return
    os.makedirs(folder, exist_ok=True)
    key = os.path.realpath(folder)
    if key in _HELD:
        _HELD[key] += 1
        try:
            yield
        finally:
            _HELD[key] -= 1
        return
    fd = os.open(os.path.join(folder, LOCK), os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise FolderBusy(f"{folder} is being written by {describe(_read(fd))}: wait for it, or stop it "
                             f"first") from None
        previous = _read(fd)
        if _remote_and_live(folder, previous):
            raise FolderBusy(f"{folder} is being written by {describe(previous)}: wait for it, or stop it first")
        if previous:
            print(f"note: took over the lock of {folder} from {describe(previous)}, which is gone",
                  file=sys.stderr)
        me = {"pid": os.getpid(), "host": socket.gethostname(), "command": command or _command(),
              "since": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
        os.ftruncate(fd, 0)
        os.pwrite(fd, (json.dumps(me) + "\n").encode(), 0)
        _HELD[key] = 1
        try:
            yield
        finally:
            del _HELD[key]
            os.ftruncate(fd, 0)  # released cleanly: the next holder has nothing to take over
    finally:
        os.close(fd)  # releases the flock
