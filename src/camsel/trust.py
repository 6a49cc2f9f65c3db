"""What an open take (no access control on the router) still refuses (SPEC §10;
docs/protocol.md §9): frame ids the sim cannot have sent, and messages of a kind only one
role sends that come from another session.

* :class:`FrameGate` — a frame id is the sim's only if it is below the take's frame count and no
  further past the newest one seen than the frames the sim can have sent since (the rate times
  the time passed since the newest frame was *due*, plus :data:`AHEAD_SLACK`). The sim sends
  frame t at or after its due time, frame t ≥ 1 of real time at least (t − s) periods after
  frame s was due (skipped frames in between or not), and one frame a tree in lock-step, so a
  real take never passes the bound however late the newest frame was delivered; a forged id far
  ahead is refused instead of becoming the newest frame, which would make every real frame after
  it look stale.
* :class:`Senders` — the Zenoh session (its id, ``zid``) of a tracked node: learnt from the
  replier of a valid answer on the node's ``stats/<role>/<id>`` queryable each time its ready
  (or alive) token comes up (asked again, while the token stays up, until it answers),
  forgotten when it goes. A subscription ``from_role`` takes only
  samples whose ``source_info`` names that session (:class:`camsel.runtime.Publisher` puts it
  on every message); a sample that comes while the session is being learnt is held until it is
  known. Without access control a sender states its own ``source_info``: this stops a client
  that sends on another node's key from its own session, and a forger that copies the session
  id is seen as a second replier (the tracked session is then unknown, every sample dropped and
  counted); only ``--secure``'s access rules stop a sender for good.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Any

import zenoh

from camsel import wire
from camsel.drops import DropCounter

log = logging.getLogger("camsel.trust")

#: Frames past the newest one (beyond what the rate allows) that still pass :class:`FrameGate`:
#: below the camnodes' 16 frames of state, so an id let through never prunes a real frame.
AHEAD_SLACK = 8
#: Gets of a tracked node's report in the first round each time its token comes up; a node that
#: answers none of them is then asked again, every RETRY_MAX_S at the most, while its token stays up.
LEARN_TRIES = 3
RETRY_MAX_S = 2.0
#: Samples of a role held while its session is being learnt (its first messages can come before
#: the answer that names its session: a restarted coordinator's first bundle did); more are refused.
HOLD_MAX = 64


class FrameGate:
    """Admits the frame ids the sim can have sent (module docstring).

    ``frames``: the take's frame count (None: no bound); ``rate_hz``: its rate (None: frames
    may come at any pace, the bound is ``slack`` past the newest); ``slack`` None: no bound past
    the newest (the default gate admits every id). ``rx_ns`` are the receiving node's readings of
    the run's stamp clock, ``due_ns`` the frame's due time on the same clock: the bound counts
    from when the newest frame was due (never later than it was received), not from its
    delivery, which a loaded machine or a busy link delays by many periods.
    """

    def __init__(self, frames: int | None = None, rate_hz: float | None = None,
                 slack: int | None = None) -> None:
        self.frames, self.rate, self.slack = frames, rate_hz, slack
        self.newest = -1
        self._rx_newest = 0

    def limit(self, rx_ns: int) -> int | None:
        """The highest frame id admitted at ``rx_ns`` (None: any below the frame count)."""
        top = None if self.frames is None else self.frames - 1
        if self.newest < 0 or self.slack is None:
            return top
        ahead = self.newest + self.slack
        if self.rate is not None:
            ahead += int(max(0, rx_ns - self._rx_newest) * self.rate / 1e9)
        return ahead if top is None else min(ahead, top)

    def admit(self, t: int, rx_ns: int, due_ns: int | None = None) -> bool:
        """Whether frame ``t``, received at ``rx_ns`` (due at ``due_ns``), can be the sim's; an
        admitted id past the newest becomes the newest."""
        lim = self.limit(rx_ns)
        if lim is not None and t > lim:
            return False
        if t > self.newest:
            self.newest = t
            self._rx_newest = rx_ns if due_ns is None else min(rx_ns, due_ns)
        return True


class Senders:
    """The tracked session of each role's node (module docstring), for ``Node.subscribe``."""

    def __init__(self, run: str, drops: DropCounter, lock: threading.RLock) -> None:
        self.run, self.drops, self.lock = run, drops, lock
        self._zid: dict[str, str | None] = {}
        self._gen: dict[str, int] = {}  # token changes seen, per role: a learning round's own
        self._tracked: set[str] = set()
        self._learnt = threading.Condition()
        self._tries: dict[str, int] = {}  # learning rounds finished, per role
        self._hold_lock = threading.Lock()
        self._learning: set[str] = set()  # roles whose session a get is learning now
        self._held: dict[str, list[tuple[str | None, bytes, Callable[[bytes], None],
                                         Callable[[], None]]]] = {}

    def tracked(self, role: str) -> bool:
        return role in self._tracked

    def track(self, role: str, presence: Callable[..., Any], session: Callable[[], Any],
              token: str = "ready") -> None:
        """Track ``role``'s node 0 (``presence(kind, wildcard, on_change)`` watches its
        ``token``, ``ready`` or ``alive``; ``session()`` the session to ask on). A node whose
        own start-up must end before that node's does (a camnode: the coordinator is ready only
        after the cameras) tracks ``alive``, which comes after the stats queryable."""
        self._tracked.add(role)
        self._zid[role] = None
        want = (wire.alive_key if token == "alive" else wire.ready_key)(self.run, role, 0)

        def on_change(key: str, up: bool) -> None:
            if key != want:
                return
            with self.lock:
                self._zid[role] = None
                gen = self._gen[role] = self._gen.get(role, 0) + 1
            if up:  # asked from a thread of its own: a get must not wait on Zenoh's thread
                with self._hold_lock:
                    self._learning.add(role)
                threading.Thread(target=self._learn, args=(role, session(), gen), daemon=True,
                                 name=f"camsel-sender-{role}").start()

        wildcard = (wire.alive_wildcard if token == "alive" else wire.ready_wildcard)(self.run, role)
        presence(token, wildcard, on_change)

    def _learn(self, role: str, session: zenoh.Session | None, gen: int) -> None:
        try:
            self._learn_zid(role, session, gen)
        finally:
            with self._hold_lock:
                self._learning.discard(role)
                held = self._held.pop(role, [])
            want = self._zid.get(role)
            for zid, payload, deliver, refuse in held:
                if want is not None and zid == want:
                    deliver(payload)
                else:
                    refuse()

    def _learn_zid(self, role: str, session: zenoh.Session | None, gen: int) -> None:
        """A learning round (:data:`LEARN_TRIES` gets), then, if nobody answered, more gets less
        and less often while the token that started it is the last change seen (``gen``)."""
        if session is None:
            return
        key = wire.stats_key(self.run, role, 0)
        zids: set[str] = set()
        try:
            # Asked again if nobody answered (a get made while routes settle can come back empty).
            for attempt in range(LEARN_TRIES):
                zids = self._answering(session, key, role)
                if zids or attempt == LEARN_TRIES - 1:
                    break
                time.sleep(0.2 * (attempt + 1))
            self._found(role, zids, gen)
            with self._learnt:
                self._tries[role] = self._tries.get(role, 0) + 1
                self._learnt.notify_all()
            # Still nobody (200 processes starting on 2 cores left gets unanswered for tens of
            # seconds): a session not learnt refuses every message of the role, so it is asked
            # until it answers; what comes meanwhile is held (:meth:`hold`).
            delay = 0.5
            while not zids and self._gen.get(role) == gen:
                time.sleep(delay)
                delay = min(2 * delay, RETRY_MAX_S)
                if self._gen.get(role) != gen:
                    return
                zids = self._answering(session, key, role)
                if zids:
                    self._found(role, zids, gen)
        except zenoh.ZError as exc:  # the session closed under the get: nothing to learn
            log.info("%s: no session learnt (%s)", key, exc)

    def _found(self, role: str, zids: set[str], gen: int) -> None:
        """The sessions that answered as ``role`` 0: one is tracked; none or several, none is."""
        with self.lock:
            if self._gen.get(role) != gen:  # its token changed meanwhile: a newer round decides
                return
            self._zid[role] = next(iter(zids)) if len(zids) == 1 else None
            if len(zids) > 1:
                self.drops.drop(f"stats/{role}_sessions", f"{len(zids)} sessions answer as "
                                f"{role} 0: its messages are refused until one is left")
        log.info("%s 0 is session %s", role, self._zid[role] or f"unknown ({len(zids)} answered)")

    def _answering(self, session: zenoh.Session, key: str, role: str) -> set[str]:
        """The session ids of every valid reply of ``role`` on ``key``."""
        zids: set[str] = set()
        for reply in session.get(key, timeout=5.0, consolidation=zenoh.ConsolidationMode.NONE):
            if reply.ok is None or reply.replier_id is None:
                continue
            with self.lock:
                msg = wire.decode_or_drop(reply.ok.payload.to_bytes(), "stats", self.drops,
                                          run=self.run, key=str(reply.ok.key_expr))
            if msg is not None and msg.get("role") == role:
                zids.add(str(reply.replier_id.zid))
        return zids

    def wait_learnt(self, role: str, rounds: int, timeout: float) -> bool:
        """Block until ``rounds`` learning rounds of ``role`` have finished (or ``timeout``)."""
        with self._learnt:
            return self._learnt.wait_for(lambda: self._tries.get(role, 0) >= rounds, timeout)

    def hold(self, role: str, sample: zenoh.Sample, deliver: Callable[[bytes], None],
             refuse: Callable[[], None]) -> bool:
        """While ``role``'s session is being learnt, keep a sample that :meth:`accepts` refused
        (up to :data:`HOLD_MAX`; its payload is copied only then): once learnt,
        ``deliver(payload)`` is called if it came from that session, else ``refuse()`` (on the
        learning thread). False: nothing is being learnt, or too much is held; the caller
        decides now, the payload unread."""
        si = sample.source_info
        zid = None if si is None else str(si.source_id.zid)
        with self._hold_lock:
            if role not in self._learning:
                return False
            held = self._held.setdefault(role, [])
            if len(held) >= HOLD_MAX:
                return False
            held.append((zid, sample.payload.to_bytes(), deliver, refuse))
            return True

    def accepts(self, role: str, sample: zenoh.Sample) -> bool:
        """Whether ``sample`` comes from ``role``'s tracked session."""
        want = self._zid.get(role)
        si = sample.source_info
        return want is not None and si is not None and str(si.source_id.zid) == want

    def session_of(self, role: str) -> str | None:
        """The tracked session id of ``role`` (None: none known now)."""
        return self._zid.get(role)
