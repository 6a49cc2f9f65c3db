"""Integration tests of the distributed system (issue 3): real processes on a real local Zenoh.

Every role runs as its own subprocess (`camsel launch` starts them); pytest-asyncio orchestrates.
Each test uses its own free port (the embedded router picks one) and its own output directory, and
checks that every process it caused to start is gone at the end.
"""

from __future__ import annotations

import asyncio
import json
import os
import signal
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
import zenoh

from camsel import wire
from camsel.rigio import load_rig
from camsel.zconf import EmbeddedRouter, client_config
from sim.simulate import RunParams, run_simulation, simulate_frames

pytestmark = pytest.mark.integration

LAUNCH_TIMEOUT_S = 240.0


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # A zombie (exited, not yet reaped by launch) counts as gone.
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(") ", 1)[1][0] != "Z"
    except OSError:
        return False


async def launch(out: Path, *args: str, timeout: float = LAUNCH_TIMEOUT_S,
                 on_ready=None) -> tuple[int, str, str]:
    """Run `camsel launch ... --out OUT`; return (exit code, stdout, stderr)."""
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "app.cli", "launch", *args, "--out", str(out),
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE, start_new_session=True)
    try:
        if on_ready is None:
            stdout, stderr = await asyncio.wait_for(proc.communicate(), timeout)
        else:
            # Read stderr line by line until launch says everything is ready, then act.
            err_lines = []
            while True:
                line = await asyncio.wait_for(proc.stderr.readline(), timeout)
                if not line:
                    break
                err_lines.append(line.decode())
                if b"ready in" in line:
                    await on_ready()
                    break
            stdout, rest = await asyncio.wait_for(proc.communicate(), timeout)
            stderr = "".join(err_lines).encode() + rest
    except BaseException:
        proc.send_signal(signal.SIGTERM)  # launch stops its children on SIGTERM
        await asyncio.wait_for(proc.wait(), 30)
        raise
    finally:
        pids = out / "pids.json"
        if pids.exists():
            left = [n for n, pid in json.loads(pids.read_text()).items() if _alive(pid)]
            for pid in json.loads(pids.read_text()).values():
                if _alive(pid):
                    os.killpg(pid, signal.SIGKILL)
            assert not left, f"processes left running after launch: {left}"
    return proc.returncode, stdout.decode(), stderr.decode()


def simulate_json(args: list[str]) -> dict:
    """`camsel simulate --json` in-process."""
    import contextlib
    import io

    from app.cli import main
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert main(["simulate", "--json", *args]) == 0
    return json.loads(buf.getvalue())


def canon(x) -> str:
    return json.dumps(x, sort_keys=True)


@pytest.mark.parametrize("cost,extra,hosting", [
    ("quantity", [], ["--per-process", "3"]),   # several camera nodes in one process
    ("quantity", ["--cap", "2"], ["--per-process", "2"]),  # neighbour cap: the same pruned graph
    ("quality", ["--rays", "3"], []),
    ("static", ["--first-level", "max"], []),
])
async def test_launch_equals_simulate(tmp_path: Path, cost: str, extra: list[str],
                                      hosting: list[str]) -> None:
    run_args = ["--cameras", "8", "--markers", "100", "--frames", "100", "--cost", cost,
                "--seed", "3", *extra]
    code, out, err = await launch(tmp_path, *run_args, *hosting, "--pace", "lockstep",
                                  "--save-trees", "--json")
    assert code == 0, err
    got = json.loads(out)
    want = simulate_json(run_args)
    for key in want:  # the same object as simulate --json ...
        assert canon(got[key]) == canon(want[key]), key
    assert "latency" in got and "drops" in got  # ... plus the two sections
    assert got["latency"]["frames"]["total"] == 100 and got["latency"]["frames"]["dropped"] == 0
    # Tree by tree, bit for bit.
    full = json.loads((tmp_path / "results.json").read_text())
    params = RunParams(**full["params"])
    rig = load_rig(tmp_path / "rig.json")
    trees = [r.tree for r in simulate_frames(params, rig)]
    assert len(trees) == 100
    assert [canon(t) for t in full["trees"]] == [canon(t) for t in trees]
    if cost == "static":  # one tree built once, broadcast with every frame
        assert len({canon(t) for t in full["trees"]}) == 1
    assert full["drops"]["row_disagreements"] == 0
    assert full["drops"]["trees_with_missing_cameras"] == 0


