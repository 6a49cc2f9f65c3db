"""The per-frame state machines of the camnode and the coordinator, driven by events without a bus.

Each node is built as its start-up would leave it (neighbour graph, hosts, ready cameras), its
publishers replaced by recorders, and fed encoded messages through its own handlers; what it
sends is decoded and checked against the offline computation (sim.simulate) of the same frame.
"""

from __future__ import annotations

import numpy as np
import pytest

from camnode.cost import cost_row
from camnode.node import CamNode
from camnode.partition import neighbours, overlap_counts, overlap_graph, space_partition
from camsel import wire
from camsel.geometry import axis_sines_row
from camsel.runspec import TABLE_WAIT_FRACTION
from coordinator.node import Coordinator
from coordinator.relay import TableRelay
from sim.simulate import RunParams, frame_source, frame_tables, make_rig

RUN = "state"
MS = 1_000_000


class Recorder:
    """Stands in for a Publisher: keeps what was put."""

    def __init__(self) -> None:
        self.sent: list[dict] = []

    def put(self, payload: bytes) -> None:
        self.sent.append(wire.decode(payload))


@pytest.fixture(scope="module")
def world():
    params = RunParams(cameras=5, markers=60, seed=2)
    rig = make_rig(params)
    adj = overlap_graph(overlap_counts(space_partition(rig)))
    frame = next(frame_source(params, rig))
    return rig, adj, frame


def camnode(world, ids: list[int], exchange: str = "forward") -> CamNode:
    rig, adj, _ = world
    node = CamNode(rig, ids, RUN, "quantity", 0.05, None, exchange, None, 1.0)
    for j in ids:  # what setup() derives from the voxel exchange
        node.nbrs[j] = neighbours(adj, j)
        node.sines[j] = axis_sines_row(rig.optical_axes, j)
    node.needs = frozenset(int(k) for j in ids for k in node.nbrs[j]) - set(ids)
    node.alive = set(range(rig.n_cameras))
    node.is_ready = True
    node.tables_pub, node.rows_pub = Recorder(), Recorder()
    node.wake_at = lambda t: None  # no timer thread: deadlines are driven by hand
    return node


def input_of(frame, t: int, cams: list[int], due: int, budget: int) -> bytes:
    im = frame.images
    xy = np.concatenate([im.blobs(j) for j in cams])
    offsets = np.cumsum([0] + [len(im.blobs(j)) for j in cams])
    return wire.encode(wire.make_input(RUN, t, cams, frame.predictions, offsets, xy, due, budget))


def bundle_of(tables, t: int, host: int, cams: list[int], due: int, budget: int) -> bytes:
    return wire.encode(wire.make_bundle(RUN, t, host, cams, [tables[k] for k in cams],
                                        [0] * len(cams), [0] * len(cams), [1] * len(cams),
                                        due, budget))


def test_rows_wait_for_the_bundle_and_equal_the_offline_rows(world) -> None:
    rig, adj, frame = world
    node = camnode(world, [0, 1])
    offline = frame_tables(rig, frame, 0.05)
    now = wire.now_ns()
    node._on_input(wire.input_key(RUN, 0), input_of(frame, 0, [0, 1], now, 100 * MS), now)
    sent = node.tables_pub.sent
    assert len(sent) == 1 and sent[0]["cams"] == [0, 1]
    for j, (ids, p) in wire.split_tables(sent[0]).items():  # the offline im_overlap tables
        assert np.array_equal(ids, offline[j][0]) and np.array_equal(p, offline[j][1])
    assert node.rows_pub.sent == []  # other processes' tables are still awaited
    others = sorted(node.needs)
    node._on_bundle(wire.bundle_key(RUN, 0), bundle_of(offline, 0, 0, others, now, 100 * MS),
                    now)
    (rows,) = node.rows_pub.sent
    assert rows["cams"] == [0, 1] and rows["frame"] == 0
    for i, j in enumerate([0, 1]):
        nb = {int(k): offline[int(k)] for k in neighbours(adj, j)}
        want = cost_row("quantity", j, offline[j], nb, axis_sines_row(rig.optical_axes, j))
        assert np.array_equal(rows["rows"][i], want)
    assert node.stats["rows_partial"] == 0


