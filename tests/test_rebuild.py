"""Hybrid association (``--rebuild-every K``): the tree is built on frames t with t % K == 0 and
sent again on the frames between, which skip im_overlap and the costs.

Offline: every tree is checked against association_tree of an independently computed C (the
frame's own for a built frame, its base frame's for the others), scores against each frame's own
truth. The coordinator's reuse path (hold while the base is being built, fall back when the base
never comes) is driven by hand without a bus; one lock-step launch checks the distributed run
against the offline one and that the camnodes only worked on the built frames.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from test_distributed import canon, launch, simulate_json

import sim.simulate as simulate_mod
from camsel import wire
from camsel.errors import InputError
from camsel.rigio import load_rig
from coordinator.node import Coordinator
from coordinator.tree import association_tree
from sim.evaluate import evaluate_tree, present_markers
from sim.limits import check_params
from sim.simulate import (
    RunParams,
    dynamic_cost,
    frame_source,
    frame_tables,
    make_rig,
    make_world,
    simulate_frames,
)

RUN = "rebuild"
MS = 1_000_000


def own_trees(params: RunParams) -> list[tuple[np.ndarray, dict]]:
    """(C, tree) of every frame from its own tables: today's behaviour, computed here."""
    rig = make_rig(params)
    world = make_world(rig, params.cap)
    out = []
    for _, frame in zip(range(params.frames), frame_source(params, rig), strict=False):
        C = dynamic_cost(params.cost, frame_tables(rig, frame, params.sigma), world)
        out.append((C, association_tree(C, params.first_level, params.cost)))
    return out


@pytest.fixture(scope="module")
def small() -> RunParams:
    return RunParams(cameras=8, markers=80, frames=7, seed=5)


def test_k1_builds_every_frame_from_its_own_rows(small: RunParams) -> None:
    want = own_trees(small)
    got = list(simulate_frames(small, make_rig(small)))
    assert [r.frame for r in got] == list(range(7))
    for r, (C, tree) in zip(got, want, strict=True):
        assert np.array_equal(r.C, C)
        assert canon(r.tree) == canon(tree)
    # Not vacuous: the world moves, so frames have trees of their own.
    assert len({canon(t) for _, t in want}) > 1


def test_k3_reuses_the_base_frames_tree_and_scores_each_frame_on_its_own_truth(
        small: RunParams) -> None:
    params = RunParams(**{**small.as_dict(), "rebuild_every": 3})
    own = own_trees(small)
    rig = make_rig(params)
    got = list(simulate_frames(params, rig))
    for r in got:
        base = r.frame - r.frame % 3
        C, tree = own[base]
        assert np.array_equal(r.C, C), r.frame
        assert canon(r.tree) == canon(tree), r.frame
    assert canon(got[0].tree) == canon(got[1].tree) == canon(got[2].tree)
    assert canon(got[3].tree) == canon(own[3][1])  # frame 3 is rebuilt ...
    # ... and the reuse is visible: some frame between builds would have had another tree.
    assert any(canon(own[t][1]) != canon(own[t - t % 3][1]) for t in (1, 2, 4, 5))
    # Scores: frame 4's reused tree against frame 4's own observations, not frame 3's.
    frames = list(zip(range(7), frame_source(params, rig), strict=False))
    f4 = frames[4][1]
    want = evaluate_tree(own[3][1], f4.images.observed, params.rays, present_markers(f4.truth))
    assert json.dumps(got[4].evaluation, sort_keys=True) == json.dumps(want, sort_keys=True)
    f3 = frames[3][1]
    assert not np.array_equal(f3.images.observed, f4.images.observed)


def test_frames_between_builds_run_no_im_overlap_and_no_cost(small: RunParams,
                                                            monkeypatch: pytest.MonkeyPatch) -> None:
    calls = {"im_overlap": [], "cost": 0}
    real_overlap, real_cost = simulate_mod.im_overlap, simulate_mod.cost_matrix

    def counting_overlap(rig, j, *a, **k):
        calls["im_overlap"].append(j)
        return real_overlap(rig, j, *a, **k)

    def counting_cost(*a, **k):
        calls["cost"] += 1
        return real_cost(*a, **k)

    monkeypatch.setattr(simulate_mod, "im_overlap", counting_overlap)
    monkeypatch.setattr(simulate_mod, "cost_matrix", counting_cost)
    params = RunParams(**{**small.as_dict(), "rebuild_every": 3})
    world = make_world(make_rig(params), None)
    seen = []  # the pipeline's own work (scoring may run im_overlap for its own ends)
    for frame, _ in simulate_mod.combo_frames(params, world, [("quantity", "greedy")]):
        seen.append((frame.frame, len(calls["im_overlap"]), calls["cost"]))
    n = params.cameras
    # Cumulative counts after each frame: work only on frames 0, 3 and 6.
    assert seen == [(0, n, 1), (1, n, 1), (2, n, 1), (3, 2 * n, 2), (4, 2 * n, 2),
                    (5, 2 * n, 2), (6, 3 * n, 3)]


