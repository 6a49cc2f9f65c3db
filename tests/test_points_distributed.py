"""The distributed take rebuilds the points (``--reconstruct``; SPEC §9b, §10).

Integration: a short lock-step take on a real local Zenoh; a client subscribed to
``camsel/<run>/points`` before the take gets every frame's points, which equal, bit for bit,
those `camsel simulate`'s pipeline rebuilds from the same seed (its own in-process run, not the
take's); markers.c3d and truth.c3d equal the files that run's frames give; results.json's
reconstruction means equal simulate's. Units: the blobs riding on the rows (present only with the
option, validated, malformed ones a counted drop), the run spec's check of the option.
"""

from __future__ import annotations

import asyncio
import json
import threading
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import zenoh
from test_distributed import launch

from camsel import wire
from camsel.errors import InputError
from camsel.profiling import ms_text
from camsel.rigio import load_rig
from camsel.runspec import RunParams, RunSpec
from camsel.zconf import EmbeddedRouter, client_config

N, M, FRAMES, SEED = 5, 30, 12, 3
RUN_ARGS = ["--cameras", str(N), "--markers", str(M), "--frames", str(FRAMES), "--seed", str(SEED)]


# ------------------------------------------------------------------------------------- units

def _rows(blobs):
    return wire.make_rows("pt1", 4, [1, 2], np.zeros((2, N)), "quantity", 10, 1000, blobs=blobs)


def _dropped(msg: dict) -> list[str]:
    drops = wire.DropCounter("test", log_first=0)
    out = wire.decode_or_drop(wire.encode(msg), "rows", drops, key=wire.rows_key("pt1", 1),
                              run="pt1", n_cameras=N, n_markers=M)
    assert (out is None) == (drops.total == 1)
    return list(drops.as_dict())


def test_rows_carry_blobs_only_when_given_and_they_round_trip() -> None:
    plain = _rows(None)
    assert not {"blobs", "blob_offsets", "blob_labels"} & set(plain)  # off: not a byte more
    xy = np.array([[10.0, 20.0], [30.5, 40.25], [1.0, 2.0]])
    msg = _rows(([0, 2, 3], xy, np.array([5, -1, 29])))
    got = wire.decode_validated(wire.encode(msg), "rows", n_cameras=N, n_markers=M)
    assert got["blob_offsets"] == [0, 2, 3]
    assert np.array_equal(got["blobs"], xy) and got["blobs"].dtype == np.dtype("<f8")
    assert got["blob_labels"].tolist() == [5, -1, 29]
    assert len(wire.encode(msg)) - len(wire.encode(plain)) > xy.nbytes


def test_rows_with_malformed_blobs_are_counted_drops() -> None:
    xy = np.array([[10.0, 20.0], [30.5, 40.25], [1.0, 2.0]])
    good = _rows(([0, 2, 3], xy, np.array([5, -1, 29])))
    assert _dropped(good) == []
    nan = xy.copy()
    nan[1, 0] = np.nan
    cases = {
        "rows/nonfinite": {**good, "blobs": nan},
        "rows/shape": {**good, "blobs": xy[:, :1].copy()},
        "rows/field": {**good, "blob_offsets": [0, 3, 2]},  # not non-decreasing to B
    }
    for reason, msg in cases.items():
        assert _dropped(msg) == [reason], reason
    assert _dropped({k: v for k, v in good.items() if k != "blob_offsets"}) == ["rows/field"]
    assert _dropped({**good, "blob_offsets": [0, 2]}) == ["rows/shape"]  # K + 1 entries
    assert _dropped({**good, "blob_labels": np.array([5, -2, 0])}) == ["rows/range"]
    assert _dropped({**good, "blob_labels": np.array([5, 0, M])}) == ["rows/range"]
    assert _dropped({**good, "blobs": xy.astype("<f4")}) == ["rows/dtype"]


def test_camnode_labels_are_the_offline_labels() -> None:
    """camnode.blobs' labels of one process's cameras equal sim.reconstruct.frame_labels of the
    whole frame, on those cameras' rows (two implementations, same im_overlap tables)."""
    from camnode.blobs import overlaps_riding
    from sim.reconstruct import frame_labels
    from sim.simulate import frame_overlaps, frame_source, make_rig
    params = RunParams(cameras=N, markers=M, seed=SEED)
    rig = make_rig(params)
    frame = next(iter(frame_source(params, rig)))
    im = frame.images
    want = frame_labels(frame_overlaps(rig, frame, params.sigma), im.offsets)
    cams = [1, 2, 3]
    a, b = im.offsets[1], im.offsets[4]
    offsets = (im.offsets[1:5] - a).tolist()
    for mode in ("off", "geometry", "identity"):
        res, riding = overlaps_riding(rig, cams, frame.predictions, params.sigma, im.centroids[a:b],
                                      offsets, "greedy", mode)
        assert len(res) == 3
        if mode == "off":
            assert riding is None
            continue
        assert riding[0] == offsets and np.array_equal(riding[1], im.centroids[a:b])
        assert (riding[2] is None) == (mode == "geometry")
        if mode == "identity":
            assert np.array_equal(riding[2], want[a:b])


