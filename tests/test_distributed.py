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
from _procs import alive, write_spec

from camsel import wire
from camsel.rigio import load_rig
from camsel.zconf import EmbeddedRouter, client_config
from sim.simulate import OFFLINE_ONLY, RunParams, simulate_frames

pytestmark = pytest.mark.integration

LAUNCH_TIMEOUT_S = 240.0



async def launch(out: Path, *args: str, timeout: float = LAUNCH_TIMEOUT_S,
                 on_ready=None) -> tuple[int, str, str]:
    """Run `camsel launch ... --out OUT`; return (exit code, stdout, stderr)."""
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "camsel_cli.cli", "launch", *args, "--out", str(out),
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
            left = [n for n, pid in json.loads(pids.read_text()).items() if alive(pid)]
            for pid in json.loads(pids.read_text()).values():
                if alive(pid):
                    os.killpg(pid, signal.SIGKILL)
            assert not left, f"processes left running after launch: {left}"
    return proc.returncode, stdout.decode(), stderr.decode()


def simulate_json(args: list[str]) -> dict:
    """`camsel simulate --json` in-process."""
    import contextlib
    import io

    from camsel_cli.cli import main
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert main(["simulate", "--json", "--match", "off", *args]) == 0  # no wall times
    return json.loads(buf.getvalue())


def canon(x) -> str:
    return json.dumps(x, sort_keys=True)


def check_equal_to_simulate(tmp_path: Path, out: str, run_args: list[str], frames: int) -> dict:
    """The launch's --json object equals simulate's, and its trees equal the offline trees bit
    for bit; returns the full results.json."""
    got = json.loads(out)
    want = simulate_json(run_args)
    if "frames" in got:  # launch's frame lines also say what each frame got: here, all kept whole
        outcomes = [(f.pop("outcome"), f.pop("missing", None), f.pop("partial", None))
                    for f in got["frames"]]
        assert all(o == ("kept", [], []) for o in outcomes), outcomes
    for key in (k for k in want if k not in OFFLINE_ONLY):  # the same object as simulate --json ...
        assert canon(got[key]) == canon(want[key]), key
    assert {"latency", "drops", "deliveries", "run"} <= set(got)  # ... plus the run's own sections
    take = got["latency"]["take"]
    assert take["kept"] == frames, take  # every tree whole and within the budget
    full = json.loads((tmp_path / "results.json").read_text())
    params = RunParams(**full["params"])
    rig = load_rig(tmp_path / "rig.json")
    trees = [r.tree for r in simulate_frames(params, rig)]
    assert len(trees) == frames
    assert [canon(t) for t in full["trees"]] == [canon(t) for t in trees]
    assert full["drops"]["row_disagreements"] == 0
    assert full["drops"]["trees_with_missing_cameras"] == 0
    return full


async def launch_lockstep_equals_simulate(tmp_path: Path, run_args: list[str], frames: int,
                                         *launch_only: str,
                                         timeout: float = LAUNCH_TIMEOUT_S) -> dict:
    """A lock-step `camsel launch` of ``run_args`` (plus ``launch_only``, options simulate does not
    take) that must exit 0 and equal `camsel simulate` of ``run_args`` (check_equal_to_simulate);
    returns the full results.json."""
    code, out, err = await launch(tmp_path, *run_args, *launch_only, "--pace", "lockstep",
                                  "--save-trees", "--json", timeout=timeout)
    assert code == 0, err
    return check_equal_to_simulate(tmp_path, out, run_args, frames)


@pytest.mark.parametrize("cost,extra,hosting", [
    ("quantity", ["--exchange", "mesh"], ["--per-process", "3"]),  # several cameras a process
    ("quantity", ["--exchange", "forward", "--cap", "2"], ["--per-process", "2"]),  # pruned graph
    ("quality", ["--exchange", "forward", "--rays", "3"], []),
    ("quality", ["--exchange", "mesh"], []),
    ("static", ["--first-level", "max"], []),
])
async def test_launch_equals_simulate_lockstep(tmp_path: Path, cost: str, extra: list[str],
                                               hosting: list[str]) -> None:
    # 40 frames, each tree compared bit for bit with the offline one: every frame takes the same
    # paths (lock-step, nothing carried from frame to frame), so more frames add CPU, not checks.
    sim_args = [a for a in extra if a not in ("--exchange", "mesh", "forward")]
    run_args = ["--cameras", "8", "--markers", "100", "--frames", "40", "--cost", cost,
                "--seed", "3", *sim_args]
    full = await launch_lockstep_equals_simulate(tmp_path, run_args, 40, *extra, *hosting)
    if cost == "static":  # one tree built once, sent with every frame
        assert len({canon(t) for t in full["trees"]}) == 1
    elif "--cap" not in extra:  # the whole overlap graph: its deliveries follow the topology
        check_deliveries(tmp_path, full, 8, 40, extra[extra.index("--exchange") + 1],
                         int(hosting[1]) if hosting else 1)


