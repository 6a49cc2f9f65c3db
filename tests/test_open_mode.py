"""An open take (no access control) that cannot be fooled silently (SPEC §10, docs/protocol.md §9).

Unit tests: the frame gate's bounds, the stop token, the stamp clock a node is given, an error
inside a handler. Integration: one short lock-step take per attack by a plain Zenoh client on the
take's router — a stop without the take's token, trees from a session other than the
coordinator's (at the sim, and after a camera's rows), relay bundles from another session, frame
and input messages from the future — each take must still equal the offline run, with the attack
counted under its reason in results.json; in real time (marked realtime), a stop without the
token and frames from the future, each take played whole.
"""

from __future__ import annotations

import json
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from test_faults import Take
from test_fuzz import canon, drop_reasons, offline_trees, run_launch, simulate_json
from test_node_state import camnode, input_of, world  # noqa: F401 — world is a fixture

from camsel import wire
from camsel.clock import Clock
from camsel.runspec import RunSpec
from camsel.runtime import Node, StallWatch
from camsel.trust import AHEAD_SLACK, FrameGate
from camsel.zconf import EmbeddedRouter, client_config
from coordinator.tree import association_tree
from sim.simulate import RunParams

RUN = "state"  # test_node_state's run id
MS = 1_000_000


# ---- the frame gate ------------------------------------------------------------------------

def test_gate_refuses_frames_past_the_take() -> None:
    gate = FrameGate(frames=10)  # no rate, no slack: only the frame count bounds
    assert gate.admit(0, 0) and gate.admit(9, 0)
    assert not gate.admit(10, 0) and not gate.admit(10**6, 0)
    assert gate.newest == 9


def test_gate_follows_the_rate_from_the_newest_frame() -> None:
    gate = FrameGate(frames=10**6, rate_hz=100.0, slack=AHEAD_SLACK)
    assert gate.admit(50, 0)  # the first frame seen: anything below the frame count
    assert not gate.admit(50 + AHEAD_SLACK + 1, 0)  # at once: at most the slack further
    assert gate.admit(50 + AHEAD_SLACK, 0)
    newest = 50 + AHEAD_SLACK
    # 2 s later the sim can have sent 200 more frames (a stall it catches up on): admitted
    assert gate.limit(2_000_000_000) == newest + AHEAD_SLACK + 200
    assert gate.admit(newest + 200, 2_000_000_000)
    assert not gate.admit(newest + 200 + AHEAD_SLACK + 1, 2_000_000_000)
    assert gate.admit(3, 2_000_000_000)  # an older frame is never refused (late, not forged)


def test_default_gate_admits_every_frame() -> None:
    gate = FrameGate()
    assert all(gate.admit(t, 0) for t in (5, 10**9, 0))


def test_camnode_drops_an_input_from_the_future_and_keeps_its_frames(world) -> None:  # noqa: F811
    _, _, frame = world
    node = camnode(world, [0, 1])
    node.gate = FrameGate(frames=20, rate_hz=120.0, slack=AHEAD_SLACK)
    now = 10**12
    node._on_input(wire.input_key(RUN, 0), input_of(frame, 2, [0, 1], now, 100 * MS), now)
    for t in (10**6, 20, 2 + AHEAD_SLACK + 1):  # past the take; past the newest by > the slack
        node._on_input(wire.input_key(RUN, 0), input_of(frame, t, [0, 1], now, 100 * MS), now)
    assert node.drops.count("input/future") == 3
    node._on_input(wire.input_key(RUN, 0), input_of(frame, 3, [0, 1], now, 100 * MS), now + MS)
    assert node.stats["frames"] == 2 and node.stats["skip:stale"] == 0  # frame 3 was computed
    assert [m["frame"] for m in node.tables_pub.sent] == [2, 3]


# ---- the stop token, the clock, errors -----------------------------------------------------

class Bare(Node):
    role = "coordinator"


def control(cmd: str = "stop", **args: str) -> bytes:
    return wire.encode(wire.make_control("tok", cmd, args))


def test_a_stop_needs_the_takes_token() -> None:
    node = Bare("coordinator", "tok")
    node.take_token = "ab" * 16
    node._on_control("camsel/tok/control", control(), 0)
    node._on_control("camsel/tok/control", control(token="cd" * 16), 0)
    assert not node.stop.is_set() and node.drops.count("control/bad_token") == 2
    node._on_control("camsel/tok/control", control(token="ab" * 16), 0)
    assert node.stop.is_set()


