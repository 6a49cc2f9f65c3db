"""Memory of matches (``--memory``, coordinator.memory): higher levels score group pairs only by
the markers the tables have not yet reconstructed below.

References here are written independently of the vectorised code: plain Python loops over camera
pairs and markers, straight from the definition in coordinator.memory's docstring.
"""

from __future__ import annotations

import itertools
import json
import math
from pathlib import Path

import numpy as np
import pytest

from camnode.cost import cost_matrix
from coordinator.memory import MatchMemory, dense_tables, reduced_cost
from coordinator.tree import association_tree, validate_tree
from sim.evaluate import evaluate_tree
from sim.experiment import zero_rate_levels
from sim.simulate import RunParams, make_rig, simulate_frames

# ---------------------------------------------------------------------------------------------
# hand-worked case

X, Y, Z = (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)
# |sin θ| is 1 between different axes, 0 between equal ones: (0,3), (1,4), (2,5) are parallel.
AXES6 = np.array([X, Y, Z, X, Y, Z])
A, B, D = 10, 11, 12  # marker ids
# A: cameras 0..3 (p 1); B: cameras 0 and 4 (p 0.5); D: cameras 4, 5 (p 1).
TABLES6 = [
    (np.array([A, B]), np.array([1.0, 0.5])),
    (np.array([A]), np.array([1.0])),
    (np.array([A]), np.array([1.0])),
    (np.array([A]), np.array([1.0])),
    (np.array([B, D]), np.array([0.5, 1.0])),
    (np.array([D]), np.array([1.0])),
]


def _observed(tables: list, n_markers: int) -> np.ndarray:
    obs = np.zeros((len(tables), n_markers), dtype=bool)
    for j, (ids, _) in enumerate(tables):
        obs[j, ids] = True
    return obs


def test_hand_worked_memory_avoids_the_merge_that_adds_nothing() -> None:
    # C by hand (quantity): c(0,1) = c(0,2) = c(1,2) = c(1,3) = c(2,3) = 1 (marker A, sin 1),
    # c(0,3) = 0 (parallel), c(0,4) = 0.5·0.5 = 0.25 (B), c(4,5) = 1 (D), every other pair 0.
    want_C = np.zeros((6, 6))
    for j, k, v in [(0, 1, 1), (0, 2, 1), (1, 2, 1), (1, 3, 1), (2, 3, 1), (0, 4, 0.25),
                    (4, 5, 1)]:
        want_C[j, k] = want_C[k, j] = v
    C = cost_matrix("quantity", TABLES6, AXES6, ~np.eye(6, dtype=bool))
    assert np.array_equal(C, want_C)
    # Level 0 (both): 0 takes 1 (tie with 2, smallest k), then (2,3), then (4,5) → g0, g1, g2.
    # Report, level 1: score(g0,g1) = c(0,2) = 1 > score(g0,g2) = c(0,4) = 0.25, so g0+g1
    # (A already reconstructed by both pairs: nothing new), g2 alone; level 2 finds B.
    report = association_tree(C, "greedy", "quantity")
    assert report["levels"][0] == [{"children": [0, 1], "cameras": [0, 1], "score": 1.0},
                                   {"children": [2, 3], "cameras": [2, 3], "score": 1.0},
                                   {"children": [4, 5], "cameras": [4, 5], "score": 1.0}]
    assert report["levels"][1] == [{"children": [0, 1], "cameras": [0, 1, 2, 3], "score": 1.0},
                                   {"children": [2], "cameras": [4, 5], "score": 0.0}]
    assert report["levels"][2] == [{"children": [0, 1], "cameras": [0, 1, 2, 3, 4, 5],
                                    "score": 0.25}]
    # Memory: level 0 reconstructs A and D; c' keeps only B: c'(0,4) = 0.25, all else 0, so
    # g0 merges g2 (score 0.25, reconstructs B) and g1 passes up; level 2 scores 0 (nothing left).
    mem = association_tree(C, "greedy", "quantity",
                           memory=MatchMemory(TABLES6, AXES6, "quantity", 2))
    assert mem["levels"][0] == report["levels"][0]
    assert mem["levels"][1] == [{"children": [0, 2], "cameras": [0, 1, 4, 5], "score": 0.25},
                                {"children": [1], "cameras": [2, 3], "score": 0.0}]
    assert mem["levels"][2] == [{"children": [0, 1], "cameras": [0, 1, 4, 5, 2, 3],
                                 "score": 0.0}]
    assert mem["memory"] is True and "memory" not in report
    validate_tree(mem, 6)
    obs = _observed(TABLES6, 13)
    new = lambda t: [lv["new"] for lv in evaluate_tree(t, obs, 2)["levels"]]  # noqa: E731
    assert new(report) == [2, 0, 1]  # a level with rate 0
    assert new(mem) == [2, 1, 0]     # B one level earlier; the last level has nothing left


