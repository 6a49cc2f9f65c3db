"""Access control on a secured router: per-role credentials and ACL rules from camsel.topology.

Real Zenoh sessions over TCP on loopback (a free port): a router with the generated dictionary and
access-control list, clients with and without credentials; and a whole `camsel launch --secure`
take attacked while it runs, compared with `camsel simulate` of the same seed.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import queue
import signal
import stat
import subprocess
import sys
import threading
import time
import traceback
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import zenoh

from camsel import security, topology, wire
from camsel.errors import InputError
from camsel.zconf import EmbeddedRouter, client_config

pytestmark = pytest.mark.integration

RUN = "sec1"
PROCS = [[0, 1], [2], [3]]  # camnode processes camnode-0 (cameras 0, 1), camnode-2, camnode-3


def _open(endpoint: str, auth: Path | None = None) -> zenoh.Session:
    return zenoh.open(client_config([endpoint], auth_file=auth))


def _wait(cond, timeout: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:  # polling a condition with a deadline
        if cond():
            return True
        time.sleep(0.02)
    return cond()


@pytest.fixture()
def secured(tmp_path: Path):
    files = security.generate(tmp_path / "auth", RUN, PROCS)
    with EmbeddedRouter(auth_dir=tmp_path / "auth") as router:
        yield router.endpoint, files


def test_generated_files_are_private_and_rules_follow_the_topology(tmp_path: Path) -> None:
    files = security.generate(tmp_path / "auth", RUN, PROCS)
    assert set(files) == {"camnode-0", "camnode-2", "camnode-3", "coordinator", "sim", "operator"}
    d = tmp_path / "auth"
    assert stat.S_IMODE(d.stat().st_mode) == 0o700
    for f in [*d.iterdir()]:
        assert stat.S_IMODE(f.stat().st_mode) == 0o600, f
    users = {u: security.load_credentials(f) for u, f in files.items()}
    assert all(u == user for u, (user, _) in users.items())
    assert len({p for _, p in users.values()}) == len(users)  # one password each
    acl = security.access_control(RUN, PROCS)
    rules = {r["id"]: r for r in acl["rules"]}
    ingress_put = {}  # user -> keys it may put, from the policies
    for pol in acl["policies"]:
        for sid in pol["subjects"]:
            for name in next(s for s in acl["subjects"] if s["id"] == sid)["usernames"]:
                for rid in pol["rules"]:
                    r = rules[rid]
                    if "put" in r["messages"] and r["flows"] == ["ingress"]:
                        ingress_put.setdefault(name, set()).update(r["key_exprs"])
    p = f"camsel/{RUN}"
    # Every put route's sender role may put its key; nobody else may put tree / frame / control.
    for r in topology.ROUTES:
        if r.how == "put" and r.kind in ("tree", "frame", "control"):
            allowed = {u for u, keys in ingress_put.items() if f"{p}/{r.kind}" in keys}
            want = {r.sender} | ({"operator"} if r.kind == "control" else set())
            assert allowed == want, r.kind
    assert ingress_put["camnode-0"] == {f"{p}/tables/0", f"{p}/rows/0", f"{p}/stats/camnode/0",
                                        f"{p}/stats/camnode/1"}
    with pytest.raises(InputError, match="two camnode processes"):
        security.access_control(RUN, [[0, 1], [1, 2]])


def test_bad_credentials_files_are_one_line_errors(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="not found"):
        security.load_credentials(tmp_path / "none.json")
    (tmp_path / "bad.json").write_text("{\"user\": \"x\"}")
    with pytest.raises(InputError, match="bad credentials file"):
        client_config(["tcp/127.0.0.1:7447"], auth_file=tmp_path / "bad.json")
    with pytest.raises(InputError, match="not found"):
        EmbeddedRouter(auth_dir=tmp_path / "nothing").__enter__()


@pytest.mark.parametrize("argv,msg", [
    (["secure", "--run", "r", "--out", "OUT", "--cameras", "0-3", "--cameras", "3-5"], "two hosts"),
    (["secure", "--run", "bad run", "--out", "OUT", "--cameras", "0"], "bad run id"),
    (["secure", "--run", "r", "--out", "OUT", "--cameras", "0-3", "--per-process", "0"],
     "--per-process"),
    (["router", "--listen", "tcp/127.0.0.1:7447", "--auth-dir", "OUT"], "not found"),
])
def test_cli_bad_input_is_one_line(tmp_path: Path, capsys, argv, msg) -> None:
    from camsel_cli import cli
    assert cli.main([a.replace("OUT", str(tmp_path / "o")) for a in argv]) == 2
    err = capsys.readouterr().err
    assert msg in err and len(err.strip().splitlines()) == 1, err


@pytest.mark.parametrize("module", ["camnode.node"])  # every node shares check_node_arguments
def test_node_bad_credentials_file_exits_2(tmp_path: Path, module: str) -> None:
    from _procs import write_spec

    from camsel_cli import cli
    rig = tmp_path / "rig.json"
    assert cli.main(["rig", "--cameras", "2", "--out", str(rig)]) == 0
    spec = write_spec(tmp_path / "run.json", rig)
    bad = tmp_path / "bad.json"
    bad.write_text("{\"user\": 1}")
    who = {"camnode.node": ["--id", "0"]}.get(module, [])
    r = subprocess.run([sys.executable, "-m", module, *who, "--spec", str(spec), "--connect",
                        "tcp/127.0.0.1:7447", "--auth", str(bad)], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 2 and "bad credentials file" in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_client_without_credentials_is_refused(secured, tmp_path: Path) -> None:
    endpoint, files = secured
    with pytest.raises(zenoh.ZError):
        _open(endpoint)
    wrong = tmp_path / "wrong.json"
    wrong.write_text(json.dumps({"user": "operator", "password": "not-the-password"}))
    with pytest.raises(zenoh.ZError):
        _open(endpoint, wrong)
    with _open(endpoint, files["operator"]):  # the router itself is up and accepts the operator
        pass


def test_camnode_may_send_only_its_own_keys(secured) -> None:
    endpoint, files = secured
    p = f"camsel/{RUN}"
    got: list[str] = []
    tokens: set[str] = set()
    replies: list[str] = []
    lock = threading.Lock()

    def on_sample(s: zenoh.Sample) -> None:
        with lock:
            got.append(str(s.key_expr))

    def on_token(s: zenoh.Sample) -> None:
        with lock:
            (tokens.add if s.kind == zenoh.SampleKind.PUT else tokens.discard)(str(s.key_expr))

    with _open(endpoint, files["operator"]) as op, _open(endpoint, files["camnode-2"]) as cam, \
            _open(endpoint, files["coordinator"]) as coord:
        sub = op.declare_subscriber(f"{p}/**", on_sample)
        lsub = op.liveliness().declare_subscriber(f"{p}/**", on_token, history=True)
        # The camnode's own keys, and other processes' / roles' keys it does not own.
        own = [f"{p}/tables/2", f"{p}/rows/2", f"{p}/stats/camnode/2"]
        forged = [f"{p}/rows/0", f"{p}/rows/3", f"{p}/tables/3", f"{p}/tree", f"{p}/control",
                  f"{p}/frame", f"{p}/input/2", f"{p}/bundle/2", f"{p}/bundle/all",
                  f"{p}/stats/camnode/3", f"{p}/stats/coordinator/0", "camsel/otherrun/rows/2"]
        own_token = cam.liveliness().declare_token(f"{p}/ready/camnode/2")
        fake_tokens = [cam.liveliness().declare_token(k) for k in
                       (f"{p}/ready/camnode/3", f"{p}/ready/coordinator/0", f"{p}/alive/sim/0")]
        # A queryable on another process's host key: the coordinator's get must not see it.
        fake_q = cam.declare_queryable(f"{p}/host/3", lambda q: q.reply(f"{p}/host/3", b"forged"))
        own_q = cam.declare_queryable(f"{p}/host/2", lambda q: q.reply(f"{p}/host/2", b"real"))
        assert _wait(lambda: f"{p}/ready/camnode/2" in tokens)
        stop = wire.encode(wire.make_control(RUN, "stop"))
        pub = cam.declare_publisher(f"{p}/tree")  # a declared publisher is refused the same way

        def attempt() -> bool:
            for k in forged:
                cam.put(k, stop)
            pub.put(stop)
            for k in own:  # after the forged ones, on the same session: in order behind them
                cam.put(k, b"own")
            with lock:
                return set(own) <= set(got)

        assert _wait(attempt), got
        for r in coord.get(f"{p}/host/*", timeout=5.0):
            if r.ok is not None:
                replies.append(str(r.ok.key_expr))
        with lock:
            assert set(got) == set(own), f"forged keys arrived: {set(got) - set(own)}"
            assert tokens == {f"{p}/ready/camnode/2"}, tokens
        assert replies == [f"{p}/host/2"]
        # The operator may stop the take; the sim may too (it ends every take), nobody else.
        assert _wait(lambda: op.put(f"{p}/control", stop) or f"{p}/control" in got)
        for d in (pub, fake_q, own_q, own_token, *fake_tokens, sub, lsub):
            d.undeclare()


def test_tls_router_encrypts_and_checks_its_certificate(tmp_path: Path) -> None:
    files = security.generate(tmp_path / "auth", RUN, PROCS, tls_hosts=["127.0.0.1"])
    ca = security.load_root_ca(files["sim"])
    assert ca is not None and ca.read_text().startswith("-----BEGIN CERTIFICATE-----")
    assert not list((tmp_path / "auth").glob("*ca.key"))  # the CA signed once and is gone
    p = f"camsel/{RUN}"
    with EmbeddedRouter(auth_dir=tmp_path / "auth", tls=True) as router:
        assert router.endpoint.startswith("tls/127.0.0.1:")
        plain = router.endpoint.replace("tls/", "tcp/", 1)
        with pytest.raises(zenoh.ZError):  # plain TCP to the TLS port
            _open(plain, files["operator"])
        no_ca = tmp_path / "no-ca.json"
        user, password = security.load_credentials(files["operator"])
        no_ca.write_text(json.dumps({"user": user, "password": password}))
        with pytest.raises(zenoh.ZError):  # right password, but the certificate is not trusted
            _open(router.endpoint, no_ca)
        got: list[bytes] = []
        with _open(router.endpoint, files["operator"]) as op, \
                _open(router.endpoint, files["sim"]) as sim:
            sub = op.declare_subscriber(f"{p}/frame", lambda s: got.append(s.payload.to_bytes()))
            assert _wait(lambda: sim.put(f"{p}/frame", b"over tls") or got), got
            assert set(got) == {b"over tls"}
            sub.undeclare()


# ---- a whole secured take under attack --------------------------------------------------------

TAKE = ["--cameras", "6", "--markers", "50", "--frames", "20", "--seed", "3"]


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(") ", 1)[1][0] != "Z"
    except OSError:
        return False


class Attacker(threading.Thread):
    """While the take runs: a client without credentials keeps trying to connect, and a client
    with camnode-0's credentials republishes every tree it sees as the next frames' trees, and
    puts forged stop commands and forged rows of another process."""

    def __init__(self, endpoint: str, run: str, cred: Path, n: int) -> None:
        super().__init__(daemon=True)
        self.endpoint, self.run_id, self.cred, self.n = endpoint, run, cred, n
        self.stop = threading.Event()
        self.refused = self.connected = self.forged = self.forged_trees = 0
        self.error: str | None = None

    def run(self) -> None:
        try:
            self._attack()
        except BaseException:  # noqa: BLE001 — reported by the test
            self.error = traceback.format_exc()

    def _attack(self) -> None:
        run = self.run_id
        trees: queue.SimpleQueue = queue.SimpleQueue()
        with _open(self.endpoint, self.cred) as s:
            # The callback only hands trees over: one thread uses the session. Remote trees only:
            # not this session's own forgeries.
            sub = s.declare_subscriber(wire.tree_key(run), lambda smp: trees.put(smp.payload.to_bytes()),
                                       allowed_origin=zenoh.Locality.REMOTE)
            stop = wire.encode(wire.make_control(run, "stop"))
            while not self.stop.is_set():
                try:
                    with _open(self.endpoint):
                        self.connected += 1
                except zenoh.ZError:
                    self.refused += 1
                for t in range(25):
                    rows = wire.make_rows(run, t, [3], np.zeros((1, self.n)), "quantity")
                    s.put(wire.rows_key(run, 3), wire.encode(rows))
                s.put(wire.control_key(run), stop)
                self.forged += 1
                with contextlib.suppress(queue.Empty):
                    while True:  # every tree seen, republished as the next frames' trees
                        msg = wire.decode(trees.get(timeout=0.05))
                        for t in range(msg["frame"] + 1, msg["frame"] + 4):
                            s.put(wire.tree_key(run), wire.encode({**msg, "frame": t}))
                            self.forged_trees += 1
            sub.undeclare()


def _simulate_json(args: list[str]) -> dict:
    from camsel_cli.cli import main
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert main(["simulate", "--json", *args]) == 0
    return json.loads(buf.getvalue())


def test_secured_take_under_attack_equals_simulate(tmp_path: Path) -> None:
    out = tmp_path / "take"
    run = "sectake"
    proc = subprocess.Popen(
        [sys.executable, "-m", "camsel_cli.cli", "launch", *TAKE, "--pace", "lockstep", "--secure",
         "--run-id", run, "--save-trees", "--json", "--out", str(out), "--startup-timeout", "40",
         "--tree-timeout", "10"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    attacker = None
    watchdog = threading.Timer(150, proc.send_signal, (signal.SIGTERM,))  # a hung launch ends
    watchdog.start()
    try:
        # launch writes router.json and the credentials before it starts a node: the attacker is
        # on the bus before the first frame.
        assert _wait(lambda: (out / "router.json").exists() or proc.poll() is not None, 60)
        router = json.loads((out / "router.json").read_text())
        attacker = Attacker(router["endpoint"], run, out / "auth" / "camnode-0.json", 6)
        attacker.start()
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        watchdog.cancel()
        if attacker is not None:
            attacker.stop.set()
            attacker.join(15)
            assert not attacker.is_alive(), "the attacker thread did not stop"
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            proc.wait(30)
        pids = out / "pids.json"
        if pids.exists():
            left = [pid for pid in json.loads(pids.read_text()).values() if _alive(pid)]
            for pid in left:
                os.killpg(pid, signal.SIGKILL)
            assert not left, f"processes left running: {left}"
    assert proc.returncode == 0, stderr[-2000:]
    assert attacker.error is None, attacker.error
    assert attacker.forged > 0 and attacker.refused > 0 and attacker.connected == 0
    assert attacker.forged_trees >= 3  # it saw real trees during the take and forged the next
    got = json.loads(stdout)
    want = _simulate_json(TAKE)
    assert json.dumps(got["levels"], sort_keys=True) == json.dumps(want["levels"], sort_keys=True)
    assert got["latency"]["take"]["kept"] == 20, got["latency"]["take"]
    full = json.loads((out / "results.json").read_text())
    from camsel.rigio import load_rig
    from sim.simulate import RunParams, simulate_frames
    trees = [r.tree for r in simulate_frames(RunParams(**full["params"]), load_rig(out / "rig.json"))]
    assert [json.dumps(t, sort_keys=True) for t in full["trees"]] == \
        [json.dumps(t, sort_keys=True) for t in trees]
    # Forged messages never reached a node: no drop anywhere, no row disagreement.
    assert full["drops"]["total"] == 0, full["drops"]
    assert full["drops"]["row_disagreements"] == 0


# ---- several hosts: camsel secure, camsel router --auth-dir, deploy/run-host.sh --auth-dir -------

def test_secured_multihost_take_via_run_host(tmp_path: Path) -> None:
    from _procs import Procs, first_line, group_alive
    from test_deploy import LINE_TIMEOUT_S, RUN_HOST, _read_pids

    from camsel.zconf import free_port
    from camsel_cli import cli

    run, auth = "sechosts", tmp_path / "auth"
    assert cli.main(["secure", "--run", run, "--out", str(auth), "--cameras", "0-2",
                     "--cameras", "3-5", "--per-process", "3"]) == 0
    # The run's one description, copied to every host (deploy/README.md).
    spec = tmp_path / "run" / "run.json"
    assert cli.main(["launch", "--cameras", "6", "--markers", "50", "--frames", "10", "--pace",
                     "lockstep", "--clock", "wall", "--startup-timeout", "60", "--run-id", run,
                     "--out", str(spec.parent), "--prepare"]) == 0
    procs = Procs()
    try:
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        router = procs.start([sys.executable, "-m", "camsel_cli.cli", "router", "--listen", endpoint,
                              "--auth-dir", str(auth)], log=tmp_path / "router.err", pipe=True)
        assert first_line(router, LINE_TIMEOUT_S) == f"router listening on {endpoint}"
        with pytest.raises(zenoh.ZError):  # the standalone router refuses a client without them
            _open(endpoint)
        common = ["--router", endpoint, "--spec", str(spec), "--auth-dir", str(auth)]
        res = spec.parent / "sim-result.json"
        hosts = {}
        for name, args in (("a", ["--cameras", "0-2", "--per-process", "3"]),
                           ("b", ["--cameras", "3-5", "--per-process", "3", "--coordinator"]),
                           ("c", ["--sim"])):
            hosts[name] = procs.start(["bash", str(RUN_HOST), *common, *args, "--logs",
                                       str(tmp_path / f"logs-{name}")],
                                      log=tmp_path / f"run-host-{name}.log", cwd=tmp_path)
        deadline = time.monotonic() + 120
        try:
            codes = [h.wait(timeout=max(0.1, deadline - time.monotonic())) for h in hosts.values()]
        finally:
            for name in hosts:
                procs.extra_groups |= set(_read_pids(tmp_path / f"logs-{name}").values())
        logs = {n: (tmp_path / f"run-host-{n}.log").read_text() for n in hosts}
        assert codes == [0, 0, 0], logs
        # Passwords travel in files only: not in any child's argv (shown by --dry-run), nor logs.
        dry = subprocess.run(["bash", str(RUN_HOST), *common, "--cameras", "0-2", "--per-process",
                              "3", "--coordinator", "--dry-run"], capture_output=True, text=True)
        assert dry.returncode == 0 and dry.stdout.count("--auth ") == 2, dry
        passwords = [ln.split(":", 1)[1] for ln in (auth / "passwords.txt").read_text().split()]
        texts = [dry.stdout] + [f.read_text() for f in tmp_path.rglob("*.log")]
        assert len(texts) > 3 and not [p for p in passwords for t in texts if p in t]
        result = json.loads(res.read_text())
        assert result["latency"]["frames"]["total"] == 10
        assert result["latency"]["frames"]["dropped"] == 0, result["latency"]["frames"]
        assert result["drops"]["trees_with_missing_cameras"] == 0, result["drops"]
        want = _simulate_json(["--cameras", "6", "--markers", "50", "--frames", "10"])
        assert json.dumps(result["levels"], sort_keys=True) == json.dumps(want["levels"], sort_keys=True)
    finally:
        procs.stop_all()
        left = sorted(g for g in procs.groups() if group_alive(g))
        assert not left, f"process groups left running: {left}"


def key_sink() -> tuple[list[str], threading.Lock, Callable[[zenoh.Sample], None]]:
    """``(keys received, their lock, the subscriber callback that appends to them)``."""
    got: list[str] = []
    lock = threading.Lock()

    def on_sample(s: zenoh.Sample) -> None:
        with lock:
            got.append(str(s.key_expr))
    return got, lock, on_sample


def test_camnode_reads_only_its_own_input_and_bundle(secured) -> None:
    """camnode-2's credentials: its own input and bundle, the shared bundle, the tree and control
    arrive; another process's input and bundle keys never do, by an exact key or a wildcard."""
    endpoint, files = secured
    p = f"camsel/{RUN}"
    got, lock, on_sample = key_sink()

    own = [f"{p}/input/2", f"{p}/bundle/2", f"{p}/bundle/all", f"{p}/tree", f"{p}/control"]
    others = [f"{p}/input/0", f"{p}/input/3", f"{p}/bundle/0", f"{p}/bundle/3"]
    by_sender = {"sim": [k for k in own + others if "/input/" in k or k.endswith("control")],
                 "coordinator": [k for k in own + others if "/bundle/" in k or k.endswith("tree")]}
    with _open(endpoint, files["camnode-2"]) as cam, _open(endpoint, files["sim"]) as sim, \
            _open(endpoint, files["coordinator"]) as coord:
        subs = [cam.declare_subscriber(k, on_sample) for k in own + others]
        subs += [cam.declare_subscriber(f"{p}/input/*", on_sample),
                 cam.declare_subscriber(f"{p}/bundle/**", on_sample)]
        senders = {"sim": sim, "coordinator": coord}

        def attempt() -> bool:
            for who, keys in by_sender.items():
                for k in sorted(keys, key=lambda k: k in own):  # the others' first, in order
                    senders[who].put(k, b"x")
            with lock:
                return set(own) <= set(got)

        assert _wait(attempt), got
        with lock:
            assert set(got) == set(own), f"another process's keys arrived: {set(got) - set(own)}"
        for s in subs:
            s.undeclare()
