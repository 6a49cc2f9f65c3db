"""Real time degrades, never collapses: frames are rendered only when sent, from a per-frame seed;
the sim admits a frame only when its tree can come back in time; every frame's outcome is written.

Offline: the frame source's advance/render split against full iteration and against the seed
derivation by hand; the admission model against hand-worked timelines; the take's summary and
warning lines. Integration: a short real-time take whose kept frames equal `camsel simulate`'s,
tree for tree.
"""

from __future__ import annotations

from itertools import islice

import numpy as np
import pytest

from camsel import profiling
from camsel.config import WorldConfig
from camsel.errors import InputError
from sim.frames import RENDER_STREAM, FrameSource, render_rng, rig_rng
from sim.render import render_images
from sim.rig import generate_rig

MS = 1_000_000  # ns


# --- the frame source: the world moves on, only sent frames are rendered ----------------------

@pytest.mark.parametrize("cfg", [WorldConfig(), WorldConfig(dropout=0.2, spurious=2.0)])
def test_skipping_renders_leaves_the_other_frames_bit_identical(cfg: WorldConfig) -> None:
    rig = generate_rig(12, rig_rng(3))
    full = list(islice(FrameSource(rig, 80, 5, cfg, occluders=2), 9))
    sparse = FrameSource(rig, 80, 5, cfg, occluders=2)
    for t in range(9):
        t_, pred, truth = sparse.advance()  # every frame: the world moves on
        assert t_ == t
        assert np.array_equal(pred, full[t].predictions) and np.array_equal(truth, full[t].truth)
        if t in (0, 4, 5, 8):  # only these are rendered, out of the stream's old order
            assert sparse.render(t, truth).same_as(full[t].images), t


def test_frame_render_seed_is_its_own_grandchild() -> None:
    # By hand, from numpy's own spawning: root → child RENDER_STREAM → its child t.
    ref = np.random.SeedSequence(11).spawn(4)[RENDER_STREAM].spawn(7)[6]
    assert np.array_equal(render_rng(11, 6).random(5), np.random.default_rng(ref).random(5))
    rig = generate_rig(6, rig_rng(1))
    src = FrameSource(rig, 30, 11)
    frames = list(islice(src, 7))
    want = render_images(rig, frames[6].truth, np.random.default_rng(ref), WorldConfig())
    assert frames[6].images.same_as(want)
    assert not frames[5].images.same_as(frames[6].images)
    for bad in (-1, 1.5, True):
        with pytest.raises(InputError):
            render_rng(11, bad)


# --- admission: a frame goes out only when its tree can come back in time ----------------------

def test_admission_by_hand() -> None:
    from sim.node import Admission

    a = Admission(25 * MS, 8_333_333)
    assert a.max_in_flight == 3  # ⌊25 / 8.33⌋
    assert a.decide(0, 0, 0, 0, set()) is None  # nothing in flight: always sent
    a.sent(0, 0, set())
    assert a.decide(8 * MS, 8 * MS, 8 * MS, 0, {0}) is None  # nothing measured yet
    assert a.decide(8 * MS, 8 * MS, 8 * MS, 0, {0, 1, 2}) == "in_flight"
    a.tree(0, 0, 20 * MS, 0)
    assert a.lone == 20 * MS
    a.sent(1, 100 * MS, set())  # alone: predicted back at 100 + 20
    assert a.back[1] == 120 * MS
    # Frame due at 110 with frame 1 in flight: back at max(110 + 20, 120 + no spacing yet) = 130,
    # within 110 + 25; 6 ms of render still to do make it 136: past the budget.
    assert a.decide(110 * MS, 110 * MS, 110 * MS, 0, {1}) is None
    assert a.decide(110 * MS, 110 * MS, 110 * MS, 6 * MS, {1}) == "predicted_late"
    # Decided ahead, at 110 for a frame due at 125: frame 1 is predicted back by then.
    assert a.decide(125 * MS, 125 * MS, 110 * MS, 30 * MS, {1}) is None
    # Overdue at 121 (predicted 120, no tree): still in flight at 125; 125 + 30 + 20 > 150.
    assert a.decide(125 * MS, 125 * MS, 121 * MS, 30 * MS, {1}) == "predicted_late"
    # A lone frame goes however long one frame takes.
    assert a.decide(200 * MS, 200 * MS, 200 * MS, 10**9, set()) is None