def test_run_spec_checks_reconstruct() -> None:
    spec = RunSpec(run="r1", rig="rig.json", params=RunParams(), reconstruct="geometry")
    spec.check()
    for ok in (RunParams(cost="static"), RunParams(rebuild_every=2)):  # the rows carry the blobs
        replace(spec, params=ok).check()
    for bad, text in ((replace(spec, reconstruct="yes"), "reconstruct must be one of"),
                      (replace(spec, floor=True), "bus floor"),
                      (replace(spec, baseline_frames=-1), "baseline_frames must be an integer"),
                      (replace(spec, baseline_frames=2.5), "baseline_frames must be an integer"),
                      (replace(spec, baseline_frames=1001), "from 0 to 1000"),
                      (replace(spec, points_workers=-1), "points_workers must be auto or an"),
                      (replace(spec, points_workers=65), "points_workers .* from 0 to 64"),
                      (replace(spec, points_workers=True), "points_workers must be auto or an"),
                      (replace(spec, points_workers="all"), "points_workers must be auto or an")):
        with pytest.raises(InputError, match=text):
            bad.check()
    assert RunSpec.from_dict(spec.to_dict()).reconstruct == "geometry"
    assert RunSpec.from_dict(replace(spec, baseline_frames=0).to_dict()).baseline_frames == 0
    assert RunSpec.from_dict(replace(spec, points_workers=3).to_dict()).points_workers == 3
    assert RunSpec.from_dict(spec.to_dict()).points_workers == "auto"  # the default


def test_auto_points_workers_is_a_process_per_core_in_real_time_only() -> None:
    """``auto``: one thread where one frame is in flight (lock-step) or one core is all there is;
    in real time a process per core, at most AUTO_POINTS_WORKERS; a number is itself."""
    from camsel.runspec import AUTO_POINTS_WORKERS, points_workers_for
    assert AUTO_POINTS_WORKERS == 4
    got = {(pace, c): points_workers_for("auto", pace, c)
           for pace in ("realtime", "lockstep") for c in (1, 2, 3, 16)}
    assert got == {("realtime", 1): 0, ("realtime", 2): 2, ("realtime", 3): 3,
                   ("realtime", 16): 4, ("lockstep", 1): 0, ("lockstep", 2): 0,
                   ("lockstep", 3): 0, ("lockstep", 16): 0}
    assert points_workers_for(0, "realtime", 16) == 0 and points_workers_for(3, "lockstep", 1) == 3


# -------------------------------------------------------------------------------- integration

def _offline(full: dict, rig_path: Path, mode: str):
    """simulate's frames with the tree's points, on the take's params and rig."""
    from sim.simulate import simulate_frames
    params = RunParams(**full["params"])
    return params, list(simulate_frames(params, load_rig(rig_path), reconstruct=mode,
                                        keep_points=True))


@pytest.mark.integration
@pytest.mark.parametrize("mode,hosting,baselines,tree", [
    ("geometry", "2", None, []), ("identity", "3", 4, []),
    # Trees not made from the frame's rows: the rows carry the blobs only.
    ("geometry", "3", 0, ["--cost", "static", "--save-trees"]),
    ("identity", "2", 0, ["--rebuild-every", "5", "--save-trees"]),
    # Matched in two processes of the coordinator's own, up to two frames at a time.
    ("geometry", "2", 0, ["--points-workers", "2"])],
    ids=["geometry", "identity", "static-tree", "tree-reused", "two-matching-processes"])
