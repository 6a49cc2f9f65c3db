"""Multi-host deployment on loopback: `camsel router` and `deploy/run-host.sh` (issue: multi-host).

Every process a test starts runs in its own process group and is stopped by group in a finally
block; each test asserts that nothing it caused to start is left running. Synchronisation is on
the router's "listening" line, liveliness tokens, Zenoh matching status and process exit, each with
a bounded timeout. Only 127.0.0.1, only free ports, scouting off (camsel.zconf).
"""

from __future__ import annotations

import json
import queue
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh
from _procs import Procs, first_line, group_alive

from camsel import wire
from camsel.zconf import client_config, free_port
from camsel_cli import cli

pytestmark = pytest.mark.integration

REPO = Path(__file__).resolve().parents[1]
RUN_HOST = REPO / "deploy" / "run-host.sh"
VENV_BIN = REPO / ".venv" / "bin"
LINE_TIMEOUT_S = 20.0
RUN_TIMEOUT_S = 120.0
LOCKSTEP = ["--pace", "lockstep", "--deadline-ms", "2000", "--table-wait-ms", "1200", "--clock",
            "wall", "--startup-timeout", "60"]


def _router_argv(*args: str) -> list[str]:
    """`camsel router ARGS` as a subprocess (this interpreter, so the venv's package)."""
    return [sys.executable, "-m", "camsel_cli.cli", "router", *args]


def _command(name: str, argv: list[str]) -> int:
    """`camsel NAME ARGV` in-process."""
    return cli.main([name, *argv])


def _prepare(folder: Path, run: str, *args: str) -> Path:
    """The file of a multi-host run, as deploy/README.md makes it: `camsel launch --prepare`
    writes FOLDER/run.json, its rig inside (and FOLDER/rig.json for people); every host gets it."""
    assert _command("launch", [*args, "--run-id", run, "--out", str(folder), "--prepare"]) == 0
    assert {p.name for p in folder.iterdir()} == {"rig.json", "run.json"}
    return folder / "run.json"


def _read_pids(logs: Path) -> dict[str, int]:
    f = logs / "pids"
    if not f.exists():
        return {}
    return {name: int(pid) for name, pid in (ln.split() for ln in f.read_text().splitlines() if ln)}





def _start_router(procs: Procs, tmp_path: Path) -> str:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = procs.start(_router_argv("--listen", endpoint), log=tmp_path / "router.err", pipe=True)
    assert first_line(router, LINE_TIMEOUT_S) == f"router listening on {endpoint}"
    return endpoint


# ---- (a) camsel router -------------------------------------------------------------------------
def test_router_routes_and_stops_on_sigterm(procs, tmp_path):
    endpoint = _start_router(procs, tmp_path)
    router = procs.procs[0]
    got: queue.Queue[bytes] = queue.Queue()
    matched = threading.Event()
    with zenoh.open(client_config([endpoint])) as sub_s, zenoh.open(client_config([endpoint])) as pub_s:
        sub = sub_s.declare_subscriber("camsel-test/deploy/x", lambda s: got.put(s.payload.to_bytes()))
        pub = pub_s.declare_publisher("camsel-test/deploy/x")
        listener = pub.declare_matching_listener(lambda st: st.matching and matched.set())
        if pub.matching_status.matching:
            matched.set()
        assert matched.wait(10.0), "the router never routed the subscription to the publisher"
        pub.put(b"through the router")
        assert got.get(timeout=10.0) == b"through the router"
        listener.undeclare()
        pub.undeclare()
        sub.undeclare()
    router.send_signal(signal.SIGTERM)
    assert router.wait(timeout=15.0) == 0


@pytest.mark.parametrize("endpoint", ["udp/127.0.0.1:7447", "tcp/127.0.0.1", "tcp/127.0.0.1:0",
                                      "tcp/127.0.0.1:70000", "127.0.0.1:7447", "tcp/bad host:1"])
def test_router_bad_endpoint_exits_2(procs, endpoint):
    p = procs.start(_router_argv("--listen", endpoint), pipe=True)
    out, _ = p.communicate(timeout=30.0)
    assert p.returncode == 2
    assert "listening" not in out


def test_router_refuses_placeholder_config(procs):
    p = procs.start(_router_argv("--config", str(REPO / "deploy" / "zenohd-multihost.json5")))
    assert p.wait(timeout=30.0) == 2


