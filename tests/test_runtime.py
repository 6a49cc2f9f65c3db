"""The node runtime's own measurements."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from contextlib import ExitStack

import pytest
import zenoh
from _procs import Procs, first_line, wait_until

from camsel import wire
from camsel.process import RouterLink
from camsel.runtime import Node, Presence
from camsel.zconf import EmbeddedRouter, client_config


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="VmHWM is Linux's")
def test_peak_rss_is_the_process_own_not_its_launcher() -> None:
    """ru_maxrss survives fork + exec on Linux: a node started by a large launcher must still
    report its own peak (a fresh interpreter is well under the 150 MiB held here)."""
    held = bytearray(150 * 1024 * 1024)
    held[::4096] = b"\x01" * len(held[::4096])  # touch every page: resident, not just reserved
    out = subprocess.run(
        [sys.executable, "-c",
         "import resource; from camsel.runtime import rss_mb; "
         "print(rss_mb(), resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)"],
        capture_output=True, text=True, timeout=60, check=True).stdout.split()
    own, inherited = float(out[0]), float(out[1])
    assert inherited > 150  # the launcher's peak, as the kernel reports it to the child
    assert own < 100, own
    del held


class _Host(Node):
    role = "camnode"


class _Asker(Node):
    role = "coordinator"


RUN = "rq"


@pytest.fixture
def pair():
    """A camnode-role node answering ``host/0`` (cameras [0]) and a coordinator-role node that
    asks, on their own sessions of one router; the host's declarations are in (its token seen)
    before the test's first get, as in a start-up."""
    with EmbeddedRouter() as r, ExitStack() as stack:
        nodes = []
        for cls, name in ((_Host, "camnode[0..2]"), (_Asker, "coordinator")):
            node = cls(name, RUN, "forward")
            node.session, node.n = stack.enter_context(zenoh.open(client_config([r.endpoint]))), 3
            stack.callback(node.close)
            nodes.append(node)
        host, asker = nodes
        host.queryable("host", wire.host_key(RUN, 0),
                       lambda: wire.encode(wire.make_host(RUN, [0], [1, 2])))
        yield host, asker


def _await_token(host: Node, asker: Node) -> None:
    host.token("alive", wire.alive_key(RUN, "camnode", 0))
    p = Presence(asker.session, wire.alive_wildcard(RUN, "camnode"))
    assert not p.wait_for([wire.alive_key(RUN, "camnode", 0)], 10.0, threading.Event())
    p.undeclare()


def test_query_covering_asks_again_until_every_awaited_id_has_answered(pair) -> None:
    """A declared queryable that gives no reply to the first get (what a busy start-up did at
    N = 100) is asked again; the result has each host once, and the repeat is counted."""
    host, asker = pair
    calls: list[int] = []

    def second() -> bytes | None:  # the process hosting cameras 1 and 2: silent the first time
        calls.append(1)
        return None if len(calls) == 1 else wire.encode(wire.make_host(RUN, [1, 2], [0]))

    host.queryable("host", wire.host_key(RUN, 1), second)
    _await_token(host, asker)
    got = asker.query_covering("host", wire.kind_wildcard(RUN, "host"), 10.0,
                               lambda m: m["cams"], lambda: {0, 1, 2}, n_cameras=3)
    assert sorted(m["cams"] for m in got) == [[0], [1, 2]]
    assert len(calls) == 2
    assert asker.counts["retry:host"] == 1


def test_query_covering_stops_waiting_for_an_id_that_left(pair) -> None:
    """An id no longer wanted (its node went away: its token went) ends the asking well before
    the timeout, with the replies there are, once the router link's own event would have come
    (``RouterLink.before_s`` after the token went) and has not."""
    host, asker = pair
    asker.link = RouterLink(before_s=0.3)
    other = host.session.liveliness().declare_token(wire.alive_key(RUN, "camnode", 1))
    watch = asker.presence("alive", wire.alive_wildcard(RUN, "camnode"))
    _await_token(host, asker)
    assert not watch.wait_for([wire.alive_key(RUN, "camnode", 1)], 10.0, threading.Event())
    other.undeclare()  # the node hosting camera 1 goes
    wait_until(lambda: wire.alive_key(RUN, "camnode", 1) not in watch.alive(), 20.0,
               "the token's going")
    got = asker.query_covering("host", wire.kind_wildcard(RUN, "host"), 600.0,
                               lambda m: m["cams"], lambda: {0}, n_cameras=3)
    ended = time.monotonic()
    assert [m["cams"] for m in got] == [[0]]
    assert ended - asker.token_went_at >= 0.3 and asker.counts["retry:host"] >= 1