async def test_take_points_equal_simulate(tmp_path: Path, mode: str, hosting: str,
                                          baselines: int | None, tree: list[str]) -> None:
    """``baselines``: --baseline-frames (None: the default, 20, so every one of the 12 frames;
    4: every third frame, 0, 3, 6 and 9)."""
    run = f"points-{mode}-{len(tree)}-{tree[0][2:6] if tree else ''}"
    got: dict[int, dict] = {}
    lock = threading.Lock()
    with EmbeddedRouter() as router, zenoh.open(client_config([router.endpoint])) as s:
        def on_points(sample: zenoh.Sample) -> None:
            msg = wire.decode_validated(sample.payload.to_bytes(), "points", n_cameras=N, run=run)
            with lock:
                assert msg["frame"] not in got
                got[msg["frame"]] = msg

        sub = s.declare_subscriber(wire.route_key(run, "points"), on_points)
        code, out, err = await launch(tmp_path, *RUN_ARGS, "--pace", "lockstep", "--run-id", run,
                                      "--router", router.endpoint, "--insecure", "--per-process",
                                      hosting, "--reconstruct", mode, "--json", *tree,
                                      *([] if baselines is None else
                                        ["--baseline-frames", str(baselines)]))
        await asyncio.sleep(0)
        sub.undeclare()
    assert code == 0, err
    full = json.loads((tmp_path / "results.json").read_text())
    params, frames = _offline(full, tmp_path / "rig.json", mode)
    assert sorted(got) == list(range(FRAMES))
    take = full["latency"]["take"]  # the sim counts the points it got as the client did
    assert take["points"] == take["kept_with_points"] == take["kept"] == FRAMES, take
    assert full["reconstruction"]["frames_without_points"] == 0
    assert sum(m["points"].shape[0] for m in got.values()) > 5 * FRAMES  # points to compare
    from camsel_cli.commands._checks import take_file_bytes
    from sim.reconstruct import SCORE_KEYS
    # The disk check's estimate covers the lines with their points' scores, and what it adds a
    # line for them covers the bytes each line's scores take.
    assert (tmp_path / "frames.jsonl").stat().st_size <= take_file_bytes(FRAMES, N, False, True)
    added = take_file_bytes(1, N, False, True) - take_file_bytes(1, N, False, False)
    scores = [len(json.dumps(json.loads(x)["reconstruction"]))
              for x in (tmp_path / "frames.jsonl").read_text().splitlines()]
    assert len(scores) == FRAMES and 0 < max(scores) <= added, (max(scores), added)
    every = {None: 1, 4: 3, 0: 0}[baselines]
    lines = [json.loads(x) for x in (tmp_path / "frames.jsonl").read_text().splitlines()]
    for f in frames:
        msg, want = got[f.frame], f.points
        # Each frame's line scores its points as simulate scores that frame's; the baselines,
        # run after the take, are in results.json's entry of the frames they ran on, as
        # simulate's are (the line was written before them).
        line = lines[f.frame]["reconstruction"]
        assert line["all_pairs"] is None and line["oracle"] is None
        entry = full["frames"][f.frame]["reconstruction"]
        assert {k: entry["tree"][k] for k in SCORE_KEYS if k != "ms"} == \
            {k: f.reconstruction["tree"][k] for k in SCORE_KEYS if k != "ms"}, f.frame
        for part in ("all_pairs", "oracle"):
            if every and f.frame % every == 0:
                assert _but_ms(entry[part]) == _but_ms(f.reconstruction[part]), (f.frame, part)
            else:
                assert entry[part] is None, (f.frame, part)
        assert msg["missing"] == [] and msg["mode"] == mode
        assert np.array_equal(msg["points"], want["points"]), f.frame  # bit for bit
        assert np.array_equal(msg["residual_mm"], want["residual_mm"]), f.frame
        assert msg["ray_tests"] == f.reconstruction["tree"]["ray_tests"]
        assert (msg["n_rays"] >= 2).all() and msg["n_rays"].shape == (want["points"].shape[0],)
    if mode == "geometry" and not tree:
        _check_replay_points(tmp_path, frames)
    if tree and "--save-trees" in tree:  # the take's trees were the static or reused ones
        assert (params.cost, params.rebuild_every) != ("quantity", 1)
        assert [t["levels"] for t in full["trees"]] == [f.tree["levels"] for f in frames]
    if baselines != 0:
        _check_scores(full, frames, 1 if baselines is None else 3)
    _check_c3d(tmp_path, frames, params, full["c3d"]["rate_hz"])
    if "--points-workers" in tree:  # the matching processes went with the coordinator
        coordinator = json.loads((tmp_path / "pids.json").read_text())["coordinator"]
        assert _in_session(coordinator) == []


def _check_replay_points(out: Path, frames: list) -> None:
    """The replay's figure of each frame's points is simulate's scores of that frame; a take
    longer than the figure draws point by point is drawn as the mean of each bin of frames."""
    from camsel_cli.replay import MAX_POINTS, Replay
    rp = Replay(out)
    series = rp.points_series()
    for key in ("true_positives", "ghosts", "missed"):
        assert series[key].tolist() == [f.reconstruction["tree"][key] for f in frames], key
    fig = rp.page_config()["figures"]["points"]
    assert fig["data"][0]["y"] == [f.reconstruction["tree"]["true_positives"] for f in frames]
    # 3 bins' worth of frames a point: frames 0, 1, 2 → one point, a frame without points left out.
    rp.frames = 3 * MAX_POINTS
    rp.lines = {t: {"reconstruction": None if t % 3 == 2 else
                    {"tree": {"true_positives": t % 3, "ghosts": 0, "missed": 1}}}
                for t in range(rp.frames)}
    long = rp.points_figure({})["data"]
    assert len(long[0]["x"]) == MAX_POINTS and long[0]["x"][:2] == [1.0, 4.0]
    assert set(long[0]["y"]) == {0.5} and set(long[2]["y"]) == {1.0}