@pytest.mark.parametrize("spawn", ["fork", "exec"])
async def test_nodes_forked_or_new_interpreters_equal_simulate(tmp_path: Path, spawn: str) -> None:
    """--spawn fork (the default: forks of one preloaded process) and exec (a new interpreter
    each) start the same nodes: both equal simulate, and pids.json names the spawner only with
    fork."""
    run_args = ["--cameras", "6", "--markers", "80", "--frames", "12", "--cost", "quality",
                "--seed", "5"]
    await launch_lockstep_equals_simulate(tmp_path, run_args, 12, "--spawn", spawn)
    pids = json.loads((tmp_path / "pids.json").read_text())
    assert ("spawner" in pids) == (spawn == "fork")
    assert {n for n in pids if n != "spawner"} == {*(f"camnode-{i}" for i in range(6)),
                                                   "coordinator", "sim"}


@pytest.mark.realtime
@pytest.mark.parametrize("exchange", ["mesh", "forward"])
async def test_launch_equals_simulate_realtime(tmp_path: Path, exchange: str) -> None:
    """A real-time take the box keeps easily (8 cameras, 30 Hz) gives the offline trees.

    The budget is generous (0.5 s, against ~15 ms typical here) because the first two frames of a
    take cost several times more than the rest and a shared CI machine may stall for tens of ms:
    this test is about equality while frames overlap, not about speed."""
    run_args = ["--cameras", "8", "--markers", "100", "--frames", "60", "--seed", "4"]
    code, out, err = await launch(tmp_path, *run_args, "--exchange", exchange, "--rate", "30",
                                  "--budget-ms", "500", "--pace", "realtime", "--save-trees",
                                  "--json")
    assert code == 0, err
    full = check_equal_to_simulate(tmp_path, out, run_args, 60)
    lat = full["latency"]
    assert lat["pace"] == "realtime" and lat["take"]["skipped"] == 0
    # Paced by the clock: frame t ≥ 1 was due 1/30 s after frame t-1, whatever the trees did,
    # from the moment the tree of frame 0 (sent alone, before the clock) came in.
    due, rx = np.array(full["raw"]["due_ns"]), np.array(full["raw"]["tree_rx_ns"])
    assert np.all(np.diff(due[1:]) == int(1e9 / 30)) and due[1] == rx[0] + int(1e9 / 30)


async def test_missing_camnode_is_listed(tmp_path: Path) -> None:
    code, out, err = await launch(tmp_path, "--cameras", "8", "--markers", "80", "--frames", "20",
                                  "--cost", "quantity", "--absent", "3", "--pace", "lockstep",
                                  "--startup-timeout", "3", "--save-trees", "--json")
    assert code == 0, err
    got = json.loads(out)
    assert got["latency"]["frames"]["total"] == 20
    assert got["latency"]["frames"]["dropped"] == 0
    assert got["latency"]["take"]["partial"] == 20
    assert got["drops"]["trees_with_missing_cameras"] == 20
    assert got["drops"]["missing_cameras"] == [3]
    # The missing camera scores zero with everyone: the level-0 group that holds it scores 0.
    trees = json.loads((tmp_path / "results.json").read_text())["trees"]
    for tree in trees:
        (group,) = [g for g in tree["levels"][0] if 3 in g["cameras"]]
        assert group["score"] == 0.0


