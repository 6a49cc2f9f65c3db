"""A router that dies and comes back on the same endpoint: the nodes reconnect by themselves.

`camsel router` runs as its own process (a stand-in for the router host); it is SIGKILLed and
started again on the same port. Zenoh clients reconnect on their own (camsel.zconf: retry every
<= 1 s, forever) and re-declare their subscribers, queryables and liveliness tokens; the take goes
on and the frames lost while the router was away are counted in results.json. Loopback only,
free ports, every process in its own process group and stopped by group in a finally block.
"""

from __future__ import annotations

import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh
from _procs import Procs, first_line

from camsel import zconf
from camsel.rigio import load_rig
from camsel.zconf import client_config, free_port
from sim.simulate import RunParams, simulate_frames

pytestmark = pytest.mark.integration

REPO = Path(__file__).resolve().parents[1]
LINE_TIMEOUT_S = 30.0
TAKE_TIMEOUT_S = 150.0
OUTAGE_S = 2.0  # how long the router stays dead: the fault itself, not a synchronisation





def _router(procs: Procs, endpoint: str) -> subprocess.Popen:
    """`camsel router --listen ENDPOINT` as its own process, returned once it listens."""
    p = procs.start([sys.executable, "-m", "camsel_cli.cli", "router", "--listen", endpoint], pipe=True,
                    cwd=REPO)
    assert first_line(p, LINE_TIMEOUT_S) == f"router listening on {endpoint}"
    return p


def _kill(p: subprocess.Popen) -> None:
    os.killpg(p.pid, signal.SIGKILL)
    p.wait(timeout=10.0)


class Tokens:
    """Liveliness tokens under a key, as PUT/DELETE events, for waiting on a change."""

    def __init__(self, session: zenoh.Session, key: str) -> None:
        self.alive: set[str] = set()
        self.cond = threading.Condition()
        self.sub = session.liveliness().declare_subscriber(key, self._on, history=True)

    def _on(self, sample: zenoh.Sample) -> None:
        with self.cond:
            key = str(sample.key_expr)
            (self.alive.add if sample.kind == zenoh.SampleKind.PUT else self.alive.discard)(key)
            self.cond.notify_all()

    def wait(self, pred, timeout: float) -> bool:
        with self.cond:
            return self.cond.wait_for(lambda: pred(self.alive), timeout=timeout)