def test_table_deadline_sends_partial_rows_and_late_tables_are_dropped(world) -> None:
    rig, _, frame = world
    node = camnode(world, [2], exchange="mesh")
    offline = frame_tables(rig, frame, 0.05)
    now = wire.now_ns()
    node._on_input(wire.input_key(RUN, 2), input_of(frame, 5, [2], now, 10 * MS), now)
    assert node.rows_pub.sent == []
    wait = int(TABLE_WAIT_FRACTION * 10 * MS)  # the table wait: its share of the 10 ms budget
    assert node.on_deadline(now + wait - MS) == now + wait
    node.on_deadline(now + wait)
    (rows,) = node.rows_pub.sent
    assert node.stats["rows_partial"] == 1
    assert not rows["rows"].any()  # no neighbour table came: every cost is 0
    k = sorted(node.needs)[0]
    late = wire.make_tables(RUN, 5, [k], [offline[k]], [0], [0], now, 10 * MS)
    node._on_tables(wire.tables_key(RUN, k), wire.encode(late), now + wait + MS)
    assert node.drops.count("tables/late") == 1 and len(node.rows_pub.sent) == 1


def test_an_input_past_its_table_deadline_is_skipped_not_computed(world) -> None:
    _, _, frame = world
    node = camnode(world, [3])
    due = wire.now_ns()
    past = int(TABLE_WAIT_FRACTION * 10 * MS) + MS  # past the table wait of a 10 ms budget
    node._on_input(wire.input_key(RUN, 3), input_of(frame, 7, [3], due, 10 * MS), due + past)
    assert node.stats["skip:expired"] == 1
    assert node.tables_pub.sent == [] and node.rows_pub.sent == []
    # The same frame again is stale: it is not computed a second time.
    node._on_input(wire.input_key(RUN, 3), input_of(frame, 7, [3], due, 10 * MS), due)
    assert node.stats["skip:stale"] == 1


def test_a_neighbour_leaving_releases_the_rows_waiting_for_it(world) -> None:
    rig, _, frame = world
    node = camnode(world, [0], exchange="mesh")
    offline = frame_tables(rig, frame, 0.05)
    now = wire.now_ns()
    node._on_input(wire.input_key(RUN, 0), input_of(frame, 1, [0], now, 100 * MS), now)
    needed = sorted(node.needs)
    for k in needed[:-1]:
        msg = wire.make_tables(RUN, 1, [k], [offline[k]], [0], [0], now, 100 * MS,
                               stamps={"table_pub": now})
        node._on_tables(wire.tables_key(RUN, k), wire.encode(msg), now + MS)
    assert node.rows_pub.sent == []
    node._on_presence(wire.alive_key(RUN, "camnode", needed[-1]), False)
    (rows,) = node.rows_pub.sent
    assert rows["rows"][0][needed[-1]] == 0 and node.stats["rows_partial"] == 0


def coordinator(n: int, hosts: dict[int, tuple[list[int], list[int]]] | None = None) -> Coordinator:
    node = Coordinator(n, RUN, "quantity", "greedy", "forward" if hosts else "mesh", None, 1.0)
    node.ready = set(range(n))
    node.tree_pub = Recorder()
    node.wake_at = lambda t: None
    if hosts:
        node.relay = TableRelay(hosts)
        node.host_of = {c: h for h, (cams, _) in hosts.items() for c in cams}
        node.bundle_pubs = {h: Recorder() for h in node.relay.sources}
    return node


def rows_msg(t: int, cams: list[int], rows: np.ndarray, due: int, budget: int) -> bytes:
    return wire.encode(wire.make_rows(RUN, t, cams, rows, "quantity", due, budget))