def test_a_lone_frame_under_overload_carries_a_budget_it_can_make() -> None:
    """Round trips under the deadline's share of the budget: every frame carries the take's
    budget. Past it (overload), a frame sent alone carries 3 measured round trips, at most 8
    budgets, so its waits do not cut it short; a frame with another in flight never does."""
    from sim.node import Admission

    a = Admission(25 * MS, 8_333_333)
    assert a.frame_budget(set()) == 25 * MS  # nothing measured yet
    a.tree(0, 0, 20 * MS, 0)  # 20 ms < 0.85 × 25 ms: the budget fits
    assert a.frame_budget(set()) == 25 * MS
    for t in range(1, 10):  # the round trip grows to 50 ms (whole trees, late)
        a.tree(t, 100 * t * MS, (100 * t + 50) * MS, 100 * t * MS)
    assert a.lone == 50 * MS
    assert a.frame_budget(set()) == 150 * MS
    assert a.frame_budget({7}) == 25 * MS  # not alone: the take's budget
    for t in range(10, 20):
        a.tree(t, 100 * t * MS, (100 * t + 90) * MS, 100 * t * MS)
    assert a.frame_budget(set()) == 200 * MS  # 3 × 90 ms capped at 8 × 25 ms


def test_admission_spacing_from_overlapping_trees() -> None:
    from sim.node import Admission

    a = Admission(60 * MS, 8_333_333)
    a.sent(0, 0, set())
    a.sent(1, 10 * MS, {0})
    a.tree(0, 0, 40 * MS, 0)
    a.tree(1, 10 * MS, 80 * MS, 10 * MS)  # sent before tree 0 came: 40 ms between the two trees
    assert a.lone == 55 * MS  # median of 40 and 70
    assert a.spacing(80 * MS) == 40 * MS
    assert a.spacing(80 * MS + 10**9) == pytest.approx(20 * MS)  # halves per idle second
    a.sent(2, 100 * MS, set())  # alone: back at 155
    # Behind it, a frame due at 110 would be back at ≈ 155 + 40, past 110 + 60.
    assert a.decide(110 * MS, 110 * MS, 110 * MS, 0, {2}) == "predicted_late"
    for k in range(12):  # the lone figure is the median of the last 9 round trips
        a.tree(10 + k, 0, (k + 1) * MS, 0)
    assert a.lone == 8 * MS  # median of 4 .. 12 ms
    # A tree cut short by a deadline (not whole) did not make it in time: it counts as one
    # period past its budget (due 0 + 60 + 8.33 ms), not as the 3 ms it took.
    for k in range(5):
        a.tree(30 + k, 0, 3 * MS, 0, whole=False)
    assert a.lone == 60 * MS + 8_333_333  # 5 of the last 9 samples


def test_admission_window_shrinks_on_a_miss_and_grows_back() -> None:
    from sim.node import Admission

    a = Admission(25 * MS, 8_333_333, cut=0.5)
    assert a.window == 3.0  # starts at max_in_flight
    a.tree(0, 0, 10 * MS, 0)  # in time: stays at the maximum
    assert a.window == 3.0
    a.tree(1, 5 * MS, 40 * MS, 5 * MS)  # late (40 > 5 + 25): halved
    assert a.window == 1.5
    a.tree(2, 10 * MS, 45 * MS, 10 * MS, whole=False)  # sent before that cut: not cut again
    assert a.window == 1.5
    assert a.decide(50 * MS, 50 * MS, 50 * MS, 0, {7}) == "in_flight"  # ⌊1.5⌋ = 1 in flight
    a.tree(3, 50 * MS, 60 * MS, 50 * MS)  # in time: + 1/1.5
    assert a.window == pytest.approx(1.5 + 1 / 1.5)
    assert a.decide(90 * MS, 90 * MS, 90 * MS, 0, {7, 8}) == "in_flight"  # ⌊2.17⌋ = 2
    a.tree(4, 70 * MS, 200 * MS, 70 * MS, whole=False)  # sent after the cut: halved again
    assert a.window == pytest.approx((1.5 + 1 / 1.5) / 2)
    a.tree(5, 250 * MS, 400 * MS, 250 * MS, whole=False)
    assert a.window == 1.0  # never below one: a lone frame always goes
    assert Admission(25 * MS, 8_333_333).cut == 0.75  # the default: a miss costs a quarter
    assert a.decide(500 * MS, 500 * MS, 500 * MS, 0, set()) is None


