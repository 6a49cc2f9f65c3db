"""Start node processes as forks of one process that has already imported what they import.

A node started as a new interpreter (``python -m camnode.node ...``) spends about 0.3-0.4 s of
CPU importing numpy, zenoh and the node's modules before it does anything; a take of N cameras,
one per process, pays that N + 2 times at start-up, and again for every restart. A
:class:`Spawner` is one such interpreter that has done those imports once (``preload``), or,
while the caller runs one thread and the spawner's environment is the caller's, a fork of the
caller, which has made most of those imports already (`camsel launch` creates it before its
router starts zenoh's threads); each :meth:`Spawner.spawn` forks it, and the fork runs the
node module's entry point (``main()``, what its ``__main__`` block calls; a module not
preloaded runs as ``python -m`` would), with the same arguments, environment and working
directory.

What a spawned process is, to the caller, is what ``subprocess.Popen(argv, stdout=log,
stderr=STDOUT, stdin=DEVNULL, start_new_session=True)`` gives: its own session and process group,
the log file as stdout and stderr, and the caller as its parent. The spawner forks twice and the
caller is a child subreaper (Linux ``PR_SET_CHILD_SUBREAPER``), so the node is re-parented to the
caller as the intermediate process exits; the node waits for that before running, so that its
parent-death signal (:func:`camsel.process.die_with_parent`) is armed against the caller.
:class:`Forked` is the caller's handle: ``pid``, ``poll``, ``wait``, ``returncode`` as Popen's.

Linux only (:func:`available`); elsewhere callers start new interpreters.

The protocol on the socket pair between caller and spawner: a request is one JSON line
``{"argv": [module, arg, ...]}`` sent with the log file's descriptor (SCM_RIGHTS); the reply is
``{"pid": N}`` or ``{"error": "..."}``. The spawner exits when the caller closes its end.
"""

from __future__ import annotations

import contextlib
import ctypes
import gc
import importlib
import json
import os
import select
import signal
import socket
import subprocess
import sys
import time
from typing import IO, Any

from camsel.process import parent_death_signal, run_and_exit

_PR_SET_CHILD_SUBREAPER = 36
_MAX_REQUEST = 1 << 20


def available() -> bool:
    """Whether processes can be spawned by fork here (Linux: subreaper and pidfd)."""
    return sys.platform.startswith("linux") and hasattr(os, "pidfd_open")