def test_combo_frames_reuses_every_dynamic_combo_and_keeps_static(small: RunParams) -> None:
    params = RunParams(**{**small.as_dict(), "frames": 4, "rebuild_every": 2})
    world = make_world(make_rig(params), None)
    combos = [("quantity", "greedy"), ("quality", "max"), ("static", "greedy")]
    outs = [out for _, out in simulate_mod.combo_frames(params, world, combos)]
    rig = world.rig
    frames = list(zip(range(4), frame_source(params, rig), strict=False))
    for t, out in enumerate(outs):
        base = frames[t - t % 2][1]
        tables = frame_tables(rig, base, params.sigma)
        for cost, first in combos[:2]:
            C = dynamic_cost(cost, tables, world)
            assert np.array_equal(out[(cost, first)][0], C)
            assert canon(out[(cost, first)][1]) == canon(association_tree(C, first, cost))
        static = world.static_cost()
        assert canon(out[combos[2]][1]) == canon(association_tree(static, "greedy", "static"))


def test_params_refuse_k0_and_static() -> None:
    with pytest.raises(InputError, match="rebuild-every"):
        check_params(RunParams(rebuild_every=0))
    with pytest.raises(InputError):
        check_params(RunParams(cost="static", rebuild_every=2))
    check_params(RunParams(rebuild_every=5))


def test_tree_message_reused_from_is_optional_and_checked() -> None:
    tree = association_tree(np.zeros((3, 3)), "greedy", "quantity")
    plain = wire.decode(wire.encode(wire.make_tree(RUN, 4, tree)))
    assert "reused_from" not in plain
    assert wire.validate(plain, "tree", n_cameras=3)["frame"] == 4
    for ok in (0, 3, 4):
        msg = wire.decode(wire.encode(wire.make_tree(RUN, 4, tree, reused_from=ok)))
        assert wire.validate(msg, "tree", n_cameras=3)["reused_from"] == ok
    for bad in (5, -1, "3", 2.0, True):
        msg = wire.decode(wire.encode(wire.make_tree(RUN, 4, tree)))
        msg["reused_from"] = bad
        with pytest.raises(wire.WireError):
            wire.validate(msg, "tree", n_cameras=3)


# ---- the coordinator's reuse path, without a bus -------------------------------------------

class Recorder:
    def __init__(self) -> None:
        self.sent: list[dict] = []

    def put(self, payload: bytes) -> None:
        self.sent.append(wire.validate(wire.decode(payload), "tree", n_cameras=4))


def coordinator(k: int) -> Coordinator:
    node = Coordinator(4, RUN, "quantity", "greedy", "mesh", None, 1.0, rebuild_every=k)
    node.ready = set(range(4))
    node.tree_pub = Recorder()
    node.wake_at = lambda t: None
    return node


def frame_msg(t: int, now: int) -> bytes:
    return wire.encode(wire.make_frame(RUN, t, 10, now, 10 * MS))


def rows_msg(t: int, cams: list[int], rows: np.ndarray, now: int) -> bytes:
    return wire.encode(wire.make_rows(RUN, t, cams, rows, "quantity", now, 10 * MS))


C4 = np.array([[0, 3, 1, 0], [3, 0, 0, 2], [1, 0, 0, 5], [0, 2, 5, 0]], dtype=float)


def test_coordinator_holds_reuse_frames_until_the_base_tree_is_built() -> None:
    now = wire.now_ns()
    node = coordinator(3)
    node._on_frame(wire.frame_key(RUN), frame_msg(0, now), now)
    node._on_rows(wire.rows_key(RUN, 0), rows_msg(0, [0, 1], C4[:2], now), now)
    # Frames 1 and 2 come while frame 0 still waits for rows 2 and 3: held, nothing sent.
    node._on_frame(wire.frame_key(RUN), frame_msg(1, now), now)
    node._on_frame(wire.frame_key(RUN), frame_msg(2, now), now)
    assert node.tree_pub.sent == []
    node._on_rows(wire.rows_key(RUN, 2), rows_msg(0, [2, 3], C4[2:], now), now)
    t0, t1, t2 = node.tree_pub.sent
    assert [m["frame"] for m in (t0, t1, t2)] == [0, 1, 2]
    assert "reused_from" not in t0 and t1["reused_from"] == t2["reused_from"] == 0
    # greedy by hand on C4: (0, 1) with 3, then (2, 3) with 5.
    assert [g["cameras"] for g in t0["tree"]["levels"][0]] == [[0, 1], [2, 3]]
    assert canon(t1["tree"]) == canon(t0["tree"]) == canon(t2["tree"])
    assert node.stats["trees_reused"] == 2 and node.stats["trees_reused_fallback"] == 0
    # The base is built now: frame 2 again is a duplicate, not a third copy.
    node._on_frame(wire.frame_key(RUN), frame_msg(2, now), now)
    assert node.drops.count("frame/duplicate") == 1 and len(node.tree_pub.sent) == 3