class _Server:
    """A coordinator stand-in for the sim without a bus: frames are served one at a time,
    first in first out, ``service_s`` each, and their trees handed to the sim as Zenoh would."""

    def __init__(self, sim, tree, service_s: float, first_s: float | None = None) -> None:
        import queue
        import threading

        self.sim, self.tree, self.service_s = sim, tree, service_s
        self.first_s = service_s if first_s is None else first_s  # frame 0's service
        self.budgets: dict[int, int] = {}  # frame → the budget_ns it carried
        self.queue: queue.Queue = queue.Queue()
        # Per frame sent: (frames already waiting or being served, had a tree come back yet).
        self.queued_at_send: list[tuple[int, bool]] = []
        self._busy = 0
        self.answer_until: int | None = None  # frames after it get no tree
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def put(self, payload: bytes) -> None:  # the sim's frame publisher
        self.queued_at_send.append((self._busy, self.sim.admission.lone is not None))
        self._busy += 1
        self.queue.put(payload)

    def _serve(self) -> None:
        import time

        from camsel import wire
        while (payload := self.queue.get()) is not None:
            msg = wire.decode(payload)
            self.budgets[msg["frame"]] = msg["budget_ns"]
            if self.answer_until is not None and msg["frame"] > self.answer_until:
                with self.sim.lock:
                    self._busy -= 1
                continue  # a coordinator that stopped building trees, its token still up
            # The pipeline's compute, one frame at a time.
            time.sleep(self.first_s if msg["frame"] == 0 else self.service_s)
            reply = wire.encode(wire.make_tree(self.sim.run, msg["frame"], self.tree, [], 0,
                                               msg["due_ns"], msg["budget_ns"]))
            with self.sim.lock:
                self._busy -= 1
                self.sim._on_tree("tree", reply, wire.now_ns())

    def close(self) -> None:
        self.queue.put(None)
        self.thread.join(10)


def _play_served(sim, service_s: float, first_s: float | None = None,
                 answer_until: int | None = None) -> _Server:
    """Play ``sim``'s take against a :class:`_Server` (4 cameras' trees; none after frame
    ``answer_until``) and tally every frame."""
    from coordinator.tree import association_tree

    server = _Server(sim, association_tree(np.zeros((4, 4)), "greedy", "quantity"), service_s,
                     first_s)
    server.answer_until = answer_until
    sim.frame_pub, sim.input_pubs, sim.coordinator_up = server, [], True
    try:
        sim.play()
    finally:
        server.close()
    with sim.lock:
        sim._tally_until(sim.params.frames - 1)
        sim.frames_file.close()
    return server


def test_overloaded_sim_renders_only_what_it_sends_and_queues_nothing(tmp_path, monkeypatch) -> None:
    """A pipeline far slower than the rate (60 ms a frame, 120 Hz, budget 25 ms): the sim sends
    a frame when the one before is back, never a second behind it once it has measured one, and
    renders only the frames it sends (plus at most one rendered ahead and then not sent per frame
    sent); every frame has one line saying what it got."""
    import json

    from camsel.rigio import save_rig
    from sim import node as sim_node
    from sim.simulate import RunParams, make_rig

    F = 150
    params = RunParams(cameras=4, markers=20, seed=2, frames=F)
    save_rig(make_rig(params), tmp_path / "rig.json")
    sim = sim_node.Sim(params, str(tmp_path / "rig.json"), "over", 120.0, "realtime", 25.0,
                       [0, 1, 2, 3], 1.0, 1.0, False, frames_out=str(tmp_path / "frames.jsonl"))
    renders = []
    real_source = sim_node.frame_source

    def counted(p, rig):
        src = real_source(p, rig)
        plain = src.render
        src.render = lambda t, truth: (renders.append(t), plain(t, truth))[1]
        return src

    monkeypatch.setattr(sim_node, "frame_source", counted)
    server = _play_served(sim, 0.06)
    take, sent = sim.tally.take, sim.tally.sent
    why = (take, sim.skipped, sent, len(renders), server.queued_at_send)
    assert take["total"] == F and sent == len(server.queued_at_send) >= 2, why
    assert take["skipped"] == F - sent == sum(sim.skipped.values()), why
    assert sim.skipped["predicted_late"] + sim.skipped["in_flight"] > 0, why
    assert max((q for q, measured in server.queued_at_send if measured), default=0) == 0, why
    assert len(renders) <= 2 * sent, why
    assert set(renders) >= {t for t in range(F) if sim.pub[t]}
    lines = [json.loads(x) for x in (tmp_path / "frames.jsonl").read_text().splitlines()]
    assert sorted(e["frame"] for e in lines) == list(range(F))
    by = {e["frame"]: e for e in lines}
    for t in range(F):
        if not sim.pub[t]:
            assert by[t]["outcome"] == "skipped" and by[t]["reason"] in sim_node.SKIP_REASONS
        elif sim.tree_rx[t]:  # 60 ms > 25 ms: a tree is late, unless it is the first ones' luck
            assert by[t]["outcome"] == ("late" if sim.tree_rx[t] > sim.due[t] + 25 * MS else "kept")
            assert by[t]["missing"] == [] and by[t]["partial"] == []
        else:
            assert by[t]["outcome"] == "no_tree"