# ---------------------------------------------------------------------------------------------
# brute-force references

def _sin(u: np.ndarray, v: np.ndarray) -> float:
    d = max(-1.0, min(1.0, float(u[0] * v[0] + u[1] * v[1] + u[2] * v[2])))
    return abs(math.sin(math.acos(d)))


def ref_reduced(cost: str, tables: list, axes: np.ndarray, C: np.ndarray,
                removed: set[int]) -> np.ndarray:
    n = len(tables)
    out = np.zeros((n, n))
    maps = [dict(zip(map(int, ids), map(float, p), strict=True)) for ids, p in tables]
    for a, b in itertools.combinations(range(n), 2):
        if C[a, b] == 0:
            continue
        common = [i for i in maps[a] if i in maps[b] and i not in removed]
        s = sum(maps[a][i] * maps[b][i] for i in common) * _sin(axes[a], axes[b])
        if cost == "quality":
            s = s / len(common) if common else 0.0
        out[a, b] = out[b, a] = s
    return out


def ref_reconstructed(tables: list, groups: list[list[int]], rays: int) -> set[int]:
    out = set()
    for cams in groups:
        count: dict[int, int] = {}
        for j in cams:
            for i in tables[j][0]:
                count[int(i)] = count.get(int(i), 0) + 1
        out |= {i for i, c in count.items() if c >= rays}
    return out


def ref_tree_levels(C: np.ndarray, level0: list[dict], tables: list, axes: np.ndarray,
                    cost: str, rays: int, memory: bool) -> list[list[dict]]:
    """The levels above level 0 by SPEC §8's greedy rule, loops only; with memory the pair
    score is the brute-force c' over the markers not yet reconstructed."""
    levels, prev, removed = [], level0, set()
    while len(prev) > 1:
        if memory:
            removed |= ref_reconstructed(tables, [g["cameras"] for g in prev], rays)
            c = ref_reduced(cost, tables, axes, C, removed)
        else:
            c = C
        merged, level = set(), []
        for g in range(len(prev)):
            if g in merged:
                continue
            best, best_h = -1.0, None
            for h in range(g + 1, len(prev)):
                if h in merged:
                    continue
                s = max(c[a, b] for a in prev[g]["cameras"] for b in prev[h]["cameras"])
                if s > best:
                    best, best_h = s, h
            if best_h is None:
                level.append({"children": [g], "cameras": list(prev[g]["cameras"]),
                              "score": 0.0})
            else:
                merged |= {g, best_h}
                level.append({"children": [g, best_h],
                              "cameras": prev[g]["cameras"] + prev[best_h]["cameras"],
                              "score": best})
        levels.append(level)
        prev = level
    return levels


def random_tables(rng: np.random.Generator, n: int, m: int, density: float) -> list:
    out = []
    for _ in range(n):
        ids = np.flatnonzero(rng.random(m) < density)
        out.append((ids, rng.uniform(0.05, 1.0, ids.size)))
    return out


def random_axes(rng: np.random.Generator, n: int) -> np.ndarray:
    a = rng.normal(size=(n, 3))
    return a / np.linalg.norm(a, axis=1, keepdims=True)