def test_query_covering_does_not_take_the_tokens_a_link_loss_took_for_nodes_gone(pair) -> None:
    """While this session's link to the router is down every token seems gone, and a get then
    comes back short: the asking goes on until the link is back and every awaited id answered.
    (A camnode whose host get ended so took one host for all, subscribed to no bundle and made
    partial rows for the whole take.)"""
    host, asker = pair
    asker.link = RouterLink(after_s=0.2, before_s=0.2)
    calls: list[int] = []

    def second() -> bytes | None:  # cameras 1 and 2: not reached while the link is down
        calls.append(1)
        return None if len(calls) == 1 else wire.encode(wire.make_host(RUN, [1, 2], [0]))

    host.queryable("host", wire.host_key(RUN, 1), second)
    _await_token(host, asker)
    looks: list[int] = []

    def wanted() -> set[int]:
        looks.append(1)
        if len(looks) == 1:  # the link went during the first get: every token with it
            asker.link.lost()
            return set()
        asker.link.back()
        return {0, 1, 2}

    got = asker.query_covering("host", wire.kind_wildcard(RUN, "host"), 600.0,
                               lambda m: m["cams"], wanted, n_cameras=3)
    assert sorted(m["cams"] for m in got) == [[0], [1, 2]]


def test_subscribers_and_queryables_are_declared_again_once_the_link_is_back() -> None:
    """The router goes and comes back on the same endpoint: once the node's link is back, each
    of its subscribers and queryables is declared again, and each message and query is then
    answered once, not twice."""
    got: list[bytes] = []
    with EmbeddedRouter() as r, zenoh.open(client_config([r.endpoint])) as session:
        node = _Host("camnode[0..2]", RUN, "forward")
        node.session, node.n = session, 3
        node._decls.append(session.info.declare_transport_events_listener(node._on_transport))
        try:
            node.subscribe("control", wire.control_key(RUN), lambda k, p, rx: got.append(p))
            node.queryable("host", wire.host_key(RUN, 0),
                           lambda: wire.encode(wire.make_host(RUN, [0], [1, 2])))
            port = r.port
            r.close()
            wait_until(lambda: node.link.recent(), 20.0, "the link's loss")
            with EmbeddedRouter(port=port) as again, \
                    zenoh.open(client_config([again.endpoint])) as other:
                wait_until(lambda: node.counts.get("redeclared") == 2, 20.0,
                           "the declarations again")
                for payload in (b"a", b"b", b"c"):
                    other.put(wire.control_key(RUN), payload)
                wait_until(lambda: b"c" in got, 20.0, "the messages")
                replies = list(other.get(wire.host_key(RUN, 0), timeout=5.0,
                                         consolidation=zenoh.ConsolidationMode.NONE))
        finally:
            node.close()
    assert got == [b"a", b"b", b"c"]
    assert len([rep for rep in replies if rep.ok is not None]) == 1


NODE_SCRIPT = """
import signal
import sys
from camsel.runtime import Node

class Coordinator(Node):
    role = "coordinator"

node = Coordinator("coordinator", "rs", None)
node.start([sys.argv[1]])
print("up", flush=True)
node.run_until_stopped()
node.close()
ignored = all(signal.getsignal(s) is signal.SIG_IGN for s in (signal.SIGTERM, signal.SIGINT))
print("stopped", "ignoring" if ignored else "handling", flush=True)
"""


