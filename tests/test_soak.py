"""Long takes stay flat: fixed-size per-frame storage, and a short soak on real processes.

The unit tests drive the bounded stores (camsel.profiling.StampRing, TakeTally and
sim.simulate.EvaluationMean) against the whole-take functions they replace, and the sim's
per-frame state through its own handlers without a bus. The integration test
runs `camsel launch` for 1,250 lock-step frames on a small rig (bench/soak.py's runner; the
long soaks are bench/soak.py's) with a history shorter than the take, so every ring wraps, and
checks that no frame was lost and that no process's resident memory grew by more than a bound
over the take's second half.
"""

from __future__ import annotations

import json
import random
import sys
from pathlib import Path

import numpy as np
import pytest

from camsel import profiling
from sim.simulate import EvaluationMean

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "bench"))
import soak  # noqa: E402 — bench/soak.py, not a package

FRAMES = 1250
CAMERAS = 5
MARKERS = 10
HISTORY = 250  # < FRAMES: the rings of every node wrap 5 times
RSS_FROM, RSS_TO = 500, 1000  # the growth's frames: after start-up, to the last RSS point
# VmRSS growth allowed per process from frame RSS_FROM to RSS_TO, MiB. Per-frame records kept in
# RAM grew a process by about 1 KiB a frame (a dict of stamps; with 60 markers, 2,000 frames:
# every camnode 1.2–1.35 MiB, the coordinator 1.0 and the sim 2.1 over 1,250 frames), so by
# 0.4 MiB or more over these 500 frames, whatever the markers. With the fixed rings and 10
# markers a process grew by at most 0.035 MiB here (a machine loaded at 17 on 2 cores): the
# allocator settling. 60 markers made that settling up to 0.45 MiB, which needed 1,250 frames
# measured and 2,000 played; 10 markers keep the per-frame arrays small and steady, so a short
# take tells records from settling.
RSS_GROWTH_MAX_MB = 0.2


def test_stamp_ring_keeps_the_last_frames() -> None:
    ring = profiling.StampRing(8, 2)
    for t in range(20):
        row = ring.row(t)
        row[:] = [t, 10 * t]
    assert ring.row(3) is None  # older than the frames kept: refused, the newer row stays
    frames, table = ring.window()
    assert frames.tolist() == list(range(12, 20))
    assert table[:, 1].tolist() == [10 * t for t in range(12, 20)]
    assert ring.has(19) and not ring.has(11)
    ring.row(20)[0] = 7  # claiming a row zeroes what the older frame left in it
    assert ring.window()[1][-1].tolist() == [7, 0]


def test_take_tally_equals_the_whole_take_functions() -> None:
    rng = np.random.default_rng(3)
    F, period, budget = 25_000, 8_000_000, 24_000_000
    due = np.arange(F, dtype=np.int64) * period + 10**9
    pub = np.where(rng.random(F) < 0.1, 0, due + 1000)  # 10 % never sent
    rx = np.where((pub > 0) & (rng.random(F) < 0.97), due + rng.integers(1, 3 * budget, F), 0)
    partial = rng.random(F) < 0.05
    points = np.where(rng.random(F) < 0.6, rx + 5, 0)  # a reconstructing take's points
    tally = profiling.TakeTally(budget, period, window=10_000)
    with_points = profiling.TakeTally(budget, period, window=10_000, points=True)
    for t in range(F):
        tally.add(t, int(pub[t]), int(due[t]), int(rx[t]), bool(partial[t]))
        with_points.add(t, int(pub[t]), int(due[t]), int(rx[t]), bool(partial[t]), int(points[t]))
    assert tally.take == profiling.take_outcomes(pub, due, rx, partial, budget)
    assert with_points.take == profiling.take_outcomes(pub, due, rx, partial, budget, points)
    assert tally.frames == profiling.frame_outcomes(due, rx, period)
    wins = tally.windows()
    assert [(w["first"], w["last"]) for w in wins] == [(0, 9999), (10000, 19999), (20000, 24999)]
    for w in wins:
        sl = slice(w["first"], w["last"] + 1)
        part = profiling.take_outcomes(pub[sl], due[sl], rx[sl], partial[sl], budget)
        assert {k: w[k] for k in tally.KINDS} == {k: part[k] for k in tally.KINDS}
        got = (pub[sl] > 0) & (rx[sl] > 0)
        assert w["round_trip"] == profiling.percentiles_us((rx[sl] - pub[sl])[got])
    with pytest.raises(ValueError, match="out of order"):
        tally.add(F + 1, 0, 0, 0, False)


