"""Count what a secured Zenoh router's access control refused, by user, key and message (SPEC §10).

Zenoh's access control drops a refused message silently; the one trace it leaves is a log line of
target ``zenoh::net::routing::interceptor::access_control``, at TRACE level in zenoh 1.10::

    <zid> on Interface(lo)+Username(camnode-0)+Transport(Tcp)+<zid> is unauthorized to Put (ingress)
      on camsel/r/tree   (one line)
    Using cached result: <zid> is unauthorized to Put (ingress) on camsel/r/rows/3

zenoh-python sends its logs (``zenoh.init_log_from_env_or``) to this process's standard output,
file descriptor 1, not to Python's logging. While a :class:`Capture` is open, fd 1 is a pipe (of
1 MiB, so that a busy moment of this process never stalls the router's threads) that a thread
reads: refusals are counted, every other line (this process's own prints, a child's output, logs
a user asked for with RUST_LOG) goes on to the real standard output. At that level zenoh also logs
every message it lets through and, when a key is first declared, the permissions it caches for
it: both are skipped (the cache's lines are the ones that follow "caching permissions for" on the
same thread, for the same key). The cost is one formatted log line per message routed, in the
router's own threads; bench/security.py measures it with the rest of access control.

Captures are per process: two secured routers open in one process at once count each other's
refusals (launch runs one).
"""

from __future__ import annotations

import fcntl
import io
import json
import os
import re
import sys
import threading
from collections import Counter
from typing import Any

import zenoh

from camsel import wire
from camsel.geometry import listed

__all__ = ["ACL_TARGET", "Capture", "Denials", "parse_lines", "summary", "refused_key", "ask"]

ACL_TARGET = "zenoh::net::routing::interceptor::access_control"
PIPE_BYTES = 1 << 20
MAX_KEYS = 50  # distinct keys listed (a forger may make up any number); the rest are summed

_ANSI = re.compile(rb"\x1b\[[0-9;]*m")
_LINE = re.compile(rb"ThreadId\((\d+)\)\s+" + re.escape(ACL_TARGET.encode()) + rb"\S*\s+(.*)")
_CACHING = re.compile(rb"caching permissions for `([^`]*)`")
_DECISION = re.compile(rb"(?:Using cached result: )?([0-9a-f]+)(?: on (\S+))? is (un)?authorized "
                       rb"to (.+?) on (\S+)\s*$")
_USER = re.compile(rb"Username\(([^)]*)\)")
_TARGET = ACL_TARGET.encode()


class Denials:
    """Refusals counted: by user, by key, by message (``put (ingress)``, ...)."""

    def __init__(self) -> None:
        self.by_user: Counter[str] = Counter()
        self.by_key: Counter[str] = Counter()
        self.by_message: Counter[str] = Counter()
        self.total = 0
        self.counted = True  # False: this process has no standard output to read zenoh's log from
        self._lock = threading.Lock()

    def add(self, user: str, message: str, key: str) -> None:
        with self._lock:
            self.total += 1
            self.by_user[user] += 1
            self.by_message[message] += 1
            if key in self.by_key or len(self.by_key) < MAX_KEYS:
                self.by_key[key] += 1
            else:
                self.by_key["(other keys)"] += 1

    def as_dict(self) -> dict[str, Any]:
        """``{"total", "by_user", "by_key", "by_message"}``, each count the refused messages
        (a declaration counts as one), largest first."""
        with self._lock:
            return {"total": self.total,
                    **{name: dict(c.most_common()) for name, c in
                       (("by_user", self.by_user), ("by_key", self.by_key),
                        ("by_message", self.by_message))},
                    **({} if self.counted else {"counted": False})}


class _Parser:
    """Zenoh's access-control lines → refusals; the state of each zenoh thread's cache listing."""

    def __init__(self) -> None:
        self.users: dict[bytes, str] = {}  # zid -> username, from its first uncached decision
        self.caching: dict[bytes, bytes] = {}  # thread -> key whose permissions it is listing

    def feed(self, line: bytes, sinks: list[Denials]) -> bool:
        """Count ``line`` into ``sinks`` if it is a refusal; False if it is no access-control line."""
        if _TARGET not in line:
            return False
        if not self.caching and b"unauthorized" not in line and b"caching" not in line:
            return True  # a message let through: most lines, skipped without a regex
        m = _LINE.search(_ANSI.sub(b"", line))
        if m is None:
            return False
        thread, text = m.groups()
        c = _CACHING.search(text)
        if c is not None:
            self.caching[thread] = c[1]
            return True
        d = _DECISION.search(text)
        if d is None:
            self.caching.pop(thread, None)
            return True
        zid, subject, refused, message, key = d.groups()
        if subject is not None:
            u = _USER.search(subject)
            self.users.setdefault(zid, u[1].decode(errors="replace") if u else "(no username)")
        if self.caching.get(thread) == key and not text.startswith(b"Using cached"):
            return True  # a permission cached for the key, not a message
        self.caching.pop(thread, None)
        if refused:
            for s in sinks:
                s.add(self.users.get(zid, "(unknown session)"), message.decode().lower(),
                      key.decode(errors="replace"))
        return True


def parse_lines(lines: list[bytes]) -> Denials:
    """The refusals in zenoh log ``lines`` (for tests and for a saved log)."""
    d, p = Denials(), _Parser()
    for line in lines:
        p.feed(line, [d])
    return d