@pytest.mark.parametrize("cost", ["quantity", "quality"])
@pytest.mark.parametrize("seed", range(6))
def test_reduced_cost_equals_brute_force(cost: str, seed: int) -> None:
    rng = np.random.default_rng(seed)
    n, m = int(rng.integers(2, 14)), int(rng.integers(1, 40))
    tables = random_tables(rng, n, m, float(rng.uniform(0.05, 0.6)))
    if seed % 2:  # p = 0 entries (a hostile table): identified, so they count in quality's |I'|
        tables = [(ids, np.where(rng.random(ids.size) < 0.3, 0.0, q)) for ids, q in tables]
    axes = random_axes(rng, n)
    adj = rng.random((n, n)) < 0.7
    adj = (adj | adj.T) & ~np.eye(n, dtype=bool)  # some pairs pruned, like a neighbour cap
    C = cost_matrix(cost, tables, axes, adj)
    C = np.triu(C, 1) + np.triu(C, 1).T
    removed = {int(i) for i in rng.choice(m, size=int(rng.integers(0, m)), replace=False)}
    P, B = dense_tables(tables, n)
    cols = np.unique(np.concatenate([t[0] for t in tables]))
    keep = ~np.isin(cols, sorted(removed))
    got = reduced_cost(cost, P, B, MatchMemory(tables, axes, cost, 2).S, C, keep)
    want = ref_reduced(cost, tables, axes, C, removed)
    assert np.array_equal(got == 0, want == 0)
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=0)
    assert np.array_equal(got, got.T)
    # With nothing removed, c' is the cost itself (up to the order of the sum).
    full = reduced_cost(cost, P, B, MatchMemory(tables, axes, cost, 2).S, C,
                        np.ones(cols.size, dtype=bool))
    np.testing.assert_allclose(full, C, rtol=1e-12, atol=0)


def _same_tree(got: dict, want_levels: list[list[dict]]) -> None:
    assert len(got) == len(want_levels)
    for gl, wl in zip(got, want_levels, strict=True):
        assert [(g["children"], g["cameras"]) for g in gl] == \
            [(w["children"], w["cameras"]) for w in wl]
        np.testing.assert_allclose([g["score"] for g in gl], [w["score"] for w in wl],
                                   rtol=1e-12, atol=0)


@pytest.mark.parametrize("rays", [2, 3])
@pytest.mark.parametrize("cost", ["quantity", "quality"])
@pytest.mark.parametrize("seed", range(5))
def test_memory_tree_equals_brute_force(cost: str, rays: int, seed: int) -> None:
    rng = np.random.default_rng(100 + seed)
    n, m = int(rng.integers(3, 17)), int(rng.integers(5, 60))
    tables = random_tables(rng, n, m, float(rng.uniform(0.05, 0.4)))
    axes = random_axes(rng, n)
    C = cost_matrix(cost, tables, axes, ~np.eye(n, dtype=bool))
    C = np.triu(C, 1) + np.triu(C, 1).T
    for first in ("greedy", "max"):
        tree = association_tree(C, first, cost, memory=MatchMemory(tables, axes, cost, rays))
        validate_tree(tree, n)
        _same_tree(tree["levels"][1:],
                   ref_tree_levels(C, tree["levels"][0], tables, axes, cost, rays, True))
        plain = association_tree(C, first, cost)
        assert tree["levels"][0] == plain["levels"][0]  # level 0 is unchanged
        _same_tree(plain["levels"][1:],
                   ref_tree_levels(C, plain["levels"][0], tables, axes, cost, rays, False))


def test_missing_tables_identify_nothing() -> None:
    # Camera 1's table never came: same tree as with an empty table for it.
    tables = list(TABLES6)
    C = cost_matrix("quantity", TABLES6, AXES6, ~np.eye(6, dtype=bool))
    with_none = [t if j != 1 else None for j, t in enumerate(tables)]
    empty = [t if j != 1 else (np.zeros(0, np.int64), np.zeros(0)) for j, t in enumerate(tables)]
    a = association_tree(C, "greedy", "quantity", memory=MatchMemory(with_none, AXES6, "quantity", 2))
    b = association_tree(C, "greedy", "quantity", memory=MatchMemory(empty, AXES6, "quantity", 2))
    assert a == b
    validate_tree(a, 6)
    none = association_tree(C, "greedy", "quantity", memory=MatchMemory([None] * 6, AXES6,
                                                                        "quantity", 2))
    assert all(g["score"] == 0.0 for lv in none["levels"][1:] for g in lv)  # nothing to score
    with pytest.raises(ValueError):
        MatchMemory(TABLES6, AXES6, "static", 2)


