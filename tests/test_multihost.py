"""A take across stand-in hosts (network namespaces), and a camera host's cable pulled and put back.

deploy/netns-rig.sh builds the hosts: the router host (which also holds the switch, a bridge), two
camera hosts and a control host (coordinator and sim), joined by veth pairs into that bridge, on
10.77.0.0/24 addresses that exist only inside those namespaces, with no route out. Each host runs
deploy/run-host.sh exactly as deploy/README.md says a real multi-host run does: only the router
endpoint (tcp/10.77.0.1:7447) and --clock wall differ from a one-host run. Root only (namespaces);
skipped elsewhere with the reason. Every namespace, and every process in it, is removed in a
finally block, also on failure; namespace names are unique per test run.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest
from _procs import first_line

from camsel.rigio import load_rig
from camsel_cli import cli
from sim.simulate import RunParams, simulate_frames

pytestmark = pytest.mark.integration

REPO = Path(__file__).resolve().parents[1]
RIG_SH = REPO / "deploy" / "netns-rig.sh"
RUN_HOST = REPO / "deploy" / "run-host.sh"
ROUTER_IP = "10.77.0.1"
ENDPOINT = f"tcp/{ROUTER_IP}:7447"
CAMERAS = {"cam1": "0-1", "cam2": "2-3"}
N, FRAMES, RATE = 4, 220, 10.0
CUT_S = 5.0  # the cable stays out this long: the fault itself (> the 2 s lease), not a wait
TEST_BUDGET_S = 90.0


def _why_not() -> str | None:
    if sys.platform != "linux":
        return "network namespaces are Linux only"
    if os.geteuid() != 0:
        return "needs root to create network namespaces (ip netns add)"
    if shutil.which("ip") is None:
        return "'ip' (iproute2) not found"
    probe = f"csprobe{os.getpid()}"
    r = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True, timeout=10)
    if r.returncode != 0:
        return f"ip netns unavailable: {r.stderr.strip()[:120]}"
    subprocess.run(["ip", "netns", "del", probe], capture_output=True, timeout=10)
    return None


def _rig_sh(*args: str) -> None:
    r = subprocess.run(["bash", str(RIG_SH), *args], capture_output=True, text=True, timeout=30)
    assert r.returncode == 0, r.stderr


def _namespaces(name: str) -> list[str]:
    out = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True, timeout=10).stdout
    return [ln.split()[0] for ln in out.splitlines() if ln.split() and ln.split()[0].startswith(f"{name}-")]


@pytest.fixture
def netns_rig():
    """Namespaces NAME-router, NAME-cam1, NAME-cam2, NAME-ctl; yields (NAME, processes list)."""
    why = _why_not()
    if why:
        pytest.skip(why)
    name = f"cs{uuid.uuid4().hex[:8]}"
    procs: list[subprocess.Popen] = []
    try:
        _rig_sh("up", name, "2")
        yield name, procs
    finally:
        # Stop our own process groups (run-host.sh passes TERM on to its children), then remove
        # the namespaces; `down` kills whatever is still inside them (only this test's processes).
        for p in procs:
            if p.poll() is None:
                try:
                    os.killpg(p.pid, signal.SIGTERM)
                except ProcessLookupError:
                    pass
        deadline = time.monotonic() + 10.0
        for p in procs:
            try:
                p.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(timeout=5.0)
        for p in procs:
            if p.stdout is not None:
                p.stdout.close()
        subprocess.run(["bash", str(RIG_SH), "down", name], capture_output=True, timeout=30)
        assert not _namespaces(name), f"namespaces left: {_namespaces(name)}"


def _in_ns(procs: list[subprocess.Popen], ns: str, argv: list[str], log: Path,
           stdout_pipe: bool = False) -> subprocess.Popen:
    with open(log, "w") as f:  # the child keeps its own copy of the descriptor
        p = subprocess.Popen(["ip", "netns", "exec", ns, *argv], cwd=REPO, stdin=subprocess.DEVNULL,
                             stdout=subprocess.PIPE if stdout_pipe else f, stderr=f, text=True,
                             start_new_session=True)
    procs.append(p)
    return p



def _lines(path: Path) -> int:
    return len(path.read_text().splitlines()) if path.exists() else 0


def test_take_across_netns_hosts_survives_a_cut_link(netns_rig, tmp_path):
    name, procs = netns_rig
    t_start = time.monotonic()
    router = _in_ns(procs, f"{name}-router",
                    [sys.executable, "-m", "camsel_cli.cli", "router", "--listen", ENDPOINT],
                    tmp_path / "router.log", stdout_pipe=True)
    assert first_line(router, 30.0) == f"router listening on {ENDPOINT}"
    run = f"netns-{name}"
    # One run.json for every host (deploy/README.md): written once, read by every node.
    assert cli.main(["launch", "--cameras", str(N), "--markers", "30", "--frames", str(FRAMES),
                     "--rate", str(RATE), "--pace", "realtime", "--clock", "wall",
                     "--startup-timeout", "60", "--save-trees", "--run-id", run,
                     "--out", str(tmp_path), "--prepare"]) == 0
    common = ["bash", str(RUN_HOST), "--router", ENDPOINT, "--spec", str(tmp_path / "run.json")]
    hosts = {h: _in_ns(procs, f"{name}-{h}", [*common, "--cameras", ids, "--logs", str(tmp_path / h)],
                       tmp_path / f"run-host-{h}.log") for h, ids in CAMERAS.items()}
    res, trees_file = tmp_path / "sim-result.json", tmp_path / "trees.jsonl"  # as the spec says
    hosts["ctl"] = _in_ns(procs, f"{name}-ctl", [*common, "--coordinator", "--sim",
                                                "--logs", str(tmp_path / "ctl")],
                          tmp_path / "run-host-ctl.log")

    def logs() -> str:
        return "\n".join(f"--- {p.name}\n{p.read_text()[-1500:]}" for p in sorted(tmp_path.rglob("*.log")))

    deadline = t_start + 45.0
    while _lines(trees_file) < 30:  # polled with a deadline: the sim streams its trees
        assert all(h.poll() is None for h in hosts.values()), logs()
        assert time.monotonic() < deadline, f"no 30 trees within 45 s\n{logs()}"
        time.sleep(0.1)
    cut_at = _lines(trees_file)
    _rig_sh("cut", name, "cam1")  # cam1's cable out at the switch: packets dropped, no FIN/RST
    time.sleep(CUT_S)
    _rig_sh("restore", name, "cam1")
    codes = {}
    for h, p in hosts.items():
        codes[h] = p.wait(timeout=max(1.0, t_start + TEST_BUDGET_S - 5 - time.monotonic()))
    assert codes == {h: 0 for h in hosts}, logs()

    result = json.loads(res.read_text())
    assert result["latency"]["clock"] == "wall"
    take = result["latency"]["take"]
    assert take["total"] == FRAMES
    trees: list[dict | None] = [None] * FRAMES
    for line in trees_file.read_text().splitlines():
        e = json.loads(line)
        trees[e["frame"]] = e["tree"]
    cut_off = {0, 1}
    # While the cable was out, cam1's cameras were listed missing: first their rows were late
    # (the coordinator builds at its deadline), then, once the router's lease on cam1's session
    # expired, absent (their ready tokens went down); cam2's cameras never were absent.
    gaps = result["faults"]["cameras_missing"]
    assert {g["camera"] for g in gaps if g["absent"] > 0} == cut_off, gaps
    partial = [t for t, flag in enumerate(result["raw"]["partial"], result["raw"]["first_frame"])
               if flag]
    assert [t for t in partial if t >= cut_at], "no tree with missing cameras after the cut"
    # Their tokens came back by themselves: the session reconnected once the cable was back.
    for j in cut_off:
        seen = [e["ready"] for e in result["faults"]["events"] if e["node"] == f"camnode/{j}"]
        assert seen[:2] == [False, True], (j, seen)
    # Meanwhile the rest of the rig went on: while cam1 was absent, the other cameras' frames got
    # their trees (a router that stalls on the dead link would leave these frames unplayed).
    ev = [e["frame"] for e in result["faults"]["events"] if e["node"] == "camnode/0"]
    during = range(ev[0] + 5, ev[1])
    played = [t for t in during if trees[t] is not None]
    assert len(played) >= len(during) // 2, (list(during), played, take)
    # Later trees are whole again (no camera missing) and equal the offline computation.
    last_gap = max(g["last"] for g in gaps if g["camera"] in cut_off)
    assert last_gap < FRAMES - 20, f"cam1 never rejoined: missing up to frame {last_gap}"
    rig = load_rig(tmp_path / "rig.json")
    offline = [r.tree for r in simulate_frames(RunParams(**result["params"]), rig)]
    tail = [t for t in range(last_gap + 1, FRAMES) if trees[t] is not None]
    assert len(tail) >= 15, tail
    # On a loaded box any camera's rows can still be late now and then, or made without a
    # neighbour's table: those trees are partial (missing cameras, or partial rows).
    late = {t for g in gaps for t in range(g["first"], g["last"] + 1)}
    partial_set = set(partial)
    whole = [t for t in tail if t not in late and t not in partial_set]
    assert len(whole) >= len(tail) // 2, (tail, gaps)
    for t in whole:
        assert json.dumps(trees[t], sort_keys=True) == json.dumps(offline[t], sort_keys=True), t