def _in_session(sid: int) -> list[int]:
    """The live processes of session ``sid`` (a node is a session leader: its children are in
    its session unless they left it)."""
    left = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:  # gone meanwhile
            continue
        if int(fields[3]) == sid and fields[0] != "Z":
            left.append(int(stat.parent.name))
    return left


@pytest.mark.integration
@pytest.mark.realtime
async def test_a_real_time_take_counts_each_frames_points_from_its_first_frame(tmp_path: Path) -> None:
    """Paced by the clock, at a rate the matching keeps up with (5 Hz, 12 frames of 5 cameras):
    every frame is kept with its points, counted per frame (raw points_rx_ns: after its tree),
    and none of the first frames is skipped: frame 0's points (a first matching's and scoring's
    one-off costs) are paid before the clock starts, as its tree is."""
    code, out, err = await launch(tmp_path, *RUN_ARGS, "--pace", "realtime", "--rate", "5",
                                  "--budget-ms", "1000", "--reconstruct", "geometry")
    assert code == 0, err
    full = json.loads((tmp_path / "results.json").read_text())
    take = full["latency"]["take"]
    assert take["skipped"] == 0 and take["kept"] == FRAMES, take
    assert take["points"] == take["kept_with_points"] == FRAMES, take
    raw = full["raw"]
    assert all(p > t > 0 for p, t in zip(raw["points_rx_ns"], raw["tree_rx_ns"], strict=True))
    # Each frame's points come after its tree: every percentile of their latency is above the
    # trees' (order statistics of element-wise larger samples).
    lat = full["latency"]
    pts, trees = lat["points_round_trip"], lat["sim_round_trip"]
    assert pts["n"] == trees["n"] == FRAMES
    assert all(pts[k] > trees[k] for k in ("p50_us", "p95_us", "p99_us", "max_us")), (pts, trees)
    assert f"3D points: in at the sim p50 {ms_text(pts['p50_us'])} ms, p99 " in out
    # --points-workers auto, in real time: a matching process per core (at most 4) on 2 or more.
    from camsel.process import cores
    where = (f"{min(cores(), 4)} matching processes of the coordinator" if cores() >= 2 else
             "the coordinator's matching thread")
    assert f"; {where}, --points-workers auto)" in out, out
    log = (tmp_path / "logs" / "coordinator.log").read_text()
    assert (f"matching in {min(cores(), 4)} processes of its own" in log) == (cores() >= 2), log
    assert f"with their 3D points: {FRAMES} of the kept frames (100.0 % of the take)" in out
    assert full["reconstruction"]["frames"] == FRAMES
    assert full["reconstruction"]["frames_without_points"] == 0
    # Each frame's line has its points' scores (its own count of points is on the points' key).
    assert [e["frame"] for e in full["frames"] if e["reconstruction"] is not None] == \
        list(range(FRAMES))


def _check_scores(full: dict, frames: list, every: int) -> None:
    """The take's tree scores are the offline run's over every frame; its baselines (all pairs,
    the oracle, the tree level by level) the offline run's over every ``every``-th frame."""
    from sim.reconstruct import SCORE_KEYS, ReconstructionMean
    acc, some = ReconstructionMean(), ReconstructionMean()
    for f in frames:
        acc.add(f.reconstruction)
        if f.frame % every == 0:
            some.add(f.reconstruction)
    rec = full["reconstruction"]
    want, have = acc.mean()["tree"], rec["tree"]
    assert rec["frames"] == FRAMES
    for k in SCORE_KEYS:
        if k != "ms":  # a wall time
            assert have[k] == want[k], k
    sampled = some.mean()
    assert rec["baselines"]["frames"] == len(range(0, FRAMES, every)) == sampled["frames"]
    assert rec["baselines"]["every"] == every and rec["baselines"]["without_tree"] == 0
    for got, ref in [(rec["all_pairs"], sampled["all_pairs"]), (rec["oracle"], sampled["oracle"]),
                     (rec["baselines"]["tree"], sampled["tree"]),
                     *zip(rec["tree"]["by_level"], sampled["tree"]["by_level"], strict=True)]:
        assert {k: v for k, v in got.items() if k != "ms"} == \
            {k: v for k, v in ref.items() if k not in ("ms", "by_level")}
    assert rec["all_pairs"]["ray_tests"] > rec["baselines"]["tree"]["ray_tests"] > 0
    # ... and each of those frames' own, as simulate scores that frame.
    by_frame = rec["baselines"]["by_frame"]
    assert [b["frame"] for b in by_frame] == list(range(0, FRAMES, every))
    for b in by_frame:
        want = frames[b["frame"]].reconstruction
        for part in ("all_pairs", "oracle"):
            assert _but_ms(b[part]) == _but_ms(want[part]), (b["frame"], part)
        assert _but_ms(b["tree"]) == _but_ms(want["tree"]), b["frame"]
        assert [_but_ms(lv) for lv in b["tree"]["by_level"]] == \
            [_but_ms(lv) for lv in want["tree"]["by_level"]], b["frame"]