# ---------------------------------------------------------------------------------------------
# the offline run

def test_memory_off_gives_todays_tree_and_on_is_valid() -> None:
    base = RunParams(cameras=12, markers=120, frames=3, seed=4)
    rig = make_rig(base)
    off = list(simulate_frames(base, rig))
    on = list(simulate_frames(RunParams(**{**base.__dict__, "memory": True}), rig))
    for r_off, r_on in zip(off, on, strict=True):
        # Off: today's tree (no memory argument) on the frame's C, no label.
        assert r_off.tree == association_tree(r_off.C, "greedy", "quantity")
        assert "memory" not in r_off.tree
        validate_tree(r_on.tree, 12)
        assert r_on.tree["memory"] is True
        assert np.array_equal(r_on.C, r_off.C)
        assert r_on.tree["levels"][0] == r_off.tree["levels"][0]


def test_memory_has_no_more_zero_rate_levels_than_the_report() -> None:
    """A property that could fail: on a fixed seed set with r = 2 the levels that reconstruct
    nothing (though reconstructable markers are left) are no more with memory than without."""
    totals = {}
    for memory in (False, True):
        zero = 0
        for seed in range(4):
            p = RunParams(cameras=20, markers=200, frames=3, seed=seed, rays=2, memory=memory)
            ev = [r.evaluation for r in simulate_frames(p, make_rig(p))]
            zero += zero_rate_levels(ev)[0]
        totals[memory] = zero
    assert totals[True] <= totals[False], totals
    assert totals[False] > 0  # the seed set does exercise the report's zero-rate levels


# ---------------------------------------------------------------------------------------------
# the distributed run (lock-step): trees equal `camsel simulate --memory` bit for bit

RUN_ARGS = ["--cameras", "8", "--markers", "100", "--frames", "20", "--cost", "quantity",
            "--seed", "3", "--memory"]


def test_the_distributed_case_exercises_memory() -> None:
    """The launch below is only a check of memory if its trees differ from the report's."""
    p = RunParams(cameras=8, markers=100, frames=20, seed=3, memory=True)
    rig = make_rig(p)
    on = [r.tree["levels"] for r in simulate_frames(p, rig)]
    off = [r.tree["levels"] for r in simulate_frames(RunParams(cameras=8, markers=100, frames=20,
                                                               seed=3), rig)]
    assert on != off


@pytest.mark.integration
@pytest.mark.parametrize("exchange,hosting", [("mesh", ["--per-process", "3"]),
                                              ("forward", ["--per-process", "2"]),
                                              ("mesh", [])])
async def test_launch_memory_equals_simulate_lockstep(tmp_path: Path, exchange: str,
                                                      hosting: list[str]) -> None:
    from test_distributed import launch_lockstep_equals_simulate
    full = await launch_lockstep_equals_simulate(tmp_path, RUN_ARGS, 20, "--exchange", exchange,
                                                 *hosting)
    assert all(t.get("memory") is True for t in full["trees"])
    # Every table was in when its tree was built (a frame message overtaken by its own tree,
    # `frame/stale`, happens with or without memory and is not this test's business).
    assert not any("tables/missing" in d for d in full["drops"]["by_process"].values()), \
        full["drops"]