class _Redirect:
    """fd 1 into a pipe read by one thread while any :class:`Capture` is open (process-wide)."""

    lock = threading.Lock()
    sinks: list[Denials] = []
    saved: int | None = None
    reader: threading.Thread | None = None
    stdout: Any = None  # sys.stdout before the capture
    logging_on = False

    @classmethod
    def start_logging(cls) -> None:
        # Once per process (zenoh installs one global subscriber): a user's RUST_LOG is kept and
        # the access-control target added to it.
        if cls.logging_on:
            return
        cls.logging_on = True
        wanted = f"{ACL_TARGET}=trace"
        env = os.environ.get("RUST_LOG")
        if env:
            os.environ["RUST_LOG"] = f"{env},{wanted}"
            zenoh.try_init_log_from_env()
        else:
            zenoh.init_log_from_env_or(wanted)

    @classmethod
    def open(cls, sink: Denials) -> None:
        with cls.lock:
            cls.sinks.append(sink)
            if sys.__stdout__ is None:  # started without fd 1: any file may hold that number now
                sink.counted = False
                return
            cls.start_logging()
            if cls.saved is not None:
                return
            _flush()
            r, w = os.pipe()
            try:
                fcntl.fcntl(w, 1031, PIPE_BYTES)  # F_SETPIPE_SZ (Linux)
            except OSError:
                pass
            try:
                cls.saved = os.dup(1)
            except OSError:  # no standard output at all: zenoh's lines go nowhere, none counted
                os.close(r)
                os.close(w)
                sink.counted = False
                return
            os.dup2(w, 1)
            os.close(w)
            cls.stdout = sys.stdout
            if _on_fd1(sys.stdout):  # this process's prints: straight to the real stdout
                sys.stdout = io.TextIOWrapper(io.FileIO(os.dup(cls.saved), "w"),
                                              encoding=sys.stdout.encoding,
                                              errors=sys.stdout.errors, line_buffering=True)
            cls.reader = threading.Thread(target=cls._read, args=(r, cls.saved),
                                          name="camsel-acl-log", daemon=True)
            cls.reader.start()

    @classmethod
    def close(cls, sink: Denials) -> None:
        with cls.lock:
            if sink not in cls.sinks:
                return
            last = len(cls.sinks) == 1 and cls.saved is not None
            if last:
                # fd 1 back: the pipe's last writer is gone, so the reader drains it and ends
                # (every line written so far is counted before this returns).
                _flush()
                if sys.stdout is not cls.stdout and cls.stdout is not None:
                    sys.stdout.close()
                    sys.stdout = cls.stdout
                os.dup2(cls.saved, 1)
                assert cls.reader is not None
                cls.reader.join(10)
                os.close(cls.saved)
                cls.saved, cls.reader = None, None
            cls.sinks.remove(sink)

    @classmethod
    def _read(cls, fd: int, out: int) -> None:
        parser, rest = _Parser(), b""
        while True:
            try:
                chunk = os.read(fd, 1 << 16)
            except OSError:
                break
            if not chunk:
                break
            lines = (rest + chunk).split(b"\n")
            rest = lines.pop()
            other, sinks = [], list(cls.sinks)
            for line in lines:
                try:
                    if not parser.feed(line, sinks):
                        other.append(line)
                except Exception:  # noqa: BLE001 — never stop reading: the router would block
                    continue
            if other:
                _write_all(out, b"\n".join(other) + b"\n")
        if rest:
            _write_all(out, rest)
        os.close(fd)


def _flush() -> None:
    if sys.stdout is not None:  # None: started without a standard output
        sys.stdout.flush()


def _on_fd1(stream: Any) -> bool:
    try:
        return stream.fileno() == 1
    except (AttributeError, OSError, ValueError):  # pytest's capture, a StringIO, ...
        return False


def _write_all(fd: int, data: bytes) -> None:
    try:
        while data:
            data = data[os.write(fd, data):]
    except OSError:
        pass


class Capture:
    """``with Capture() as d:`` counts into ``d`` (a :class:`Denials`) what every secured router
    of this process refuses from the moment it is entered to the moment it is left; open it
    before the router starts."""

    def __init__(self) -> None:
        self.denials = Denials()
        self._open = False

    def __enter__(self) -> Denials:
        _Redirect.open(self.denials)
        self._open = True
        return self.denials

    def __exit__(self, *exc: object) -> None:
        if self._open:
            self._open = False
            _Redirect.close(self.denials)


def summary(d: dict[str, Any]) -> str:
    """One line for people from :meth:`Denials.as_dict`: the count, the top users and keys."""
    if d.get("counted") is False:
        return "the router's refusals were not counted (no standard output to read its log from)"
    if not d["total"]:
        return "no message refused by the router's access control"

    def top(counts: dict[str, int]) -> str:
        return listed([f"{k} {v}" for k, v in counts.items()], 3)
    return (f"{d['total']} message(s) refused by the router's access control (by user: "
            f"{top(d['by_user'])}; by key: {top(d['by_key'])})")


def refused_key(run: str) -> str:
    """``camsel/<run>/router/refused``: where `camsel router --auth-dir` answers its counts."""
    return f"{wire.PREFIX}/{wire.check_run(run)}/router/refused"


def ask(session: zenoh.Session, run: str, timeout_s: float = 2.0) -> dict[str, Any] | None:
    """The refusals so far of the `camsel router` that ``session`` is on (an operator's session
    of run ``run``), or None if no such router answers (a zenohd, an open router)."""
    try:
        for reply in session.get(refused_key(run), timeout=timeout_s):
            if reply.ok is not None:
                d = json.loads(reply.ok.payload.to_bytes())
                if isinstance(d, dict) and isinstance(d.get("total"), int):
                    return d
    except (zenoh.ZError, ValueError):
        return None
    return None