def test_cli_router_in_process(capsys):
    """`camsel router` is a CLI subcommand; bad input is one line on stderr and exit 2."""
    assert "router" in cli.COMMANDS
    assert cli.main(["router", "--listen", "udp/127.0.0.1:7447"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("camsel router: error: bad endpoint") and len(err.splitlines()) == 1


def test_router_module_entry_point(procs):
    """`python -m camsel_cli.commands.router` behaves as `camsel router`."""
    p = procs.start([sys.executable, "-m", "camsel_cli.commands.router", "--listen", "tcp/127.0.0.1"])
    assert p.wait(timeout=30.0) == 2


# ---- (b) two "hosts" on loopback -------------------------------------------------------------
def _run_host(procs: Procs, tmp_path: Path, name: str, *args: str) -> tuple[subprocess.Popen, Path]:
    logs = tmp_path / f"logs-{name}"
    p = procs.start(["bash", str(RUN_HOST), *args, "--logs", str(logs)],
                    log=tmp_path / f"run-host-{name}.log", cwd=tmp_path, default_signals=True)
    return p, logs


def _wait_all(hosts: list[subprocess.Popen], timeout: float) -> list[int]:
    deadline = time.monotonic() + timeout
    return [h.wait(timeout=max(0.1, deadline - time.monotonic())) for h in hosts]


def test_two_hosts_on_loopback(procs, tmp_path):
    endpoint = _start_router(procs, tmp_path)
    run = "deploy-test"
    spec = _prepare(tmp_path / "run", run, "--cameras", "6", "--markers", "50", "--frames", "10",
                    *LOCKSTEP)
    common = ["--router", endpoint, "--spec", str(spec)]
    host_a, logs_a = _run_host(procs, tmp_path, "a", *common, "--cameras", "0-2")
    host_b, logs_b = _run_host(procs, tmp_path, "b", *common, "--cameras", "3-5", "--per-process", "3",
                               "--coordinator")
    # The sim's host gets nothing but a copy of run.json, in a folder of its own.
    (tmp_path / "simhost").mkdir()
    shutil.copy(spec, tmp_path / "simhost" / "run.json")
    host_c, logs_c = _run_host(procs, tmp_path, "c", "--router", endpoint, "--spec",
                               str(tmp_path / "simhost" / "run.json"), "--sim")
    res = tmp_path / "simhost" / "sim-result.json"  # where the spec says, beside it
    hosts = [host_a, host_b, host_c]
    try:
        codes = _wait_all(hosts, RUN_TIMEOUT_S)
    finally:
        for logs in (logs_a, logs_b, logs_c):
            procs.extra_groups |= set(_read_pids(logs).values())
    logs_text = {h: (tmp_path / f"run-host-{h}.log").read_text() for h in "abc"}
    assert codes == [0, 0, 0], logs_text
    assert set(_read_pids(logs_a)) == {"camnode-0", "camnode-1", "camnode-2"}
    assert set(_read_pids(logs_b)) == {"camnode-3", "coordinator"}
    assert set(_read_pids(logs_c)) == {"sim"}
    result = json.loads(res.read_text())
    assert result["levels"], "no scored frames"
    frames = result["latency"]["frames"]
    assert frames["total"] == 10 and frames["dropped"] == 0, frames
    assert result["latency"]["clock"] == "wall"
    assert result["drops"]["trees_with_missing_cameras"] == 0, result["drops"]
    assert result["drops"]["reports_received"] == 7  # 6 camnodes + coordinator
    # Everything ended on the sim's stop command; nothing of theirs is left.
    assert not [g for g in procs.extra_groups if group_alive(g)]


# ---- run-host.sh stops exactly its own children on SIGTERM / SIGINT -------------------------------------
@pytest.mark.parametrize("sig, code", [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_run_host_signal_stops_its_children(procs, tmp_path, sig, code):
    endpoint = _start_router(procs, tmp_path)
    run = "deploy-sigterm"
    spec = _prepare(tmp_path / "run", run, "--cameras", "6", "--markers", "20", "--startup-timeout", "120")
    # Two of six cameras: they come up and wait for the other four, which never start.
    host, logs = _run_host(procs, tmp_path, "a", "--router", endpoint, "--spec", str(spec),
                           "--cameras", "0-1")
    want = {wire.alive_key(run, "camnode", j) for j in (0, 1)}
    up: set[str] = set()
    cond = threading.Condition()

    def on_token(sample: zenoh.Sample) -> None:
        with cond:
            (up.add if sample.kind == zenoh.SampleKind.PUT else up.discard)(str(sample.key_expr))
            cond.notify_all()

    with zenoh.open(client_config([endpoint])) as s:
        sub = s.liveliness().declare_subscriber(wire.alive_wildcard(run), on_token, history=True)
        with cond:
            assert cond.wait_for(lambda: want <= up, timeout=60.0), f"alive: {sorted(up)}"
        sub.undeclare()
    pids = _read_pids(logs)
    procs.extra_groups |= set(pids.values())
    assert set(pids) == {"camnode-0", "camnode-1"}
    assert all(group_alive(g) for g in pids.values())
    host.send_signal(sig)
    try:
        rc = host.wait(timeout=30.0)
    except subprocess.TimeoutExpired:
        # which signals bash ignores (one ignored at its start cannot be trapped) and its log
        status = Path(f"/proc/{host.pid}/status").read_text().splitlines()
        masks = [x for x in status if x.startswith(("SigBlk", "SigIgn", "SigCgt"))]
        mine = [x for x in Path("/proc/self/status").read_text().splitlines()
                if x.startswith(("SigBlk", "SigIgn"))]
        log = (tmp_path / "run-host-a.log").read_text()[-1500:]
        raise AssertionError(f"run-host.sh did not exit: bash {masks}, pytest {mine}\n{log}") from None
    assert rc == code
    assert not [n for n, g in pids.items() if group_alive(g)]
    assert procs.procs[0].poll() is None, "run-host.sh must not touch processes it did not start"


# ---- (c) --dry-run --------------------------------------------------------------------------
def test_run_host_dry_run(tmp_path):
    """Every child gets the one spec file and only what differs per process."""
    spec = tmp_path / "run.json"
    spec.write_text("{}")  # --dry-run only checks that the file exists
    r = "tcp/10.0.0.1:7447"  # printed, never contacted
    out = subprocess.run(
        ["bash", str(RUN_HOST), "--router", r, "--spec", str(spec), "--cameras", "0-4,7",
         "--per-process", "2", "--coordinator", "--sim", "--dry-run"],
        capture_output=True, text=True, timeout=30, cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    bindir = f"{VENV_BIN}/" if (VENV_BIN / "camnode").exists() else ""
    common = f"--spec {spec} --connect {r}"
    assert out.stdout.splitlines() == [
        f"{bindir}camnode --ids 0,1 {common}",
        f"{bindir}camnode --ids 2,3 {common}",
        f"{bindir}camnode --ids 4,7 {common}",
        f"{bindir}coordinator {common}",
        f"{bindir}sim {common}",
    ]
    assert not (tmp_path / "camsel-logs").exists(), "--dry-run must not create anything"
    one = subprocess.run(["bash", str(RUN_HOST), "--router", r, "--spec", str(spec),
                          "--cameras", "3", "--dry-run"], capture_output=True, text=True, timeout=30)
    assert one.stdout.splitlines() == [f"{bindir}camnode --id 3 {common}"]


@pytest.mark.parametrize("args", [
    ["--router", "udp/127.0.0.1:7447", "--coordinator"],
    ["--router", "tcp/127.0.0.1:7447"],                      # nothing to start
    ["--router", "tcp/127.0.0.1:7447", "--cameras", "5-2"],
    ["--router", "tcp/127.0.0.1:7447", "--cameras", "x"],
    ["--router", "tcp/127.0.0.1:7447", "--cameras", "1", "--per-process", "0"],
    ["--router", "tcp/127.0.0.1:7447", "--coordinator", "--bogus"],
    ["--router", "tcp/127.0.0.1:7447", "--coordinator", "--rig", "rig.json"],  # the spec has it
    ["--router", "tcp/127.0.0.1:7447", "--coordinator", "--spec", "missing.json"],
])
def test_run_host_bad_input_exits_2(tmp_path, args):
    spec = tmp_path / "run.json"
    spec.write_text("{}")
    out = subprocess.run(["bash", str(RUN_HOST), "--spec", str(spec), *args, "--dry-run"],
                         capture_output=True, text=True, timeout=30, cwd=tmp_path)
    assert out.returncode == 2
    assert out.stderr.startswith("run-host.sh: error:") and len(out.stderr.splitlines()) == 1
