"""The table relay of --exchange forward (coordinator.relay.TableRelay): hand-worked layouts and a
brute-force property over random layouts and arrival orders."""

from __future__ import annotations

from hypothesis import given, settings
from hypothesis import strategies as st

from coordinator.relay import TableRelay

# host id → (cameras it hosts, cameras whose tables it needs), written to exercise the edge cases:
#   host 0 needs 2 (host 2) and 5 (host 5)
#   host 2 needs 0, 1 (host 0) and 3 (host 3), given out of order
#   host 3 needs 2 (host 2); 9 is hosted by nobody and 3 is its own, both dropped
#   host 5 needs nothing: it is only a source
HOSTS = {0: ([0, 1], [2, 5]), 2: ([2], [3, 1, 0]), 3: ([3, 4], [2, 9, 3]), 5: ([5], [])}
EVERYONE = {0, 2, 3, 5}


def tables(host: int) -> dict[int, str]:
    """A host's tables: camera → a token naming it, so a bundle's entries can be checked."""
    return {c: f"T{c}" for c in HOSTS[host][0]}


def relay() -> TableRelay:
    return TableRelay(HOSTS)


def test_layout_is_reduced_to_real_needs() -> None:
    r = relay()
    assert r.needs == {0: [2, 5], 2: [0, 1, 3], 3: [2]}
    assert r.sources == {0: {2, 5}, 2: {0, 3}, 3: {2}}
    assert {s: sorted(d) for s, d in r.readers.items()} == {0: [2], 2: [0, 3], 3: [2], 5: [0]}


def test_bundles_go_out_when_every_needed_source_is_in() -> None:
    r = relay()
    assert r.add(0, 2, tables(2), EVERYONE) == [(3, [2], ["T2"])]  # host 0 still waits for 5
    assert r.pending(0)
    assert r.add(0, 3, tables(3), EVERYONE) == []  # host 2 still waits for 0
    assert r.add(0, 5, tables(5), EVERYONE) == [(0, [2, 5], ["T2", "T5"])]
    assert r.pending(0)
    # cameras in ascending order although 3 arrived before 0 and the needs were given 3, 1, 0
    assert r.add(0, 0, tables(0), EVERYONE) == [(2, [0, 1, 3], ["T0", "T1", "T3"])]
    assert not r.pending(0)
    assert r.add(0, 0, tables(0), EVERYONE) == [] and r.expire(0) == []  # all served: nothing more
    assert r.recheck(0, {0}) == []


def test_one_table_can_complete_several_bundles() -> None:
    r = relay()
    assert r.add(1, 5, tables(5), EVERYONE) == []
    assert r.add(1, 0, tables(0), EVERYONE) == []
    assert r.add(1, 3, tables(3), EVERYONE) == [(2, [0, 1, 3], ["T0", "T1", "T3"])]
    # host 2's table completes hosts 0 and 3 at once, in destination order
    assert r.add(1, 2, tables(2), EVERYONE) == [(0, [2, 5], ["T2", "T5"]), (3, [2], ["T2"])]
    assert not r.pending(1)


def test_duplicates_are_ignored() -> None:
    r = relay()
    assert r.add(0, 5, tables(5), EVERYONE) == []
    assert r.add(0, 5, {5: "other"}, EVERYONE) == []  # a second copy neither counts nor replaces
    assert r.add(0, 2, tables(2), EVERYONE) == [(0, [2, 5], ["T2", "T5"]), (3, [2], ["T2"])]
    assert r.add(0, 2, tables(2), EVERYONE) == []  # nobody gets a second bundle


def test_a_source_that_is_gone_is_not_waited_for() -> None:
    r = relay()
    # host 5 already gone when host 2's table comes: host 0 gets what there is at once
    assert r.add(0, 2, tables(2), {0, 2, 3}) == [(0, [2], ["T2"]), (3, [2], ["T2"])]