@pytest.mark.parametrize("exchange", ["mesh", "forward"])
async def test_bad_payloads_are_dropped_not_fatal(tmp_path: Path, exchange: str) -> None:
    """Garbage on every key of a live run is counted and dropped; the run's trees are unaffected."""
    run = f"badinput-{exchange}"
    args = ["--cameras", "6", "--markers", "60", "--frames", "60", "--cost", "quantity",
            "--seed", "5"]
    stop = threading.Event()
    with EmbeddedRouter() as router:
        def inject() -> None:
            good = wire.make_rows(run, 0, [2], np.zeros((1, 6)), "quantity", 0, 10**9)
            tables = wire.make_tables(run, 0, [1], [(np.array([0, 1]), np.array([0.5, 1.0]))],
                                      [0], [0], 0, 10**9)
            bad = [
                (wire.rows_key(run, 2), b"\x00garbage"),
                (wire.rows_key(run, 2), wire.encode({**good, "rows": np.full((1, 6), np.nan)})),
                (wire.rows_key(run, 2), wire.encode({**good, "rows": np.zeros((1, 5))})),
                (wire.rows_key(run, 4), wire.encode(good)),  # key says 4, payload says 2
                (wire.rows_key(run, 2), wire.encode({**good, "frame": 10 ** 9})),
                (wire.tables_key(run, 1), wire.encode({**tables, "ids": np.array([1, 0])})),
                (wire.tables_key(run, 1), wire.encode({"v": 2, "kind": "tables"})),
                (wire.bundle_key(run, 0), wire.encode({**tables, "kind": "bundle"})),
                (wire.input_key(run, 0), b"\xc1"),
                (wire.frame_key(run), wire.encode({"v": 99})),
                (wire.tree_key(run), wire.encode({"v": 2, "kind": "tree", "run": run})),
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
                                          "--exchange", exchange, "--router", router.endpoint, "--insecure",
                                          "--json")
        finally:
            stop.set()
            injector.join(10)
    assert code == 0, err
    got = json.loads(out)
    drops = got["drops"]["by_process"]
    coord = drops["coordinator/0"]
    for reason in ("rows/decode", "rows/nonfinite", "rows/shape", "rows/range", "frame/version"):
        assert coord.get(reason, 0) > 0, (reason, coord)
    cams = {r for k, d in drops.items() if k.startswith("camnode") for r in d}
    # A tree from any session but the coordinator's is refused before it is read.
    assert "input/decode" in cams and "tree/wrong_sender" in cams, cams
    kind = "tables/" if exchange == "mesh" else "bundle/"
    assert any(r.startswith(kind) for r in cams), cams
    if exchange == "forward":  # the relay validates what it forwards
        assert coord.get("tables/field", 0) > 0, coord
    # Nothing got through: the scores equal the offline run's.
    want = simulate_json(args)
    assert canon(got["levels"]) == canon(want["levels"])


# (mesh, 1), (forward, 1) and (mesh, 3) are checked on the lock-step takes above (quality with
# forward and 3 rays, quality with mesh, quantity with mesh and 3 cameras a process), which count
# their messages the same way: a take of its own for each would only repeat the start-up.
@pytest.mark.parametrize("exchange,per_process", [("forward", 3)])
async def test_deliveries_per_frame_follow_the_topology(tmp_path: Path, exchange: str,
                                                        per_process: int) -> None:
    frames, n = 30, 8
    code, out, err = await launch(tmp_path, "--cameras", str(n), "--markers", "60", "--frames",
                                  str(frames), "--pace", "lockstep", "--exchange", exchange,
                                  "--per-process", str(per_process), "--json")
    assert code == 0, err
    check_deliveries(tmp_path, json.loads(out), n, frames, exchange, per_process)


def check_deliveries(tmp_path: Path, got: dict, n: int, frames: int, exchange: str,
                     per_process: int) -> None:
    """Messages counted by every process of the take in ``tmp_path`` (``got``: its results)
    equal what the topology implies, worked out here from the rig's overlap graph: one input per
    camnode process and a frame message per frame from the sim; one tables and one rows message
    per process; tables from each neighbour process (mesh) or one bundle (forward); one tree to
    everyone."""
    from camnode.partition import overlap_counts, overlap_graph, space_partition
    rig = load_rig(tmp_path / "rig.json")
    adj = overlap_graph(overlap_counts(space_partition(rig)))
    hosts = [list(range(i, min(n, i + per_process))) for i in range(0, n, per_process)]
    host_of = {c: h for h, cams in enumerate(hosts) for c in cams}
    needs = [{k for c in cams for k in np.flatnonzero(adj[c]) if host_of[k] != h}
             for h, cams in enumerate(hosts)]
    P = len(hosts)
    tables_in = sum(len({host_of[k] for k in nd}) for nd in needs)  # mesh: one per needed process
    # forward: a process that needs every other camera shares one bundle with the others that
    # do (the router fans it out); any other process that needs someone gets its own.
    dense = [bool(nd) and nd == set(range(n)) - set(cams) for cams, nd in zip(hosts, needs,
                                                                           strict=True)]
    bundles_in = sum(1 for nd in needs if nd)  # every process that needs anyone hears one
    bundles_out = sum(1 for nd, d in zip(needs, dense, strict=True) if nd and not d) + any(dense)
    d = got["deliveries"]["by_role"]
    assert d["sim"]["by_kind"] == {"tx:input": P * frames, "tx:frame": frames,
                                   "rx:tree": frames, "tx:control": 1,
                                   "rx:control": 1}  # the sim hears its own stop
    want_cam = {"rx:input": P * frames, "tx:tables": P * frames, "tx:rows": P * frames,
                "rx:tree": P * frames}
    want_coord = {"rx:frame": frames, "rx:rows": P * frames, "tx:tree": frames}
    if exchange == "mesh":
        want_cam["rx:tables"] = tables_in * frames
    else:
        want_cam["rx:bundle"] = bundles_in * frames
        want_coord.update({"rx:tables": P * frames, "tx:bundle": bundles_out * frames})
    assert d["camnode"]["by_kind"] == want_cam
    assert d["coordinator"]["by_kind"] == want_coord
    assert d["camnode"]["processes"] == P
    # The run's topology.json names every key a process used, with this run's id.
    run = got["run"]["id"]
    keys = {r["key"] for r in json.loads((tmp_path / "topology.json").read_text())}
    used = {k.split(":")[1] for role in d.values() for k in role["by_kind"]}
    for kind in used:
        assert any(k.startswith(f"camsel/{run}/{kind}") for k in keys), kind


