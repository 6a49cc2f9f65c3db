"""Waiting for SIGTERM / SIGINT without a lock in the signal handler.

A Python signal handler runs in the main thread between two bytecodes, possibly while that thread
holds the very lock the handler needs: ``threading.Event.set()`` from a handler deadlocks when the
signal lands inside ``Event.wait()`` holding the Event's condition lock. The handler here only
writes a byte to a pipe; the waiter reads it with ``select``.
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
        os.set_blocking(self._w, False)
        self._previous: dict[signal.Signals, Any] = {}

    def _handle(self, signum: int, _frame: Any) -> None:
        self.signum = self.signum or signum
        try:
            os.write(self._w, b"\0")
        except BlockingIOError:  # a full pipe already holds a pending stop
            pass

    def __enter__(self) -> StopSignals:
        self._previous = {s: signal.signal(s, self._handle) for s in self.signals}
        return self

    def __exit__(self, *exc: type[BaseException] | BaseException | TracebackType | None) -> None:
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
        return bool(ready) or self.fired