def test_a_burst_of_terms_stops_a_node_cleanly(tmp_path) -> None:
    """Many TERMs in a row (the launcher's and the kernel's parent-death signal can both come):
    the node stops cleanly and exits 0, and ignores more once closed. (The deadlock this guards
    against, a handler that interrupts its own Event.set() and then waits on that Event's lock,
    needs a signal to land inside that window; Python coalesces pending signals, so a burst does
    not force it. It was seen once in the full suite, and is excluded by construction: the
    handler takes no lock.)"""
    procs = Procs()
    try:
        with EmbeddedRouter() as r:
            proc = procs.start([sys.executable, "-c", NODE_SCRIPT, r.endpoint], pipe=True,
                               log=tmp_path / "node.log")
            assert first_line(proc, 30) == "up"
            for _ in range(300):
                try:
                    os.kill(proc.pid, signal.SIGTERM)
                except ProcessLookupError:  # already gone: it stopped on an early one
                    break
            out, _ = proc.communicate(timeout=30)
        assert proc.returncode == 0, (proc.returncode, (tmp_path / "node.log").read_text()[-800:])
        # Closed, it ignores TERM and INT: at exit Python would put their default action back,
        # and a TERM of the burst landing then killed the node (exit -15) in a parallel run.
        assert out.strip() == "stopped ignoring"
    finally:
        assert procs.stop_all() == []


EXIT_SCRIPT = """
import sys
import threading
import time

import zenoh

from camsel.process import run_and_exit
from camsel.zconf import client_config

inside = threading.Event()


def on_sample(sample):
    inside.set()
    time.sleep(30)  # one of Zenoh's threads inside Python when the process ends


def main():
    global session, sub
    session = zenoh.open(client_config([sys.argv[1]]))
    sub = session.declare_subscriber("camsel/exit/**", on_sample)
    session.put("camsel/exit/a", b"x")
    assert inside.wait(20)
    print("written without a newline", end="")
    return int(sys.argv[2])


run_and_exit(main)
"""


@pytest.mark.parametrize("code", [0, 7])
def test_a_node_process_exits_with_its_code_whatever_zenohs_threads_do(tmp_path, code) -> None:
    """A node process ends through ``run_and_exit``: its exit code and everything it wrote come
    out, and its end does not wait on Zenoh's threads. Here one of them is inside a Python
    callback, on a session left open, when ``main`` returns: the interpreter's own exit would
    wait on it for good (zenoh 1.10), and a thread entering Python while the interpreter
    finalises would abort the process (SIGABRT)."""
    with EmbeddedRouter() as r:
        proc = subprocess.run([sys.executable, "-c", EXIT_SCRIPT, r.endpoint, str(code)],
                              capture_output=True, text=True, timeout=60)
    assert (proc.returncode, proc.stdout) == (code, "written without a newline"), proc.stderr[-800:]


def test_run_and_exit_gives_the_code_of_an_error_or_a_system_exit() -> None:
    """An exception: its traceback on stderr and exit 1; ``sys.exit(2)`` (argparse's errors):
    2; ``sys.exit("words")``: the words on stderr and exit 1; ``None``: 0."""
    cases = {"raise ValueError('bad input')": (1, "ValueError: bad input"),
             "sys.exit(2)": (2, ""), "sys.exit('words')": (1, "words"), "return None": (0, "")}
    for body, (want, err) in cases.items():
        script = ("import sys\nfrom camsel.process import run_and_exit\n"
                  f"def main():\n    {body}\nrun_and_exit(main)\n")
        proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                              timeout=60)
        assert proc.returncode == want and err in proc.stderr, (body, proc.returncode, proc.stderr)


def test_run_and_exit_without_a_standard_output_or_error() -> None:
    """A process started with fd 1 or 2 closed (Python then sets sys.stdout / sys.stderr to None)
    still exits with main's code, an error's 1 included: nothing to flush or print to is not an
    error of its own."""
    import os

    for body, want in (("return 5", 5), ("raise ValueError('bad')", 1), ("sys.exit('why')", 1)):
        script = ("import sys\nfrom camsel.process import run_and_exit\n"
                  f"def main():\n    {body}\nrun_and_exit(main)\n")
        for fd in (1, 2):
            proc = subprocess.run([sys.executable, "-c", script], capture_output=fd == 1,
                                  timeout=60, preexec_fn=lambda fd=fd: os.close(fd))
            assert proc.returncode == want, (body, fd, proc.returncode, proc.stderr)
