"""A command's run folders from its first moment to its last: signals, phases, heartbeat, status.

Every command (`train`, `evaluate`, `reproduce`) runs inside one `RunGuard`, entered before
anything is compiled. It owns the `status` file of each run folder it tracks:

- **Signals.** SIGINT/SIGTERM at any moment end the command with exit status 128 + signal and
  every tracked, unfinished folder's status set to `failed: interrupted by SIG... at <phase>;
  resume with: ...`. In the learning phase the driver polls (`polling`): it checkpoints at the
  next chunk boundary and raises `Interrupted`. In every other phase (compilation, warm-up,
  evaluation, measures, file writing) a watchdog thread acts at once, also while the main thread
  is inside a long C++ call such as an XLA compile (Python runs signal handlers only between
  bytecodes; the watchdog wakes on `signal.set_wakeup_fd` instead): it waits for the critical
  section in progress (a checkpoint or an atomic file write, `files.critical`) to finish,
  writes the statuses and exits. A second signal does the same in the learning phase too, unless
  it comes within `REPEAT_S` of the first: that is one request delivered twice (`timeout` signals
  its child and then the child's whole process group; a batch system may do the same), which
  would otherwise end the command before its checkpoint.
  From the Python API (`hard_exit=False`: a notebook must survive an interrupt) the signal is
  raised as `Interrupted` in the main thread instead, at the next bytecode.
- **Heartbeat.** A thread rewrites each running folder's status every `HEARTBEAT_S` seconds with
  host, pid, phase and time, so a run killed by SIGKILL (which no handler sees) is recognisable:
  `run_folder.describe_status` reports it as `stale (last heartbeat ...)`.
- **Lost peers.** In a job of several processes a lost process normally makes this one's next
  collective fail, and the command ends with a `failed: lost process ...` status. But an orbax
  checkpoint's barriers do not fail: they wait 300 s for the lost peer. So the heartbeat thread also
  asks the coordination service which processes it has lost (every `HEARTBEAT_S`, or every half
  `parallel.peer_timeout()` where that is sooner); one still lost a `peer_timeout()` later (the
  main thread has not failed by itself) ends the command the same way from here: statuses,
  one error line, exit status 1 (an unfinished checkpoint stays an orbax temporary folder, which a
  resume deletes).
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import sys
import threading
import time

from jcpl_jax import files
from jcpl_jax.running import run_folder


HEARTBEAT_S = 10.0
POLLED_PHASES = ("learning",)  # the driver handles a first signal itself, at a chunk boundary
REPEAT_S = 0.5  # a signal this soon after the one before is the same request delivered again


class Interrupted(Exception):
    """SIGINT/SIGTERM arrived; what could be saved was saved."""

    def __init__(self, signum: int, phase: str, step: int | None = None):
        self.signum, self.phase, self.step = signum, phase, step
        at = f"at {phase}" + (f", env step {step}" if step is not None else "")
        super().__init__(f"interrupted by {signal.Signals(signum).name} {at}")


class RunGuard:
    """Signals, phases, heartbeat and status of one command's run folders (see the module docstring).

    `resume`: the command that continues a folder, given the folder (shown in its status).
    Outside the main thread (a notebook's worker, a test thread) it tracks status and heartbeat
    but leaves the process's signal handlers alone.
    """

    def __init__(self, resume=lambda folder: f"python -m jcpl_jax.train --resume {folder}", hard_exit: bool = True,
                 prog: str = "jcpl_jax"):
        self.resume = resume
        self.hard_exit = hard_exit
        self.prog = prog  # the command's name in its error lines
        self._lost_since: float | None = None  # when the coordination service first reported a lost peer
        self.phase = "start"
        self.received: int | None = None
        self.signal_phase: str | None = None  # the phase the main thread was in when the signal came
        self._handled = 0  # signals this handler has seen (repeats within REPEAT_S counted once)
        self._handled_at = -float("inf")  # time.monotonic() of the last one counted
        self._folders: dict[str, str] = {}  # folder -> its state as this guard wrote it
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._old_handlers: dict = {}
        self._wakeup = None
        self._threads: list[threading.Thread] = []

    # ---- what the command tells the guard --------------------------------------------------------

    def set_phase(self, phase: str) -> None:
        self.phase = phase
        self._heartbeat()

    def track(self, folder: str) -> None:
        """From now on `folder`'s status is this command's: running, with a heartbeat."""
        with self._lock:
            self._folders[folder] = "running"
        self._write(folder, "running")

    def finish(self, folder: str, state: str = "finished", reason: str = "") -> None:
        """The folder's final status (finished, or failed with the reason); no more heartbeats."""
        with self._lock:
            self._folders[folder] = state
        self._write(folder, state, reason)

    @contextlib.contextmanager
    def polling(self, phase: str = "learning"):
        """A phase in which the driver checks `received` between chunks and stops there itself."""
        previous = self.phase
        self.set_phase(phase)
        yield self  # left as it was on an exception: the status names the phase that failed
        self.phase = previous

    # ---- entering and leaving ----------------------------------------------------------------------

    def __enter__(self) -> "RunGuard":
        if threading.current_thread() is threading.main_thread():
            read, write = os.pipe()
            os.set_blocking(write, False)
            self._wakeup = (read, write)
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old_handlers[sig] = signal.signal(sig, self._handle)
            self._old_wakeup = signal.set_wakeup_fd(write, warn_on_full_buffer=False)
            if self.hard_exit:
                self._start(self._watch)
        self._start(self._beat)
        _ACTIVE.append(self)
        return self

    def __exit__(self, *exc) -> None:
        _ACTIVE.remove(self)
        self._stop.set()
        if self._wakeup is not None:
            signal.set_wakeup_fd(self._old_wakeup)
            for sig, handler in self._old_handlers.items():
                signal.signal(sig, handler)
            os.write(self._wakeup[1], b"\0")  # wakes the watchdog to leave
        for t in self._threads:
            t.join(timeout=2)
        if self._wakeup is not None:
            for fd in self._wakeup:
                os.close(fd)

    # ---- internals ----------------------------------------------------------------------------------

    def _start(self, target) -> None:
        t = threading.Thread(target=target, daemon=True, name=f"jcpl-guard-{target.__name__}")
        t.start()
        self._threads.append(t)

    def _handle(self, signum, frame) -> None:
        """The Python-level handler (main thread, between bytecodes). With `hard_exit` the watchdog
        acts and this records the signal and, for one that stops the command, lets no new write
        start; without, a signal outside a polled phase (or a second one) is raised here as
        `Interrupted`."""
        if self.received is None:
            self.received = signum
            self.signal_phase = self.phase
        now = time.monotonic()
        if now - self._handled_at < REPEAT_S:
            return
        self._handled_at = now
        self._handled += 1  # not `received`, which the watchdog may set before this handler runs
        stopping = self.phase not in POLLED_PHASES or self._handled > 1
        if self.hard_exit and stopping:
            # no new write starts from here on (the one in progress ends): a main thread that ran on
            # before the watchdog woke could otherwise write the rest of the run and mark it finished
            files.stop_writes(wait=False)
        elif stopping:
            raise Interrupted(signum, self.phase)

    def _watch(self) -> None:
        """Wakes on every signal byte; acts at once unless the driver is polling (first signal)."""
        seen, seen_at = 0, -float("inf")
        while not self._stop.is_set():
            try:
                data = os.read(self._wakeup[0], 64)
            except OSError:
                return
            for b in data:
                now = time.monotonic()
                if b not in (signal.SIGINT, signal.SIGTERM) or now - seen_at < REPEAT_S:
                    continue
                seen, seen_at = seen + 1, now
                self.received = self.received or b
                phase = self.signal_phase or self.phase  # where the signal found the command
                if phase in POLLED_PHASES and seen == 1:
                    print(f"\n{signal.Signals(b).name} received: checkpointing at the end of this chunk "
                          f"(send it again to stop at once)", file=sys.stderr, flush=True)
                    continue
                self._stop_now(b, phase)

    def _stop_now(self, signum: int, phase: str) -> None:
        err = Interrupted(signum, phase)
        self._exit(str(err), f"\n{err}", 128 + signum)

    def _exit(self, reason: str, line: str, code: int, wait_for_writes: bool = True) -> None:
        """Ends the process from a guard thread: the critical section in progress finishes first
        (unless it never will) and no new one starts, every running folder is marked failed with
        `reason`, `line` goes to stderr."""
        files.stop_writes(wait=wait_for_writes)
        files.enable_final_writes()
        self._mark_failed(reason)
        print(line, file=sys.stderr, flush=True)
        os._exit(code)

    def mark_interrupted(self, err: Interrupted) -> None:
        """Every tracked folder that is still running: `failed: <err>; resume with: ...`."""
        self._mark_failed(str(err))

    def _mark_failed(self, reason: str) -> None:
        for folder, state in list(self._folders.items()):
            if state == "running":
                self.finish(folder, "failed", f"{reason}; resume with: {self.resume(folder)}")

    def _beat(self) -> None:
        while not self._stop.wait(self._interval()):
            self._heartbeat()
            if self.hard_exit:
                self._check_peers()

    @staticmethod
    def _interval() -> float:
        """Seconds between beats: `HEARTBEAT_S`, in a job at most half the peer timeout (a lost peer
        is then noticed within about twice its timeout)."""
        from jcpl_jax.running import parallel

        return min(HEARTBEAT_S, parallel.peer_timeout() / 2) if parallel.joined() else HEARTBEAT_S

    def _check_peers(self) -> None:
        """Ends the command if a peer of its job has been lost for `parallel.peer_timeout()` (see the
        module docstring); nothing outside a job of several processes or once it is being left."""
        from jcpl_jax.running import parallel

        lost = None if parallel.leaving() else parallel.lost_processes()
        if not lost:
            self._lost_since = None
            return
        now = time.monotonic()
        self._lost_since = self._lost_since or now
        if now - self._lost_since < parallel.peer_timeout():
            return
        reason = parallel.lost_message(lost, f"noticed at {self.phase}, where this process waited for it")
        # exit status 1 (cli.EXIT_FAILED), as when the main thread notices the loss itself; no wait
        # for the write in progress: it may be the checkpoint that waits for the lost peer
        self._exit(reason, f"{self.prog}: error: {reason}", 1, wait_for_writes=False)

    def _heartbeat(self) -> None:
        for folder, state in list(self._folders.items()):
            if state == "running":
                self._write(folder, "running")

    def _write(self, folder: str, state: str, reason: str = "") -> None:
        try:
            run_folder.set_status(folder, state, reason, heartbeat={
                "host": socket.gethostname(), "pid": os.getpid(), "phase": self.phase,
                "heartbeat": time.strftime("%Y-%m-%dT%H:%M:%S%z")})
        except OSError:
            pass  # a folder that cannot be written: the command reports the write error itself


_ACTIVE: list[RunGuard] = []


def active() -> RunGuard | None:
    """The innermost guard of this process, if a command is running inside one."""
    return _ACTIVE[-1] if _ACTIVE else None


def set_phase(phase: str) -> None:
    g = active()
    if g is not None:
        g.set_phase(phase)