def test_coordinator_falls_back_to_the_newest_tree_when_the_base_never_comes() -> None:
    now = wire.now_ns()
    node = coordinator(3)
    node._on_frame(wire.frame_key(RUN), frame_msg(0, now), now)
    node._on_rows(wire.rows_key(RUN, 0), rows_msg(0, [0, 1, 2, 3], C4, now), now)
    # The sim skipped frame 3 (overload): frame 4's base will never be built.
    node._on_frame(wire.frame_key(RUN), frame_msg(4, now), now)
    (t0, t4) = node.tree_pub.sent
    assert t4["frame"] == 4 and t4["reused_from"] == 0 and canon(t4["tree"]) == canon(t0["tree"])
    assert node.stats["trees_reused_fallback"] == 1
    # A base still within its deadline, built from part of its rows: the held frames get that
    # tree, missing cameras and all.
    node._on_frame(wire.frame_key(RUN), frame_msg(6, now), now)
    node._on_rows(wire.rows_key(RUN, 0), rows_msg(6, [0, 1], C4[:2], now), now)
    node._on_frame(wire.frame_key(RUN), frame_msg(7, now), now)
    node.on_deadline(now + 9 * MS)
    t6, t7 = node.tree_pub.sent[2:]
    assert t6["missing"] == t7["missing"] == [2, 3] and t7["reused_from"] == 6


def test_coordinator_with_no_tree_at_all_sends_one_of_no_rows() -> None:
    now = wire.now_ns()
    node = coordinator(2)
    node._on_frame(wire.frame_key(RUN), frame_msg(1, now), now)  # frame 0 never came
    (t1,) = node.tree_pub.sent
    assert t1["frame"] == 1 and "reused_from" not in t1 and t1["missing"] == [0, 1, 2, 3]
    assert node.stats["trees_reused_fallback"] == 1


# ---- distributed ----------------------------------------------------------------------------

@pytest.mark.integration
@pytest.mark.parametrize("exchange", ["mesh", "forward"])
async def test_launch_rebuild_every_3_equals_simulate(tmp_path: Path, exchange: str) -> None:
    frames, k = 10, 3
    run_args = ["--cameras", "5", "--markers", "60", "--frames", str(frames), "--seed", "6",
                "--rebuild-every", str(k)]
    code, out, err = await launch(tmp_path, *run_args, "--exchange", exchange,
                                  "--pace", "lockstep", "--save-trees", "--json")
    assert code == 0, err
    full = json.loads((tmp_path / "results.json").read_text())
    assert full["latency"]["take"]["kept"] == frames
    params = RunParams(**full["params"])
    assert params.rebuild_every == k
    offline = list(simulate_frames(params, load_rig(tmp_path / "rig.json")))
    assert [canon(t) for t in full["trees"]] == [canon(r.tree) for r in offline]  # bit for bit
    want = simulate_json(run_args)
    for key in ("reconstructable", "levels", "all_pairs_ray_comparisons"):
        assert canon(full[key]) == canon(want[key]), key
    built = math.ceil(frames / k)
    assert full["rebuild"] == {"every": k, "built": built, "reused": frames - built,
                               "reused_other": 0}
    counters = full["processes"]["counters"]
    cams = [v for name, v in counters.items() if name.startswith("camnode/")]
    assert len(cams) == 5
    for c in cams:  # the camnodes worked on the built frames only
        assert c["frames"] == built and c["rx:input"] == built, c
    coord = counters["coordinator/0"]
    assert coord["trees"] == frames and coord["trees_reused"] == frames - built
    assert coord["trees_reused_fallback"] == 0


@pytest.mark.integration
@pytest.mark.realtime
async def test_launch_rebuild_every_3_in_real_time_equals_simulate(tmp_path: Path) -> None:
    """Paced by the clock, the frames between builds still carry no inputs and get the offline
    trees. Slow rate, generous budget (a shared machine): this is about equality, not speed;
    the hold path of overlapping frames is driven deterministically above."""
    frames, k = 30, 3
    run_args = ["--cameras", "6", "--markers", "60", "--frames", str(frames), "--seed", "7",
                "--rebuild-every", str(k)]
    code, out, err = await launch(tmp_path, *run_args, "--rate", "20", "--budget-ms", "1000",
                                  "--pace", "realtime", "--save-trees", "--json")
    assert code == 0, err
    full = json.loads((tmp_path / "results.json").read_text())
    take = full["latency"]["take"]
    assert take["skipped"] == 0 and take["kept"] == frames, take
    offline = list(simulate_frames(RunParams(**full["params"]), load_rig(tmp_path / "rig.json")))
    assert [canon(t) for t in full["trees"]] == [canon(r.tree) for r in offline]
    built = math.ceil(frames / k)
    assert full["rebuild"] == {"every": k, "built": built, "reused": frames - built,
                               "reused_other": 0}