def test_frame_zero_goes_alone_and_the_clock_starts_when_its_tree_is_in(tmp_path) -> None:
    """A take whose first frame is slow (500 ms where the others take 1 ms; 10 Hz, budget
    300 ms), as every process's first messages make it: frame 0 is sent alone with the lock-step
    budget on the wire, and frames 1.. are due from the moment its tree came in (t0 = tree 0's
    arrival, frame t at t0 + t × period), so none of them waits behind it or is judged against a
    clock that ran while it was out. Frame 0 is judged as any frame (late: 500 ms > 300 ms), and
    its round trip is not fed to the admission."""
    import json

    from camsel.rigio import save_rig
    from sim import node as sim_node
    from sim.simulate import RunParams, make_rig

    F, period, budget, tree_timeout_s = 6, 100 * MS, 300 * MS, 5.0
    params = RunParams(cameras=4, markers=20, seed=3, frames=F)
    save_rig(make_rig(params), tmp_path / "rig.json")
    sim = sim_node.Sim(params, str(tmp_path / "rig.json"), "first", 10.0, "realtime", 300.0,
                       [0, 1, 2, 3], 1.0, tree_timeout_s, False,
                       frames_out=str(tmp_path / "frames.jsonl"))
    server = _play_served(sim, 0.001, first_s=0.5)
    rx0 = int(sim.tree_rx[0])
    why = (sim.tally.take, sim.skipped, server.budgets, rx0)
    assert server.budgets[0] == int(tree_timeout_s * 1e9), why  # the lock-step budget
    assert server.queued_at_send[0] == (0, False) and rx0 > 0, why
    sent = [t for t in range(1, F) if sim.pub[t]]
    assert sent and sent[0] == 1, why  # nothing in flight at frame 1: it always goes
    assert server.queued_at_send[1][0] == 0, why  # frame 0 was served and back before it
    for t in sent:  # the schedule starts at tree 0's arrival
        assert int(sim.due[t]) == rx0 + t * period and int(sim.pub[t]) >= rx0, (t, why)
        assert server.budgets[t] <= 8 * budget, (t, why)  # a take's budget, not frame 0's
    # Frame 0 is scored against the take's budget from its send: 500 ms served → late.
    lines = {e["frame"]: e for e in map(json.loads, (tmp_path / "frames.jsonl").read_text()
                                         .splitlines())}
    assert int(sim.due[0]) <= int(sim.pub[0]) and rx0 - int(sim.due[0]) > budget
    assert lines[0]["outcome"] == "late" and sim.tally.take["late"] >= 1, why
    # The admission saw every tree but frame 0's (F − 1 ≤ its 9 samples: all of them kept).
    want = sorted(int(sim.tree_rx[t]) - int(sim.pub[t]) for t in sent if sim.tree_rx[t])
    assert sorted(sim.admission._rt) == want, why