def test_recheck_after_a_source_leaves_releases_the_waiting() -> None:
    r = relay()
    assert r.add(1, 2, tables(2), EVERYONE) == [(3, [2], ["T2"])]
    assert r.add(1, 0, tables(0), EVERYONE) == []
    assert r.recheck(1, EVERYONE) == []  # nothing changed
    assert r.recheck(1, {0, 2, 3}) == [(0, [2], ["T2"])]  # 5 left: host 0 waits no more
    assert r.recheck(1, {0, 2, 3}) == []
    assert r.recheck(1, {0, 2}) == [(2, [0, 1], ["T0", "T1"])]  # 3 left too
    assert not r.pending(1)
    assert r.expire(1) == [] and r.add(1, 3, tables(3), EVERYONE) == []
    assert r.recheck(9, {0}) == []  # a frame the relay has not heard of


def test_expire_releases_partial_bundles_once() -> None:
    r = relay()
    assert r.add(2, 2, tables(2), EVERYONE) == [(3, [2], ["T2"])]
    assert r.pending(2)
    assert r.expire(2) == [(0, [2], ["T2"]), (2, [], [])]  # every unserved host, what is there
    assert not r.pending(2)
    assert r.expire(2) == []
    assert r.add(2, 5, tables(5), EVERYONE) == [] and r.add(2, 0, tables(0), EVERYONE) == []
    assert r.recheck(2, set()) == []


def test_expire_of_a_frame_with_no_tables_serves_everyone_empty() -> None:
    r = relay()
    assert r.pending(7)
    assert r.expire(7) == [(0, [], []), (2, [], []), (3, [], [])]
    assert not r.pending(7) and r.expire(7) == []


def test_hosts_without_needs_never_get_a_bundle() -> None:
    # host 0's only need is its own camera, host 1's a camera nobody hosts, host 2 needs nothing
    r = TableRelay({0: ([0, 1], [1]), 1: ([2], [7]), 2: ([3], [])})
    assert r.sources == {} and not r.pending(0)
    for h, cams in ((0, [0, 1]), (1, [2]), (2, [3])):
        assert r.add(0, h, {c: c for c in cams}, {0, 1, 2}) == []
    assert r.expire(0) == [] and r.recheck(0, set()) == []

    r = relay()  # host 5 has no needs: it is in no bundle list, even at expiry
    assert {d for d, _, _ in r.expire(3)} == {0, 2, 3}


def test_forget_before_drops_old_state() -> None:
    r = relay()
    r.add(10, 2, tables(2), EVERYONE)  # partial
    r.expire(11)  # done
    r.add(12, 5, tables(5), EVERYONE)  # partial
    r.expire(13)  # done
    assert set(r.frames) == {10, 12} and r.done == {11, 13}
    r.forget_before(12)
    assert set(r.frames) == {12} and r.done == {13}
    # frame 12's state survived: host 2's table now completes host 0's bundle
    assert r.add(12, 2, tables(2), EVERYONE) == [(0, [2, 5], ["T2", "T5"]), (3, [2], ["T2"])]
    assert not r.pending(13)


def test_a_host_with_every_source_gone_is_served_without_waiting_for_expire() -> None:
    r = TableRelay({0: ([0], [1]), 1: ([1], []), 2: ([2], [0])})
    alive = {0, 2}  # host 1 left before frame 0: host 0 has nothing to wait for
    out = r.add(0, 0, {0: "T0"}, alive)
    assert sorted(d for d, _, _ in out) == [0, 2]


def test_a_need_listed_twice_is_bundled_once() -> None:
    r = TableRelay({0: ([0], []), 1: ([1], [0, 0])})
    assert r.add(0, 0, {0: "T0"}, {0, 1}) == [(1, [0], ["T0"])]


# ------------------------------------------------------------------ brute force

@st.composite
def scenario(draw):
    n_cams = draw(st.integers(1, 8))
    # camera → group; a host is a group, named by its lowest camera
    group = draw(st.lists(st.integers(0, 3), min_size=n_cams, max_size=n_cams))
    by_group: dict[int, list[int]] = {}
    for c, g in enumerate(group):
        by_group.setdefault(g, []).append(c)
    # needs unique, in any order (a host message's needs are strictly ascending on the wire)
    hosts = {cams[0]: (cams, draw(st.lists(st.integers(0, n_cams + 1), max_size=6, unique=True)))
             for cams in by_group.values()}
    ids = sorted(hosts)
    # ("send", frame, host) or ("leave", host); a host that left sends nothing more
    event = st.one_of(st.tuples(st.just("send"), st.integers(0, 2), st.sampled_from(ids)),
                      st.tuples(st.just("leave"), st.sampled_from(ids)))
    return hosts, draw(st.lists(event, max_size=25))