def test_client_redeclares_everything_after_router_restart(procs):
    """A client session rejoins a restarted router by itself, with its subscriber, queryable and
    liveliness token declared again (zenoh does it; camsel.zconf only shortens the retry)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = _router(procs, endpoint)
    got: queue.Queue[bytes] = queue.Queue()
    with zenoh.open(client_config([endpoint])) as a, zenoh.open(client_config([endpoint])) as b:
        sub = a.declare_subscriber("camsel-test/rc/data", lambda s: got.put(s.payload.to_bytes()))
        qbl = a.declare_queryable("camsel-test/rc/q", lambda q: q.reply("camsel-test/rc/q", b"answer"))
        token = a.liveliness().declare_token("camsel-test/rc/tok/a")
        tokens = Tokens(b, "camsel-test/rc/tok/**")
        pub = b.declare_publisher("camsel-test/rc/data")
        up = {"camsel-test/rc/tok/a"}
        assert tokens.wait(lambda s: s == up, 10.0)

        def answers() -> list[bytes]:
            return [r.ok.payload.to_bytes() for r in b.get("camsel-test/rc/q", timeout=2.0) if r.ok]

        assert answers() == [b"answer"]
        _kill(router)
        # The router's TCP end closed: b sees a's token go at once (no lease to wait).
        assert tokens.wait(lambda s: not s, 10.0), "token still listed after the router died"
        assert answers() == []
        time.sleep(OUTAGE_S)
        t_up = time.monotonic()
        router = _router(procs, endpoint)
        assert tokens.wait(lambda s: s == up, 15.0), "token not declared again after the restart"
        rejoin_s = time.monotonic() - t_up
        assert answers() == [b"answer"], "queryable not declared again"
        while not got.empty():
            got.get_nowait()
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline:  # the subscriber's route may trail the token's
            pub.put(b"after")
            try:
                assert got.get(timeout=0.2) == b"after"
                break
            except queue.Empty:
                continue
        else:
            pytest.fail("subscriber not declared again after the router restart")
        for d in (pub, tokens.sub, token, qbl, sub):
            d.undeclare()
    # Retry capped at 1 s: well under zenoh's 4 s; generous for a loaded box.
    assert rejoin_s < 10.0, rejoin_s


def test_take_survives_router_restart(procs, tmp_path):
    """`camsel launch --router EXT` (real time): the router is killed mid-take and restarted on
    the same port; every node reconnects by itself, the trees of later frames are whole again and
    equal the offline trees, and the frames lost in between are counted, not hidden."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = _router(procs, endpoint)
    n, frames, rate = 4, 150, 10.0
    out = tmp_path / "take"
    launch = procs.start([sys.executable, "-m", "camsel_cli.cli", "launch", "--router", endpoint,
                          "--insecure", "--cameras", str(n), "--markers", "30", "--frames", str(frames),
                          "--rate", str(rate), "--save-trees", "--startup-timeout", "60",
                          "--out", str(out)], cwd=REPO, log=tmp_path / "launch.txt")
    trees_file = out / "trees.jsonl"

    def trees_in() -> int:
        return len(trees_file.read_text().splitlines()) if trees_file.exists() else 0

    try:
        deadline = time.monotonic() + 90.0
        while trees_in() < 20:  # a polled condition with a deadline: the sim streams its trees
            assert launch.poll() is None, f"launch exited early ({launch.returncode})"
            assert time.monotonic() < deadline, "no 20 trees within 90 s"
            time.sleep(0.1)
        before = trees_in()
        _kill(router)
        time.sleep(OUTAGE_S)
        router = _router(procs, endpoint)
        code = launch.wait(timeout=TAKE_TIMEOUT_S)
    finally:
        pids = out / "pids.json"
        if pids.exists():
            procs.extra_groups |= set(json.loads(pids.read_text()).values())
    assert code == 0, (out / "logs" / "sim.log").read_text()[-2000:]
    result = json.loads((out / "results.json").read_text())
    assert result["status"] == "complete"
    take, trees = result["latency"]["take"], result["trees"]
    assert take["total"] == frames == len(trees)
    # Frames lost while the router was away are counted, and the counts add up to the take.
    no_tree = sum(t is None for t in trees)
    assert no_tree > 0, "the outage cost no frame: was the router really down?"
    assert take["skipped"] + take["no_tree"] == no_tree, take
    assert take["kept"] + take["partial"] + take["late"] + no_tree == frames, take
    assert result["faults"]["frames_without_coordinator"] == take["skipped_by_reason"]["no_coordinator"]
    # The sim saw every node go and come back (ready tokens), in that order, and says why: its
    # link to the router went (none of them left), in results.json and in launch's fault lines.
    events = result["faults"]["events"]
    for node in [f"camnode/{j}" for j in range(n)] + ["coordinator/0"]:
        seen = [(e["ready"], e["cause"]) for e in events if e["node"] == node]
        assert seen[:2] == [(False, "router"), (True, "router")], (node, seen)
    said = (tmp_path / "launch.txt").read_text()
    assert (f"fault: the link to the router went (the router restarted, or the link was cut) "
            f"at {events[0]['t_s']:g} s (frame {events[0]['frame']}): {n + 1} node(s) seemed to "
            f"leave, {n + 1} came back by ") in said, said[-3000:]
    # Trees resumed: after the last frame without one, trees again, and those with no camera
    # missing (a loaded box may still make some camera's rows late now and then) equal the
    # offline computation of the same frames.
    last_gap = max(t for t in range(frames) if trees[t] is None)
    assert last_gap < frames - 20, f"trees did not resume: last frame without a tree {last_gap}"
    late = {t for g in result["faults"]["cameras_missing"] for t in range(g["first"], g["last"] + 1)}
    resumed = [t for t in range(last_gap + 1, frames) if trees[t] is not None]
    # Partial frames (a camera's rows made without a neighbour's table, which the reconnecting
    # nodes see at different moments) are flagged as such, and left out like missing cameras.
    by_frame = {f["frame"]: f for f in result["frames"]}
    late |= {t for t, f in by_frame.items() if f.get("partial")}
    whole = [t for t in resumed if t not in late]
    assert len(whole) >= len(resumed) // 2, result["faults"]["cameras_missing"]
    offline = [r.tree for r in simulate_frames(RunParams(**result["params"]),
                                               load_rig(out / "rig.json"))]
    for t in [*(t for t in range(min(before, 10)) if t not in late), *whole]:
        assert json.dumps(trees[t], sort_keys=True) == json.dumps(offline[t], sort_keys=True), \
            (t, by_frame.get(t))


@pytest.mark.parametrize("name", ["zenoh-node.json5", "zenoh-router.json5", "zenohd-multihost.json5"])
def test_deploy_configs_carry_the_lease(name):
    """The documented configs (and a zenohd started from them) use camsel's lease, so a cut link
    is noticed as fast on a real router host as with `camsel router`; the node's also the retry."""
    conf = zconf.load_config(REPO / "deploy" / name)
    ours = zconf.client_config(["tcp/127.0.0.1:7447"]) if "node" in name \
        else zconf.router_config(["tcp/127.0.0.1:7447"])
    for key in ("transport/link/tx/lease", "transport/link/tx/keep_alive"):
        assert json.loads(conf.get_json(key)) == json.loads(ours.get_json(key)), key
    assert json.loads(ours.get_json("transport/link/tx/lease")) == zconf.LEASE_MS
    if "node" in name:
        assert json.loads(conf.get_json("connect/retry")) == json.loads(ours.get_json("connect/retry"))