class Forked:
    """A process spawned by a :class:`Spawner` and re-parented to this one: the part of
    ``subprocess.Popen`` that a supervisor uses."""

    def __init__(self, pid: int, args: list[str]) -> None:
        self.pid, self.args = pid, args
        self.returncode: int | None = None
        self._pidfd = os.pidfd_open(pid)

    def poll(self) -> int | None:
        if self.returncode is None:
            try:
                pid, status = os.waitpid(self.pid, os.WNOHANG)
            except ChildProcessError:  # reaped elsewhere: its status is lost
                pid, status = self.pid, 255 << 8
            if pid == self.pid:
                self.returncode = os.waitstatus_to_exitcode(status)
                os.close(self._pidfd)
        return self.returncode

    def kill(self) -> None:
        """SIGKILL it, unless it has exited."""
        if self.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(self.pid, signal.SIGKILL)

    def wait(self, timeout: float | None = None) -> int:
        """Its exit code (negative: killed by that signal); ``subprocess.TimeoutExpired`` if it
        has not exited within ``timeout`` seconds. Waits on the process's pidfd, no polling."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while self.poll() is None:
            left = None if deadline is None else deadline - time.monotonic()
            if left is not None and left <= 0:
                raise subprocess.TimeoutExpired(self.args, timeout or 0.0)
            select.select([self._pidfd], [], [], left)
        assert self.returncode is not None
        return self.returncode


class Spawner:
    """One preloaded interpreter that forks the processes this one asks for (module docstring):
    a fork of this process when that is what a new interpreter would be (:meth:`_fork`), else a
    new one.

    ``preload``: modules it imports before its first fork. ``env``: the environment of the spawner
    and so of every process it starts. ``log``: where the spawner's own messages go."""

    def __init__(self, preload: list[str], env: dict[str, str], log: IO[Any]) -> None:
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(_PR_SET_CHILD_SUBREAPER, 1, 0, 0, 0) != 0:
            raise OSError(ctypes.get_errno(), "prctl(PR_SET_CHILD_SUBREAPER) failed")
        self._sock, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_STREAM)
        with theirs:
            if single_threaded() and _same_environment(env):
                self.proc: subprocess.Popen | Forked = self._fork(theirs, preload, env, log)
            else:
                self.proc = subprocess.Popen(
                    [sys.executable, "-m", "camsel.spawner", str(theirs.fileno()),
                     ",".join(preload)], pass_fds=[theirs.fileno()], stdin=subprocess.DEVNULL,
                    stdout=log, stderr=subprocess.STDOUT, env=env)
        self._reader = self._sock.makefile("rb")

    def _fork(self, theirs: socket.socket, preload: list[str], env: dict[str, str],
              log: IO[Any]) -> Forked:
        """The spawner as a fork of this process, which has imported most of what the nodes
        import (numpy, zenoh, camsel): ~0.3 s of CPU less than a new interpreter's imports. Only
        while this process has one thread (:func:`single_threaded`): no zenoh runtime, no other
        thread whose locks the fork could inherit held. The fork starts as a new interpreter
        would: stdin /dev/null, stdout and stderr ``log``, ``env``, the default handlers of TERM
        and INT, and it ends with ``os._exit``, never running this process's exit handlers."""
        for stream in (sys.stdout, sys.stderr):  # nothing buffered here is written twice
            if stream is not None:  # (None: started without that stream)
                stream.flush()
        pid = os.fork()
        if pid == 0:
            code = 1
            try:
                self._sock.close()
                os.dup2(log.fileno(), 1)
                os.dup2(log.fileno(), 2)
                # Every other descriptor of this process (a new interpreter has none: Popen's
                # close_fds) now reads /dev/null: the files and pipes stay out of the nodes, and
                # the numbers stay taken, so that an object of this process that closes one
                # later does not close another file that got its number.
                devnull = os.open(os.devnull, os.O_RDONLY)
                for fd in {int(x) for x in os.listdir("/proc/self/fd")} - {1, 2, theirs.fileno()}:
                    with contextlib.suppress(OSError):
                        os.dup2(devnull, fd)
                signal.signal(signal.SIGTERM, signal.SIG_DFL)
                signal.signal(signal.SIGINT, signal.default_int_handler)
                os.environ.clear()
                os.environ.update(env)
                serve(theirs, preload)
                code = 0
            except SystemExit as exc:  # a module run as __main__ that exits: its code
                code = exc.code if isinstance(exc.code, int) else int(exc.code is not None)
                if not isinstance(exc.code, int | None):
                    print(exc.code, file=sys.stderr)
            except BaseException as exc:  # what a new interpreter would print, then exit
                import traceback

                traceback.print_exc()
                code = 130 if isinstance(exc, KeyboardInterrupt) else 1
            finally:
                for stream in (sys.stdout, sys.stderr):
                    with contextlib.suppress(Exception):
                        stream.flush()
                os._exit(code)
        return Forked(pid, [sys.executable, "-m", "camsel.spawner"])

    def spawn(self, argv: list[str], log: IO[Any]) -> Forked:
        """Run ``argv`` = ``[module, arg, ...]`` as ``python -m module arg ...`` would, its
        stdout and stderr on ``log``, in a new session."""
        line = (json.dumps({"argv": argv}) + "\n").encode()
        try:
            socket.send_fds(self._sock, [line], [log.fileno()])
            reply = self._reader.readline()
        except OSError as exc:
            raise OSError(f"the process spawner is gone ({exc}); see its log") from None
        if not reply:
            raise OSError(f"the process spawner exited ({self.proc.poll()}); see its log")
        answer = json.loads(reply)
        if "error" in answer:
            raise OSError(f"the process spawner could not start {argv[0]}: {answer['error']}")
        return Forked(int(answer["pid"]), [sys.executable, "-m", *argv])

    def close(self, timeout: float = 5.0) -> None:
        """Stop the spawner (it exits when its socket closes); the processes it started go on."""
        self._reader.close()
        self._sock.close()
        try:
            self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


