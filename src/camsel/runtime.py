"""The node runtime every camsel process shares: a Zenoh session, counted publishers and
subscribers, presence via liveliness, deadlines, stop.

A node is a state machine driven by events (the dora-rs shape), but with no queue in between:
each Zenoh callback runs the node's handler directly on Zenoh's thread, under the node's lock, so
a message costs one wake of the receiving process and no hop to another thread. The main thread
only keeps time: it sleeps until the earliest deadline a handler asked for (:meth:`Node.wake_at`)
and then calls :meth:`Node.on_deadline`. Every message in and out is counted by kind (count and
bytes), and every handler's exception is a counted drop, never a dead node.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any, NoReturn

import zenoh

from camsel import profiling, topology, wire
from camsel.argparsing import Parser
from camsel.clock import Clock
from camsel.drops import COUNTER_PREFIX
from camsel.errors import InputError
from camsel.geometry import Rig
from camsel.process import (  # noqa: F401 — the runtime's names, where they always were
    ORPHAN_GRACE_S,
    PARENT_ENV,
    RouterLink,
    StallWatch,
    cpu_seconds,
    die_with_parent,
    orphaned,
    parent_death_signal,
    parse_ids,
    rss_mb,
    run_and_exit,
    setup_logging,
)
from camsel.runspec import RunSpec
from camsel.trust import AHEAD_SLACK, FrameGate, Senders
from camsel.zconf import CONNECT_TIMEOUT_MS, check_endpoint, check_zenoh_runtime, client_config, error_text

log = logging.getLogger("camsel.runtime")

Handler = Callable[[str, bytes, int], None]  # (key expression, payload, receive stamp ns)
_ENCODING = zenoh.Encoding(wire.ENCODING)


def add_node_arguments(p: argparse.ArgumentParser) -> None:
    """The options every node takes: the run's spec file and what differs per process (the
    router endpoints, the credentials). The run's settings are all in the spec."""
    p.add_argument("--spec", required=True, metavar="FILE",
                   help="the run's description (run.json, written by camsel launch; see "
                        "docs/protocol.md): run id, rig, parameters and every node setting")
    p.add_argument("--connect", required=True, action="append", metavar="ENDPOINT",
                   help="Zenoh router endpoint, e.g. tcp/127.0.0.1:7447 (repeatable)")
    p.add_argument("--auth", default=None, metavar="FILE",
                   help="credentials file of this node's user on a secured router (camsel secure); "
                        "passwords are only ever read from files, never from the command line")


@dataclass(frozen=True)
class NodeInputs:
    """What a node starts from: its router endpoints, the run's spec, the spec's rig and the
    stamp clock the spec names (every process of a run stamps with the same one)."""

    endpoints: list[str]
    spec: RunSpec
    rig: Rig
    clock: Clock
    auth: str | None = None  # the credentials file its session authenticates with (--auth)


def check_node_arguments(args: argparse.Namespace) -> NodeInputs:
    """Check the :func:`add_node_arguments` options and read the spec and its rig (InputError,
    one line): the node's inputs, with the spec's stamp clock and the credentials file."""
    endpoints = [check_endpoint(e) for e in args.connect]
    spec = RunSpec.load(args.spec)
    rig = spec.load_rig()
    spec.expected(rig.n_cameras)  # an expected camera not in the rig: refused here
    auth = getattr(args, "auth", None)
    if auth is not None:
        client_config(endpoints, auth_file=auth)  # a bad file is a one-line error now, not later
    return NodeInputs(endpoints, spec, rig, Clock(spec.clock), auth)


