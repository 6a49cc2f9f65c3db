"""The sim's report of a running take on ``stats/sim/0`` (docs/protocol.md §9), as an operator's
tool asks for it."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from _procs import Procs, wait_until

from camsel import wire
from camsel.drops import DropCounter
from camsel.zconf import client_config

REPO = Path(__file__).resolve().parent.parent


def _ask(session: zenoh.Session, run: str) -> list[dict]:
    drops = DropCounter("test")
    got = []
    for reply in session.get(wire.stats_key(run, "sim", 0), timeout=5.0,
                             consolidation=zenoh.ConsolidationMode.NONE):
        if reply.ok is not None:
            msg = wire.decode_or_drop(reply.ok.payload.to_bytes(), "stats", drops, run=run,
                                      key=str(reply.ok.key_expr))
            assert msg is not None, drops.as_dict()
            got.append(msg)
    return got


@pytest.mark.integration
def test_a_running_takes_sim_answers_with_the_take_so_far(tmp_path: Path) -> None:
    """Mid-take (4 cameras, 20 Hz, 200 frames, secured), a get on ``stats/sim/0`` with the
    operator's credentials has one reply: the sim's report, valid as any node's. Its counters
    (frames sent, skips by reason) agree with its own stamps of the frames sent (each sent, at or after
    its due time; a tree in after its frame went out), and a later answer has sent more. At the
    end, results.json counts the sim once (its own reply to the end-of-take get is not taken
    for another node's report). `camsel status` of the run folder says the same mid-take, with
    every node answering, and says the take is over once it is."""
    run, frames = "simstats", 200
    out = tmp_path / "take"
    procs = Procs()
    try:
        launch = procs.start([sys.executable, "-m", "camsel_cli.cli", "launch", "--run-id", run,
                              "--cameras", "4", "--markers", "30", "--frames", str(frames),
                              "--rate", "20", "--no-progress", "--out", str(out)], cwd=REPO,
                             log=tmp_path / "launch.txt")
        wait_until(lambda: (out / "router.json").is_file() or launch.poll() is not None, 90,
                   "the take's router")
        info = json.loads((out / "router.json").read_text())  # the operator's credentials
        assert info["secured"]
        with zenoh.open(client_config([info["endpoint"]], auth_file=info["auth"])) as session:
            deadline = time.monotonic() + 90.0
            seen: list[dict] = []
            while time.monotonic() < deadline and launch.poll() is None:
                got = _ask(session, run)
                assert len(got) <= 1, got
                if got and got[0]["counters"].get("tx:frame", 0) >= 10:
                    seen.append(got[0])
                    if len(seen) == 2 and seen[1]["counters"]["tx:frame"] > \
                            seen[0]["counters"]["tx:frame"]:
                        break
                time.sleep(0.2)  # polling a queryable: there is no event for "more frames sent"
            assert len(seen) == 2, (tmp_path / "launch.txt").read_text()[-2000:]
            first, later = seen
            assert later["counters"]["tx:frame"] > first["counters"]["tx:frame"]
            for rep in seen:
                assert (rep["role"], rep["ident"]) == ("sim", "0")
                assert rep["stages"] == ["due", "frame_pub", "tree_rx", "partial", "points_rx"]
                c = rep["counters"]
                assert {f"skipped:{r}" for r in ("in_flight", "behind", "no_trees", "stopped")} \
                    <= set(c)
                f, table = np.asarray(rep["frames"]), np.asarray(rep["table"])
                assert f.size == c["tx:frame"] and np.all(np.diff(f) > 0), (f, c)
                due, pub, rx = table[:, 0], table[:, 1], table[:, 2]
                assert np.all(pub > 0) and np.all(pub >= due)
                assert np.all((rx == 0) | (rx > pub))
                # Every frame up to the newest sent was sent or skipped (and perhaps a few after).
                assert c["tx:frame"] + sum(v for k, v in c.items() if k.startswith("skipped:")) \
                    >= f[-1] + 1
            # `camsel status` asks the same, and the nodes: all 5 answer, mid-take.
            status = subprocess.run([sys.executable, "-m", "camsel_cli.cli", "status", str(out),
                                     "--json"], capture_output=True, text=True, timeout=60,
                                    cwd=REPO)
            assert status.returncode == 0, status.stderr
            doc = json.loads(status.stdout)  # (a 10 s take: still running, ~1 s in)
            assert doc["running"] and doc["run"] == run, doc
            assert doc["sim"]["frames_sent"] >= later["counters"]["tx:frame"]
            assert doc["sim"]["take_frames"] == later["take_frames"] == frames
            assert sorted(doc["nodes"]) == [*(f"camnode/{j}" for j in range(4)), "coordinator/0"]
            assert launch.wait(timeout=90) == 0, (tmp_path / "launch.txt").read_text()[-2000:]
    finally:
        assert procs.stop_all() == []
    over = subprocess.run([sys.executable, "-m", "camsel_cli.cli", "status", str(out)],
                          capture_output=True, text=True, timeout=60, cwd=REPO)
    assert over.returncode == 0 and over.stdout.strip() == \
        f"take {run} is over: {out / 'results.json'}", over
    result = json.loads((out / "results.json").read_text())
    assert result["status"] == "complete"
    assert [k for k in result["processes"]["cpu_s"] if k.startswith("sim")] == ["sim"]
    assert result["drops"]["reports_received"] == 5  # 4 cameras and the coordinator


def test_status_reads_the_sims_report_in_a_takes_words() -> None:
    """`camsel status`'s reading of a sim report, worked by hand: 5 of 40 frames sent, 1 skipped
    (behind); of the frames held, frames 0 and 1 whole (round trips 2 and 4 ms), 2 with a
    camera missing (6 ms), 3 with partial rows (8 ms), 4 without a tree yet."""
    from camsel.profiling import PARTIAL_MISSING, PARTIAL_ROWS
    from camsel_cli.commands.status import _lines, _sim_state

    ms = 1_000_000
    pub = np.array([10, 20, 30, 40, 50]) * ms
    rx = pub + np.array([2, 4, 6, 8, 0]) * ms
    rx[4] = 0
    flags = [0, 0, PARTIAL_MISSING, PARTIAL_ROWS, 0]
    table = np.stack([pub, pub, rx, flags], axis=1)
    rep = {"stages": ["due", "frame_pub", "tree_rx", "partial"], "frames": np.array([0, 1, 2, 3, 5]),
           "table": table, "cpu_s": 1.5, "take_frames": 40,
           "counters": {"tx:frame": 5, "rx:tree": 4, "skipped:behind": 1, "skipped:stopped": 0,
                        "drop:tree/unexpected": 2}}
    got = _sim_state(rep)
    assert (got["frames_sent"], got["trees_in"], got["newest_frame"]) == (5, 4, 5)
    assert got["skipped"] == {"behind": 1} and got["drops"] == {"tree/unexpected": 2}
    w = got["window"]
    assert (w["frames"], w["whole"], w["cameras_missing"], w["partial_rows"], w["no_tree_yet"]) \
        == (5, 2, 1, 1, 1)
    assert w["round_trip_p50_ms"] == 5.0  # the median of 2, 4, 6, 8
    text = "\n".join(_lines("r1", "tcp/127.0.0.1:7447", got,
                            {"camnode/0": {"counters": {}}, "coordinator/0": {"counters": {}}}))
    assert "sim: 5 of 40 frames sent, 1 skipped (behind 1), 4 trees in" in text
    assert "2 whole trees, 1 with cameras missing, 1 with partial rows, 1 without a tree yet" in text
    assert "nodes answering: 1 camera(s) (0) and the coordinator" in text
    assert "take is ending" not in text  # 5 sent + 1 skipped of 40
    assert "3D points" not in text  # no --reconstruct: no points came
    # A reconstructing take's report: the points of frames 0 and 2 are in (and of 5, whose tree
    # is not: not a frame with its points).
    rep_points = {**rep, "stages": [*rep["stages"], "points_rx"],
                  "table": np.column_stack([table, [9 * ms, 0, 9 * ms, 0, 9 * ms]]),
                  "counters": {**rep["counters"], "rx:points": 3}}
    text = "\n".join(_lines("r1", "tcp/127.0.0.1:7447", _sim_state(rep_points), {}))
    assert "3D points: 3 frames' points in; of its last 5 frames sent, 2 with a tree and its " \
        "points" in text
    # The last frame played (34 more sent, 0 more skipped: 39 + 1 = 40), the nodes gone.
    rep["counters"]["tx:frame"] = 39
    text = "\n".join(_lines("r1", "tcp/127.0.0.1:7447", _sim_state(rep), {}))
    assert "nodes answering: no camera and no coordinator\n  every frame is played: the take is " \
        "ending" in text


def test_status_bad_arguments_are_one_line_errors(tmp_path: Path, capsys) -> None:
    """Each bad way to name a take: exit 2 and one line saying what is wrong."""
    from camsel_cli.cli import main

    (tmp_path / "empty").mkdir()
    (tmp_path / "broken").mkdir()
    (tmp_path / "broken" / "router.json").write_text("{not json")
    cases = [(["status"], "give a run folder, or --connect and --run"),
             (["status", str(tmp_path), "--run", "r1"], "not both"),
             (["status", "--connect", "tcp/127.0.0.1:7447"], "give a run folder, or --connect"),
             (["status", str(tmp_path / "none")], "is not a directory"),
             (["status", str(tmp_path / "empty")], "is not the folder of a take"),
             (["status", str(tmp_path / "broken")], "is not the folder of a take"),
             (["status", "--connect", "tcp/127.0.0.1:7447", "--run", "bad/id"], "run")]
    for argv, words in cases:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err.strip()
        assert err.startswith("camsel status: error: ") and words in err and "\n" not in err, \
            (argv, err)
