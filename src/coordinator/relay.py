"""The table relay of ``--exchange forward`` (SPEC §10 step 3): per frame, gather the camnode
processes' tables and release to each process one bundle with the tables its cameras need.

Pure bookkeeping, no I/O: the coordinator's shell feeds it decoded tables and sends what it
returns. A process's bundle goes out as soon as every ready process it needs has sent its tables,
or at the frame's relay deadline with what is there (:meth:`TableRelay.expire`); each process gets
at most one bundle per frame, so a camnode treats a bundle as final.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

Bundle = tuple[int, list[int], list[Any]]  # (destination host, camera ids ascending, their entries)


@dataclass
class _Frame:
    got: dict[int, Mapping[int, Any]] = field(default_factory=dict)  # source host → cam → entry
    sent: set[int] = field(default_factory=set)  # destinations already served


SHARED = -1  # destination id of the shared bundle (wire.ALL_HOSTS)


def dense_hosts(hosts: Mapping[int, tuple[Iterable[int], Iterable[int]]]) -> set[int]:
    """The hosts whose cameras need the table of every camera the other hosts host: in a dense
    rig, all of them. One shared bundle serves them all."""
    everyone = {int(c) for cams, _ in hosts.values() for c in cams}
    out = set()
    for h, (cams, needs) in hosts.items():
        others = everyone - {int(c) for c in cams}
        if others and others <= {int(k) for k in needs}:
            out.add(h)
    return out


class TableRelay:
    """``hosts``: host id → (cameras it hosts, cameras whose tables it needs).

    With ``shared``, the hosts of :func:`dense_hosts` get one bundle between them (destination
    :data:`SHARED`, every camera's table), released when every alive host's tables are in: one
    message for the router to fan out instead of one each.
    """

    def __init__(self, hosts: Mapping[int, tuple[Iterable[int], Iterable[int]]],
                 shared: bool = False) -> None:
        owner = {int(c): h for h, (cams, _) in hosts.items() for c in cams}
        self.dense = dense_hosts(hosts) if shared else set()
        # A need nobody hosts is dropped: that camera is absent and no table of it will come.
        self.needs: dict[int, list[int]] = {}
        self.sources: dict[int, frozenset[int]] = {}
        for h, (_, needs) in hosts.items():
            mine = sorted({int(k) for k in needs if int(k) in owner and owner[int(k)] != h})
            if mine and h not in self.dense:
                self.needs[h] = mine
                self.sources[h] = frozenset(owner[k] for k in mine)
        if self.dense:
            self.needs[SHARED] = sorted(owner)
            self.sources[SHARED] = frozenset(hosts)
        self.readers: dict[int, list[int]] = {}  # source → destinations that need it
        for d, srcs in sorted(self.sources.items()):
            for s in srcs:
                self.readers.setdefault(s, []).append(d)
        self.frames: dict[int, _Frame] = {}
        self.done: set[int] = set()  # frames every destination got its bundle of

    def pending(self, t: int) -> bool:
        """Whether some destination still waits for its bundle of frame ``t``."""
        return bool(self.sources) and t not in self.done

    def _bundle(self, t: int, f: _Frame, d: int) -> Bundle:
        f.sent.add(d)
        cams, entries = [], []
        for k in self.needs[d]:
            for src in f.got.values():
                if k in src:
                    cams.append(k)
                    entries.append(src[k])
                    break
        if len(f.sent) == len(self.sources):
            self.done.add(t)
            self.frames.pop(t, None)
        return d, cams, entries

    def _ready(self, f: _Frame, d: int, alive: set[int]) -> bool:
        return d not in f.sent and all(s in f.got or s not in alive for s in self.sources[d])

    def add(self, t: int, source: int, tables: Mapping[int, Any], alive: set[int]) -> list[Bundle]:
        """Take host ``source``'s tables of frame ``t`` (camera → entry); the bundles now
        complete. ``alive``: the hosts still ready (a host that left is not waited for)."""
        if t in self.done:
            return []
        f = self.frames.get(t)
        first = f is None
        if first:
            f = self.frames[t] = _Frame()
        elif source in f.got:
            return []
        f.got[source] = tables
        # On a frame's first table every destination is looked at (one whose sources all left
        # is complete now); later only the readers of the arriving source can become complete.
        dests = sorted(self.sources) if first else self.readers.get(source, ())
        return [self._bundle(t, f, d) for d in dests if self._ready(f, d, alive)]

    def recheck(self, t: int, alive: set[int]) -> list[Bundle]:
        """Bundles of frame ``t`` complete now that ``alive`` shrank."""
        f = self.frames.get(t)
        if f is None:
            return []
        return [self._bundle(t, f, d) for d in sorted(self.sources) if self._ready(f, d, alive)]

    def expire(self, t: int) -> list[Bundle]:
        """Frame ``t``'s relay deadline: every destination not yet served gets what is there."""
        if t in self.done or not self.sources:
            return []
        f = self.frames.setdefault(t, _Frame())
        return [self._bundle(t, f, d) for d in sorted(self.sources) if d not in f.sent]

    def forget_before(self, t: int) -> None:
        """Drop the state of frames before ``t`` (the caller refuses late tables for them)."""
        for old in [x for x in self.frames if x < t]:
            del self.frames[old]
        self.done = {x for x in self.done if x >= t}
