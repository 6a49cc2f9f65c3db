"""Progress bars for the long commands: tqdm on standard error, only on a terminal.

The packages below this layer (sim, camnode, coordinator, camsel) never import tqdm: their
loops take a callback, and the commands here turn the callback into a bar. A bar shows done /
total, the rate and the ETA; it is off with ``--json``, ``--no-progress``, or when standard error
is not a terminal (a pipe or a log file would only collect carriage returns).
"""

from __future__ import annotations

import argparse
import os
import sys
import threading
from typing import Any

from camsel import wire


def enabled(args: argparse.Namespace) -> bool:
    """Whether a command run with ``args`` shows progress bars."""
    return (not getattr(args, "json", False) and not getattr(args, "no_progress", False)
            and sys.stderr.isatty())


class _NoBar:
    """What :func:`progress` returns when progress is off: every call does nothing."""

    n = 0

    def update(self, n: int = 1) -> None:
        pass

    def close(self) -> None:
        pass

    def __enter__(self) -> _NoBar:
        return self

    def __exit__(self, *exc: object) -> None:
        pass


def progress(total: int, desc: str, on: bool, unit: str = "frame") -> Any:
    """A tqdm bar of ``total`` ``unit``s on stderr if ``on``, else a bar that does nothing.

    Both have ``update(n=1)``, ``close()`` and work as context managers.
    """
    if not on:
        return _NoBar()
    from tqdm import tqdm

    try:
        cols = os.get_terminal_size(sys.stderr.fileno()).columns
    except (OSError, ValueError):
        cols = 0
    # A terminal that reports no size (0 × 0: e.g. under `script`) would get no bar at all.
    width: dict[str, Any] = {"dynamic_ncols": True} if cols > 0 else {"ncols": 80, "nrows": 24}
    return tqdm(total=total, desc=desc, unit=unit, file=sys.stderr, smoothing=0.1, leave=True,
                **width)


class TakeProgress:
    """The frames of a distributed take as the sim plays it: a subscriber on the run's ``frame``
    key (the sim puts one small message per frame sent, at most 4 KiB) drives the bar to the
    highest frame id seen + 1, so a frame the sim skipped still moves the take on. It costs the
    router one more delivery per frame, and is not declared when the bar is off.
    """

    def __init__(self, session: Any, run: str, total: int, on: bool, desc: str = "take") -> None:
        self.bar = progress(total, desc, on)
        self._lock = threading.Lock()
        self._played, self._total = 0, total
        self._sub = None
        if on and session is not None:
            self._sub = session.declare_subscriber(wire.frame_key(run), self._on_sample)

    def _on_sample(self, sample: Any) -> None:
        try:
            msg = wire.decode(sample.payload)
            t = msg["frame"]
            if msg.get("kind") != "frame" or type(t) is not int or not 0 <= t < self._total:
                return
        except (wire.WireError, KeyError):
            return  # not a frame message: it only moves nothing
        with self._lock:
            if t + 1 > self._played:
                self.bar.update(t + 1 - self._played)
                self._played = t + 1

    def close(self) -> None:
        if self._sub is not None:
            self._sub.undeclare()
            self._sub = None
        with self._lock:
            self.bar.close()

    def __enter__(self) -> TakeProgress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