def test_run_specs_get_a_fresh_token_and_files_keep_theirs(tmp_path: Path) -> None:
    a = RunSpec(run="r", rig="rig.json", params=RunParams())
    b = RunSpec(run="r", rig="rig.json", params=RunParams())
    assert len(a.token) == 32 and int(a.token, 16) >= 0 and a.token != b.token
    assert a == b  # the token is no setting of the run
    assert RunSpec.load(a.save(tmp_path / "run.json")).token == a.token
    data = a.to_dict()
    del data["token"]
    assert RunSpec.from_dict(data).token is None  # read by every process: none made up
    with pytest.raises(Exception, match="token"):
        RunSpec.from_dict({**a.to_dict(), "token": "not hex"})


def test_a_node_stamps_with_the_clock_it_is_given(world) -> None:  # noqa: F811
    rig, _, frame = world
    fake = Clock()
    fake.now_ns = lambda: 777  # every read of this node's clock
    node = camnode(world, [2], exchange="mesh")
    node.clock = fake
    node._on_input(wire.input_key(RUN, 2), input_of(frame, 0, [2], 0, 10**15), 5)
    (tables,) = node.tables_pub.sent
    assert tables["stamps"]["table_pub"] == 777
    assert node.slots[0].overlap_done[2] == 777


def test_an_error_in_a_handler_is_a_drop_with_its_reason() -> None:
    node = Bare("coordinator", "tok")
    node.error("tree", RuntimeError("Undeclared publisher"))
    assert node.counters()["drop:tree/error"] == 1


# ---- integration: attacks on a real open take ---------------------------------------------

N, FRAMES = 4, 12
ARGS = ["--cameras", str(N), "--markers", "40", "--frames", str(FRAMES), "--seed", "5"]


