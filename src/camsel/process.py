"""The process side of a camsel node (SPEC §10): its life with the launcher (die with it,
never outlive it), camera id lists, CPU, memory and logging, whether the process itself
stalled past its session's lease (:class:`StallWatch`) and whether its link to the router went
(:class:`RouterLink`)."""

from __future__ import annotations

import logging
import os
import resource
import signal
import sys
import threading
import time
import traceback
from collections.abc import Callable
from typing import NoReturn

from camsel import profiling
from camsel.errors import InputError
from camsel.zconf import LEASE_MS


class StallWatch:
    """Whether this process itself stalled (stopped, or starved of CPU) long enough for the
    router to drop its session: a thread that wakes every ``tick_s`` notes each wake-up that
    came ``threshold_s`` or more after the one before. When the process resumes, its session's
    tokens of every other node go and come back at once, before or just after that thread wakes:
    :meth:`recent` says so for both orders."""

    def __init__(self, threshold_s: float = 0.75 * LEASE_MS / 1e3, tick_s: float = 0.1,
                 after_s: float = 2.0) -> None:
        self.threshold_s, self.tick_s, self.after_s = threshold_s, tick_s, after_s
        self._beat = time.monotonic()
        self._stall_end = -1e9
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="camsel-stall", daemon=True)
            self._thread.start()

    def _run(self) -> None:
        while True:
            time.sleep(self.tick_s)
            now = time.monotonic()
            if now - self._beat >= self.threshold_s:
                self._stall_end = now
            self._beat = now

    def recent(self) -> bool:
        """A stall is going on (the thread has not woken for ``threshold_s``) or ended less
        than ``after_s`` ago."""
        now = time.monotonic()
        return self._thread is not None and (now - self._beat >= self.threshold_s
                                             or now - self._stall_end < self.after_s)


class RouterLink:
    """Whether this process's session lost its router (the router restarted, or the link was cut):
    fed by the session's transport events (:meth:`lost`, :meth:`back`). When the link goes, the
    router's end undeclares every other node's token first, and the transport's own event comes
    just after them: :meth:`lost` returns whether a presence change noted ``before_s`` earlier
    belongs to it. Once back, every token comes again: :meth:`recent` says so for ``after_s``."""

    def __init__(self, after_s: float = 2.0, before_s: float = 0.5) -> None:
        self.after_s, self.before_s = after_s, before_s
        self._down = False
        self._back_at = -1e9
        self.losses = 0

    def lost(self) -> None:
        self._down = True
        self.losses += 1

    def back(self) -> bool:
        """The link is up; True if it had been lost (not the first link's coming)."""
        if not self._down:
            return False
        self._down, self._back_at = False, time.monotonic()
        return True

    def recent(self) -> bool:
        """The link is down now, or came back less than ``after_s`` ago."""
        return self._down or time.monotonic() - self._back_at < self.after_s

    def covers(self, t: float) -> bool:
        """Whether a presence change at ``t`` (monotonic s) came just before the link's loss."""
        return self._down and time.monotonic() - t <= self.before_s


PARENT_ENV = "CAMSEL_PARENT_PID"  # set by `camsel launch` for its children
ORPHAN_GRACE_S = 3.0
_PR_SET_PDEATHSIG = 1


def orphaned() -> bool:
    """Whether this process was started by a launcher (``CAMSEL_PARENT_PID``) that is gone."""
    parent = os.environ.get(PARENT_ENV)
    return parent is not None and os.getppid() != int(parent)


def parent_death_signal() -> None:
    """Have the kernel send this process SIGTERM when its parent dies, even by SIGKILL (Linux
    ``PR_SET_PDEATHSIG``; elsewhere nothing)."""
    if sys.platform.startswith("linux"):
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)


def die_with_parent() -> None:
    """When started by `camsel launch`, get SIGTERM the moment the launcher dies
    (:func:`parent_death_signal`), so that no node outlives it; if it is already gone, stop now.
    No effect for a node started by hand or by deploy/run-host.sh."""
    if os.environ.get(PARENT_ENV) is None:
        return
    parent_death_signal()
    if orphaned():  # the launcher died before the line above: nobody will signal us
        os.kill(os.getpid(), signal.SIGTERM)


def parse_ids(text: str, n_cameras: int | None = None) -> list[int]:
    """Camera ids from ``"3"``, ``"0-24"`` or ``"0-9,20,30-31"`` (ascending, unique)."""
    ids: set[int] = set()
    try:
        for part in text.split(","):
            part = part.strip()
            if "-" in part:
                a, b = (int(x) for x in part.split("-", 1))
                if b < a:
                    raise ValueError
                ids.update(range(a, b + 1))
            else:
                ids.add(int(part))
    except ValueError:
        raise InputError(f"bad camera ids {text!r}: expected e.g. 3, 0-24 or 0-9,20") from None
    if not ids or min(ids) < 0:
        raise InputError(f"bad camera ids {text!r}: ids must be >= 0")
    if n_cameras is not None and max(ids) >= n_cameras:
        raise InputError(f"camera id {max(ids)} is not in the rig (ids 0..{n_cameras - 1})")
    return sorted(ids)


def cores() -> int:
    """CPU cores this process may run on (its affinity: a container's or taskset's share)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:
        return os.cpu_count() or 1


def cpu_seconds() -> float:
    """User + system CPU seconds of this process so far."""
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def rss_mb() -> float:
    """Peak resident memory of this process, MiB.

    Read from ``VmHWM`` in /proc/self/status where there is one: ``ru_maxrss`` survives fork and
    exec on Linux, so a node started by a large launcher would report the launcher's peak.
    """
    mb = profiling.proc_status_mb("VmHWM")
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0 if mb is None else mb


def setup_logging(name: str, verbose: bool = False) -> logging.Logger:
    logging.basicConfig(level=logging.DEBUG if verbose else logging.INFO,
                        format=f"%(asctime)s {name}[{os.getpid()}] %(levelname)s %(message)s")
    return logging.getLogger(name)


def exit_process(code: int) -> NoReturn:
    """End this node process with ``code`` once its session is closed: logging's handlers and
    stdout / stderr flushed, then ``os._exit``, without the interpreter's finalisation.

    Zenoh's threads outlive a closed session. One that enters Python while the interpreter
    finalises is made to exit there (``pthread_exit``), which unwinds through Zenoh's Rust frames,
    and glibc aborts the process ("FATAL: exception not rethrown", SIGABRT) after its work is
    done; one still inside Python when ``main`` returns keeps the interpreter's exit waiting.
    Files a node writes are closed by the node itself.
    """
    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        if stream is None:  # started without that descriptor (Python sets it to None)
            continue
        try:
            stream.flush()
        except (OSError, ValueError):  # closed, or its reader gone: nothing more can be said
            pass
    os._exit(code)


def run_and_exit(main: Callable[[], int | None]) -> NoReturn:
    """``main()`` as a node process's entry point, its result the exit code
    (:func:`exit_process`): ``SystemExit`` (argparse's errors) gives its code; any other
    exception its traceback on stderr, as the interpreter prints it, and exit 1."""
    try:
        code = main()
    except SystemExit as exc:
        code = exc.code
    except BaseException:  # noqa: BLE001 — what the interpreter would have printed and done
        if sys.stderr is not None:
            traceback.print_exc()
        code = 1
    if code is None:
        code = 0
    elif not isinstance(code, int):  # sys.exit("message"): printed, exit 1
        if sys.stderr is not None:
            print(code, file=sys.stderr)
        code = 1
    exit_process(code)
