"""The thin I/O shell every process shares: an event inbox, presence via liveliness, stop signals.

A node is a loop over incoming events (the dora-rs shape): Zenoh callbacks only stamp the arrival
time and enqueue ``(tag, key, payload, rx_ns)``; the node's own thread takes events off the
:class:`Inbox` and does the work. That keeps Zenoh's threads free and keeps asyncio off the
per-frame path (issue 3: bridging into asyncio cost ~1.5 ms a hop).
"""

from __future__ import annotations

import logging
import os
import queue
import resource
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterable
from typing import Any

import zenoh

from camsel import wire
from camsel.errors import InputError
from camsel.zconf import CONNECT_TIMEOUT_MS, client_config

log = logging.getLogger("camsel.runtime")

Event = tuple[str, str, bytes, int]  # (tag, key expression, payload bytes, receive stamp ns)


class Inbox:
    """A multi-producer queue of events fed by Zenoh callbacks."""

    def __init__(self) -> None:
        self._q: queue.SimpleQueue[Event] = queue.SimpleQueue()

    def handler(self, tag: str) -> zenoh.handlers.Callback:
        """A subscriber callback that enqueues ``(tag, key, payload, rx_ns)``.

        It runs directly on Zenoh's network thread (``indirect=False``): zenoh-python's default
        hands every sample to a Python thread of its own first, a hop that cost milliseconds a
        frame with 20 camera nodes on 2 cores. The callback only stamps and enqueues, so holding
        the network thread for it is cheap.
        """
        put = self._q.put
        now = wire.now_ns

        def on_sample(sample: zenoh.Sample) -> None:
            put((tag, str(sample.key_expr), sample.payload.to_bytes(), now()))

        return zenoh.handlers.Callback(on_sample, indirect=False)

    def post(self, tag: str, key: str = "", payload: bytes = b"") -> None:
        """Enqueue an event from the node itself (e.g. a presence change)."""
        self._q.put((tag, key, payload, wire.now_ns()))

    def get(self, timeout: float | None) -> Event | None:
        """The next event, or None after ``timeout`` seconds (None: wait forever)."""
        try:
            return self._q.get(timeout=timeout) if timeout is None or timeout > 0 \
                else self._q.get_nowait()
        except queue.Empty:
            return None


class Presence:
    """Which tokens under a key prefix are alive, kept current by a liveliness subscriber.

    ``on_change(key, alive)`` (optional) is called from Zenoh's thread on every change.
    """

    def __init__(self, session: zenoh.Session, wildcard: str,
                 on_change: Callable[[str, bool], None] | None = None) -> None:
        self._alive: set[str] = set()
        self._cond = threading.Condition()
        self._on_change = on_change
        self._sub = session.liveliness().declare_subscriber(wildcard, self._update, history=True)

    def _update(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        alive = sample.kind == zenoh.SampleKind.PUT
        with self._cond:
            (self._alive.add if alive else self._alive.discard)(key)
            self._cond.notify_all()
        if self._on_change is not None:
            self._on_change(key, alive)

    def alive(self) -> set[str]:
        with self._cond:
            return set(self._alive)

    def wait_for(self, keys: Iterable[str], timeout: float,
                 stop: threading.Event | None = None) -> set[str]:
        """Block until every key is alive, ``timeout`` passes or ``stop`` is set; return the missing."""
        want = set(keys)
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                missing = want - self._alive
                left = deadline - time.monotonic()
                if not missing or left <= 0 or (stop is not None and stop.is_set()):
                    return missing
                # Bounded wait so a stop request is noticed; progress is event-driven.
                self._cond.wait(min(left, 0.2))

    def undeclare(self) -> None:
        self._sub.undeclare()


def stop_on_signals(stop: threading.Event, inbox: Inbox | None = None) -> None:
    """SIGTERM / SIGINT set ``stop`` (and wake the node's loop) instead of killing mid-frame."""
    def handle(signum: int, _frame: Any) -> None:
        stop.set()
        if inbox is not None:
            inbox.post("signal")

    signal.signal(signal.SIGTERM, handle)
    signal.signal(signal.SIGINT, handle)


def parse_ids(text: str, n_cameras: int | None = None) -> list[int]:
    """Camera ids from ``"3"``, ``"0-24"`` or ``"0-9,20,30-31"`` (ascending, unique)."""
    ids: set[int] = set()
    try:
        for part in text.split(","):
            part = part.strip()
            if "-" in part:
                a, b = (int(x) for x in part.split("-", 1))
                if b < a:
                    raise ValueError
                ids.update(range(a, b + 1))
            else:
                ids.add(int(part))
    except ValueError:
        raise InputError(f"bad camera ids {text!r}: expected e.g. 3, 0-24 or 0-9,20") from None
    if not ids or min(ids) < 0:
        raise InputError(f"bad camera ids {text!r}: ids must be >= 0")
    if n_cameras is not None and max(ids) >= n_cameras:
        raise InputError(f"camera id {max(ids)} is not in the rig (ids 0..{n_cameras - 1})")
    return sorted(ids)


def publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    """A publisher for one per-frame key with the run's QoS.

    Congestion control BLOCK: Zenoh's default (DROP) silently discards messages when a transmit
    queue is full — with 50 cameras fanning tables out to 49 neighbours each, that lost tables,
    rows and trees and stalled lockstep runs. Blocking pushes back on the sender instead.
    Batching stays on (express=False): measured here with 20 cameras, express cost 35–40 % of the
    sustained lockstep rate and raised the end-to-end p50 (more syscalls and wake-ups per frame).
    """
    return session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)


def open_client(endpoints: list[str]) -> zenoh.Session:
    """A client session on the router(s) ``endpoints``, retried for ``CONNECT_TIMEOUT_MS``
    (on a multi-host start the router may come up after this node); a one-line InputError if
    none answers."""
    try:
        return zenoh.open(client_config(endpoints, timeout_ms=CONNECT_TIMEOUT_MS))
    except zenoh.ZError as exc:
        first = str(exc).splitlines()[0][:120] if str(exc) else type(exc).__name__
        raise InputError(f"cannot reach zenoh router {', '.join(endpoints)}: {first}") from None


def cpu_seconds() -> float:
    """User + system CPU seconds of this process so far."""
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def rss_mb() -> float:
    """Peak resident memory of this process, MiB."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def setup_logging(name: str, verbose: bool = False) -> logging.Logger:
    # Zenoh delivers samples on its own threads, which must take the GIL to enqueue them. With
    # CPython's default 5 ms switch interval a busy node thread delays every arrival by up to
    # 5 ms; 0.2 ms keeps hand-offs well under the 8.33 ms frame period.
    sys.setswitchinterval(float(os.environ.get("CAMSEL_SWITCH_INTERVAL", "0.0002")))
    logging.basicConfig(level=logging.DEBUG if verbose else logging.INFO,
                        format=f"%(asctime)s {name}[{os.getpid()}] %(levelname)s %(message)s")
    return logging.getLogger(name)