def test_coordinator_builds_when_all_rows_are_in_or_at_the_deadline() -> None:
    n, now = 4, wire.now_ns()
    c = np.array([[0, 3, 1, 0], [3, 0, 0, 2], [1, 0, 0, 5], [0, 2, 5, 0]], dtype=float)
    node = coordinator(n)
    node._on_rows(wire.rows_key(RUN, 0), rows_msg(0, [0, 1], c[:2], now, 10 * MS), now)
    assert node.tree_pub.sent == []
    node._on_rows(wire.rows_key(RUN, 2), rows_msg(0, [2, 3], c[2:], now, 10 * MS), now)
    (tree,) = node.tree_pub.sent
    # greedy by hand: 0 takes its best k > 0, camera 1 (3); then 2 pairs with 3 (5).
    assert [g["cameras"] for g in tree["tree"]["levels"][0]] == [[0, 1], [2, 3]]
    assert tree["missing"] == []
    # Frame 1: only host 0's rows; the deadline (0.85 × budget) builds with 2 and 3 missing.
    node._on_rows(wire.rows_key(RUN, 0), rows_msg(1, [0, 1], c[:2], now, 10 * MS), now)
    assert node.on_deadline(now + 8 * MS) == now + int(8.5 * MS)
    node.on_deadline(now + 9 * MS)
    assert node.tree_pub.sent[-1]["missing"] == [2, 3] and node.tree_pub.sent[-1]["frame"] == 1
    # A row for a frame already built is late, not a second tree.
    node._on_rows(wire.rows_key(RUN, 2), rows_msg(1, [2, 3], c[2:], now, 10 * MS), now)
    assert node.drops.count("rows/late") == 1 and len(node.tree_pub.sent) == 2


def test_relay_in_the_coordinator_bundles_and_expires() -> None:
    now = wire.now_ns()
    hosts = {0: ([0], [1, 2]), 1: ([1], [0]), 2: ([2], [])}
    node = coordinator(3, hosts)

    def tables(cam: int, t: int) -> bytes:
        return wire.encode(wire.make_tables(RUN, t, [cam], [(np.array([cam]), np.array([1.0]))],
                                            [0], [0], now, 10 * MS, stamps={"table_pub": now}))

    node._on_tables(wire.tables_key(RUN, 1), tables(1, 0), now)
    assert node.bundle_pubs[0].sent == []  # host 0 still waits for camera 2
    assert node.bundle_pubs[1].sent == []  # host 1 needs camera 0: not in yet
    node._on_tables(wire.tables_key(RUN, 2), tables(2, 0), now)
    (b0,) = node.bundle_pubs[0].sent
    assert b0["cams"] == [1, 2] and b0["cam"] == 0
    # Frame 1: nobody sends; the relay deadline (0.4 × budget) releases empty bundles.
    node._on_frame(wire.frame_key(RUN), wire.encode(wire.make_frame(RUN, 1, 5, now, 10 * MS)),
                   now)
    node.on_deadline(now + 4 * MS + 1)
    assert node.bundle_pubs[0].sent[-1]["frame"] == 1 and node.bundle_pubs[0].sent[-1]["cams"] == []
    # Expired: frame 0 for host 1 (camera 0 never came), frame 1 for hosts 0 and 1.
    assert node.stats["bundles_partial"] == 3
    assert node.bundle_pubs[1].sent[0]["frame"] == 0 and node.bundle_pubs[1].sent[0]["cams"] == []


def test_relay_wait_sets_when_incomplete_bundles_go() -> None:
    """The run spec's relay_wait_ms replaces the default 0.4 × budget: with 1.5 ms and a 10 ms
    budget, frame 1's bundles (no table came) wait until due + 1.5 ms, not due + 4 ms."""
    now = wire.now_ns()
    hosts = {0: ([0], [1]), 1: ([1], [0])}
    node = coordinator(2, hosts)
    node.relay_wait_ns = int(1.5 * MS)
    node._on_frame(wire.frame_key(RUN), wire.encode(wire.make_frame(RUN, 1, 5, now, 10 * MS)), now)
    assert node.on_deadline(now + MS) == now + int(1.5 * MS)  # the next wake: the relay wait
    assert node.bundle_pubs[0].sent == []
    node.on_deadline(now + int(1.5 * MS))
    assert [b["frame"] for b in node.bundle_pubs[0].sent] == [1]
    assert node.bundle_pubs[0].sent[0]["cams"] == [] and node.stats["bundles_partial"] == 2