def node_parser(prog: str, description: str | None) -> Parser:
    """A node's parser (whole flags only, one-line usage errors) with the options every node
    takes (:func:`add_node_arguments`); the role adds its own (a camnode's ``--id`` / ``--ids``)."""
    p = Parser(prog=prog, description=description, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_node_arguments(p)
    return p


def node_main(parser: argparse.ArgumentParser, argv: list[str] | None,
              build: Callable[[NodeInputs, argparse.Namespace], Node]) -> int:
    """A node process from its command line to its exit code, the same for every role: parse,
    read the spec (:func:`check_node_arguments`), ``build`` the role's node, open its session,
    refuse a second node of its ids in the run (:meth:`Node.refuse_if_running` on
    :meth:`Node.idents`), then :meth:`Node.admitted` and :meth:`Node.serve`, and close. Bad input
    up to the refusal: one line ``<prog>: error: ...``, exit 2."""
    args = parser.parse_args(argv)
    node = None
    try:
        check_zenoh_runtime()
        inputs = check_node_arguments(args)
        node = build(inputs, args)
        node.take_token, node.gate = inputs.spec.token, Node.frame_gate(inputs.spec)
        node.start(inputs.endpoints, inputs.auth)
        node.refuse_if_running(node.idents())
        node.admitted()
    except InputError as exc:
        if node is not None:
            node.close()
        print(f"{parser.prog}: error: {exc}", file=sys.stderr)
        return 2
    try:
        return node.serve()
    finally:
        node.close()


class Publisher:
    """A declared Zenoh publisher that counts what it sends (``tx:<kind>``, ``txb:<kind>``)."""

    def __init__(self, node: Node, kind: str, key: str) -> None:
        self.kind, self.key = kind, key
        self._node = node
        self._tally = node.counter("tx", kind)
        # Congestion control BLOCK: Zenoh's default (DROP) silently discards messages when a
        # transmit queue is full (it lost tables under fan-out at N = 50); blocking pushes back.
        # Batching stays on (express=False): express cost a third of the lock-step rate here.
        self._pub = node.session.declare_publisher(
            key, encoding=_ENCODING, congestion_control=zenoh.CongestionControl.BLOCK)
        # Names this session on every message: a subscriber declared ``from_role`` checks it.
        self._source = zenoh.SourceInfo(self._pub.id, 0)

    def put(self, payload: bytes) -> None:
        self._pub.put(payload, source_info=self._source)
        self._tally(len(payload))

    def undeclare(self) -> None:
        self._pub.undeclare()


#: What a node logs each time its link to the router goes (launch counts these lines in the
#: nodes' logs to say why a start-up did not finish).
LINK_LOST = "the link to the router went: reconnecting"


class Redeclarable:
    """A subscriber or queryable that can be declared again on the same session
    (:meth:`Node._declare_again`): ``declare()`` makes the Zenoh object, first here and again on
    each :meth:`again`."""

    def __init__(self, declare: Callable[[], Any]) -> None:
        self._declare = declare
        self._obj = declare()

    def again(self) -> None:
        """Undeclare the object, then declare it anew (no sample is delivered twice)."""
        self._obj.undeclare()
        self._obj = self._declare()

    def undeclare(self) -> None:
        self._obj.undeclare()


class Node:
    """One camsel process on the bus; roles subclass it and implement their handlers.

    Use: :meth:`start` opens the client session; the role declares what it needs
    (:meth:`subscribe`, :meth:`publisher`, :meth:`queryable`, :meth:`token`, :meth:`presence`),
    each checked against :mod:`camsel.topology`; :meth:`run_until_stopped` keeps time until
    :meth:`request_stop`; :meth:`close` undeclares everything and closes the session.
    """

    role = "node"
    n: int | None = None  # cameras in the rig, set by the role: sizes the payload limits
    #: The token whose coming up has a ``from_role`` subscription learn that role's session
    #: (:meth:`camsel.trust.Senders.track`).
    trust_token = "ready"

    def __init__(self, name: str, run: str, exchange: str | None = None,
                 clock: Clock | None = None) -> None:
        self.name, self.run, self.exchange = name, run, exchange
        #: The stamp clock of this node's receive stamps and deadlines (the run spec's, from
        #: :class:`NodeInputs`; by default monotonic, one host's).
        self.clock = clock if clock is not None else Clock("monotonic")
        self.lock = threading.RLock()
        self._cond = threading.Condition(self.lock)
        self.stop = threading.Event()
        self.drops = wire.DropCounter(name)
        #: The launcher's per-take token (the spec's): a ``stop`` without it is refused.
        self.take_token: str | None = None
        self.senders = Senders(run, self.drops, self.lock)
        #: Which frame ids can be the sim's (the take's, set with the token; else any).
        self.gate = FrameGate()
        self._closing = False
        self._handles_signals = False  # start() installed the TERM / INT handlers
        self.stall = StallWatch()
        self.link = RouterLink()
        #: Why the presence change being handled happened: ``"node"`` (that node's session came
        #: or went), ``"own_session"`` (this process stalled past its lease: the router dropped
        #: its session, so every other node seemed to leave and come back) or ``"router"`` (this
        #: session lost its router — restarted, or the link cut — and every token went with it).
        #: A change recorded by :meth:`presence_event` is relabelled ``"router"`` when the link's
        #: loss is known, just after the tokens it took.
        self.presence_cause = "node"
        self._changes: deque[tuple[float, dict[str, Any]]] = deque(maxlen=1024)
        self.counts: dict[str, int] = {}
        self.session: zenoh.Session | None = None
        self._decls: list[Any] = []
        self._redeclare_lock = threading.Lock()
        #: When a token watched by :meth:`presence` last went (monotonic s).
        self.token_went_at = -1e9
        self._wake_ns: int | None = None
        self.cpu_ready_s = 0.0
        self.rss_ready_mb = 0.0
        self.rss_trace = profiling.RssTrace()
        self.records: profiling.StampRing | None = None  # a role's per-frame stamps, if it keeps any
        self.log = setup_logging(name)

    # ---- the role's process (node_main) -------------------------------------------------------
    @classmethod
    def add_arguments(cls, parser: argparse.ArgumentParser) -> None:
        """The role's own options beside :func:`add_node_arguments` (a camnode's ``--id``)."""

    @classmethod
    def from_inputs(cls, inputs: NodeInputs, args: argparse.Namespace) -> Node:
        """The role's node from the checked spec and its own options (InputError: exit 2)."""
        raise NotImplementedError

    @classmethod
    def parser(cls) -> Parser:
        """The role's parser: its module's docstring as help, the common and its own options."""
        p = node_parser(cls.role, sys.modules[cls.__module__].__doc__)
        cls.add_arguments(p)
        return p

    @classmethod
    def main(cls, argv: list[str] | None = None) -> int:
        """The role's process from its command line to its exit code (:func:`node_main`)."""
        return node_main(cls.parser(), argv, cls.from_inputs)

    @classmethod
    def entry(cls) -> NoReturn:
        """The role's command (and ``python -m``): :meth:`main` as a process, ended by
        :func:`camsel.process.run_and_exit`."""
        run_and_exit(cls.main)

    # ---- life cycle (node_main) ------------------------------------------------------------
    def idents(self) -> list[int]:
        """The ids of this process's nodes in its role (a camnode's cameras; else ``[0]``)."""
        return [0]

    def admitted(self) -> None:
        """Called once the session is open and no other node of these ids is in the run (the
        sim opens its output files here); InputError: exit 2."""

    def setup(self) -> None:
        """The role's start-up: declarations, waits, ready token (docs/protocol.md §8)."""

    def report(self, ident: int) -> bytes | None:
        """The end-of-run report of this process's node ``ident`` (a role's counters, CPU,
        memory and stamps); None: the role reports nothing."""
        return None

    def process_cpu_s(self) -> float:
        """CPU seconds of this process so far, and of the processes it runs for its role (a
        role that starts some adds theirs)."""
        return cpu_seconds()

    def mark_ready(self) -> None:
        """Note the CPU and memory start-up took (reported beside the take's)."""
        self.cpu_ready_s = self.process_cpu_s()
        self.rss_ready_mb = profiling.vmrss_mb()

    def stamps_report(self, ident: int, stages: tuple[str, ...], frames: Any, table: Any,
                      counters: dict[str, int], process: bool = True,
                      more: dict[str, Any] | None = None) -> bytes:
        """Node ``ident``'s report (docs/protocol.md §9): ``table`` (F, len(stages)) int64 values
        of its last ``frames`` (F,); with ``process``, the process's CPU and memory too (peak;
        VmRSS at ready, now and every few hundred frames) — true for one node of a process only,
        so sums over reports count each process once; ``more``: the role's own fields."""
        extra: dict[str, Any] = dict(more or {})
        cpu = rss = ready = 0.0
        if process:
            cpu, rss, ready = self.process_cpu_s(), rss_mb(), self.cpu_ready_s
            extra.update(rss_ready_mb=self.rss_ready_mb, rss_end_mb=profiling.vmrss_mb(),
                         rss_trace=self.rss_trace.points())
        msg = wire.make_report(self.run, self.role, ident, counters, cpu, rss, stages, frames,
                               table, cpu_ready_s=ready)
        if self.records is not None:
            extra["history"] = self.records.capacity
        return wire.encode({**msg, **extra})

    def declare_reports(self) -> None:
        """A queryable ``stats/<role>/<id>`` answering :meth:`report` for each of :meth:`idents`."""
        for i in self.idents():
            self.queryable("stats", wire.stats_key(self.run, self.role, i), lambda i=i: self.report(i))

    def final_reports(self) -> None:
        """Put each node's report on its stats key once, on stop: a subscriber that listens then
        gets it after the queryables are gone (a put, not stored: best effort)."""
        with self.lock:
            for i in self.idents():
                payload = self.report(i)
                if payload is not None:
                    self.put("stats", wire.stats_key(self.run, self.role, i), payload)

    def serve(self) -> int:
        """The process after start-up checks: :meth:`setup`, keep time until a stop command or
        signal, the final reports; the exit code. The sim overrides it (it plays the take)."""
        self.setup()
        self.run_until_stopped()
        self.final_reports()
        self.log.info("stopped: %s drops %s", getattr(self, "stats", {}), self.drops.as_dict())
        return 0

    def _on_control(self, key: str, payload: bytes, rx: int) -> None:
        """``control``: a ``stop`` with the take's token ends :meth:`run_until_stopped` (every
        role subscribes); one without it is a drop ``control/bad_token``."""
        msg = wire.decode_or_drop(payload, "control", self.drops, run=self.run)
        if msg is None or msg["cmd"] != "stop":
            return
        if self.take_token is not None and msg["args"].get("token") != self.take_token:
            self.drops.drop("control/bad_token", "a stop without the take's token: ignored")
            return
        self.request_stop()

    def send_stop(self) -> None:
        """Put a ``stop`` with the take's token on ``control``: every node of the run stops."""
        args = {"token": self.take_token} if self.take_token is not None else None
        self.put("control", wire.control_key(self.run),
                 wire.encode(wire.make_control(self.run, "stop", args)))

    @staticmethod
    def frame_gate(spec: RunSpec) -> FrameGate:
        """The :class:`camsel.trust.FrameGate` of a take: its frame count and rate."""
        return FrameGate(spec.params.frames, spec.rate, AHEAD_SLACK)

    # ---- session and declarations --------------------------------------------------------
    def start(self, endpoints: list[str], auth_file: str | None = None) -> None:
        """Open the client session (with the credentials ``auth_file``; InputError if no router
        answers) and handle TERM / INT. It sets this process's switch interval and Zenoh's
        receive threads: a node is the process's one job."""
        # Zenoh delivers samples on its own threads, which must take the GIL to enqueue them. With
        # CPython's default 5 ms switch interval a busy node thread delays every arrival by up to
        # 5 ms; 0.2 ms keeps hand-offs well under the 8.33 ms frame period.
        sys.setswitchinterval(float(os.environ.get("CAMSEL_SWITCH_INTERVAL", "0.0002")))
        # One Zenoh receive thread: every handler takes the node's lock anyway, and a second
        # thread only adds GIL and lock hand-offs (measured at N = 20, lock-step: 2–16 % less
        # CPU per frame, 7 pairs side by side). Set before the session opens Zenoh's runtime;
        # a user's own ZENOH_RUNTIME wins.
        os.environ.setdefault("ZENOH_RUNTIME", "(rx: (worker_threads: 1))")

        # The handler only writes a byte; a thread of its own does the stopping. A handler runs
        # in the main thread between two bytecodes, possibly inside Event.set() or a Condition
        # that the stop needs too: a second TERM there (the launcher's and the kernel's
        # parent-death signal) deadlocked a sim on the Event's own lock.
        wake_r, wake_w = os.pipe()
        os.set_blocking(wake_w, False)
        threading.Thread(target=self._stop_on_signal, args=(wake_r,), name="camsel-stop",
                         daemon=True).start()

        def on_signal(_signum: int, _frame: Any) -> None:
            try:
                os.write(wake_w, b"\0")
            except BlockingIOError:  # a full pipe already holds a pending stop
                pass

        signal.signal(signal.SIGTERM, on_signal)
        signal.signal(signal.SIGINT, on_signal)
        self._handles_signals = True
        die_with_parent()
        self.stall.start()
        self.session = open_client(endpoints, auth_file)
        self._decls.append(self.session.info.declare_transport_events_listener(self._on_transport))

    def _on_transport(self, event: Any) -> None:
        """The session's link to its router opened or closed (a Zenoh transport event)."""
        if event.transport.whatami != zenoh.WhatAmI.ROUTER:
            return
        with self.lock:
            if event.kind == zenoh.SampleKind.PUT:
                if self.link.back():  # from a thread of its own: not on Zenoh's
                    threading.Thread(target=self._declare_again, name="camsel-redeclare",
                                     daemon=True).start()
                return
            self.link.lost()
            for t, change in self._changes:  # the tokens the loss took, noted just before it
                if change.get("cause") == "node" and self.link.covers(t):
                    change["cause"] = "router"
        self.log.warning(LINK_LOST)

    def presence_event(self, change: dict[str, Any]) -> dict[str, Any]:
        """``change`` (a role's record of a presence change, made in an ``on_change``) with its
        ``cause`` (:attr:`presence_cause`), kept so that a router loss noticed a moment later
        relabels it."""
        change["cause"] = self.presence_cause
        self._changes.append((time.monotonic(), change))
        return change

    def refuse_if_running(self, idents: Iterable[int | str], grace_s: float = 2.0) -> None:
        """Refuse to start (close the session, raise InputError) if a node of this role with one
        of ``idents`` already has its alive token in this run on this router: a second run with
        the same run id. Call after :meth:`start`, before declaring anything. A token seen is
        looked for again for ``grace_s``: the router drops a dead predecessor's token (a node
        restarted after a crash) as soon as it notices the connection gone."""
        mine = {wire.alive_key(self.run, self.role, i): i for i in idents}
        deadline = time.monotonic() + grace_s
        while True:
            replies = self.session.liveliness().get(wire.alive_wildcard(self.run, self.role),
                                                    timeout=5.0)
            taken = sorted((mine[k] for r in replies if r.ok is not None
                            and (k := str(r.ok.key_expr)) in mine), key=str)
            if not taken or time.monotonic() >= deadline:
                break
            time.sleep(0.25)  # a get with a deadline: only a token already there waits here
        if taken:
            self.close()
            who = "camera" if self.role == "camnode" else self.role
            more = f" (and {len(taken) - 1} more)" if len(taken) > 1 else ""
            raise InputError(f"{who} {taken[0]}{more} of run {self.run} is already running on "
                             "this router")

    def count(self, direction: str, kind: str, nbytes: int) -> None:
        """Count one message in (``rx``) or out (``tx``) of ``kind``, and its bytes."""
        c = self.counts
        k = f"{direction}:{kind}"
        c[k] = c.get(k, 0) + 1
        kb = f"{direction}b:{kind}"
        c[kb] = c.get(kb, 0) + nbytes

    def counter(self, direction: str, kind: str) -> Callable[[int], None]:
        """``count(direction, kind, ·)`` with the two counter names made once: a handler's
        messages are counted per message."""
        c = self.counts
        k, kb = f"{direction}:{kind}", f"{direction}b:{kind}"

        def tally(nbytes: int) -> None:
            c[k] = c.get(k, 0) + 1
            c[kb] = c.get(kb, 0) + nbytes

        return tally

    def _route(self, direction: str, kind: str, how: str) -> None:
        if not topology.allows(self.role, direction, kind, how, self.exchange):
            raise ValueError(f"{self.role} may not {direction} {kind} by {how} "
                             f"(exchange {self.exchange}): not in camsel.topology")

    def subscribe(self, kind: str, key: str, handler: Handler, from_role: str | None = None) -> None:
        """Call ``handler(key, payload, rx_ns)`` for every sample on ``key``, on Zenoh's thread
        (``indirect=False``: no hop to a Python thread of zenoh-python's own), under the lock.
        A payload above :func:`camsel.wire.max_payload` is a drop ``<kind>/oversize``, unread;
        with ``from_role``, one from any session but that role's tracked node's
        (:class:`camsel.trust.Senders`, which holds it while that session is being learnt) is a
        drop ``<kind>/wrong_sender``, unread."""
        self._route("receive", kind, "put")
        if from_role is not None and not self.senders.tracked(from_role):
            self._route("receive", "stats", "query")
            self.senders.track(from_role, self.presence, lambda: self.session, self.trust_token)
        lock, now, drops = self.lock, self.clock.now_ns, self.drops
        tally = self.counter("rx", kind)
        limit = wire.max_payload(kind, self.n)
        accepts, hold = self.senders.accepts, self.senders.hold

        def refuse(key: str, size: int) -> None:
            with lock:
                tally(size)
                drops.drop(f"{kind}/wrong_sender", f"{key[:80]}: not from the {from_role} "
                           "session tracked")

        def take(key: str, payload: bytes, rx: int) -> None:
            with lock:
                if self._closing:  # publishers may be undeclared already: nothing more is done
                    return
                tally(len(payload))
                try:
                    handler(key, payload, rx)
                except Exception as exc:  # noqa: BLE001 — one bad event must not take the node down
                    self.error(kind, exc)

        def on_sample(sample: zenoh.Sample) -> None:
            rx = now()
            size = len(sample.payload)
            key = str(sample.key_expr)
            if from_role is not None and not accepts(from_role, sample):
                if size <= limit and hold(from_role, sample, lambda p: take(key, p, rx),
                                          lambda: refuse(key, size)):
                    return
                if not accepts(from_role, sample):  # (learnt between the two looks: taken)
                    refuse(key, size)
                    return
            if size > limit:  # dropped unread: no copy, no decode of a flood of huge payloads
                with lock:
                    tally(size)
                    drops.drop(f"{kind}/oversize", f"{key[:80]}: {size} bytes, limit {limit}")
                return
            take(key, sample.payload.to_bytes(), rx)

        self._decls.append(Redeclarable(lambda: self.session.declare_subscriber(
            key, zenoh.handlers.Callback(on_sample, indirect=False))))

    def publisher(self, kind: str, key: str) -> Publisher:
        self._route("send", kind, "put")
        pub = Publisher(self, kind, key)
        self._decls.append(pub)
        return pub

    def put(self, kind: str, key: str, payload: bytes) -> None:
        """A one-off put (control, final reports), counted like a publisher's."""
        self._route("send", kind, "put")
        self.session.put(key, payload, encoding=_ENCODING)
        self.count("tx", kind, len(payload))

    def queryable(self, kind: str, key: str, reply: Callable[[], bytes | None]) -> None:
        """Answer every query on ``key`` with ``reply()`` (called under the lock; None: no answer)."""
        self._route("send", kind, "query")

        def on_query(query: zenoh.Query) -> None:
            with self.lock:
                try:
                    payload = reply()
                except Exception as exc:  # noqa: BLE001
                    self.error("query", exc, key)
                    return
            if payload is not None:
                query.reply(key, payload, encoding=_ENCODING)

        self._decls.append(Redeclarable(lambda: self.session.declare_queryable(key, on_query)))

    def query(self, kind: str, key: str, timeout_s: float, **limits: Any) -> list[dict[str, Any]]:
        """Every valid reply of kind ``kind`` to a get on ``key`` (bad ones are counted drops)."""
        self._route("receive", kind, "query")
        out = []
        # No consolidation: Zenoh's default keeps one reply per key, so any client answering on
        # a node's key (garbage included) could displace the real reply; every reply is judged.
        for reply in self.session.get(key, timeout=timeout_s,
                                      consolidation=zenoh.ConsolidationMode.NONE):
            if reply.ok is None:
                continue
            # Not counted as deliveries: those are the per-frame puts; queries are start-up and end.
            msg = wire.decode_or_drop(reply.ok.payload.to_bytes(), kind, self.drops, run=self.run,
                                      key=str(reply.ok.key_expr), **limits)
            if msg is not None:
                out.append(msg)
        return out

    def query_covering(self, kind: str, key: str, timeout_s: float,
                       covers: Callable[[dict[str, Any]], Iterable[int]],
                       wanted: Callable[[], set[int]], **limits: Any) -> list[dict[str, Any]]:
        """:meth:`query` on ``key``, asked again until the replies cover every id of
        ``wanted()`` (called under the node's lock after each get: a node that left is no longer
        waited for) or ``timeout_s`` has passed; one reply per id of ``covers(reply)`` (the
        newest).

        A get on a wildcard made while many nodes are starting has come back without the replies
        of queryables that were declared (N = 100, two camnodes of 100 saw no other process's
        ``host`` reply): asking once would leave those ids out of the result for the whole take.
        Each repeat is counted (``retry:<kind>``) and logged; a short back-off between tries
        keeps a get that returns at once from spinning.

        When this session's link to the router goes, or this process stalls past its lease,
        every token seems to go at once, and the link's own event comes up to
        ``RouterLink.before_s`` after them: ``wanted()`` is not believed when it says nothing is
        lacking while the link is down or just back, while this process just stalled, or for
        that long after a token watched by :meth:`presence` went, and the get is asked again (a
        camnode that took the replies it had at such a moment for every host's subscribed to no
        bundle and made partial rows for the whole take).
        """
        deadline = time.monotonic() + timeout_s
        got: dict[int, dict[str, Any]] = {}
        tries = 0
        while True:
            tries += 1
            for msg in self.query(kind, key, max(0.1, deadline - time.monotonic()), **limits):
                for i in covers(msg):
                    got[int(i)] = msg
            with self.lock:
                lacking = wanted() - got.keys()
                unsure = self.link.recent() or self.stall.recent() or \
                    time.monotonic() - self.token_went_at < self.link.before_s
            if (not lacking and not unsure) or time.monotonic() >= deadline or self.stop.is_set():
                break
            self.counts[f"retry:{kind}"] = self.counts.get(f"retry:{kind}", 0) + 1
            if lacking:
                self.log.info("%s: no reply yet for %d of the ids awaited (%s), asking again",
                              key, len(lacking), sorted(lacking)[:8])
            else:
                self.log.info("%s: the nodes' tokens went or came back with the router link "
                              "meanwhile, asking again", key)
            self.stop.wait(min(0.05 * 2 ** tries, 1.0))
        if lacking:
            self.log.warning("%s: no reply for %s after %d tries", key, sorted(lacking)[:8], tries)
        return list({id(m): m for m in got.values()}.values())  # a message covering several ids once

    def token(self, kind: str, key: str) -> None:
        """Declare a liveliness token (``kind`` alive or ready)."""
        self._route("send", kind, "token")
        self._decls.append(self.session.liveliness().declare_token(key))

    def presence(self, kind: str, wildcard: str,
                 on_change: Callable[[str, bool], None] | None = None) -> Presence:
        """A :class:`Presence` on ``wildcard`` whose ``on_change`` runs under the node's lock."""
        self._route("receive", kind, "token")

        def locked(key: str, alive: bool) -> None:
            with self.lock:
                if not alive:
                    self.token_went_at = time.monotonic()
                if on_change is None:
                    return
                self.presence_cause = "own_session" if self.stall.recent() else \
                    "router" if self.link.recent() else "node"
                try:
                    on_change(key, alive)
                except Exception as exc:  # noqa: BLE001
                    self.error("presence", exc)

        p = Presence(self.session, wildcard, locked)
        self._decls.append(p)
        return p

    def error(self, where: str, exc: BaseException, detail: str = "") -> None:
        """An exception inside the node (a handler of ``where``: a message kind, ``query``,
        ``presence`` or ``deadline``): a drop ``<where>/error`` in the node's report, logged with
        its traceback; the node goes on."""
        what = f"{detail + ': ' if detail else ''}{type(exc).__name__}: {exc}"
        self.drops.drop(f"{where}/error", what)
        if self.drops.count(f"{where}/error") <= self.drops.log_first:
            self.log.error("%s handler failed: %s", where, what, exc_info=exc)

    def _declare_again(self) -> None:
        """Once the link to the router is back, declare every subscriber and queryable again.
        Zenoh re-declares a session's state on the new link by itself; this is a defence for a
        declaration made while the old link was being torn down, which the router may never
        have taken."""
        with self._redeclare_lock:
            if self._closing:
                return
            again = [d for d in self._decls if isinstance(d, Redeclarable)]
            for d in again:
                try:
                    d.again()
                except Exception as exc:  # noqa: BLE001 — the session closing meanwhile
                    self.log.warning("declaring again after the link's return: %s", exc)
                    return
            with self.lock:
                self.counts["redeclared"] = self.counts.get("redeclared", 0) + len(again)
        self.log.info("link back: %d subscriptions and queryables declared again", len(again))

    def close(self) -> None:
        """Undeclare everything (newest first) and close the session; a sample that arrives
        meanwhile is not handled (its handler could use a publisher already undeclared). A node
        that handles TERM and INT (:meth:`start`) ignores them from here on: nothing is left for
        them to stop, and at exit Python puts their default action back, so that one more TERM
        landing then (the launcher's and the parent-death signal can both come) killed a node
        that was exiting cleanly (exit -15, not 0)."""
        if self._handles_signals and threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGTERM, signal.SIGINT):
                signal.signal(sig, signal.SIG_IGN)
        with self.lock:
            self._closing = True
        with self._redeclare_lock:  # a declaration going on ends first; none starts after
            pass
        for d in reversed(self._decls):
            try:
                d.undeclare()
            except Exception:  # noqa: BLE001 — best effort at shutdown
                pass
        self._decls.clear()
        if self.session is not None:
            self.session.close()
            self.session = None

    # ---- time -----------------------------------------------------------------------------
    def wake_at(self, t_ns: int | None) -> None:
        """Ask for :meth:`on_deadline` at ``t_ns`` (stamp clock) or earlier; call under the lock.
        The main thread is only woken when this is earlier than what it already waits for."""
        if t_ns is not None and (self._wake_ns is None or t_ns < self._wake_ns):
            self._wake_ns = t_ns
            self._cond.notify()

    def on_deadline(self, now_ns: int) -> int | None:
        """Handle every deadline that passed; return the next one (or None). Roles override."""
        return None

    def _stop_on_signal(self, wake_r: int) -> None:
        """Stop at each TERM / INT (``on_signal`` in :meth:`start`); once the launcher is gone,
        exit after :data:`ORPHAN_GRACE_S` even if the clean stop hangs."""
        timer = None
        while os.read(wake_r, 64):
            self.request_stop()
            if timer is None and orphaned():
                # Not a daemon: interpreter exit waits for it, so a hang at exit ends too.
                timer = threading.Timer(ORPHAN_GRACE_S, os._exit, (1,))
                timer.start()

    def request_stop(self) -> None:
        self.stop.set()
        with self.lock:
            self._cond.notify()

    def run_until_stopped(self) -> None:
        """Keep time until stopped: sleep to the earliest deadline, then :meth:`on_deadline`."""
        with self._cond:
            while not self.stop.is_set():
                now = self.clock.now_ns()
                if self._wake_ns is not None and self._wake_ns <= now:
                    self._wake_ns = None
                    try:
                        self.wake_at(self.on_deadline(now))
                    except Exception as exc:  # noqa: BLE001
                        self.error("deadline", exc)
                    continue
                # Bounded: a stop from a signal handler is noticed even if its notify is missed.
                self._cond.wait(1.0 if self._wake_ns is None else min(1.0, (self._wake_ns - now) / 1e9))

    def counters(self) -> dict[str, int]:
        """Message counts by direction and kind, and drops by reason (``drop:<reason>``)."""
        return {**self.counts,
                **{f"{COUNTER_PREFIX}{k}": v for k, v in self.drops.as_dict().items()}}


def token_of(key: str) -> tuple[str, int] | None:
    """(``"alive"`` or ``"ready"``, node id) of a liveliness key; None for any other key."""
    try:
        token, (_, ident) = key.rsplit("/", 3)[-3], wire.parse_role_id(key)
        return token, int(ident)
    except (wire.WireError, ValueError, IndexError):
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


def open_client(endpoints: list[str], auth_file: str | None = None) -> zenoh.Session:
    """A client session on the router(s) ``endpoints``, retried for ``CONNECT_TIMEOUT_MS``
    (on a multi-host start the router may come up after this node); a one-line InputError if
    none answers. Authenticates with ``auth_file`` (None: none)."""
    try:
        return zenoh.open(client_config(endpoints, timeout_ms=CONNECT_TIMEOUT_MS,
                                        auth_file=auth_file))
    except zenoh.ZError as exc:
        why = " (or it refused the credentials of --auth)" if auth_file is not None else ""
        raise InputError(f"cannot reach zenoh router {', '.join(endpoints)}{why}: "
                         f"{error_text(exc)}") from None
