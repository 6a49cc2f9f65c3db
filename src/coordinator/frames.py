"""The coordinator's per-frame record: its report's columns and one frame's rows (SPEC §10, §11)."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import numpy as np

from camsel.runspec import DEADLINE_FRACTION

# Per-frame stamps the coordinator reports (SPEC §11), then its compute split (ns) and the CPU
# time of its thread for the frame's rows/tree (build_cpu_ns) and relaying (relay_cpu_ns).
COORD_STAGES = ("frame_rx", "rows_in", "tree_built", "tree_pub", "assemble_ns", "tree_ns",
                "encode_ns", "build_cpu_ns", "relay_cpu_ns", "bundle_pub")
_TREE_PUB, _RELAY_CPU, _BUNDLE_PUB = (COORD_STAGES.index(s)
                                      for s in ("tree_pub", "relay_cpu_ns", "bundle_pub"))
AHEAD = 64  # a row this many frames past the newest known frame is treated as bogus
KEEP_BUILT = 256  # frames remembered as built, to refuse their late rows


@dataclass
class FrameRows:
    """What the coordinator has of one frame until its tree is built."""

    rows: np.ndarray
    reported: np.ndarray
    due: int
    budget: int
    deadline: int
    awaiting: set[int] = field(default_factory=set)  # ready cameras whose row is not in yet
    expected: frozenset[int] = frozenset()  # the cameras ready when the frame was first seen
    partial_rows: list[int] = field(default_factory=list)  # rows made without some table
    without: list[tuple[list[int], list[int]]] = field(default_factory=list)  # (cams, tables lacked)
    rec: dict[str, int] = field(default_factory=dict)
    tables: dict[int, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)  # --memory

    def flag_lacking_present_tables(self) -> None:
        """Rows made without the table of a camera that has rows in this frame (down or
        restarting when they were made, back within the frame) are not the rows of the whole
        frame: their senders join the partial rows, so the tree is partial, not kept."""
        for cams, lacked in self.without:
            if self.reported[lacked].any():
                self.partial_rows.extend(c for c in cams if c not in self.partial_rows)


def row_deadline(due: int, budget: int, deadline_ns: int | None) -> int:
    """When a frame's rows are no longer awaited (ns): its due time plus ``deadline_ns``
    (the run spec's ``deadline_ms``), by default :data:`DEADLINE_FRACTION` × its budget."""
    return due + (deadline_ns if deadline_ns is not None else int(DEADLINE_FRACTION * budget))


def run_due(deadlines: Mapping[int, int], now: int, act: Callable[[int], None]) -> int | None:
    """Call ``act(t)`` for every frame t, in frame order, whose deadline (``deadlines``: frame →
    ns) is at or before ``now``; return the earliest deadline still ahead (None: none)."""
    nxt = None
    for t in sorted(deadlines):
        if deadlines[t] <= now:
            act(t)
        elif nxt is None or deadlines[t] < nxt:
            nxt = deadlines[t]
    return nxt