def test_relay_does_not_wait_for_a_camera_that_became_ready_mid_frame() -> None:
    """Camera 2 comes back (its ready token) after frame 0 was seen: the sim sent it no input of
    frame 0, so host 0's bundle goes out with camera 1's table alone, not at the relay deadline;
    from frame 1 on, camera 2's table is waited for again."""
    now = wire.now_ns()
    hosts = {0: ([0], [1, 2]), 1: ([1], [0]), 2: ([2], [0])}
    node = coordinator(3, hosts)
    node.ready = {0, 1}  # camera 2 restarting

    def tables(cam: int, t: int) -> bytes:
        return wire.encode(wire.make_tables(RUN, t, [cam], [(np.array([cam]), np.array([1.0]))],
                                            [0], [0], now, 10 * MS, stamps={"table_pub": now}))

    def frame(t: int) -> None:
        node._on_frame(wire.frame_key(RUN), wire.encode(wire.make_frame(RUN, t, 5, now, 10 * MS)),
                       now)

    frame(0)
    node._on_presence(wire.ready_key(RUN, "camnode", 2), True)  # back, mid-frame
    frame(1)
    node._on_tables(wire.tables_key(RUN, 1), tables(1, 0), now)
    node._on_tables(wire.tables_key(RUN, 0), tables(0, 0), now)
    (b0,) = node.bundle_pubs[0].sent
    assert (b0["frame"], b0["cams"]) == (0, [1])
    assert node.stats["bundles_partial"] == 0  # served in full: nothing of frame 0 was missing
    node._on_tables(wire.tables_key(RUN, 1), tables(1, 1), now)
    assert [b["frame"] for b in node.bundle_pubs[0].sent] == [0]  # frame 1 waits for camera 2
    node._on_tables(wire.tables_key(RUN, 2), tables(2, 1), now)
    assert (node.bundle_pubs[0].sent[-1]["frame"], node.bundle_pubs[0].sent[-1]["cams"]) == (1, [1, 2])


def test_partial_rows_are_flagged_and_the_tree_says_so(world) -> None:
    rig, _, frame = world
    node = camnode(world, [2], exchange="mesh")
    now = wire.now_ns()
    node._on_input(wire.input_key(RUN, 2), input_of(frame, 5, [2], now, 10 * MS), now)
    node.on_deadline(now + int(TABLE_WAIT_FRACTION * 10 * MS))  # the table wait ran out
    (rows,) = node.rows_pub.sent
    assert rows["partial"] is True
    # The coordinator passes it on: a tree whole in cameras but built on a partial row.
    coord = coordinator(3)
    full = wire.make_rows(RUN, 5, [0, 1], np.zeros((2, 3)), "quantity", now, 10 * MS)
    part = wire.make_rows(RUN, 5, [2], np.zeros((1, 3)), "quantity", now, 10 * MS, partial=True)
    coord._on_rows(wire.rows_key(RUN, 0), wire.encode(full), now)
    coord._on_rows(wire.rows_key(RUN, 2), wire.encode(part), now)
    (tree,) = coord.tree_pub.sent
    assert tree["missing"] == [] and tree["partial_rows"] == [2]


def test_a_camera_down_is_not_awaited_until_its_ready_token_is_back(world) -> None:
    rig, _, frame = world
    node = camnode(world, [0], exchange="mesh")
    offline = frame_tables(rig, frame, 0.05)
    needed = sorted(node.needs)
    gone = needed[-1]
    node._on_presence(wire.ready_key(RUN, "camnode", gone), False)  # it died ...
    node._on_presence(wire.alive_key(RUN, "camnode", gone), False)
    node._on_presence(wire.alive_key(RUN, "camnode", gone), True)  # ... and is starting again
    now = wire.now_ns()

    def play(t: int, senders: list[int]) -> list[dict]:
        node._on_input(wire.input_key(RUN, 0), input_of(frame, t, [0], now, 100 * MS), now)
        for k in senders:
            msg = wire.make_tables(RUN, t, [k], [offline[k]], [0], [0], now, 100 * MS)
            node._on_tables(wire.tables_key(RUN, k), wire.encode(msg), now)
        return [r for r in node.rows_pub.sent if r["frame"] == t]

    # Alive again but not ready: its table is not waited for; the rows go without it, whole.
    (rows,) = play(1, needed[:-1])
    assert rows["partial"] is False and rows["rows"][0][gone] == 0
    node._on_presence(wire.ready_key(RUN, "camnode", gone), True)  # ready: awaited again
    assert play(2, needed[:-1]) == []
    msg = wire.make_tables(RUN, 2, [gone], [offline[gone]], [0], [0], now, 100 * MS)
    node._on_tables(wire.tables_key(RUN, gone), wire.encode(msg), now)
    (rows,) = [r for r in node.rows_pub.sent if r["frame"] == 2]
    nb = {int(k): offline[int(k)] for k in node.nbrs[0]}
    want = cost_row("quantity", 0, offline[0], nb, node.sines[0])
    np.testing.assert_array_equal(rows["rows"][0], want)