async def test_missing_camnode_is_listed(tmp_path: Path) -> None:
    code, out, err = await launch(tmp_path, "--cameras", "8", "--markers", "80", "--frames", "20",
                                  "--cost", "quantity", "--absent", "3", "--pace", "lockstep",
                                  "--startup-timeout", "3", "--json")
    assert code == 0, err
    got = json.loads(out)
    assert got["latency"]["frames"]["total"] == 20
    assert got["latency"]["frames"]["dropped"] == 0
    assert got["drops"]["trees_with_missing_cameras"] == 20
    assert got["drops"]["missing_cameras"] == [3]
    # The trees still hold every camera (zero costs for the missing one).
    assert got["levels"][-1]["groups"] == 1


async def test_bad_payloads_are_dropped_not_fatal(tmp_path: Path) -> None:
    """Garbage on every key of a live run is counted and dropped; the run's trees are unaffected."""
    run = "badinput"
    args = ["--cameras", "6", "--markers", "60", "--frames", "60", "--cost", "quantity",
            "--seed", "5"]
    stop = threading.Event()
    with EmbeddedRouter() as router:
        def inject() -> None:
            good_row = wire.make_row(run, 0, 2, np.zeros(6), "quantity")
            bad = [
                (wire.row_key(run, 2), b"\x00garbage"),
                (wire.row_key(run, 2), wire.encode({**good_row, "row": np.full(6, np.nan)})),
                (wire.row_key(run, 2), wire.encode({**good_row, "row": np.zeros(5)})),
                (wire.row_key(run, 4), wire.encode(good_row)),  # key says 4, payload says 2
                (wire.row_key(run, 2), wire.encode({**good_row, "frame": 10 ** 9})),
                (wire.table_key(run, 1), wire.encode({"v": 1, "kind": "table"})),
                (wire.blobs_key(run, 0), b"\xc1"),
                (wire.frame_key(run), wire.encode({"v": 99})),
                (wire.tree_key(run), wire.encode({"v": 1, "kind": "tree", "run": run})),
                (wire.control_key(run), b"not msgpack"),
            ]
            with zenoh.open(client_config([router.endpoint])) as s:
                while not stop.is_set():
                    for key, payload in bad:
                        s.put(key, payload)
                    stop.wait(0.02)  # pace the injection; it runs until the run is over

        # Injecting from before start-up to the end hits nodes in every phase of the run.
        injector = threading.Thread(target=inject, daemon=True)
        injector.start()
        try:
            code, out, err = await launch(tmp_path, *args, "--pace", "lockstep", "--run-id", run,
                                          "--router", router.endpoint, "--json")
        finally:
            stop.set()
            injector.join(10)
    assert code == 0, err
    got = json.loads(out)
    drops = got["drops"]["by_process"]
    assert drops["coordinator/0"].get("row/decode", 0) > 0
    assert drops["coordinator/0"].get("row/nonfinite", 0) > 0
    assert drops["coordinator/0"].get("row/shape", 0) > 0
    assert drops["coordinator/0"].get("row/range", 0) > 0  # key/payload camera mismatch
    assert any("table/" in r for k, d in drops.items() if k.startswith("camnode") for r in d)
    assert got["drops"]["total"] > 0
    # Nothing got through: the scores equal the offline run's.
    want = simulate_json(args)
    assert canon(got["levels"]) == canon(want["levels"])


async def test_killed_camnode_stops_the_whole_launch(tmp_path: Path) -> None:
    async def kill_camnode() -> None:
        pids = json.loads((tmp_path / "pids.json").read_text())
        os.killpg(pids["camnode-2"], signal.SIGKILL)

    code, out, err = await launch(tmp_path, "--cameras", "5", "--markers", "50", "--frames",
                                  "100000", "--rate", "60", on_ready=kill_camnode)
    assert code == 2
    last = err.strip().splitlines()[-1]
    assert "camnode-2 died" in last and last.startswith("camsel launch: error:")


