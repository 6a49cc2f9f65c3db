"""A take survives faults: real `camsel launch` runs on a local Zenoh, with processes killed.

A camnode or the coordinator killed mid-take is listed missing, restarted by launch and back in
the trees; SIGKILL of launch takes every child with it; SIGTERM of launch writes a results.json
that says the take was cut short. Each test watches the run's trees over its own Zenoh client to
know when to strike (no sleeps), and checks that no process it caused to start is left.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import pytest
import zenoh
from _procs import alive

from camsel import wire
from camsel.rigio import load_rig
from camsel.zconf import client_config
from sim.simulate import RunParams, simulate_frames

pytestmark = pytest.mark.integration

TIMEOUT_S = 180.0



class Take:
    """One `camsel launch` in the background, and a Zenoh client counting its trees."""

    def __init__(self, out: Path, *args: str) -> None:
        self.out, self.run = out, f"faults-{uuid.uuid4().hex[:8]}"
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "camsel_cli.cli", "launch", *args, "--insecure", "--run-id", self.run,
             "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
            start_new_session=True)
        self.err: list[str] = []
        self.ready = threading.Event()
        self.trees: set[int] = set()
        self.stderr_closed = False  # launch ended (or closed its stderr): no more trees to wait for
        self._cond = threading.Condition()
        self.session: zenoh.Session | None = None
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.proc.stderr:
            self.err.append(line)
            if "on zenoh router" in line:  # "... run R on zenoh router tcp/...:P (embedded) ..."
                endpoint = line.split("on zenoh router ", 1)[1].split()[0]
                self.session = zenoh.open(client_config([endpoint]))
                self.session.declare_subscriber(wire.tree_key(self.run), self._on_tree)
            if "ready in" in line:
                self.ready.set()
        with self._cond:
            self.stderr_closed = True
            self._cond.notify_all()

    def _on_tree(self, sample: zenoh.Sample) -> None:
        msg = wire.decode(sample.payload.to_bytes())
        with self._cond:
            self.trees.add(int(msg["frame"]))
            self._cond.notify_all()

    def wait_trees(self, n: int, timeout: float = TIMEOUT_S) -> None:
        """Block until ``n`` trees of the take went by (or fail)."""
        with self._cond:
            assert self._cond.wait_for(lambda: len(self.trees) >= n or self.stderr_closed
                                       or self.proc.poll() is not None, timeout), "no trees"
        assert len(self.trees) >= n, "".join(self.err)

    def pids(self) -> dict[str, int]:
        return json.loads((self.out / "pids.json").read_text())

    def kill(self, name: str, sig: int = signal.SIGKILL) -> None:
        os.killpg(self.pids()[name], sig)

    def finish(self, timeout: float = TIMEOUT_S) -> tuple[int, dict]:
        try:
            self.proc.wait(timeout)
        finally:
            self.close()
        self._reader.join(10)
        return self.proc.returncode, json.loads((self.out / "results.json").read_text())

    def close(self) -> None:
        """Stop whatever is left (launch first, then its children) and fail if anything was."""
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(10)
        if self.session is not None:
            self.session.close()
            self.session = None
        pids = self.out / "pids.json"
        if pids.exists():
            left = {n: p for n, p in json.loads(pids.read_text()).items() if alive(p)}
            for p in left.values():
                os.killpg(p, signal.SIGKILL)
            assert not left, f"processes left running: {left}"


def _gone_within(pids: list[int], seconds: float) -> list[int]:
    """The pids still alive after waiting up to ``seconds`` for them all to go."""
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        left = [p for p in pids if alive(p)]
        if not left:
            return []
        time.sleep(0.05)  # polling a condition with a deadline: processes give no event here
    return [p for p in pids if alive(p)]


def _offline_trees(out: Path, full: dict) -> list[dict]:
    params = RunParams(**full["params"])
    return [r.tree for r in simulate_frames(params, load_rig(out / "rig.json"))]


def _canon(x: object) -> str:
    return json.dumps(x, sort_keys=True)


def _strike(out: Path, args: list[str], after: int, victim: str) -> tuple[dict, Take]:
    """A take in which ``victim`` (a child of launch, by pids.json name) is killed with SIGKILL
    once ``after`` trees went by; launch must exit 0. Returns results.json and the take."""
    take = Take(out, *args)
    try:
        take.wait_trees(after)
        take.kill(victim)
        code, full = take.finish()
    finally:
        take.close()
    assert code == 0, "".join(take.err)
    return full, take


RUN = ["--cameras", "6", "--markers", "60", "--seed", "7", "--pace", "lockstep", "--save-trees"]


@pytest.mark.parametrize("exchange", ["forward", "mesh"])
def test_camnode_killed_is_missing_then_restarted_and_back(tmp_path: Path, exchange: str) -> None:
    frames = 160
    full, _ = _strike(tmp_path, [*RUN, "--frames", str(frames), "--exchange", exchange], 30,
                         "camnode-2")
    assert full["status"] == "complete"
    faults = full["faults"]
    assert [(e["node"], e["exit"], e["restarted"]) for e in faults["exits"]] == \
        [("camnode-2", -signal.SIGKILL, True)]
    assert faults["restarts"] == {"camnode-2": 1}
    events = [e for e in faults["events"] if e["node"] == "camnode/2"]
    assert [e["ready"] for e in events] == [False, True], events
    down, up = events[0]["frame"], events[1]["frame"]
    (gap,) = faults["cameras_missing"]  # camera 2 only, one run of frames
    assert gap["camera"] == 2 and gap["absent"] == gap["frames"]  # absent, never waited for
    assert gap["frames"] == gap["last"] - gap["first"] + 1
    assert down - 1 <= gap["first"] <= down + 1  # listed missing at once (lock-step: 1 frame)
    assert gap["last"] < up + 10  # back in the trees within 10 frames of its ready token
    # No deadline waited: the frames without camera 2 took nowhere near the 25 s budget.
    e2e_s = [(full["raw"]["tree_rx_ns"][t] - full["raw"]["frame_pub_ns"][t]) / 1e9
             for t in range(gap["first"], gap["last"] + 1)]
    assert max(e2e_s) < 5.0, e2e_s
    take_ = full["latency"]["take"]
    assert take_["kept"] + take_["partial"] == frames
    # Partial: the frames without camera 2, and at most a few as it returns whose rows were
    # made, by it or a neighbour, without the other's table (the return seen at different
    # moments by different processes: flagged by the rows' `without`, never kept).
    outcome = {f["frame"]: f for f in full["frames"]}
    extra = [t for t in range(frames) if outcome[t]["outcome"] == "partial"
             and not gap["first"] <= t <= gap["last"]]
    assert take_["partial"] == gap["frames"] + len(extra)
    assert all(gap["last"] < t < up + 10 and outcome[t]["partial"] for t in extra), extra
    # Every kept frame's tree is the offline tree, bit for bit.
    offline = _offline_trees(tmp_path, full)
    for t in range(frames):
        if outcome[t]["outcome"] == "kept":
            assert _canon(full["trees"][t]) == _canon(offline[t]), t


def test_camnode_not_restarted_with_restart_never(tmp_path: Path) -> None:
    frames = 80
    full, take = _strike(tmp_path, [*RUN, "--frames", str(frames), "--restart", "never"], 20,
                            "camnode-4")
    assert [(e["node"], e["restarted"]) for e in full["faults"]["exits"]] == [("camnode-4", False)]
    (gap,) = full["faults"]["cameras_missing"]
    assert gap["camera"] == 4 and gap["last"] == frames - 1 and gap["absent"] == gap["frames"]
    assert "camnode-4 (camera 4) killed by SIGKILL" in "".join(take.err)


def test_coordinator_killed_is_noticed_restarted_and_trees_resume(tmp_path: Path) -> None:
    frames = 120
    full, _ = _strike(tmp_path, [*RUN, "--frames", str(frames)], 30, "coordinator")
    faults = full["faults"]
    assert [(e["node"], e["restarted"]) for e in faults["exits"]] == [("coordinator", True)]
    events = [e for e in faults["events"] if e["node"] == "coordinator/0"]
    assert [e["ready"] for e in events] == [False, True], events
    assert "coordinator gone at frame" in (tmp_path / "logs" / "sim.log").read_text()
    take_ = full["latency"]["take"]
    # Lock-step waits for the coordinator: only the frame in flight when it died is lost, and it
    # is counted as a frame without a tree, not hidden.
    assert take_["total"] == frames and 1 <= take_["no_tree"] <= 2, take_
    assert take_["kept"] == frames - take_["no_tree"]
    offline = _offline_trees(tmp_path, full)
    lost = [t for t in range(frames) if full["trees"][t] is None]
    assert len(lost) == take_["no_tree"] and lost[-1] <= events[1]["frame"]
    for t in range(frames):
        if t not in lost:
            assert _canon(full["trees"][t]) == _canon(offline[t]), t


def test_sigkill_of_launch_takes_every_child_with_it(tmp_path: Path) -> None:
    take = Take(tmp_path, *RUN, "--frames", "100000")
    try:
        take.wait_trees(5)
        children = list(take.pids().values())
        assert all(alive(p) for p in children)
        take.proc.send_signal(signal.SIGKILL)  # the launcher only, not its process group
        take.proc.wait(10)
        assert _gone_within(children, 10.0) == []
    finally:
        take.close()


def test_sigterm_of_launch_writes_a_cut_short_result(tmp_path: Path) -> None:
    """A long take stopped early keeps the results of the frames it played: the levels, the
    latency and a take that counts every frame, played or not."""
    take = Take(tmp_path, *RUN, "--frames", "1000000")
    try:
        take.wait_trees(20)
        take.proc.send_signal(signal.SIGTERM)
        code, full = take.finish()
    finally:
        take.close()
    assert code == 128 + signal.SIGTERM
    assert full["status"] == "cut_short" and "SIGTERM" in full["reason"]
    take_ = full["latency"]["take"]
    played = take_["total"] - take_["skipped_by_reason"]["stopped"]
    assert played >= 20 and take_["skipped_by_reason"]["stopped"] > 0
    assert take_["total"] == 1_000_000 and full["levels"] and full["latency"]["end_to_end"]["n"] > 0
    assert "cut short" in "".join(take.err)


def test_coordinator_killed_in_real_time_frames_are_skipped_and_counted(tmp_path: Path) -> None:
    frames = 240
    full, _ = _strike(tmp_path, [
        "--cameras", "6", "--markers", "60", "--seed", "8", "--pace", "realtime", "--rate", "30",
        "--budget-ms", "500", "--frames", str(frames)], 30, "coordinator")
    take_ = full["latency"]["take"]
    skipped = take_["skipped_by_reason"]
    # Paced by the clock: the frames due while the coordinator was away were not sent, and said so.
    assert skipped["no_coordinator"] >= 1 and full["faults"]["frames_without_coordinator"] == \
        skipped["no_coordinator"]
    events = [e for e in full["faults"]["events"] if e["node"] == "coordinator/0"]
    assert [e["ready"] for e in events] == [False, True]
    down, up = events[0]["frame"], events[1]["frame"]
    # Nothing was sent while it was away, and every frame sent since it is back got a tree (a
    # loaded box may still skip a frame as "behind": not sent, so no tree is owed).
    pub, rx = full["raw"]["frame_pub_ns"], full["raw"]["tree_rx_ns"]
    assert all(pub[t] == 0 for t in range(down + 1, up))
    after = [t for t in range(up + 1, frames) if pub[t] > 0]
    assert len(after) > (frames - up) // 2 and all(rx[t] > 0 for t in after)
