"""The sim's report of a running take on ``stats/sim/0`` (docs/protocol.md §9), as an operator's
tool asks for it."""

from __future__ import annotations

import json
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
    """Mid-take (4 cameras, 20 Hz, 120 frames, secured), a get on ``stats/sim/0`` with the
    operator's credentials has one reply: the sim's report, valid as any node's. Its counters
    (frames sent, skips by reason) agree with its own stamps of the frames sent (each sent, at or after
    its due time; a tree in after its frame went out), and a later answer has sent more. At the
    end, results.json counts the sim once (its own reply to the end-of-take get is not taken
    for another node's report)."""
    run, frames = "simstats", 120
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
                assert rep["stages"] == ["due", "frame_pub", "tree_rx", "partial"]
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
            assert launch.wait(timeout=90) == 0, (tmp_path / "launch.txt").read_text()[-2000:]
    finally:
        assert procs.stop_all() == []
    result = json.loads((out / "results.json").read_text())
    assert result["status"] == "complete"
    assert [k for k in result["processes"]["cpu_s"] if k.startswith("sim")] == ["sim"]
    assert result["drops"]["reports_received"] == 5  # 4 cameras and the coordinator