def _but_ms(scores: dict) -> dict:
    """Scores without their wall times (and the per-level list, compared on its own)."""
    return {k: v for k, v in scores.items() if k not in ("ms", "by_level")}


def _check_c3d(out: Path, frames: list, params: RunParams, rate: float) -> None:
    """The take's C3D files equal those sim.c3d writes from the offline frames."""
    from sim.c3d import MARKERS_FILE, TRUTH_FILE, RunC3D, marker_labels, read_points
    c3d = RunC3D(len(frames), params.markers, marker_labels(params.markers))
    for f in frames:
        c3d.add(f.points["truth"], f.points)
    ref = out / "offline"
    ref.mkdir()
    c3d.write(ref, rate)
    for name in (MARKERS_FILE, TRUTH_FILE):
        xyz, labels, hz = read_points(out / name)
        xyz_want, labels_want, hz_want = read_points(ref / name)
        assert labels == labels_want and hz == hz_want == rate, name
        assert np.array_equal(xyz, xyz_want, equal_nan=True), name


def test_the_matching_hands_frames_on_in_the_order_taken_failures_included() -> None:
    """:class:`coordinator.points_pool.PointsPool`: frames finished out of order (as P processes
    finish them) are handed on in the order they were taken; a frame whose matching raised is
    handed on as None (logged), and the matching goes on. Then the points thread itself, on
    three queued frames: each handed on once, in order, with points_fields' fields."""
    import logging
    import queue
    from concurrent.futures import Future

    from coordinator.points import PointsConfig
    from coordinator.points_pool import PointsPool, points_fields
    from coordinator.tree import association_tree
    from sim.simulate import make_rig
    rig = make_rig(RunParams(cameras=N, markers=M, seed=SEED))
    cfg = PointsConfig(rig, "geometry", 2, 0.3, 0.02, "realtime")
    out: list[tuple[int, dict | None]] = []
    three = threading.Event()

    def publish(t: int, fields: dict | None) -> None:
        out.append((t, fields))
        if len(out) == 3:
            three.set()

    pool = PointsPool(cfg, publish, logging.getLogger("test"))
    try:
        done = {}
        for t in range(3):
            done[t] = Future()
            pool.order.append(t)
        done[1].set_result({"frame": 1})
        done[0].set_exception(RuntimeError("a bad frame"))
        done[2].set_result({"frame": 2})
        pool._finished(1, done[1])
        assert out == []  # frame 0 still being matched
        pool._finished(0, done[0])
        assert out == [(0, None), (1, {"frame": 1})]
        pool._finished(2, done[2])
        assert out[2:] == [(2, {"frame": 2})] and not pool.order and not pool.done
        out.clear()
        three.clear()
        tree = association_tree(np.ones((N, N)) - np.eye(N))
        xy = rig.K[:, :2, 2][:, None, :] + np.zeros((N, 3, 2))  # 3 blobs a camera, at the centre
        jobs: queue.Queue = queue.Queue()
        for t in (5, 6, 7):
            jobs.put((t, tree, {j: (xy[j] + t, None) for j in range(N) if j != t - 5}))
        threading.Thread(target=pool.run, args=(jobs,), daemon=True).start()
        assert three.wait(60), out
        assert [t for t, _ in out] == [5, 6, 7]
        for t, fields in out:
            want = points_fields(cfg, tree, {j: (xy[j] + t, None) for j in range(N) if j != t - 5})
            assert fields["missing"] == [t - 5] == want["missing"]
            assert np.array_equal(fields["points"], want["points"])
    finally:
        pool.close()


def test_a_matching_process_gives_the_same_fields_and_counts_its_cpu() -> None:
    """``points_workers`` 1: the process is started and warmed up by the pool (its import and
    warm-up are CPU the pool counts, > 0.05 s for a Python importing numpy; none without one);
    it matches a frame to the same fields, bit for bit, as this process; close() ends it."""
    import logging
    import queue
    from dataclasses import replace as with_

    from coordinator.points import PointsConfig
    from coordinator.points_pool import PointsPool, points_fields
    from coordinator.tree import association_tree
    from sim.simulate import make_rig
    rig = make_rig(RunParams(cameras=N, markers=M, seed=SEED))
    cfg = PointsConfig(rig, "geometry", 2, 0.3, 0.02, "lockstep", workers=1)
    got: dict = {}
    one = threading.Event()
    log = logging.getLogger("test")
    assert PointsPool(with_(cfg, workers=0), lambda t, f: None, log).cpu_s() == 0.0
    pool = PointsPool(cfg, lambda t, f: (got.update({t: f}), one.set()), log)
    try:
        procs = list(pool.pool._processes.values())
        assert len(procs) == 1 and pool.cpu_s() > 0.05
        tree = association_tree(np.ones((N, N)) - np.eye(N))
        blobs = {j: (rig.K[j, :2, 2] + np.arange(6.0).reshape(3, 2), None) for j in range(N)}
        jobs: queue.Queue = queue.Queue()
        jobs.put((4, tree, blobs))
        threading.Thread(target=pool.run, args=(jobs,), daemon=True).start()
        assert one.wait(60)
        want = points_fields(cfg, tree, blobs)
        assert got[4].keys() == want.keys()
        for k, v in want.items():
            if k != "reconstruct_ms":  # a wall time
                assert np.array_equal(got[4][k], v), k
    finally:
        pool.close()
    assert not any(Path(f"/proc/{proc.pid}").exists() for proc in procs)  # ended and reaped