def test_inputs_before_the_camera_is_ready_wait_the_newest_only(world) -> None:
    """A camera restarting mid-take gets inputs before it is ready: nothing is sent then; the
    newest is handled once it is ready (its table goes out: whoever saw the ready token before
    that frame awaits it), and the older ones are counted as skipped (``skip:starting``)."""
    _, _, frame = world
    node = camnode(world, [1])
    node.is_ready = False
    now = wire.now_ns()
    for t in (3, 4):
        node._on_input(wire.input_key(RUN, 1), input_of(frame, t, [1], now, 10**12), now)
    assert node.stats["skip:starting"] == 1 and node.tables_pub.sent == []
    node.is_ready = True
    node.take_held_input()
    (sent,) = node.tables_pub.sent
    assert sent["frame"] == 4 and node.stats["frames"] == 1
    node.take_held_input()  # held once: nothing more
    assert len(node.tables_pub.sent) == 1


def test_old_frames_are_pruned_and_their_tables_refused(world) -> None:
    from camnode.node import KEEP_FRAMES

    rig, _, frame = world
    node = camnode(world, [0], exchange="mesh")
    offline = frame_tables(rig, frame, 0.05)
    now = wire.now_ns()
    for t in range(KEEP_FRAMES + 3):  # no neighbour table ever comes: every slot stays open
        node._on_input(wire.input_key(RUN, 0), input_of(frame, t, [0], now, 10**12), now)
    assert min(node.slots) >= 2 and len(node.slots) <= KEEP_FRAMES + 1
    k = sorted(node.needs)[0]
    old = wire.make_tables(RUN, 0, [k], [offline[k]], [0], [0], now, 10**12)
    node._on_tables(wire.tables_key(RUN, k), wire.encode(old), now)
    assert node.drops.count("tables/late") == 1


def test_coordinator_absent_versus_late_cameras() -> None:
    n, now = 4, wire.now_ns()
    node = coordinator(n)
    node.ready = {0, 1, 2}  # camera 3 is down when frame 0 starts
    node._on_rows(wire.rows_key(RUN, 0), rows_msg(0, [0], np.zeros((1, n)), now, 10 * MS), now)
    node._on_rows(wire.rows_key(RUN, 1), rows_msg(0, [1], np.zeros((1, n)), now, 10 * MS), now)
    assert node.tree_pub.sent == []  # camera 2 is ready: its row is awaited
    node.on_deadline(now + 9 * MS)  # it never comes: late
    (tree,) = node.tree_pub.sent
    assert tree["missing"] == [2, 3] and tree["absent"] == [3]
    # Frame 1: camera 2's token goes mid-frame: built at once, 2 absent too.
    node._on_rows(wire.rows_key(RUN, 0), rows_msg(1, [0, 1], np.zeros((2, n)), now, 10 * MS), now)
    node._on_presence(wire.ready_key(RUN, "camnode", 2), False)
    assert node.tree_pub.sent[-1]["frame"] == 1
    assert node.tree_pub.sent[-1]["missing"] == [2, 3] == node.tree_pub.sent[-1]["absent"]
    # Rows far ahead of every frame seen are refused, not given a slot.
    node._on_rows(wire.rows_key(RUN, 0), rows_msg(10**6, [0], np.zeros((1, n)), now, 10 * MS), now)
    assert node.drops.count("rows/unknown-frame") == 1 and 10**6 not in node.slots


