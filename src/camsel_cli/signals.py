"""Waiting for SIGTERM / SIGINT without a lock in the signal handler.

A Python-level signal handler runs only when the main thread runs bytecode. The kernel may hand
a process's SIGTERM to any thread that does not block it, here one of Zenoh's runtime threads:
the interpreter's C handler then only sets a flag, and a main thread blocked without a timeout
(``Event.wait()``, ``select``) never wakes to run the Python handler. Python's wakeup fd is
written by the C handler itself, from whichever thread took the signal: waiting on it with
``select`` wakes the main thread every time. (A handler that sets an Event could also deadlock
on the Event's own lock, held by the main thread it interrupted.)
"""

from __future__ import annotations

import os
import select
import signal
from types import TracebackType
from typing import Any

STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT)


class StopSignals:
    """Context manager: while inside, SIGTERM and SIGINT are recorded instead of acted on.

    ``wait(timeout)`` returns True once one came (at once if one already has). On exit the
    previous handlers come back and the pipe is closed.
    """

    def __init__(self, signals: tuple[signal.Signals, ...] = STOP_SIGNALS) -> None:
        self.signals = signals
        self.signum = 0
        self._r, self._w = os.pipe()
        os.set_blocking(self._w, False)  # set_wakeup_fd's requirement: a full pipe drops bytes
        self._previous: dict[signal.Signals, Any] = {}
        self._previous_fd = -1

    def _handle(self, signum: int, _frame: Any) -> None:
        self.signum = self.signum or signum

    def __enter__(self) -> StopSignals:
        self._previous = {s: signal.signal(s, self._handle) for s in self.signals}
        self._previous_fd = signal.set_wakeup_fd(self._w, warn_on_full_buffer=False)
        return self

    def __exit__(self, *exc: type[BaseException] | BaseException | TracebackType | None) -> None:
        signal.set_wakeup_fd(self._previous_fd)
        for s, h in self._previous.items():
            signal.signal(s, h)
        os.close(self._r)
        os.close(self._w)

    @property
    def fired(self) -> bool:
        return self.signum != 0

    def wait(self, timeout: float | None = None) -> bool:
        """Block until a stop signal came or ``timeout`` seconds passed (None: no limit)."""
        if self.fired:
            return True
        ready, _, _ = select.select([self._r], [], [], timeout)
        if ready:  # the C handler writes each signal's number; the Python one may not have run yet
            came = [n for n in os.read(self._r, 512) if n in self.signals]
            self.signum = self.signum or (came[0] if came else 0)
        return self.fired