@pytest.mark.integration
async def test_launch_memory_with_an_absent_camera_counts_its_missing_table(
        tmp_path: Path) -> None:
    """Camera 3 never starts: its table never comes, which is counted (drop tables/missing) and
    scored as an empty table; the trees equal the offline computation with that table empty."""
    from test_distributed import launch

    from camsel.rigio import load_rig
    from sim.simulate import dynamic_cost, frame_source, frame_tables, make_world
    frames = 10
    code, out, err = await launch(tmp_path, "--cameras", "8", "--markers", "100", "--frames",
                                  str(frames), "--seed", "3", "--memory", "--absent", "3",
                                  "--exchange", "mesh", "--pace", "lockstep",
                                  "--startup-timeout", "3", "--save-trees", "--json")
    assert code == 0, err
    full = json.loads((tmp_path / "results.json").read_text())
    assert full["drops"]["by_process"]["coordinator/0"]["tables/missing"] == frames
    params = RunParams(**full["params"])
    rig = load_rig(tmp_path / "rig.json")
    world = make_world(rig, params.cap)
    empty = (np.zeros(0, dtype=np.int64), np.zeros(0))
    assert len(full["trees"]) == frames
    for tree, frame in zip(full["trees"], frame_source(params, rig), strict=False):
        tables = frame_tables(rig, frame, params.sigma)
        tables[3] = empty
        C = dynamic_cost("quantity", tables, world)
        want = association_tree(C, "greedy", "quantity", memory=MatchMemory(
            [None if j == 3 else t for j, t in enumerate(tables)], rig.optical_axes,
            "quantity", 2))
        assert json.dumps(tree, sort_keys=True) == json.dumps(want, sort_keys=True)


# ---------------------------------------------------------------------------------------------
# the coordinator's state machine, without a bus

class _Recorder:
    def __init__(self) -> None:
        self.sent: list[dict] = []

    def put(self, payload: bytes) -> None:
        from camsel import wire
        self.sent.append(wire.decode(payload))


def test_coordinator_keeps_each_frames_tables_until_its_tree() -> None:
    from camsel import wire
    from coordinator.node import Coordinator
    run, ms, now = "mem", 1_000_000, wire.now_ns()
    node = Coordinator(6, run, "quantity", "greedy", "mesh", None, 1.0, memory=True, rays=2,
                       axes=AXES6)
    node.ready = set(range(6))
    node.tree_pub = _Recorder()
    node.wake_at = lambda t: None
    C = cost_matrix("quantity", TABLES6, AXES6, ~np.eye(6, dtype=bool))
    hosts = {0: [0, 1, 2], 3: [3, 4, 5]}

    def tables(t: int, h: int) -> None:
        cams = hosts[h]
        msg = wire.make_tables(run, t, cams, [TABLES6[j] for j in cams], [0] * 3, [0] * 3, now,
                               10 * ms)
        node._on_tables(wire.tables_key(run, h), wire.encode(msg), now)

    def rows(t: int, h: int) -> None:
        msg = wire.make_rows(run, t, hosts[h], C[hosts[h]], "quantity", now, 10 * ms)
        node._on_rows(wire.rows_key(run, h), wire.encode(msg), now)

    # Frame 0: each process's tables then its rows (their order on one session).
    tables(0, 0)
    rows(0, 0)
    tables(0, 3)
    tables(0, 3)  # a second copy is dropped, the first stands
    assert node.drops.count("tables/duplicate") == 1
    assert node.tree_pub.sent == []
    rows(0, 3)
    (msg,) = node.tree_pub.sent
    want = association_tree(C, "greedy", "quantity",
                            memory=MatchMemory(TABLES6, AXES6, "quantity", 2))
    assert msg["tree"] == want and msg["missing"] == []
    assert msg["tree"]["levels"][1][0]["cameras"] == [0, 1, 4, 5]  # the hand-worked merge
    # Frame 1: host 3's table never came (its rows did): counted, and scored as empty tables.
    tables(1, 0)
    rows(1, 0)
    rows(1, 3)
    assert node.drops.count("tables/missing") == 1
    got = node.tree_pub.sent[-1]
    assert got["frame"] == 1
    assert got["tree"] == association_tree(C, "greedy", "quantity", memory=MatchMemory(
        [TABLES6[j] if j < 3 else None for j in range(6)], AXES6, "quantity", 2))
    assert got["tree"] != want
    # A table after its tree is late.
    tables(1, 3)
    assert node.drops.count("tables/late") == 1
