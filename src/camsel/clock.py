"""Stamp clocks (SPEC §11; docs/protocol.md §7): one clock read per stage, in ns.

A :class:`Clock` is a value a process owns and hands to what stamps: ``monotonic``
(``time.monotonic_ns``, one host) or ``wall`` (``time.time_ns``, across hosts). Every process of a
run uses the same clock name, so stamps taken in different processes compare.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

from camsel.errors import InputError

__all__ = ["STAGES", "CLOCKS", "Clock"]

#: Stage names of SPEC §11, in pipeline order.
STAGES = ("frame_pub", "frame_rx", "overlap_done", "table_pub", "tables_in", "row_pub", "rows_in",
          "tree_built", "tree_pub", "tree_rx")
_SOURCES: dict[str, Callable[[], int]] = {"monotonic": time.monotonic_ns, "wall": time.time_ns}
#: Clock names, as ``--clock`` takes them.
CLOCKS = tuple(_SOURCES)


class Clock:
    """A named stamp clock: ``now_ns()`` is one read in ns (the bare ``time`` function, no wrapper,
    so a stamp costs one C call).

    ``Clock("wall")``; an unknown name is an InputError (it comes from the command line).
    """

    __slots__ = ("name", "now_ns")

    def __init__(self, name: str = "monotonic") -> None:
        source = _SOURCES.get(name) if isinstance(name, str) else None
        if source is None:
            raise InputError(f"bad clock {name!r}: expected monotonic or wall")
        self.name: str = name
        self.now_ns: Callable[[], int] = source

    def stamp(self, msg: dict[str, Any], stage: str) -> int:
        """Write ``msg["stamps"][stage]`` with one clock read and return it (ns); ValueError for a
        stage outside :data:`STAGES`."""
        if stage not in STAGES:
            raise ValueError(f"unknown stage {stage!r}")
        t = self.now_ns()
        msg.setdefault("stamps", {})[stage] = t
        return t

    def __repr__(self) -> str:
        return f"Clock({self.name!r})"