@settings(max_examples=300, deadline=None)
@given(scenario())
def test_relay_matches_brute_force(case) -> None:
    hosts, events = case
    owner = {c: h for h, (cams, _) in hosts.items() for c in cams}
    # what each host needs from others, worked out here independently of the relay
    want = {h: sorted({k for k in needs if k in owner and owner[k] != h})
            for h, (_, needs) in hosts.items()}
    dests = {h for h, k in want.items() if k}
    srcs = {h: {owner[k] for k in want[h]} for h in dests}
    r = TableRelay(hosts)
    alive = set(hosts)
    arrived: dict[int, set[int]] = {}  # frame → hosts whose tables came
    served: dict[int, list[int]] = {}  # frame → destinations served, in order

    def take(t: int, bundles, final: bool) -> None:
        for d, cams, entries in bundles:
            got = arrived.get(t, set())
            assert d in dests and d not in served.get(t, [])
            if not final:  # released early only with nothing left to wait for
                assert all(s in got or s not in alive for s in srcs[d])
            assert cams == [k for k in want[d] if owner[k] in got]
            assert entries == [f"T{k}" for k in cams]
            served.setdefault(t, []).append(d)

    for ev in events:
        if ev[0] == "send":
            _, t, h = ev
            if h not in alive:
                continue
            arrived.setdefault(t, set()).add(h)
            take(t, r.add(t, h, {c: f"T{c}" for c in hosts[h][0]}, set(alive)), False)
        else:
            h = ev[1]
            if h not in alive:
                continue
            alive.discard(h)
            for t in list(r.frames):  # what the coordinator does when a host leaves
                take(t, r.recheck(t, set(alive)), False)
        # nobody who has nothing left to wait for is still waiting, once the frame has started
        for t in arrived:
            for d in dests - set(served.get(t, [])):
                ready = all(s in arrived[t] or s not in alive for s in srcs[d])
                assert not ready, (t, d)

    for t in (0, 1, 2):
        take(t, r.expire(t), True)
        assert sorted(served.get(t, [])) == sorted(dests)  # exactly one bundle each
        assert not r.pending(t) and r.expire(t) == []
        for h in hosts:
            assert r.add(t, h, {}, set(hosts)) == []


# ------------------------------------------------------------------ shared bundle (dense rigs)

def test_dense_hosts_are_those_needing_every_other_camera() -> None:
    from coordinator.relay import dense_hosts
    # 0 needs 1, 2, 3 (all others): dense; 1 needs 0 only; 2 needs 0, 1, 3: dense (3 is hosted
    # with 2? no: 2 hosts 2 and 3, so its others are 0 and 1); a lone host needs nobody.
    hosts = {0: ([0], [1, 2, 3]), 1: ([1], [0]), 2: ([2, 3], [0, 1])}
    assert dense_hosts(hosts) == {0, 2}
    assert dense_hosts({0: ([0, 1], [])}) == set()


def test_one_shared_bundle_serves_the_dense_hosts() -> None:
    from coordinator.relay import SHARED
    hosts = {0: ([0], [1, 2, 3]), 1: ([1], [0]), 2: ([2, 3], [0, 1])}
    r = TableRelay(hosts, shared=True)
    assert set(r.sources) == {1, SHARED}  # host 1 its own bundle, 0 and 2 the shared one
    alive = {0, 1, 2}
    assert r.add(0, 1, {1: "T1"}, alive) == []  # host 1 waits for 0; the shared one for 0 and 2
    assert r.add(0, 0, {0: "T0"}, alive) == [(1, [0], ["T0"])]
    # The shared bundle: every camera's table, once every host's are in.
    assert r.add(0, 2, {2: "T2", 3: "T3"}, alive) == [(SHARED, [0, 1, 2, 3],
                                                        ["T0", "T1", "T2", "T3"])]
    assert not r.pending(0)
    # Frame 1: host 0's table completes host 1's bundle at once; expiry then serves the shared
    # destination once, with what came.
    assert r.add(1, 0, {0: "T0"}, alive) == [(1, [0], ["T0"])]
    assert r.expire(1) == [(SHARED, [0], ["T0"])]
    assert r.expire(1) == []