@pytest.mark.realtime
async def test_overload_skips_frames_instead_of_queueing(tmp_path: Path) -> None:
    """Far more frames per second than the box can play: frames are skipped at the source and
    counted, the trees that come back stay within a bounded latency (no queue builds up over the
    take), and every frame is accounted for."""
    frames, rate = 600, 300.0
    code, out, err = await launch(tmp_path, "--cameras", "8", "--markers", "100", "--frames",
                                  str(frames), "--rate", str(rate), "--json")
    assert code == 0, err
    got = json.loads(out)
    take = got["latency"]["take"]
    assert sum(take["skipped_by_reason"].values()) == take["skipped"] > 0, take
    full = json.loads((tmp_path / "results.json").read_text())
    pub = np.array(full["raw"]["frame_pub_ns"])
    rx = np.array(full["raw"]["tree_rx_ns"])
    assert (pub == 0).sum() == take["skipped"]  # skipped frames were never sent
    produced = (rx - pub)[(rx > 0) & (pub > 0)]
    assert produced.size > 0.05 * frames
    # A queue would hold ~2 s of frames by the end (600 frames at 300 Hz on a box that plays a
    # few tens a second); skipping keeps the produced trees far below that, at the end as at the
    # start (bounds generous for a shared machine, whose stalls reach hundreds of ms).
    assert produced.max() < 1.5e9, produced.max() / 1e6
    tenth = max(1, produced.size // 10)
    assert np.median(produced[-tenth:]) < 0.2e9, np.median(produced[-tenth:]) / 1e6


async def test_realtime_run_reports_latency_and_frames(tmp_path: Path) -> None:
    code, out, err = await launch(tmp_path, "--cameras", "6", "--markers", "100", "--frames",
                                  "120", "--rate", "60")
    assert code == 0, err
    assert "level" in out and "end_to_end" in out and "take: 120 frames" in out and "p50 ms" in out
    full = json.loads((tmp_path / "results.json").read_text())
    # The take's outcome, recounted frame by frame from the raw stamps.
    raw, lat = full["raw"], full["latency"]
    budget = int(lat["budget_ms"] * 1e6)
    count = {"kept": 0, "partial": 0, "late": 0, "no_tree": 0, "skipped": 0}
    for pub, due, rx, part in zip(raw["frame_pub_ns"], raw["due_ns"], raw["tree_rx_ns"],
                                  raw["partial"], strict=True):
        if pub == 0:
            count["skipped"] += 1
        elif rx == 0:
            count["no_tree"] += 1
        elif rx > due + budget:
            count["late"] += 1
        else:
            count["partial" if part else "kept"] += 1
    assert {k: lat["take"][k] for k in count} == count
    assert lat["budget_ms"] == pytest.approx(3e3 / 60)
    assert full["latency"]["end_to_end"]["n"] > 0
    assert full["latency"]["stages"]["im_overlap"]["n"] > 0
    for name in ("levels.csv", "latency.csv", "rig.json", "logs/coordinator.log"):
        assert (tmp_path / name).exists()
    assert set(full["latency"]["cpu_s"]) == {"sim", "camnode", "coordinator", "router"}


# (node and its arguments, changes to a good run spec); SPEC: --spec FILE of that spec.
NODE_BAD = [
    (["camnode.node", "--id", "99", "--spec", "SPEC", "--connect", "tcp/127.0.0.1:7447"], {}),
    (["camnode.node", "--id", "0", "--spec", "SPEC", "--connect", "udp/1.2.3.4"], {}),
    (["camnode.node", "--id", "0", "--spec", "missing.json", "--connect", "tcp/127.0.0.1:7447"], {}),
    (["camnode.node", "--id", "0", "--spec", "SPEC", "--connect", "tcp/127.0.0.1:7447"],
     {"rig": "missing-rig.json"}),
    (["camnode.node", "--id", "0", "--spec", "SPEC", "--connect", "tcp/127.0.0.1:7447"],
     {"expect": [0, 7]}),
    (["camnode.node", "--id", "0", "--rig", "SPEC", "--connect", "tcp/127.0.0.1:7447"], {}),
    (["coordinator.node", "--spec", "SPEC", "--connect", "tcp/127.0.0.1:7447"], {"deadline_ms": -1}),
    (["coordinator.node", "--spec", "SPEC", "--connect", "tcp/127.0.0.1:7447"], {"run": "a/b"}),
    (["sim.node", "--spec", "SPEC", "--connect", "tcp/127.0.0.1:7447"], {"budget_ms": float("nan")}),
    (["sim.node", "--spec", "SPEC", "--connect", "tcp/127.0.0.1:7447"], {"params": {"markers": 0}}),
]


@pytest.mark.parametrize(("argv", "change"), NODE_BAD,
                         ids=[f"{a[0]}-{i}" for i, (a, _) in enumerate(NODE_BAD)])
async def test_node_bad_arguments_exit_2(tmp_path: Path, argv: list[str], change: dict) -> None:
    """A node's bad input — its own arguments, or a run spec it cannot use — is one line, exit 2."""
    from camsel.rigio import save_rig
    from sim.frames import rig_rng
    from sim.rig import generate_rig
    rig = tmp_path / "rig.json"
    save_rig(generate_rig(4, rig_rng(0)), rig)
    spec = write_spec(tmp_path / "run.json", rig, params={"markers": 5})
    data = json.loads(spec.read_text())
    data.update({k: ({**data[k], **v} if isinstance(v, dict) else v) for k, v in change.items()})
    spec.write_text(json.dumps(data))
    argv = [str(spec) if a == "SPEC" else a for a in argv]
    proc = await asyncio.create_subprocess_exec(sys.executable, "-m", *argv,
                                                stderr=asyncio.subprocess.PIPE,
                                                stdout=asyncio.subprocess.PIPE, cwd=tmp_path)
    _, err = await asyncio.wait_for(proc.communicate(), 60)
    assert proc.returncode == 2
    lines = err.decode().strip().splitlines()
    assert len(lines) == 1 and "error:" in lines[0], lines


def test_simulate_reference_is_reproducible_across_processes() -> None:
    """The offline reference the equivalence tests compare against is the same in a fresh
    interpreter (no state of this process leaks into it), and another seed gives another run."""
    import subprocess
    args = ["--cameras", "8", "--markers", "100", "--frames", "3", "--seed", "3"]
    fresh = subprocess.run([sys.executable, "-m", "camsel_cli.cli", "simulate", "--json", "--match", "off",
                            *args],
                           capture_output=True, text=True, timeout=120, check=True)
    assert canon(json.loads(fresh.stdout)) == canon(simulate_json(args))
    assert canon(simulate_json(args[:-1] + ["4"])["levels"]) != canon(simulate_json(args)["levels"])


async def test_camera_that_never_starts_times_out_and_is_listed(tmp_path: Path) -> None:
    """No one is told camera 2 is absent: every node waits its start-up timeout for it, then runs
    without it, and every tree lists it missing (the path of a camera that failed to start)."""
    from camsel.rigio import save_rig
    from sim.frames import rig_rng
    from sim.rig import generate_rig
    rig = tmp_path / "rig.json"
    save_rig(generate_rig(3, rig_rng(1)), rig)
    out = tmp_path / "sim.json"
    spec = write_spec(tmp_path / "run.json", rig, "nostart", {"markers": 40, "frames": 10},
                      pace="lockstep", startup_timeout_s=2.0, deadline_ms=20000.0, tree_timeout_s=25.0,
                      outputs={"result": out.name})
    procs: list[asyncio.subprocess.Process] = []
    with EmbeddedRouter() as router:
        common = ["--spec", str(spec), "--connect", router.endpoint]
        argvs = [["camnode.node", "--ids", "0,1", *common], ["coordinator.node", *common],
                 ["sim.node", *common]]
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