def test_lockstep_ends_when_trees_stop_coming_with_the_coordinator_up(tmp_path) -> None:
    """Lock-step whose coordinator answers frames 0..4 and then nothing, its token still up
    (tree timeout 0.2 s, 40 frames): frames 5, 6 and 7 wait out a timeout each with no tree at
    all coming back, and the take ends there, the 32 frames left counted as ``no_trees`` instead
    of 32 more timeouts; the faults say so. A tree that comes back late, after its timeout,
    counts as a sign of life: the same take whose trees all come back late plays to its end."""
    import json
    from dataclasses import replace

    from camsel.rigio import save_rig
    from camsel_cli.commands.launch import _ended_early, format_faults
    from sim import node as sim_node
    from sim.pacing import SILENT_WAITS
    from sim.simulate import RunParams, make_rig

    F = 40
    params = RunParams(cameras=4, markers=20, seed=4, frames=F)
    save_rig(make_rig(params), tmp_path / "rig.json")

    def sim(name: str, frames: int = F) -> sim_node.Sim:
        return sim_node.Sim(replace(params, frames=frames), str(tmp_path / "rig.json"), name,
                            10.0, "lockstep", 200.0,
                            [0, 1, 2, 3], 1.0, 0.2, False,
                            frames_out=str(tmp_path / f"{name}.jsonl"))

    quiet = sim("quiet")
    server = _play_served(quiet, 0.001, answer_until=4)
    assert SILENT_WAITS == 3
    sent = [t for t in range(F) if quiet.pub[t]]
    assert sent == list(range(8)), (sent, quiet.skipped)  # 5, 6, 7 each waited out
    assert quiet.skipped["no_trees"] == F - 8 and quiet.trees_stopped, quiet.skipped
    assert set(server.budgets) == set(range(8))
    result = quiet.result({}, 1.0)
    faults = result["faults"]
    assert faults["trees_stopped"] and faults["frames_after_trees_stopped"] == F - 8
    take = result["latency"]["take"]
    assert take["total"] == F and take["kept"] == 5 and take["no_tree"] == 3, take
    assert take["skipped_by_reason"]["no_trees"] == F - 8, take
    assert "32 frame(s) not played" in format_faults({"exits": [], **faults})
    lines = [json.loads(x) for x in (tmp_path / "quiet.jsonl").read_text().splitlines()]
    assert [e["outcome"] for e in lines] == ["kept"] * 5 + ["no_tree"] * 3
    # launch reports it as cut short (exit 1), not as a whole take.
    status, reason = _ended_early(result, F, "complete", None)
    assert status == "cut_short" and "ended at frame 8 (32 frames not played)" in reason, reason

    # Every tree after its 0.2 s timeout (0.3 s each, first in first out): each 0.2 s wait is
    # for a tree still queued, but any three in a row hear one of the trees before it.
    late = sim("late", 10)
    _play_served(late, 0.3, answer_until=None)
    assert not late.trees_stopped and late.skipped["no_trees"] == 0, late.skipped
    assert all(late.pub[t] for t in range(10)), late.skipped
    assert _ended_early(late.result({}, 1.0), 10, "complete", None) == ("complete", None)


def test_a_lockstep_take_whose_coordinator_never_came_back_is_cut_short() -> None:
    """The sim's result when lock-step's coordinator went at frame 30 of 50 and its start-up
    timeout ran out: frames 30..49 skipped as ``no_coordinator``. launch calls the take cut short
    (exit 1) and says why; a signal's own status and reason are kept as they are."""
    from camsel_cli.commands.launch import _ended_early

    result = {"latency": {"take": {"skipped_by_reason": {"no_coordinator": 20}}},
              "faults": {"coordinator_lost": True, "frames_without_coordinator": 20}}
    status, reason = _ended_early(result, 50, "complete", None)
    assert status == "cut_short" and "did not come back" in reason and "20 frames not played" \
        in reason, reason
    assert _ended_early(result, 50, "cut_short", "interrupted by SIGTERM") == \
        ("cut_short", "interrupted by SIGTERM")
    # Back within the timeout: frames skipped while it was away, the take played to its end.
    back = {"latency": {"take": {"skipped_by_reason": {"no_coordinator": 3}}},
            "faults": {"coordinator_lost": False, "frames_without_coordinator": 3}}
    assert _ended_early(back, 50, "complete", None) == ("complete", None)


# --- the take's summary ---------------------------------------------------------------------

TAKE = {"total": 1000, "kept": 600, "partial": 50, "late": 30, "no_tree": 20, "skipped": 300,
        "skipped_by_reason": {"in_flight": 20, "predicted_late": 0, "behind": 280},
        "partial_by_cause": {"cameras_missing": 30, "rows_partial": 20},
        "late_by_cause": {"cameras_missing": 10, "rows_partial": 0}}