def test_matching_processes_that_do_not_start_leave_the_matching_in_process(
        monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture) -> None:
    """A pool whose processes die at start (here a stand-in whose jobs fail as a dead pool's
    do): one error logged, no pool, and frames are still matched, in this process."""
    import logging
    import queue
    from concurrent.futures import Future
    from concurrent.futures.process import BrokenProcessPool

    from coordinator import points_pool
    from coordinator.points import PointsConfig
    from coordinator.tree import association_tree
    from sim.simulate import make_rig

    class Dead:
        def __init__(self, *_a: object, **_k: object) -> None:
            self.shut = False

        def submit(self, *_a: object) -> Future:
            f: Future = Future()
            f.set_exception(BrokenProcessPool("a child process terminated abruptly"))
            return f

        def shutdown(self, **_k: object) -> None:
            self.shut = True

    monkeypatch.setattr(points_pool, "ProcessPoolExecutor", Dead)
    rig = make_rig(RunParams(cameras=N, markers=M, seed=SEED))
    cfg = PointsConfig(rig, "geometry", 2, 0.3, 0.02, "realtime", workers=2)
    got = threading.Event()
    with caplog.at_level(logging.ERROR):
        pool = points_pool.PointsPool(cfg, lambda t, f: got.set() if f is not None else None,
                                      logging.getLogger("test"))
    assert pool.pool is None
    assert [r.getMessage() for r in caplog.records] == [
        "the 2 matching processes did not start (a child process terminated abruptly): the "
        "coordinator matches in its own process, one frame at a time"]
    jobs: queue.Queue = queue.Queue()
    jobs.put((0, association_tree(np.ones((N, N)) - np.eye(N)), {}))
    threading.Thread(target=pool.run, args=(jobs,), daemon=True).start()
    assert got.wait(60)
    pool.close()


class _HandSim:
    """A sim driven by hand, without a bus (its handlers called under its lock, as the node's
    run): every frame of ``frames`` sent, each seen by every camera, all markers present at
    random positions; ``tree`` the one tree every frame gets."""

    def __init__(self, tmp_path: Path, mode: str, pace: str, frames: int, **kw: object) -> None:
        from camsel.rigio import save_rig
        from coordinator.tree import association_tree
        from sim import node as sim_node
        from sim.evaluate import present_markers
        from sim.simulate import make_rig
        params = RunParams(cameras=N, markers=M, seed=SEED, frames=frames)
        save_rig(make_rig(params), tmp_path / "rig.json")
        self.tree = association_tree(np.ones((N, N)) - np.eye(N))
        self.truth = truth = np.random.default_rng(0).uniform(-1, 1, (M, 3))
        self.s = s = sim_node.Sim(params, str(tmp_path / "rig.json"), f"{pace[:2]}{mode[:3]}",
                                  30.0, pace, 100.0, list(range(N)), 1.0, 5.0, False,
                                  reconstruct=mode, **kw)
        for t in range(frames):
            s.ring.row(t)
            s.pub[t] = s.due[t] = 1 + t
            s.observed[t] = (np.ones((N, M), dtype=bool), present_markers(truth), truth)

    def tree_in(self, t: int) -> None:
        with self.s.lock:
            self.s._on_tree("k", wire.encode(wire.make_tree(self.s.run, t, self.tree)), 10 + t)

    def points_in(self, t: int, points: np.ndarray | None = None) -> None:
        points = self.truth[:3] if points is None else points
        k = points.shape[0]
        with self.s.lock:
            self.s._on_points("k", wire.encode(wire.make(
                "points", self.s.run, t, n_cameras=N, mode="geometry", points=points,
                n_rays=[2] * k, residual_mm=[0.1] * k, ray_tests=7, reconstruct_ms=1.0,
                missing=[])), 20 + t)

    def tally(self, last: int) -> None:
        with self.s.lock:
            self.s._tally_until(last)