class Attacker:
    """A plain client on the take's router: ``on(kind, msg, session)`` runs on each real message
    of the run (its own are never seen: REMOTE publishers)."""

    def __init__(self, endpoint: str, run: str, on) -> None:
        self.run, self.on, self.sent = run, on, 0
        self.lock = threading.Lock()
        self.session = zenoh.open(client_config([endpoint]))
        self.pubs: dict[str, zenoh.Publisher] = {}
        self.sub = self.session.declare_subscriber(wire.run_wildcard(run), self._seen,
                                                   allowed_origin=zenoh.Locality.REMOTE)

    def put(self, key: str, msg: dict) -> None:
        pub = self.pubs.get(key)
        if pub is None:
            pub = self.pubs[key] = self.session.declare_publisher(
                key, allowed_destination=zenoh.Locality.REMOTE)
        pub.put(wire.encode(msg))
        self.sent += 1

    def _seen(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        kind = key.split("/")[2]
        if kind not in ("frame", "input", "tree", "rows"):
            return
        try:
            msg = wire.decode(sample.payload.to_bytes())
        except wire.WireError:
            return
        with self.lock:
            self.on(self, kind, key, msg)

    def close(self) -> None:
        self.sub.undeclare()
        for p in self.pubs.values():
            p.undeclare()
        self.session.close()


async def attacked_take(tmp_path: Path, run: str, on, *extra: str
                        ) -> tuple[dict, dict[str, int], int]:
    """A lock-step open take (plus launch options ``extra``) under ``on``'s attack that must
    equal the offline run, every frame kept; its drops summed by reason over every process, and
    how many forgeries were sent."""
    with EmbeddedRouter() as router:
        attacker = Attacker(router.endpoint, run, on)
        try:
            code, out, err = await run_launch(
                tmp_path, *ARGS, "--pace", "lockstep", "--run-id", run, "--router", router.endpoint,
                "--insecure", "--restart", "never", "--save-trees", "--json", *extra, timeout=90)
        finally:
            attacker.close()
    assert code == 0, err[-3000:]
    full = json.loads((tmp_path / "results.json").read_text())
    assert full["status"] == "complete", full.get("status")
    assert full["latency"]["take"]["kept"] == FRAMES, full["latency"]["take"]
    assert canon(json.loads(out)["levels"]) == canon(simulate_json(ARGS)["levels"])
    assert [canon(t) for t in full["trees"]] == [canon(t) for t in offline_trees(tmp_path)]
    return full, drop_reasons(full), attacker.sent


@pytest.mark.integration
async def test_a_stop_without_the_token_is_dropped_by_every_node(tmp_path: Path) -> None:
    def on(a: Attacker, kind: str, key: str, msg: dict) -> None:
        if kind == "tree" and msg["frame"] in (1, 2):  # mid-take: a stop as the sim sends it
            a.put(wire.control_key(a.run), wire.make_control(a.run, "stop"))

    full, reasons, sent = await attacked_take(tmp_path, "open-stop", on)
    assert sent >= 1
    by_process = full["drops"]["by_process"]
    for proc in ("sim", "coordinator/0", *(f"camnode/{j}" for j in range(N))):
        assert by_process.get(proc, {}).get("control/bad_token", 0) >= 1, (proc, by_process)


@pytest.mark.integration
async def test_a_stop_with_the_token_cuts_the_take_short_and_says_so(tmp_path: Path) -> None:
    """A stop that carries the take's token (read from the take's run.json, as an operator's
    tool would) is obeyed: the take ends early, exit 1, and results.json says cut_short, where
    and why, with the frames played kept."""
    run = "open-tokened-stop"

    def on(a: Attacker, kind: str, key: str, msg: dict) -> None:
        if kind == "tree" and msg["frame"] == 2 and not a.sent:
            token = json.loads((tmp_path / "run.json").read_text())["token"]
            a.put(wire.control_key(a.run), wire.make_control(a.run, "stop", {"token": token}))

    with EmbeddedRouter() as router:
        attacker = Attacker(router.endpoint, run, on)
        try:
            code, _, err = await run_launch(
                tmp_path, *ARGS, "--frames", "400", "--pace", "lockstep", "--run-id", run,
                "--router", router.endpoint, "--insecure", "--restart", "never", timeout=90)
        finally:
            attacker.close()
    assert attacker.sent == 1
    assert code == 1, err[-3000:]
    full = json.loads((tmp_path / "results.json").read_text())
    take = full["latency"]["take"]
    stopped = take["skipped_by_reason"]["stopped"]
    assert full["status"] == "cut_short" and 0 < stopped < 400 - 2, (full["status"], take)
    assert full["reason"] == (f"stopped by a control message at frame {400 - stopped} "
                              f"({stopped} frames not played)")
    assert take["kept"] >= 3  # frames 0..2 at least were played and scored
    assert "take cut short (stopped by a control message" in err


@pytest.mark.integration
async def test_trees_from_another_session_are_dropped_by_the_sim(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    C = rng.random((N, N))
    forged = association_tree(C + C.T, "max")  # not the take's tree: it would score otherwise

    def on(a: Attacker, kind: str, key: str, msg: dict) -> None:
        if kind == "frame":  # the moment a frame goes out, its tree, before the real one
            a.put(wire.tree_key(a.run), wire.make_tree(a.run, msg["frame"], forged, [], 0,
                                                       msg["due_ns"], msg["budget_ns"]))

    full, reasons, sent = await attacked_take(tmp_path, "open-trees", on)
    assert sent >= FRAMES
    assert full["drops"]["by_process"]["sim"].get("tree/wrong_sender", 0) >= sent, reasons


@pytest.mark.integration
async def test_frames_from_the_future_are_dropped_not_the_newest(tmp_path: Path) -> None:
    def on(a: Attacker, kind: str, key: str, msg: dict) -> None:
        if kind in ("frame", "input") and msg["frame"] < 3:  # each far ahead, and just past the take
            for t in (msg["frame"] + 10**6, FRAMES + 5):
                a.put(key, {**msg, "frame": t})

    full, reasons, sent = await attacked_take(tmp_path, "open-future", on)
    assert sent > 0
    assert reasons.get("frame/future", 0) >= 6, reasons  # 2 forgeries of each of frames 0..2
    assert reasons.get("input/future", 0) >= 6 * N, reasons  # the same of each camera's input


@pytest.mark.integration
async def test_trees_from_another_session_do_not_end_a_cameras_frame(tmp_path: Path) -> None:
    """A tree forged the moment a camera's rows go out (so it comes after them, where a tree
    ends the camera's frame) is refused by every camnode as not from the coordinator's session.
    Every frame but the last is attacked: the last frame's forgery races the real tree, and the
    take's stop behind it, to the cameras (a camera that has stopped counts nothing)."""
    forged = association_tree(np.ones((N, N)) - np.eye(N), "max")
    seen: set[int] = set()

    def on(a: Attacker, kind: str, key: str, msg: dict) -> None:
        if kind == "rows" and 0 <= msg["frame"] < FRAMES - 1 and msg["frame"] not in seen:
            seen.add(msg["frame"])
            a.put(wire.tree_key(a.run), wire.make_tree(a.run, msg["frame"], forged, [], 0,
                                                       msg["due_ns"], msg["budget_ns"]))

    full, reasons, sent = await attacked_take(tmp_path, "open-cam-trees", on)
    assert sent == FRAMES - 1
    by_process = full["drops"]["by_process"]
    for proc in (f"camnode/{j}" for j in range(N)):  # every forgery reached every camera
        assert by_process.get(proc, {}).get("tree/wrong_sender", 0) == sent, (proc, by_process)


@pytest.mark.integration
async def test_bundles_from_another_session_are_dropped_by_the_cameras(tmp_path: Path) -> None:
    """A bundle of empty tables for every other camera, forged on each camnode process's own
    bundle key the moment its input goes out (before the relay's): taken, it would end the
    camera's wait with nothing in it and change the rows; refused, the take equals simulate."""
    empty = (np.zeros(0, dtype=np.int64), np.zeros(0))

    def on(a: Attacker, kind: str, key: str, msg: dict) -> None:
        if kind == "input":
            h, others = msg["cam"], [k for k in range(N) if k not in msg["cams"]]
            a.put(wire.bundle_key(a.run, h), wire.make_bundle(
                a.run, msg["frame"], h, others, [empty] * len(others), [0] * len(others),
                [0] * len(others), [0] * len(others), msg["due_ns"], msg["budget_ns"]))

    # The relay's bundles: forward exchange (auto is mesh for these 4 processes).
    full, reasons, sent = await attacked_take(tmp_path, "open-bundles", on, "--exchange", "forward")
    assert sent == FRAMES * N  # one per frame and camnode process (one camera each)
    by_process = full["drops"]["by_process"]
    for j in range(N):
        assert by_process.get(f"camnode/{j}", {}).get("bundle/wrong_sender", 0) == FRAMES, \
            (j, by_process)


async def realtime_take(tmp_path: Path, run: str, on) -> tuple[dict, dict[str, int], int]:
    """:func:`attacked_take` in real time (10 Hz): every frame played and the take complete; its
    results.json, drops summed by reason, and how many forgeries were sent. Whether each frame
    kept its budget depends on the machine's load: the callers bound what the attack could do."""
    with EmbeddedRouter() as router:
        attacker = Attacker(router.endpoint, run, on)
        try:
            code, _, err = await run_launch(
                tmp_path, *ARGS, "--rate", "10", "--run-id", run, "--router", router.endpoint,
                "--insecure", "--restart", "never", "--save-trees", timeout=90)
        finally:
            attacker.close()
    assert code == 0, err[-3000:]
    full = json.loads((tmp_path / "results.json").read_text())
    take = full["latency"]["take"]
    assert full["status"] == "complete" and take["total"] == FRAMES, (full["status"], take)
    assert take["skipped_by_reason"]["stopped"] == 0, take
    return full, drop_reasons(full), attacker.sent


@pytest.mark.integration
@pytest.mark.realtime
async def test_a_stop_without_the_token_in_real_time_plays_the_whole_take(tmp_path: Path) -> None:
    def on(a: Attacker, kind: str, key: str, msg: dict) -> None:
        if kind == "tree" and msg["frame"] in (1, 2):
            a.put(wire.control_key(a.run), wire.make_control(a.run, "stop"))

    full, reasons, sent = await realtime_take(tmp_path, "open-rt-stop", on)
    assert sent >= 1
    for proc in ("sim", "coordinator/0", *(f"camnode/{j}" for j in range(N))):
        assert full["drops"]["by_process"].get(proc, {}).get("control/bad_token", 0) >= 1, proc


@pytest.mark.integration
@pytest.mark.realtime
async def test_frames_from_the_future_in_real_time_make_no_partial_trees(tmp_path: Path) -> None:
    """Taken as the newest frame, one input far ahead made each camera skip every real input
    after it as stale: every later tree lacked its rows. Refused, the cameras' rows are in the
    trees (a loaded machine may still make a few late), and every tree kept equals the offline
    tree of its frame."""
    def on(a: Attacker, kind: str, key: str, msg: dict) -> None:
        if kind in ("frame", "input") and msg["frame"] < 3:
            for t in (msg["frame"] + 10**6, FRAMES + 5):
                a.put(key, {**msg, "frame": t})

    full, reasons, sent = await realtime_take(tmp_path, "open-rt-future", on)
    assert reasons.get("frame/future", 0) >= 6 and reasons.get("input/future", 0) >= 6 * N, reasons
    take = full["latency"]["take"]
    lacking = take["partial_by_cause"]["cameras_missing"] + take["late_by_cause"]["cameras_missing"]
    assert lacking <= FRAMES // 4, take  # the forgery's doing: every frame from 3 on
    offline = [canon(t) for t in offline_trees(tmp_path)]
    kept = [t for t, tree in enumerate(full["trees"]) if tree is not None
            and not full["raw"]["partial"][t]]
    assert len(kept) >= FRAMES // 2, take
    assert all(canon(full["trees"][t]) == offline[t] for t in kept)


# ---- true fault records ---------------------------------------------------------------------

def test_stall_watch_says_when_this_process_stalled() -> None:
    watch = StallWatch(threshold_s=1.5, after_s=2.0)
    assert not watch.recent()  # not started: never
    watch._thread = threading.current_thread()  # as started, its beats set by hand below
    now = time.monotonic()
    watch._beat = now
    assert not watch.recent()
    watch._beat = now - 1.6  # no beat for longer than the threshold: stalled now
    assert watch.recent()
    watch._beat, watch._stall_end = now, now - 1.0  # resumed a second ago
    assert watch.recent()
    watch._stall_end = now - 2.5
    assert not watch.recent()


@pytest.mark.integration
def test_the_sims_own_session_timing_out_is_recorded_as_that(tmp_path: Path) -> None:
    """The sim stopped (SIGSTOP) past its session's lease: the router drops its session, and
    every node's ready token goes and comes back in the sim's view. Each of those events says
    its cause is the sim's own session, not the node."""
    take = Take(tmp_path, "--cameras", "3", "--markers", "30", "--frames", "80", "--rate", "10",
                "--seed", "2", "--restart", "never")
    try:
        assert take.ready.wait(120), "".join(take.err)
        take.wait_trees(5)
        take.kill("sim", signal.SIGSTOP)
        # The stall is the stimulus: longer than the 2 s lease, so the router drops the session.
        time.sleep(3.5)
        take.kill("sim", signal.SIGCONT)
        code, full = take.finish()
        said = take.proc.stdout.read()
    finally:
        take.close()
    events = full["faults"]["events"]
    assert events, full["faults"]
    assert {e["cause"] for e in events} == {"own_session"}, events
    assert {e["node"] for e in events if not e["ready"]} >= {"coordinator/0", "camnode/0"}
    first = events[0]  # one burst, one line: launch says whose fault it was
    assert (f"fault: the sim's own session timed out (the sim stalled past its lease) at "
            f"{first['t_s']:g} s (frame {first['frame']}): ") in said, said


# ---- the tracked sender, on a real router ---------------------------------------------------

class SimSide(Node):
    role = "sim"


def _await(cond, timeout: float = 10.0) -> bool:
    """Poll ``cond`` until true or ``timeout`` (a Zenoh callback of another session sets it)."""
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)
    return True


def _coordinator_report(run: str) -> bytes:
    """A valid ``stats`` answer of coordinator 0 (what a tracking node learns its session from)."""
    return wire.encode(wire.make_report(run, "coordinator", 0, {}, 0.0, 1.0, ["frame_rx"], [],
                                        np.zeros((0, 1), dtype=np.int64)))


def _a_tree(run: str) -> bytes:
    """A valid tree message of frame 0 (3 cameras)."""
    return wire.encode(wire.make_tree(run, 0, association_tree(np.ones((3, 3)) - np.eye(3)), [],
                                      0, 0, 1))


@pytest.mark.integration
def test_a_subscription_from_a_role_takes_only_its_tracked_session() -> None:
    run = "trusted"
    report = _coordinator_report(run)
    tree = _a_tree(run)
    got: list[int] = []
    with EmbeddedRouter() as router, zenoh.open(client_config([router.endpoint])) as coord, \
            zenoh.open(client_config([router.endpoint])) as other:
        node = SimSide("sim", run)
        try:
            node.session = zenoh.open(client_config([router.endpoint]))  # no signal handlers
            node.subscribe("tree", wire.tree_key(run), lambda k, p, rx: got.append(len(p)),
                           from_role="coordinator")
            coord.declare_queryable(wire.stats_key(run, "coordinator", 0),
                                    lambda q: q.reply(q.key_expr, report))
            token = coord.liveliness().declare_token(wire.ready_key(run, "coordinator", 0))
            assert node.senders.wait_learnt("coordinator", 1, 10)
            assert node.senders.session_of("coordinator") == str(coord.zid())
            pub = coord.declare_publisher(wire.tree_key(run))
            pub.put(tree, source_info=zenoh.SourceInfo(pub.id, 0))  # as runtime publishers do
            assert _await(lambda: len(got) == 1)
            other.put(wire.tree_key(run), tree)  # another session, no source_info
            forged = other.declare_publisher(wire.tree_key(run))
            forged.put(tree, source_info=zenoh.SourceInfo(forged.id, 0))  # its own session's id
            assert _await(lambda: node.drops.count("tree/wrong_sender") == 2)
            # A second session answering as the coordinator: the tracked one is unknown now
            other.declare_queryable(wire.stats_key(run, "coordinator", 0),
                                    lambda q: q.reply(q.key_expr, report))
            # Both answer a get before the token comes again (the second queryable's declaration
            # reaches the router on another link than the node's get).
            stats = wire.stats_key(run, "coordinator", 0)
            none = zenoh.ConsolidationMode.NONE
            assert _await(lambda: len([r for r in coord.get(stats, timeout=2.0, consolidation=none)
                                       if r.ok]) == 2)
            token.undeclare()
            token = coord.liveliness().declare_token(wire.ready_key(run, "coordinator", 0))
            assert node.senders.wait_learnt("coordinator", 2, 10)
            assert node.senders.session_of("coordinator") is None
            assert node.drops.count("stats/coordinator_sessions") == 1
            pub.put(tree, source_info=zenoh.SourceInfo(pub.id, 0))
            assert _await(lambda: node.drops.count("tree/wrong_sender") == 3)
            assert len(got) == 1
        finally:
            node.close()


@pytest.mark.integration
def test_messages_that_come_while_the_session_is_learnt_wait_for_it() -> None:
    """A (re)started coordinator's first messages can come before the answer that names its
    session (a restarted coordinator's first bundle was refused so, and a camera's rows of that
    frame were partial): they are held until the session is known, then taken if they came from
    it and refused if not."""
    run = "trusted-hold"
    report = _coordinator_report(run)
    tree = _a_tree(run)
    got: list[int] = []
    queries: list[zenoh.Query] = []
    with EmbeddedRouter() as router, zenoh.open(client_config([router.endpoint])) as coord, \
            zenoh.open(client_config([router.endpoint])) as other:
        node = SimSide("sim", run)
        try:
            node.session = zenoh.open(client_config([router.endpoint]))
            pings: list[str] = []  # declared before the node's get: in place once it is asked
            node.session.declare_subscriber(wire.tree_key(run) + "/ping/*",
                                            lambda s: pings.append(str(s.key_expr)))
            node.subscribe("tree", wire.tree_key(run), lambda k, p, rx: got.append(len(p)),
                           from_role="coordinator")
            coord.declare_queryable(wire.stats_key(run, "coordinator", 0), queries.append)
            # kept: a liveliness token is undeclared when its object goes
            token = coord.liveliness().declare_token(wire.ready_key(run, "coordinator", 0))
            assert _await(lambda: queries)  # the session is being learnt: the answer waits
            pub = coord.declare_publisher(wire.tree_key(run))
            pub.put(tree, source_info=zenoh.SourceInfo(pub.id, 0))
            forged = other.declare_publisher(wire.tree_key(run))
            forged.put(tree, source_info=zenoh.SourceInfo(forged.id, 0))
            # Both reached the node (a ping from each sender after them, on the same paths) and
            # neither is decided yet.
            coord.put(wire.tree_key(run) + "/ping/coord", b"")
            other.put(wire.tree_key(run) + "/ping/other", b"")
            assert _await(lambda: len(pings) == 2)
            assert got == [] and node.drops.count("tree/wrong_sender") == 0
            queries[0].reply(queries[0].key_expr, report)
            queries.clear()  # the query dropped: its get ends
            assert node.senders.wait_learnt("coordinator", 1, 10)
            assert _await(lambda: got and node.drops.count("tree/wrong_sender") == 1)
            assert got == [len(tree)]
            token.undeclare()
        finally:
            node.close()


@pytest.mark.integration
def test_a_tracked_node_that_does_not_answer_at_once_is_asked_again() -> None:
    """The coordinator's first answer missing (its queryable lets the first get go unanswered):
    the session is still learnt, by a second get, not left unknown until its token's next
    coming (which would refuse every tree of the take)."""
    run = "trusted-retry"
    report = _coordinator_report(run)
    asked: list[int] = []

    def answer(q: zenoh.Query) -> None:
        asked.append(1)
        if len(asked) > 1:
            q.reply(q.key_expr, report)

    with EmbeddedRouter() as router, zenoh.open(client_config([router.endpoint])) as coord:
        node = SimSide("sim", run)
        try:
            node.session = zenoh.open(client_config([router.endpoint]))
            node.subscribe("tree", wire.tree_key(run), lambda k, p, rx: None, from_role="coordinator")
            coord.declare_queryable(wire.stats_key(run, "coordinator", 0), answer)
            # kept: a liveliness token is undeclared when its object goes (it was not, and the
            # token came and went at once: the node could miss it under load)
            token = coord.liveliness().declare_token(wire.ready_key(run, "coordinator", 0))
            assert node.senders.wait_learnt("coordinator", 1, 20)
            assert node.senders.session_of("coordinator") == str(coord.zid())
            assert len(asked) == 2
            token.undeclare()
        finally:
            node.close()


@pytest.mark.integration
def test_a_tracked_node_that_answers_no_get_of_a_round_is_asked_until_it_does() -> None:
    """A coordinator that answers none of the first round's gets (a machine so loaded that its
    replies came too late: 200 camera processes on 2 cores) is still learnt while its token
    stays up, by the gets after the round; a tree it sends meanwhile is held, not refused, and
    taken once its session is known."""
    from camsel.trust import LEARN_TRIES

    run = "trusted-late"
    report = _coordinator_report(run)
    tree = _a_tree(run)
    asked: list[int] = []
    got: list[int] = []

    def answer(q: zenoh.Query) -> None:
        asked.append(1)
        if len(asked) > LEARN_TRIES + 1:  # the round's gets and the first one after it: none
            q.reply(q.key_expr, report)

    with EmbeddedRouter() as router, zenoh.open(client_config([router.endpoint])) as coord:
        node = SimSide("sim", run)
        try:
            node.session = zenoh.open(client_config([router.endpoint]))
            node.subscribe("tree", wire.tree_key(run), lambda k, p, rx: got.append(len(p)),
                           from_role="coordinator")
            coord.declare_queryable(wire.stats_key(run, "coordinator", 0), answer)
            token = coord.liveliness().declare_token(wire.ready_key(run, "coordinator", 0))
            assert node.senders.wait_learnt("coordinator", 1, 20)  # the round: nobody answered
            assert node.senders.session_of("coordinator") is None and len(asked) == LEARN_TRIES
            pub = coord.declare_publisher(wire.tree_key(run))
            pub.put(tree, source_info=zenoh.SourceInfo(pub.id, 0))
            assert _await(lambda: node.senders.session_of("coordinator") == str(coord.zid()), 20)
            assert len(asked) == LEARN_TRIES + 2
            assert _await(lambda: got == [len(tree)]) and node.drops.total == 0, node.drops.as_dict()
            token.undeclare()
        finally:
            node.close()


def test_a_camnode_waiting_for_the_coordinators_session_stops_on_a_stop(world) -> None:  # noqa: F811
    node = camnode(world, [0])
    node.senders.track("coordinator", lambda *a: None, lambda: None, "alive")  # never learnt
    node.startup_timeout_s = 1e9
    waiter = threading.Thread(target=node._await_coordinator, daemon=True)
    waiter.start()
    node.request_stop()
    waiter.join(30)
    assert not waiter.is_alive()
