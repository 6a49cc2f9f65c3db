"""Drops (SPEC §10; docs/protocol.md §9): a bad payload is counted and logged, never raised.

:class:`DropCounter` counts dropped payloads by reason and logs the first few of each reason;
:func:`decode_or_drop` is the one receive call of a subscriber: size limit, key, decode and
validation, with any failure counted under ``<kind>/<reason>``.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from typing import Any

from camsel.codec import WireError, decode
from camsel.schema import max_payload, validate
from camsel.topology import PER_CAMERA_KINDS, PER_HOST_KINDS, parse_id

__all__ = ["COUNTER_PREFIX", "TIMING_REASONS", "DropCounter", "decode_validated", "decode_or_drop",
           "drops_by_cause", "report_drops"]

COUNTER_PREFIX = "drop:"  # a node report's counter of drops: ``drop:<kind>/<reason>``
# Reasons of a valid payload that came when its frame no longer (or not yet) wanted it: after a
# restart, a stall or a deadline, not a fault of its sender's. Every other reason is a payload
# refused as invalid (malformed, oversize, out of range, wrong sender or token).
TIMING_REASONS = frozenset({"late", "stale", "duplicate", "unexpected", "unknown-frame", "missing"})


class DropCounter:
    """Counts dropped payloads by reason; logs the first ``log_first`` of each reason (WARNING)."""

    def __init__(self, name: str = "camsel.wire", log_first: int = 3,
                 logger: logging.Logger | None = None) -> None:
        self.name = name
        self.log_first = log_first
        self.logger = logger or logging.getLogger(name)
        self._counts: dict[str, int] = {}

    def drop(self, reason: str, detail: str = "") -> None:
        """Count one drop under ``reason``; log it if it is among the first few of that reason."""
        n = self._counts.get(reason, 0) + 1
        self._counts[reason] = n
        if n <= self.log_first:
            more = " (further drops of this reason are only counted)" if n == self.log_first else ""
            self.logger.warning("%s: dropped payload [%s] %s%s", self.name, reason, detail, more)

    def count(self, reason: str) -> int:
        """Drops counted under ``reason``."""
        return self._counts.get(reason, 0)

    @property
    def total(self) -> int:
        """All drops."""
        return sum(self._counts.values())

    def as_dict(self) -> dict[str, int]:
        """Reason → count (a copy, sorted by reason)."""
        return dict(sorted(self._counts.items()))


def report_drops(counters: Mapping[str, int]) -> dict[str, int]:
    """The drops among a node report's ``counters``, by reason (:data:`COUNTER_PREFIX` off)."""
    n = len(COUNTER_PREFIX)
    return {k[n:]: v for k, v in counters.items() if k.startswith(COUNTER_PREFIX)}


def drops_by_cause(by_process: Mapping[str, Mapping[str, int]]) -> tuple[int, int]:
    """(timing, refused): the drops of results.json's ``drops.by_process`` (process → reason
    ``<kind>/<reason>`` → count) whose reason is in :data:`TIMING_REASONS`, and the others."""
    timing = refused = 0
    for reasons in by_process.values():
        for reason, n in reasons.items():
            if reason.rpartition("/")[2] in TIMING_REASONS:
                timing += int(n)
            else:
                refused += int(n)
    return timing, refused


def decode_validated(payload: bytes | bytearray | memoryview, kind: str,
                     **limits: Any) -> dict[str, Any]:
    """``validate(decode(payload), kind, **limits)``: decode and check, or WireError."""
    return validate(decode(payload), kind, **limits)


def decode_or_drop(payload: bytes | bytearray | memoryview, kind: str, drops: DropCounter,
                   key: Any = None, **limits: Any) -> dict[str, Any] | None:
    """Decode and validate, or count the drop under ``"<kind>/<reason>"`` and return None.

    A payload above :func:`camsel.schema.max_payload` is dropped unread (``oversize``). With a
    per-host or per-camera ``key`` given, its id must parse (``key``) and match the payload's
    ``cam`` (``range``). ``limits``: those of :func:`camsel.schema.validate`.
    """
    try:
        limit = max_payload(kind, limits.get("n_cameras"))
        if len(payload) > limit:
            raise WireError(f"payload of {len(payload)} bytes exceeds the {kind} limit {limit}",
                            "oversize")
        if key is not None and (kind in PER_CAMERA_KINDS or kind in PER_HOST_KINDS):
            limits["cam"] = parse_id(key, kind)
        return decode_validated(payload, kind, **limits)
    except WireError as exc:
        drops.drop(f"{kind}/{exc.reason}", f"{str(key)[:80] if key is not None else ''}: {exc}")
        return None