def test_a_views_scene_is_the_newest_frame_that_has_its_points(tmp_path: Path) -> None:
    """With --reconstruct the sim's scene (what `camsel view` draws, with that frame's own
    points) is the newest frame whose tree and points are both in: a frame whose points the
    coordinator shed never becomes it, and points that come before their tree count too.
    Without --reconstruct it is the newest tree's, as before."""
    h = _HandSim(tmp_path, "geometry", "realtime", 8)
    s = h.s
    h.tree_in(1)
    assert s.scene is None  # its points not in yet
    h.points_in(1)
    assert s.scene[0] == 1
    h.tree_in(2)  # shed: its points never come
    h.tree_in(3)
    assert s.scene[0] == 1
    h.points_in(3)
    assert s.scene[0] == 3
    h.points_in(5)  # before its tree
    assert s.scene[0] == 3
    h.tree_in(5)
    assert s.scene[0] == 5 and s.drops.total == 0
    off = _HandSim(tmp_path, "off", "realtime", 8)
    off.tree_in(1)
    off.tree_in(2)
    assert off.s.scene[0] == 2


def test_lines_awaiting_their_points_are_bounded(tmp_path: Path,
                                                monkeypatch: pytest.MonkeyPatch) -> None:
    """Past the bound of frames awaiting their points, the oldest frame's line is written
    without them and its points, if they still come, are a counted drop (as after its tally)."""
    from sim import points as sim_points
    monkeypatch.setattr(sim_points, "OBSERVED_MAX", 2)
    h = _HandSim(tmp_path, "geometry", "lockstep", 5, frames_out=str(tmp_path / "b.jsonl"))
    for t in (1, 2, 3):
        h.tree_in(t)
    assert list(h.s.lines_awaiting) == [2, 3]
    h.points_in(1)
    assert h.s.drops.count("points/unexpected") == 1
    h.points_in(2)
    h.s.frames_file.flush()
    got = {e["frame"]: e for e in map(json.loads, (tmp_path / "b.jsonl").read_text().splitlines())}
    assert got[1]["reconstruction"] is None and got[2]["reconstruction"]["tree"]["points"] == 3
    assert 3 not in got  # still awaiting
    h.s.close()  # as a take that ended in an error: the line is written, without its points
    last = json.loads((tmp_path / "b.jsonl").read_text().splitlines()[-1])
    assert last["frame"] == 3 and last["reconstruction"] is None


def test_each_frames_line_says_what_its_points_scored(tmp_path: Path) -> None:
    """With --reconstruct a frame's frames.jsonl line waits for its points and carries their
    scores against the truth (hand-worked: points on three true markers, a point 10 m off), or
    null when they never came; points before their tree count, points after their frame was
    tallied are a counted drop, and every frame has one line. Without, the line has none."""
    F = 6

    def lines(h: _HandSim, path: Path) -> dict[int, dict]:
        h.s.frames_file.close()
        got = [json.loads(x) for x in path.read_text().splitlines()]
        assert sorted(e["frame"] for e in got) == list(range(F))  # one line each
        return {e["frame"]: e for e in got}

    h = _HandSim(tmp_path, "geometry", "lockstep", F, frames_out=str(tmp_path / "on.jsonl"))
    truth = h.truth
    h.tree_in(1)
    h.points_in(1, truth[:3])
    h.tree_in(2)  # its points never come
    h.points_in(3, np.array([truth[3], truth[3] + [10.0, 0.0, 0.0]]))  # before its tree
    h.tree_in(3)
    h.tree_in(4)
    h.tally(4)
    h.points_in(4, truth[:1])  # after its frame was tallied
    assert h.s.drops.count("points/unexpected") == 1
    h.tally(F - 1)
    got = lines(h, tmp_path / "on.jsonl")
    one, three = got[1]["reconstruction"], got[3]["reconstruction"]
    assert one["all_pairs"] is None and one["oracle"] is None
    assert {k: one["tree"][k] for k in ("points", "true_positives", "ghosts", "missed",
                                        "ray_tests")} == \
        {"points": 3, "true_positives": 3, "ghosts": 0, "missed": M - 3, "ray_tests": 7}
    assert one["tree"]["rms_mm"] < 1e-3  # on the markers (float32 on the wire)
    assert {k: three["tree"][k] for k in ("points", "true_positives", "ghosts", "missed")} == \
        {"points": 2, "true_positives": 1, "ghosts": 1, "missed": M - 1}
    assert got[2]["reconstruction"] is None and got[4]["reconstruction"] is None
    assert got[2]["outcome"] == "kept" and got[0]["outcome"] == got[5]["outcome"] == "no_tree"
    assert "reconstruction" not in got[0]
    off = _HandSim(tmp_path, "off", "lockstep", F, frames_out=str(tmp_path / "off.jsonl"))
    off.tree_in(1)
    off.tally(F - 1)
    assert "reconstruction" not in lines(off, tmp_path / "off.jsonl")[1]


