"""Process helpers shared by the tests that start real processes."""

from __future__ import annotations

import os
import queue
import signal
import subprocess
import threading
import time
from pathlib import Path

import pytest


def wait_until(cond, timeout: float, what: str):
    """Poll ``cond()`` until it returns something true (returned) or ``timeout`` s pass (the test
    fails: ``what`` not within the timeout): a wait for a state, with a deadline."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        got = cond()
        if got:
            return got
        time.sleep(0.1)
    pytest.fail(f"{what} not within {timeout} s")


def alive(pid: int) -> bool:
    """Whether ``pid`` runs (a zombie, exited but not yet reaped, counts as gone)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(") ", 1)[1][0] != "Z"
    except OSError:
        return False


def first_line(proc: subprocess.Popen, timeout: float) -> str:
    """The first stdout line of ``proc``, waited for at most ``timeout`` s ('' if it exited)."""
    q: queue.Queue[str] = queue.Queue()
    threading.Thread(target=lambda: q.put(proc.stdout.readline()), daemon=True).start()
    try:
        return q.get(timeout=timeout).strip()
    except queue.Empty:
        pytest.fail(f"no line from {proc.args} within {timeout} s")


def group_alive(pgid: int) -> bool:
    """True if a live (non-zombie) process is in process group ``pgid``."""
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(") ", 1)[1].split()
        except (OSError, IndexError):
            continue
        if int(fields[2]) == pgid and fields[0] != "Z":
            return True
    return False


class Procs:
    """Processes of one test, each its own process group; ``stop_all`` ends every one."""

    def __init__(self) -> None:
        self.procs: list[subprocess.Popen] = []
        self.extra_groups: set[int] = set()  # groups started by run-host.sh (read from its pids)
        self.files: list = []

    def start(self, argv: list[str], log: Path | None = None, pipe: bool = False,
              cwd: Path | None = None, default_signals: bool = False) -> subprocess.Popen:
        out = subprocess.PIPE if pipe else subprocess.DEVNULL
        err = subprocess.DEVNULL
        if log is not None:
            f = open(log, "w")  # noqa: SIM115 — closed in stop_all
            self.files.append(f)
            err = f
            if not pipe:
                out = f
        # default_signals: a shell script traps SIGINT as a user's terminal delivers it, even when
        # the test runner was itself started in the background (which ignores SIGINT and SIGQUIT,
        # dispositions every child inherits, and a signal ignored at a shell's start cannot be
        # trapped)
        reset = (lambda: [signal.signal(s, signal.SIG_DFL)
                          for s in (signal.SIGINT, signal.SIGQUIT, signal.SIGHUP)]) \
            if default_signals else None
        proc = subprocess.Popen(argv, stdout=out, stderr=err, stdin=subprocess.DEVNULL, text=True,
                                start_new_session=True, cwd=cwd, preexec_fn=reset)
        self.procs.append(proc)
        return proc

    def groups(self) -> set[int]:
        return {p.pid for p in self.procs} | self.extra_groups

    def stop_all(self, grace_s: float = 10.0) -> list[int]:
        """TERM, then KILL, every group; the groups still alive after that (none, normally)."""
        for sig in (signal.SIGTERM, signal.SIGKILL):
            for pgid in self.groups():
                try:
                    os.killpg(pgid, sig)
                except (ProcessLookupError, PermissionError):
                    pass
            deadline = time.monotonic() + grace_s
            for p in self.procs:
                try:
                    p.wait(timeout=max(0.1, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    pass
            while time.monotonic() < deadline and any(group_alive(g) for g in self.extra_groups):
                time.sleep(0.05)  # bounded: orphans of a killed run-host.sh are reaped by init
            if not any(group_alive(g) for g in self.groups()):
                break
        for f in self.files:
            f.close()
        return sorted(g for g in self.groups() if group_alive(g))


def write_spec(path: Path, rig: Path | str, run: str = "run0", params: dict | None = None,
               **settings: object) -> Path:
    """A run spec file (camsel.runspec, what `camsel launch` writes as DIR/run.json) for nodes
    started by hand: ``rig`` and ``run``, RunParams fields in ``params``, any other RunSpec field
    by name (``outputs`` as a dict of Outputs fields). Not checked: a test may write a bad one."""
    from camsel.runspec import Outputs, RunParams, RunSpec

    outputs = Outputs(**settings.pop("outputs", {}))
    spec = RunSpec(run=run, rig=str(rig), params=RunParams(**(params or {})), outputs=outputs,
                   **settings)
    return spec.save(path)