def test_one_take_summary_and_the_misses_by_cause() -> None:
    from camsel_cli.commands.launch import overload_warning

    assert profiling.format_take(TAKE, 25.0) == (
        "take: 1000 frames, 600 kept (60.0 %: whole tree within the 25 ms budget), 50 partial, "
        "30 late, 20 without a tree, 300 skipped (behind 280, in_flight 20)")
    assert profiling.format_misses(TAKE) == (
        "300 skipped (30.0 %: behind 280, in_flight 20), 50 partial (5.0 %: 30 with cameras "
        "missing, 20 with partial rows), 30 late (3.0 %: 10 with cameras missing), 20 without a "
        "tree (2.0 %)")
    w = overload_warning({"pace": "realtime", "rate_hz": 120.0, "budget_ms": 25.0, "take": TAKE})
    assert w is not None and "\n" not in w
    assert "600 of 1000 frames kept (60.0 %); missed: 300 skipped (30.0 %: behind 280" in w
    assert profiling.format_period({"total": 600, "on_time": 225, "late": 369, "dropped": 6}, 50.0) \
        == ("within one period (50 ms): 225 of 600 frames had their tree before the next frame was "
            "due, 369 after it, 6 no tree")


def test_partial_frames_tallied_by_cause() -> None:
    tally = profiling.TakeTally(budget_ns=100, period_ns=10)
    flags = [0, profiling.PARTIAL_MISSING, profiling.PARTIAL_ROWS,
             profiling.PARTIAL_MISSING | profiling.PARTIAL_ROWS, profiling.PARTIAL_ROWS]
    rx = [50, 50, 50, 50, 500]  # the last one is late: late, whatever its rows
    for t, (f, r) in enumerate(zip(flags, rx, strict=True)):
        tally.add(t, 1, 0, r, f)
    assert tally.take["kept"] == 1 and tally.take["partial"] == 3 and tally.take["late"] == 1
    assert tally.partial_by_cause == {"cameras_missing": 2, "rows_partial": 1}
    assert tally.late_by_cause == {"cameras_missing": 0, "rows_partial": 1}


# --- a real take: the kept frames are simulate's, tree for tree ---------------------------------

@pytest.mark.integration
async def test_kept_frames_equal_simulate_tree_for_tree(tmp_path) -> None:
    """A short real-time take (8 cameras, 25 Hz, 80 frames, default budget): every frame's line
    says what it got, agreeing with the take's tally and with the frame's own stamps; every kept
    frame's tree and scores equal `camsel simulate`'s of that frame, whichever frames around it
    were skipped, partial or late. A loaded machine loses frames, never correctness."""
    import json
    from collections import Counter

    from test_distributed import canon, launch, simulate_json

    from camsel.rigio import load_rig
    from sim.node import SKIP_REASONS
    from sim.simulate import RunParams, simulate_frames

    F = 80
    run_args = ["--cameras", "8", "--markers", "100", "--frames", str(F), "--seed", "6"]
    code, out, err = await launch(tmp_path, *run_args, "--rate", "25", "--pace", "realtime",
                                  "--save-trees", "--json")
    assert code == 0, err
    got = json.loads(out)
    full = json.loads((tmp_path / "results.json").read_text())
    lines = got["frames"]
    assert [e["frame"] for e in lines] == list(range(F))  # one line a frame
    take = got["latency"]["take"]
    kinds = ("kept", "partial", "late", "no_tree", "skipped")
    assert Counter(e["outcome"] for e in lines) == Counter({k: take[k] for k in kinds if take[k]})
    raw = full["raw"]
    assert raw["first_frame"] == 0 and len(raw["due_ns"]) == F  # the whole take in full detail
    budget_ns = int(round(got["latency"]["budget_ms"] * 1e6))
    want_frames = simulate_json(run_args)["frames"]
    want_trees = [r.tree for r in simulate_frames(RunParams(**full["params"]),
                                                  load_rig(tmp_path / "rig.json"))]
    trees = full["trees"]
    for e in lines:
        t, outcome = e["frame"], e["outcome"]
        pub, rx, due = raw["frame_pub_ns"][t], raw["tree_rx_ns"][t], raw["due_ns"][t]
        if outcome == "skipped":
            assert pub == 0 and trees[t] is None and e["reason"] in SKIP_REASONS
            continue
        if outcome == "no_tree":
            assert pub > 0 and rx == 0
            continue
        assert rx > 0 and (rx > due + budget_ns) == (outcome == "late"), e
        whole = not e["missing"] and not e["partial"]
        if outcome != "late":
            assert whole == (outcome == "kept"), e
        if outcome == "kept":
            assert canon(trees[t]) == canon(want_trees[t]), t
            scores = {k: v for k, v in e.items() if k not in ("outcome", "missing", "partial")}
            assert canon(scores) == canon(want_frames[t]), t
    assert take["kept"] > 0