def test_unsent_rest_of_a_take_counts_at_once_as_frame_by_frame() -> None:
    """The rest of a take that stopped early, counted in one call, equals the same frames added
    one by one (a short rest); a rest of 10^12 frames is counted too, in one extra window."""
    def played(tally: profiling.TakeTally, n: int) -> None:
        for t in range(n):
            tally.add(t, 10 + t, 5 + t, 40 + t if t % 3 else 0, t % 5 == 0)

    a, b = profiling.TakeTally(20, 10, window=100), profiling.TakeTally(20, 10, window=100)
    played(a, 130)
    played(b, 130)
    for t in range(130, 350):
        a.add(t, 0, 0, 0, False)
    b.add_unsent(220)
    assert (a.take, a.frames, a.next) == (b.take, b.frames, b.next)
    wa, wb = a.windows(), b.windows()
    assert [(w["first"], w["frames"], w["skipped"]) for w in wa[:2]] == \
        [(w["first"], w["frames"], w["skipped"]) for w in wb[:2]]  # the windows filled alike
    assert (wb[2]["first"], wb[2]["last"], wb[2]["skipped"]) == (200, 349, 150)  # the rest: one
    huge = profiling.TakeTally(20, 10, window=100)
    played(huge, 130)
    huge.add_unsent(10**12)
    assert huge.take["total"] == 130 + 10**12 and huge.take["skipped"] == 10**12
    assert huge.frames["dropped"] - a.frames["dropped"] == 10**12 - 220
    assert len(huge.windows()) == 3 and huge.windows()[-1]["last"] == 130 + 10**12 - 1


def test_evaluation_mean_does_not_depend_on_order() -> None:
    """Trees scored as they arrive (any order) average to the same bits as in frame order, and
    to the exact mean of the values."""
    from fractions import Fraction

    rng = random.Random(5)
    evals = [{"reconstructable": rng.randrange(100), "all_pairs_ray_comparisons": rng.randrange(10**6),
              "group_comparisons": 3, "all_pairs_group_comparisons": 6,
              "levels": [{"level": 0, "groups": 2, "merges": 2, "new": rng.randrange(50),
                          "rate": rng.random() / 3, "unmatched": rng.randrange(50),
                          "cumulative_share": rng.random(), "ray_comparisons": rng.randrange(500)}]}
             for _ in range(3000)]
    means = []
    for order in (evals, list(reversed(evals)), rng.sample(evals, len(evals))):
        acc = EvaluationMean()
        for e in order:
            acc.add(e)
        means.append(json.dumps(acc.mean(), sort_keys=True))
    assert means[0] == means[1] == means[2]
    got = json.loads(means[0])["levels"][0]
    exact = sum(Fraction(e["levels"][0]["rate"]) for e in evals) / len(evals)
    assert abs(Fraction(got["rate"]) - exact) <= Fraction(abs(got["rate"])) * 2**-52
    assert got["new"] == sum(e["levels"][0]["new"] for e in evals) / len(evals)
    bad = {**evals[0], "levels": [{**evals[0]["levels"][0], "groups": 3}]}
    with pytest.raises(ValueError, match="different shapes"):
        acc.add(bad)


class _Recorder:
    def put(self, payload: bytes) -> None:
        pass