def test_coordinator_queues_every_lockstep_frame_and_skips_in_real_time() -> None:
    """The points thread's queue (not started here): lock-step takes every frame up to its
    backlog; real time holds the newest frame, and counts the older ones it gave up."""
    from coordinator.points import LOCKSTEP_BACKLOG, Points, PointsConfig
    from coordinator.tree import association_tree
    from sim.simulate import make_rig
    rig = make_rig(RunParams(cameras=N, markers=M, seed=SEED))
    tree = association_tree(np.ones((N, N)) - np.eye(N))

    class Shell(Points):
        run = "pt1"

        def __init__(self, pace: str) -> None:
            self._init_points(PointsConfig(rig, "geometry", 2, 0.3, 0.02, pace))
            self.stats = {"points_skipped": 0}

    rt = Shell("realtime")
    for t in range(3):
        rt._publish_points(t, tree)
    assert rt.stats["points_skipped"] == 2 and rt.points_jobs.get_nowait()[0] == 2
    rt._publish_points(3, tree)  # the queue empty (the thread took frame 2): nothing given up
    assert rt.stats["points_skipped"] == 2 and rt.points_jobs.get_nowait()[0] == 3
    ls = Shell("lockstep")
    for t in range(LOCKSTEP_BACKLOG):
        ls._publish_points(t, tree)
    assert ls.stats["points_skipped"] == 0
    assert [ls.points_jobs.get_nowait()[0] for _ in range(LOCKSTEP_BACKLOG)] == list(
        range(LOCKSTEP_BACKLOG))


def test_a_static_or_reused_trees_points_wait_for_the_ready_cameras_blobs_or_the_deadline() -> None:
    """A frame whose tree is not made from rows: its points go once the tree is out and every
    camera ready at its first rows has sent its blobs, or once a camera's token goes, or at the
    deadline (due + 0.85 × budget) without the rest; rows after that are late, twice duplicates."""
    from coordinator.points import Points, PointsConfig
    from coordinator.tree import association_tree
    from sim.simulate import make_rig
    rig = make_rig(RunParams(cameras=N, markers=M, seed=SEED))
    tree = association_tree(np.ones((N, N)) - np.eye(N))

    class Clock:
        now = 0

        def now_ns(self) -> int:
            return self.now

    class Shell(Points):
        run, deadline_ns = "pt1", None

        def __init__(self) -> None:
            self._init_points(PointsConfig(rig, "geometry", 2, 0.3, 0.02, "lockstep"))
            self.stats = {"rows": 0}
            self.ready, self.clock, self.woken = {0, 1, 2}, Clock(), []
            self.drops = wire.DropCounter("test", log_first=0)
            self.published: list[tuple[int, list[int]]] = []

        def wake_at(self, at: int) -> None:
            self.woken.append(at)

        def _publish_points(self, t: int, tree: dict) -> None:
            self.published.append((t, sorted(self.frame_blobs.pop(t, {}))))

    def rows(t: int, cams: list[int]) -> dict:
        xy = np.zeros((len(cams), 2))
        return wire.make_rows("pt1", t, cams, np.zeros((len(cams), N)), "static", 1000, 100,
                              blobs=(list(range(len(cams) + 1)), xy, None))

    c = Shell()
    c._blob_rows(4, rows(4, [0]))
    c._tree_for_points(4, tree, 1000, 100)
    assert c.published == [] and c.woken == [1085]  # cameras 1 and 2 not in yet
    c._blob_rows(4, rows(4, [1, 2]))
    assert c.published == [(4, [0, 1, 2])] and c.stats["rows"] == 3
    c._blob_rows(4, rows(4, [2]))  # its points went out
    # Blobs before the tree: nothing until the tree is out.
    c._blob_rows(5, rows(5, [0, 1, 2]))
    assert c.published[-1][0] == 4
    c._tree_for_points(5, tree, 1000, 100)
    assert c.published[-1] == (5, [0, 1, 2])
    # Camera 2's token goes: not awaited any more.
    c._tree_for_points(6, tree, 1000, 100)
    c._blob_rows(6, rows(6, [0, 1]))
    c._blob_rows(6, rows(6, [1]))
    c._blobs_not_awaited(2)
    assert c.published[-1] == (6, [0, 1])
    # The deadline: the points without camera 1's blobs, not before.
    c.ready = {0, 1}
    c._tree_for_points(7, tree, 2000, 100)
    c._blob_rows(7, rows(7, [0]))
    assert c._blob_deadlines(2084) == 2085 and c.published[-1][0] == 6
    c.clock.now = 2085
    assert c._blob_deadlines(2085) is None and c.published[-1] == (7, [0])
    assert c.drops.as_dict() == {"rows/late": 1, "rows/duplicate": 1}