async def test_realtime_run_reports_latency_and_frames(tmp_path: Path) -> None:
    code, out, err = await launch(tmp_path, "--cameras", "6", "--markers", "100", "--frames",
                                  "120", "--rate", "60")
    assert code == 0, err
    assert "level" in out and "end_to_end" in out and "frames: 120 total" in out
    full = json.loads((tmp_path / "results.json").read_text())
    f = full["latency"]["frames"]
    assert f["on_time"] + f["late"] + f["dropped"] == 120
    assert full["latency"]["end_to_end"]["n"] > 0
    assert full["latency"]["stages"]["im_overlap"]["n"] > 0
    for name in ("levels.csv", "latency.csv", "rig.json", "logs/coordinator.log"):
        assert (tmp_path / name).exists()
    assert set(full["latency"]["cpu_s"]) == {"sim", "camnode", "coordinator", "router"}


@pytest.mark.parametrize("argv", [
    ["camnode.node", "--id", "99", "--rig", "RIG", "--connect", "tcp/127.0.0.1:7447"],
    ["camnode.node", "--id", "0", "--rig", "RIG", "--connect", "udp/1.2.3.4"],
    ["camnode.node", "--id", "0", "--rig", "missing.json", "--connect", "tcp/127.0.0.1:7447"],
    ["coordinator.node", "--rig", "RIG", "--connect", "tcp/127.0.0.1:7447", "--rate", "0"],
    ["sim.node", "--rig", "RIG", "--markers", "0", "--frames", "1",
     "--connect", "tcp/127.0.0.1:7447"],
])
async def test_node_bad_arguments_exit_2(tmp_path: Path, argv: list[str]) -> None:
    from camsel.rigio import save_rig
    from sim.frames import rig_rng
    from sim.rig import generate_rig
    rig = tmp_path / "rig.json"
    save_rig(generate_rig(4, rig_rng(0)), rig)
    argv = [str(rig) if a == "RIG" else a for a in argv]
    proc = await asyncio.create_subprocess_exec(sys.executable, "-m", *argv,
                                                stderr=asyncio.subprocess.PIPE,
                                                stdout=asyncio.subprocess.PIPE)
    _, err = await asyncio.wait_for(proc.communicate(), 60)
    assert proc.returncode == 2
    lines = err.decode().strip().splitlines()
    assert len(lines) == 1 and "error:" in lines[0]


def test_simulate_reference_is_deterministic() -> None:
    """The offline reference the equivalence tests compare against is itself reproducible."""
    p = RunParams(cameras=8, markers=100, frames=3, seed=3)
    assert canon(run_simulation(p)) == canon(run_simulation(p))


async def test_camera_that_never_starts_times_out_and_is_listed(tmp_path: Path) -> None:
    """No one is told camera 2 is absent: every node waits its start-up timeout for it, then runs
    without it, and every tree lists it missing (the path of a camera that failed to start)."""
    from camsel.rigio import save_rig
    from sim.frames import rig_rng
    from sim.rig import generate_rig
    rig = tmp_path / "rig.json"
    save_rig(generate_rig(3, rig_rng(1)), rig)
    out = tmp_path / "sim.json"
    procs: list[asyncio.subprocess.Process] = []
    with EmbeddedRouter() as router:
        common = ["--rig", str(rig), "--connect", router.endpoint, "--run", "nostart"]
        argvs = [["camnode.node", "--ids", "0,1", "--startup-timeout", "2", *common],
                 ["coordinator.node", "--startup-timeout", "2", "--deadline-ms", "20000", *common],
                 ["sim.node", "--markers", "40", "--frames", "10", "--pace", "lockstep",
                  "--startup-timeout", "6", "--out", str(out), *common]]
        try:
            for argv in argvs:
                procs.append(await asyncio.create_subprocess_exec(
                    sys.executable, "-m", *argv, stdout=asyncio.subprocess.DEVNULL,
                    stderr=asyncio.subprocess.DEVNULL, start_new_session=True))
            assert await asyncio.wait_for(procs[-1].wait(), 120) == 0
            # The sim's stop command ends the other nodes.
            for p in procs[:-1]:
                assert await asyncio.wait_for(p.wait(), 30) == 0
        finally:
            for p in procs:
                if p.returncode is None:
                    os.killpg(p.pid, signal.SIGKILL)
                    await p.wait()
    result = json.loads(out.read_text())
    assert result["latency"]["frames"]["total"] == 10
    assert result["latency"]["frames"]["dropped"] == 0
    assert result["drops"]["trees_with_missing_cameras"] == 10
    assert result["drops"]["missing_cameras"] == [2]
