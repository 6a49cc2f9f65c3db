"""What a secured router's access control refused, counted by user, key and message (camsel.denials).

The parser against hand-written zenoh 1.10 log lines (a permission cache listing is not a refusal,
a cached refusal is); a real secured router with known forgeries, counted exactly; a secured
`camsel launch` attacked with one camera's credentials reports them in results.json; the
standalone `camsel router` reports them when asked and when it stops.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import zenoh
from test_security import _wait, key_sink

from camsel import security
from camsel.denials import Capture, parse_lines
from camsel.zconf import EmbeddedRouter, client_config, free_port

RUN = "den1"
T = b"2026-12-24T20:20:17.661Z TRACE rx-1 ThreadId(09) zenoh::net::routing::interceptor::access_control: "
Z1, Z2 = b"2b67e4c59c0ab398a67f3d0f0a285a45", b"94ffe0b8035560e78141fe03bebcea1e"


def _subject(zid: bytes, user: bytes) -> bytes:
    return zid + b" on Interface(lo)+Username(" + user + b")+Transport(Tcp)+" + zid


def test_parser_counts_refusals_not_cached_permissions() -> None:
    lines = [
        T + b"ACL (ingress): caching permissions for `camsel/r/input/1` ...",
        T + _subject(Z1, b"camnode-0") + b" is unauthorized to Put (ingress) on camsel/r/input/1",
        T + _subject(Z1, b"camnode-0") + b" is authorized to Declare/Undeclare Subscriber (ingress) "
                                          b"on camsel/r/input/1",
        T + b"Using cached result: " + Z1 + b" is authorized to Declare Subscriber (ingress) on "
                                            b"camsel/r/input/1",
        T + _subject(Z1, b"camnode-0") + b" is unauthorized to Put (ingress) on camsel/r/tree",
        T.replace(b"ThreadId(09)", b"ThreadId(08)") + _subject(Z2, b"sim")
        + b" is unauthorized to Put (ingress) on camsel/r/rows/1",
        T + b"Using cached result: " + Z1 + b" is unauthorized to Put (ingress) on camsel/r/tree",
        T + _subject(Z2, b"sim") + b" is authorized to Put (ingress) on camsel/r/frame",
        b"\x1b[2m" + T + b"\x1b[0m" + _subject(Z2, b"sim") + b" is unauthorized to Declare Subscriber"
                                                           b" (ingress) on camsel/r/**",
        b"a line of something else",
    ]
    d = parse_lines(lines).as_dict()
    assert d == {"total": 4,
                 "by_user": {"camnode-0": 2, "sim": 2},
                 "by_key": {"camsel/r/tree": 2, "camsel/r/rows/1": 1, "camsel/r/**": 1},
                 "by_message": {"put (ingress)": 3, "declare subscriber (ingress)": 1}}


def test_secured_router_counts_each_forgery_by_user_and_key(tmp_path: Path) -> None:
    """camnode-2 forges 7 trees and 3 rows of camnode-0 and subscribes to another process's input;
    the sim forges 2 tables; everything else they send is theirs. Counted exactly, and nothing
    the router let through is counted."""
    files = security.generate(tmp_path / "auth", RUN, [[0, 1], [2]])
    p = f"camsel/{RUN}"
    got, lock, on_sample = key_sink()

    with Capture() as denials:
        with EmbeddedRouter(auth_dir=tmp_path / "auth") as router:
            def open_as(user: str) -> zenoh.Session:
                return zenoh.open(client_config([router.endpoint], auth_file=files[user]))

            with open_as("operator") as op, open_as("camnode-2") as cam, open_as("sim") as sim:
                sub = op.declare_subscriber(f"{p}/**", on_sample)
                spy = cam.declare_subscriber(f"{p}/input/0", on_sample)
                for _ in range(7):
                    cam.put(f"{p}/tree", b"forged")
                for _ in range(3):
                    cam.put(f"{p}/rows/0", b"forged")
                for _ in range(2):
                    sim.put(f"{p}/tables/0", b"forged")
                # Each session's own keys after its forgeries: once they are in, so is the count.
                assert _wait(lambda: cam.put(f"{p}/rows/2", b"own") or sim.put(f"{p}/frame", b"own")
                             or {f"{p}/rows/2", f"{p}/frame"} <= set(got))
                spy.undeclare()
                sub.undeclare()
    d = denials.as_dict()
    assert d["by_user"] == {"camnode-2": 11, "sim": 2}, d
    assert d["by_key"] == {f"{p}/tree": 7, f"{p}/rows/0": 3, f"{p}/tables/0": 2,
                           f"{p}/input/0": 1}, d
    assert d["by_message"] == {"put (ingress)": 12, "declare subscriber (ingress)": 1}, d
    assert d["total"] == 13


def _standalone(procs, auth: Path, log: Path) -> tuple[str, subprocess.Popen]:  # noqa: ANN001
    """`camsel router --auth-dir auth` on a free port, once it listens: (endpoint, process)."""
    from _procs import first_line

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = procs.start([sys.executable, "-m", "camsel_cli.cli", "router", "--listen", endpoint,
                          "--auth-dir", str(auth)], log=log, pipe=True)
    assert first_line(router, 60) == f"router listening on {endpoint}"
    return endpoint, router


def test_standalone_router_reports_refusals_on_query_and_on_exit(tmp_path: Path) -> None:
    from _procs import Procs

    auth = tmp_path / "auth"
    files = security.generate(auth, RUN, [[0]])
    procs = Procs()
    try:
        endpoint, router = _standalone(procs, auth, tmp_path / "router.err")
        p = f"camsel/{RUN}"
        with zenoh.open(client_config([endpoint], auth_file=files["camnode-0"])) as cam, \
                zenoh.open(client_config([endpoint], auth_file=files["operator"])) as op:
            for _ in range(4):
                cam.put(f"{p}/control", b"forged stop")
            def asked() -> dict | None:
                for r in op.get(f"{p}/router/refused", timeout=5.0):
                    if r.ok is not None:
                        return json.loads(r.ok.payload.to_bytes())
                return None
            assert _wait(lambda: (asked() or {}).get("total") == 4, 20), asked()
            reply = asked()
        assert reply["by_user"] == {"camnode-0": 4} and reply["by_key"] == {f"{p}/control": 4}
        router.terminate()
        assert router.wait(30) == 0
        err = (tmp_path / "router.err").read_text()
        assert "camsel router: 4 message(s) refused by the router's access control (by user: " \
               f"camnode-0 4; by key: {p}/control 4)" in err, err
    finally:
        procs.stop_all()


@pytest.mark.integration
def test_attacked_launch_reports_the_refusals_in_results(tmp_path: Path) -> None:
    """The forgeries of test_security's attacker (camnode-0's credentials) land in results.json
    drops.router, by user and by key, and the take still equals simulate."""
    from test_security import TAKE, Attacker, _simulate_json

    out, run = tmp_path / "take", "dentake"
    proc = subprocess.Popen(
        [sys.executable, "-m", "camsel_cli.cli", "launch", *TAKE, "--pace", "lockstep",
         "--run-id", run, "--json", "--out", str(out), "--startup-timeout", "40",
         "--tree-timeout", "10"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        start_new_session=True)
    attacker = None
    try:
        assert _wait(lambda: (out / "router.json").exists() or proc.poll() is not None, 60)
        info = json.loads((out / "router.json").read_text())
        assert info["secured"] and Path(info["auth"]).is_file()
        attacker = Attacker(info["endpoint"], run, out / "auth" / "camnode-0.json", 6)
        attacker.start()
        stdout, stderr = proc.communicate(timeout=150)
    finally:
        if attacker is not None:
            attacker.stop.set()
            attacker.join(15)
        if proc.poll() is None:
            proc.terminate()
            proc.wait(30)
    assert proc.returncode == 0, stderr[-2000:]
    got = json.loads(stdout)  # launch's stdout is its JSON alone: zenoh's log lines went elsewhere
    assert got["levels"] == _simulate_json(TAKE)["levels"]
    refused = got["drops"]["router"]
    # Each of its rounds: 25 rows of camnode 3, a stop, the trees it saw again (its last rounds
    # may come after the router closed: at least one whole round before).
    p = f"camsel/{run}"
    assert attacker.forged > 0 and set(refused["by_user"]) == {"camnode-0"}, refused
    assert refused["by_key"][f"{p}/rows/3"] >= 25 and refused["by_key"][f"{p}/control"] >= 1
    assert set(refused["by_key"]) <= {f"{p}/rows/3", f"{p}/control", f"{p}/tree"}, refused
    assert refused["total"] == sum(refused["by_user"].values())
    assert refused == json.loads((out / "results.json").read_text())["drops"]["router"]


@pytest.mark.integration
@pytest.mark.parametrize("exchange", ["mesh", "forward"])
def test_every_subscription_and_send_of_a_clean_take_is_allowed(tmp_path: Path,
                                                                exchange: str) -> None:
    """The rules come from camsel.topology and the nodes declare only what it lists: a secured
    take nobody attacks has nothing refused (each camnode process reads only its own input and
    bundle, and no node is denied anything it needs), and every frame is kept."""
    r = subprocess.run([sys.executable, "-m", "camsel_cli.cli", "launch", "--cameras", "5",
                        "--markers", "30", "--frames", "8", "--pace", "lockstep", "--per-process",
                        "2", "--exchange", exchange, "--json", "--out", str(tmp_path / "take"),
                        "--startup-timeout", "60", "--tree-timeout", "10"],
                       capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stderr[-2000:]
    got = json.loads(r.stdout)
    assert got["drops"]["router"] == {"total": 0, "by_user": {}, "by_key": {}, "by_message": {}}
    assert got["latency"]["take"]["kept"] == 8, got["latency"]["take"]
    assert json.loads((tmp_path / "take" / "router.json").read_text())["secured"] is True


@pytest.mark.integration
def test_launch_on_a_standalone_router_reports_its_refusals(tmp_path: Path) -> None:
    """`launch --router --auth-dir` on a `camsel router --auth-dir`: the router's counts (3
    forged stops before the take, nothing refused during it) land in results.json."""
    from _procs import Procs

    run, auth = "standalone", tmp_path / "auth"
    files = security.generate(auth, run, [[0], [1], [2]])
    procs = Procs()
    try:
        endpoint, _ = _standalone(procs, auth, tmp_path / "router.err")
        with zenoh.open(client_config([endpoint], auth_file=files["camnode-2"])) as cam:
            for _ in range(3):
                cam.put(f"camsel/{run}/control", b"forged stop")
            cam.put(f"camsel/{run}/rows/2", b"its own")  # in order behind them
        out = tmp_path / "take"
        r = subprocess.run([sys.executable, "-m", "camsel_cli.cli", "launch", "--cameras", "3",
                            "--markers", "20", "--frames", "5", "--pace", "lockstep", "--router",
                            endpoint, "--auth-dir", str(auth), "--run-id", run, "--json", "--out",
                            str(out), "--startup-timeout", "60", "--tree-timeout", "10"],
                           capture_output=True, text=True, timeout=240)
        assert r.returncode == 0, r.stderr[-2000:]
        refused = json.loads(r.stdout)["drops"]["router"]
        assert refused == {"total": 3, "by_user": {"camnode-2": 3},
                           "by_key": {f"camsel/{run}/control": 3},
                           "by_message": {"put (ingress)": 3}}, refused
    finally:
        procs.stop_all()


def test_launch_without_a_standard_output_says_it_did_not_count(tmp_path: Path) -> None:
    """No fd 1 to read zenoh's log from: the take runs, and results.json says nothing was counted
    (not that nothing was refused)."""
    import os

    out = tmp_path / "take"
    r = subprocess.run([sys.executable, "-m", "camsel_cli.cli", "launch", "--cameras", "3",
                        "--markers", "20", "--frames", "4", "--pace", "lockstep", "--no-progress",
                        "--out", str(out)], stderr=subprocess.PIPE, text=True, timeout=240,
                       preexec_fn=lambda: os.close(1))
    assert r.returncode == 0, r.stderr[-2000:]
    refused = json.loads((out / "results.json").read_text())["drops"]["router"]
    assert refused == {"total": 0, "by_user": {}, "by_key": {}, "by_message": {}, "counted": False}