def _fork_node(sock: socket.socket, argv: list[str], log_fd: int) -> list[str] | None:
    """In the spawner: fork a node for ``argv``; reply with its pid. Returns ``argv`` in the
    node itself (which then runs it), None in the spawner."""
    pid_r, pid_w = os.pipe()
    go_r, go_w = os.pipe()  # closed by the spawner once the node is re-parented
    middle = os.fork()
    if middle == 0:
        os.close(pid_r)
        os.close(go_w)
        node = os.fork()
        if node == 0:
            os.close(pid_w)
            os.setsid()
            devnull = os.open(os.devnull, os.O_RDONLY)
            os.dup2(devnull, 0)
            os.dup2(log_fd, 1)
            os.dup2(log_fd, 2)
            os.close(devnull)
            os.close(log_fd)
            sock.close()
            os.read(go_r, 1)  # EOF: the intermediate process has exited and been reaped
            os.close(go_r)
            return argv
        os.write(pid_w, str(node).encode())
        os._exit(0)
    os.close(pid_w)
    os.close(go_r)
    os.close(log_fd)
    os.waitpid(middle, 0)
    pid = int(os.read(pid_r, 32) or b"0")
    os.close(pid_r)
    os.close(go_w)
    sock.sendall((json.dumps({"pid": pid} if pid else {"error": "fork failed"}) + "\n").encode())
    return None


def _serve(sock: socket.socket) -> list[str] | None:
    """Answer spawn requests until the socket closes (None) or this process is a node (argv)."""
    buf = b""
    while True:
        data, fds, _flags, _addr = socket.recv_fds(sock, 65536, 4)
        if not data:
            return None
        buf += data
        while b"\n" in buf:
            line, buf = buf.split(b"\n", 1)
            try:
                argv = json.loads(line)["argv"]
                if not (fds and isinstance(argv, list) and argv
                        and all(isinstance(a, str) for a in argv)):
                    raise ValueError("a request is {\"argv\": [module, ...]} with a log descriptor")
            except (ValueError, KeyError, TypeError) as exc:
                for fd in fds:
                    os.close(fd)
                sock.sendall((json.dumps({"error": f"bad request: {exc}"}) + "\n").encode())
                continue
            for extra in fds[1:]:
                os.close(extra)
            if (node_argv := _fork_node(sock, argv, fds[0])) is not None:
                return node_argv
            fds = []
        if len(buf) > _MAX_REQUEST:
            return None


def _same_environment(env: dict[str, str]) -> bool:
    """Whether ``env`` is this process's environment but for camsel's own variables: what a new
    interpreter reads at start-up or at its first imports (PYTHONPATH, OPENBLAS_NUM_THREADS,
    ...) is then what this process read, and a fork of it is what that interpreter would be."""
    keys = (set(env) | set(os.environ)) - {k for k in env if k.startswith("CAMSEL_")}
    return all(env.get(k) == os.environ.get(k) for k in keys)


def single_threaded() -> bool:
    """Whether this process runs one thread only (Linux: /proc/self/task), so that a fork of it
    holds no lock another thread held (Python's, zenoh's runtime, OpenBLAS's pool)."""
    try:
        return len(os.listdir("/proc/self/task")) == 1
    except OSError:
        return False


def main(argv: list[str]) -> None:
    """``python -m camsel.spawner FD MODULES``: :func:`serve` the socket on descriptor FD with
    MODULES (comma-separated) preloaded."""
    serve(socket.socket(fileno=int(argv[0])),
          list(filter(None, argv[1].split(",") if len(argv) > 1 else [])))


def serve(sock: socket.socket, preload: list[str]) -> None:
    """The spawner: preload the modules ``preload``, then answer spawn requests on ``sock``; in
    a forked node, run the requested module: a preloaded one's ``main()`` (the node modules'
    entry point), any other as ``__main__``."""
    import runpy

    parent_death_signal()  # the spawner never outlives the process that started it
    for name in preload:
        importlib.import_module(name)
    # What was preloaded lives as long as any node: out of the collector's reach, a node's
    # collections neither walk it nor write to its pages (each write copied a page the fork
    # shared: a 6-camera, 12-frame lock-step take took 0.84x the CPU frozen).
    gc.freeze()
    node_argv = _serve(sock)
    if node_argv is None:
        return
    name, args = node_argv[0], node_argv[1:]
    module = sys.modules.get(name)
    if module is not None and callable(getattr(module, "main", None)):
        # A preloaded module (a node) runs its entry point, as its ``__main__`` block does:
        # running it again as ``__main__`` would make a second copy of it beside the preloaded one.
        sys.argv = [getattr(module, "__file__", None) or name, *args]
        run_and_exit(module.main)
    sys.argv = [name, *args]
    runpy.run_module(name, run_name="__main__", alter_sys=True)


if __name__ == "__main__":
    main(sys.argv[1:])