def test_camera_gaps_are_runs_of_frames() -> None:
    from sim.node import CameraGaps

    g = CameraGaps()
    for t in (5, 6, 8, 7, 20):  # 8 before 7: trees come in any order
        g.add(t, [2], [2] if t != 20 else [])
    g.add(6, [4], [4])
    assert g.as_list() == [
        {"camera": 2, "first": 5, "last": 8, "frames": 4, "absent": 4},
        {"camera": 2, "first": 20, "last": 20, "frames": 1, "absent": 0},
        {"camera": 4, "first": 6, "last": 6, "frames": 1, "absent": 1},
    ]


def test_a_dense_camera_subscribes_to_the_shared_bundle_whatever_hosts_it_heard(world) -> None:
    """Forward exchange: a process that needs every other camera's table takes the relay's
    shared bundle. It subscribes to it from the host replies it heard, and also when it heard
    only its own (its link to the router flapping at start-up): that camera made partial rows for
    the whole take. A process alone in the take, or one that does not need some other host's
    cameras, does not."""
    rig, _, _ = world
    n = rig.n_cameras

    def keys(ids: list[int], heard: dict[int, list[int]], needs: set[int] | None = None) -> set[str]:
        node = camnode(world, ids)
        if needs is not None:
            node.needs = frozenset(needs)
        got: list[str] = []
        node.subscribe = lambda kind, key, *a, **k: got.append(key)
        node._hosts = lambda: heard
        node._subscribe_tables()
        return set(got)

    everyone = set(range(n))
    mine, rest = [0, 1], sorted(everyone - {0, 1})
    shared = wire.bundle_all_key(RUN)
    assert keys(mine, {0: mine, 2: rest}, everyone - {0, 1}) == {wire.bundle_key(RUN, 0), shared}
    assert keys(mine, {0: mine}, everyone - {0, 1}) == {wire.bundle_key(RUN, 0), shared}
    assert keys(mine, {0: mine, 2: rest}, {2}) == {wire.bundle_key(RUN, 0)}  # not dense
    assert keys(sorted(everyone), {0: sorted(everyone)}) == {wire.bundle_key(RUN, 0)}  # alone


@pytest.mark.parametrize("cost,rebuild_every,mode", [("static", 1, "geometry"),
                                                     ("quantity", 4, "identity")])
def test_where_the_tree_is_not_made_from_rows_a_reconstructing_camera_sends_its_blobs_only(
        world, cost: str, rebuild_every: int, mode: str) -> None:
    """Frame 5 (static; or between the builds of frames 4 and 8): no table, at once one rows
    message of zeros carrying the input's blobs as received, and for identity im_overlap's label
    of each blob (the same as a build frame's rows carry: frame 8)."""
    rig, adj, frame = world
    node = camnode(world, [1, 2])
    node.cost, node.rebuild_every, node.reconstruct = cost, rebuild_every, mode
    due = wire.now_ns()
    node._on_input(wire.input_key(RUN, 1), input_of(frame, 5, [1, 2], due, 50 * MS), due)
    assert node.tables_pub.sent == [] and len(node.rows_pub.sent) == 1
    msg = wire.validate(node.rows_pub.sent[0], "rows", n_cameras=rig.n_cameras)
    im = frame.images
    assert msg["frame"] == 5 and msg["cams"] == [1, 2] and msg["cost"] == cost
    assert not msg["rows"].any() and msg["rows"].shape == (2, rig.n_cameras)
    assert np.array_equal(msg["blobs"], np.concatenate([im.blobs(1), im.blobs(2)]))
    assert list(msg["blob_offsets"]) == [0, len(im.blobs(1)), len(im.blobs(1)) + len(im.blobs(2))]
    if cost == "static":
        assert "blob_labels" not in msg
        return
    node._on_input(wire.input_key(RUN, 1), input_of(frame, 8, [1, 2], due, 50 * MS), due)
    assert len(node.tables_pub.sent) == 1  # a build frame: tables, then rows once they are in
    node.on_deadline(due + 50 * MS)
    built = wire.validate(node.rows_pub.sent[-1], "rows", n_cameras=rig.n_cameras)
    assert built["frame"] == 8 and built["rows"].any()
    assert np.array_equal(msg["blob_labels"], built["blob_labels"])