def test_sim_keeps_fixed_storage_over_a_long_take(tmp_path: Path) -> None:
    """The sim's per-frame state, driven without a bus: the ring wraps, every frame is tallied
    once, the ground truth of frames whose tree never came is bounded, and a tree of a frame
    given up is dropped, not scored."""
    from camsel import wire
    from camsel.rigio import save_rig
    from coordinator.tree import association_tree
    from sim import node as sim_node
    from sim.simulate import RunParams, frame_source, make_rig

    F, H = 3000, 2048  # more unanswered frames (1500) than the sim keeps the truth of (1024)
    params = RunParams(cameras=4, markers=20, seed=1, frames=F)
    rig = make_rig(params)
    save_rig(rig, tmp_path / "rig.json")
    sim = sim_node.Sim(params, str(tmp_path / "rig.json"), "soak", 120.0, "lockstep", 1000.0,
                       [0, 1, 2, 3], 1.0, 1.0, False, history=H,
                       frames_out=str(tmp_path / "frames.jsonl"))
    sim.frame_pub, sim.input_pubs, sim.coordinator_up = _Recorder(), [], True
    frame = next(frame_source(params, rig))
    tree = association_tree(np.zeros((4, 4)), "greedy", "quantity")
    budget = int(1e9)
    answered = [t for t in range(F) if t % 2]  # every other frame never gets a tree
    held = 0
    for t in range(F):
        sim._send(t, frame, 10**9 + t)
        if t % 2:
            sim._on_tree("k", wire.encode(wire.make_tree("soak", t, tree, [], 0, 10**9 + t,
                                                         budget)), 10**9 + t + 10)
        held = max(held, len(sim.observed))
    assert held == sim_node.OBSERVED_MAX
    assert sim.ring.capacity == H and sim.tally.next == F - H  # tallied as they left the ring
    sim._on_tree("k", wire.encode(wire.make_tree("soak", 0, tree, [], 0, 0, budget)), 5)
    assert sim.drops.count("tree/unexpected") == 1  # frame 0 was given up long ago
    sim._tally_until(F - 1)
    assert sim.tally.take == {"total": F, "kept": len(answered), "partial": 0, "late": 0,
                              "no_tree": F - len(answered), "skipped": 0}
    assert sim.scores.n == len(answered)
    frames, w = sim._window()
    assert frames.tolist() == list(range(F - H, F))
    assert (w["tree_rx"] > 0).tolist() == [bool(t % 2) for t in range(F - H, F)]
    sim.frames_file.close()
    lines = [json.loads(x) for x in (tmp_path / "frames.jsonl").read_text().splitlines()]
    assert sorted(e["frame"] for e in lines) == list(range(F))  # one line a frame, what it got
    assert [e["frame"] for e in lines if e["outcome"] == "kept"] == answered
    assert {e["outcome"] for e in lines if e["frame"] % 2 == 0} == {"no_tree"}


@pytest.mark.integration
def test_soak_no_frame_lost_memory_flat(tmp_path: Path) -> None:
    argv = soak.launch_argv(tmp_path, CAMERAS, FRAMES, 120.0, "lockstep", MARKERS, 1,
                            ["--seed", "7", "--save-trees", "--history", str(HISTORY)])
    run = soak.run_soak(tmp_path, argv, period_s=0.5, timeout_s=240.0)
    assert run["code"] == 0, run["stderr"][-3000:]
    pids = json.loads((tmp_path / "pids.json").read_text())
    assert not [n for n, pid in pids.items() if soak.vmrss_mb(pid) is not None], "left running"
    res = run["result"]

    # No frame lost: every frame has a whole tree (no camera missing), within the budget.
    assert res["latency"]["take"]["kept"] == FRAMES, res["latency"]["take"]
    assert res["drops"]["trees_with_missing_cameras"] == 0
    lines = [json.loads(x) for x in (tmp_path / "trees.jsonl").read_text().splitlines()]
    assert sorted(e["frame"] for e in lines) == list(range(FRAMES))
    for e in lines:  # the top of every tree joins all cameras
        (top,) = e["tree"]["levels"][-1]
        assert sorted(top["cameras"]) == list(range(CAMERAS))

    # The detail is the last HISTORY frames; the take-level figures cover every frame.
    assert res["latency"]["window"] == {"first": FRAMES - HISTORY, "last": FRAMES - 1,
                                        "frames": HISTORY, "history": HISTORY,
                                        "whole_take": False}
    assert len(res["raw"]["frame_pub_ns"]) == HISTORY
    assert res["latency"]["end_to_end"]["n"] == HISTORY
    (win,) = res["latency"]["windows"]
    assert (win["first"], win["last"], win["kept"], win["round_trip"]["n"]) == \
        (0, FRAMES - 1, FRAMES, FRAMES)
    assert len(res["frames"]) == FRAMES  # per-frame scores streamed to frames.jsonl, inlined

    # Memory: VmRSS as each process read it itself, at ready, at the end, and by frame.
    procs = res["processes"]
    names = {"sim", "coordinator/0", *(f"camnode/{j}" for j in range(CAMERAS))}
    assert set(procs["rss_ready_mb"]) == set(procs["rss_end_mb"]) == names
    assert all(0 < v < 1024 for v in procs["rss_ready_mb"].values())
    growth = procs["rss_growth"]
    assert set(growth) == names
    assert all(g["from_frame"] == RSS_FROM and g["to_frame"] == RSS_TO for g in growth.values()), growth
    assert max(g["mb"] for g in growth.values()) < RSS_GROWTH_MAX_MB, growth
