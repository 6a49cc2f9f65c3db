"""Every check of `camsel launch` (and profile, view) before anything is written or moved.

Each bad input below is refused with exit 2 and one exact line on stderr, no library-internal path
in it, and the output directory exactly as it was: a previous run's outputs still on top, nothing
moved to previous/, no rig.json, logs/ or auth/. The external router cases use a real router: a
closed port, an open router with the run id in use, a secured router and the wrong credentials.
"""

from __future__ import annotations

import hashlib
import subprocess
from pathlib import Path

import pytest
import zenoh
from test_cli_checks import CAMSEL, SMALL

from camsel import security
from camsel.zconf import EmbeddedRouter, client_config, free_port
from camsel_cli.commands._checks import RUN_OUTPUTS

OLD = {"results.json": "{\"status\": \"complete\"}\n", "rig.json": "{}\n", "logs/sim.log": "old\n",
       "notes.txt": "mine\n"}


def _tree(d: Path) -> dict[str, str]:
    """Every file under ``d`` with a digest of its bytes (the state that must not change)."""
    if not d.exists():
        return {}
    return {str(p.relative_to(d)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(d.rglob("*")) if p.is_file()}


@pytest.fixture()
def used_out(tmp_path: Path) -> Path:
    """An output directory holding an earlier run's outputs (and a file of the user's)."""
    out = tmp_path / "out"
    for name, text in OLD.items():
        (out / name).parent.mkdir(parents=True, exist_ok=True)
        (out / name).write_text(text)
    assert {"results.json", "rig.json", "logs"} <= set(RUN_OUTPUTS)
    return out


def _refused(argv: list[str], cwd: Path, out: Path) -> str:
    """Run camsel ``argv``; assert exit 2, one line on stderr, no zenoh source path in it and
    ``out`` unchanged; return the line after 'error: '."""
    before = _tree(out)
    r = subprocess.run([CAMSEL, *argv], cwd=cwd, capture_output=True, text=True, timeout=120,
                       stdin=subprocess.DEVNULL)
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr[-2000:]
    assert ".rs:" not in lines[0] and ".cargo" not in lines[0], lines[0]
    assert _tree(out) == before and not (out / "previous").exists()
    assert r.stdout == ""
    return lines[0].split("error: ", 1)[1]


def test_closed_router_port(tmp_path: Path, used_out: Path) -> None:
    port = free_port()  # nothing listens there
    msg = _refused(["launch", *SMALL, "--out", str(used_out), "--router", f"tcp/127.0.0.1:{port}",
                    "--insecure"], tmp_path, used_out)
    assert msg == f"cannot reach zenoh router tcp/127.0.0.1:{port}: nothing accepts connections there"


def test_run_id_in_use_on_the_router(tmp_path: Path, used_out: Path) -> None:
    with EmbeddedRouter() as router, zenoh.open(client_config([router.endpoint])) as s:
        token = s.liveliness().declare_token("camsel/busy/alive/camnode/0")
        msg = _refused(["launch", *SMALL, "--out", str(used_out), "--router", router.endpoint,
                        "--insecure", "--run-id", "busy"], tmp_path, used_out)
        token.undeclare()
    assert msg == (f"run id 'busy' is in use on {router.endpoint} (camsel/busy/alive/camnode/0 is "
                   "up): give another --run-id")


def test_secured_router_and_credentials(tmp_path: Path, used_out: Path) -> None:
    """A router started with one set of credentials: launch with another set of the same run, and
    with none at all (--insecure); camsel view without them."""
    theirs, mine = tmp_path / "theirs", tmp_path / "mine"
    security.generate(theirs, "sec", [[0], [1], [2]])
    security.generate(mine, "sec", [[0], [1], [2]])
    with EmbeddedRouter(auth_dir=theirs) as router:
        ep = router.endpoint
        msg = _refused(["launch", *SMALL, "--out", str(used_out), "--router", ep, "--auth-dir",
                        str(mine), "--run-id", "sec"], tmp_path, used_out)
        assert msg.startswith(f"zenoh router {ep} refused this session's credentials (not the "
                              "ones it was started with, or the router is open: then no "
                              "credentials are needed): "), msg
        msg = _refused(["launch", *SMALL, "--out", str(used_out), "--router", ep, "--insecure"],
                       tmp_path, used_out)
        assert msg == (f"zenoh router {ep} refused a session without credentials: its take is "
                       "secured (give the operator's, e.g. the take's DIR/auth/operator.json)")
        view_out = tmp_path / "view"
        msg = _refused(["view", "--connect", ep, "--run", "sec", "--out", str(view_out)], tmp_path,
                       view_out)
        assert msg.startswith(f"zenoh router {ep} refused a session without credentials"), msg


@pytest.mark.parametrize("extra,want", [
    (["--router", "tcp/127.0.0.1:7447"],
     "--router: a take is secured by the credentials its router was started with: give "
     "--auth-dir DIR (camsel secure, camsel router --auth-dir DIR), or --insecure for an open router"),
    (["--secure", "--insecure"],
     "--secure and --insecure contradict each other (a take is secured unless --insecure)"),
    (["--tls", "--insecure"], "--tls encrypts a secured take's links: not with --insecure"),
    (["--auth-dir", "AUTH"],
     "--auth-dir is for an external --router (the embedded router gets fresh credentials in "
     "DIR/auth/)"),
    (["--router", "tcp/127.0.0.1:7447", "--auth-dir", "AUTH", "--run-id", "other"],
     "--auth-dir: camnode-0's credentials are for run 'sec', not 'other': give --run-id sec or "
     "make them for this run"),
    (["--router", "tcp/127.0.0.1:7447", "--auth-dir", "AUTH", "--run-id", "sec", "--per-process",
      "1"],  # made for processes of cameras 0-1 and 2: none for a process of camera 1 alone
     "--auth-dir: credentials file 'AUTH/camnode-1.json' not found"),
    (["--router", "tcp/127.0.0.1:7447", "--tls", "--auth-dir", "AUTH"],
     "--tls works with the embedded router; an external one has the TLS certificate camsel "
     "secure --tls-host made for it"),
])
def test_security_options(tmp_path: Path, used_out: Path, extra: list[str], want: str) -> None:
    auth = tmp_path / "auth"
    security.generate(auth, "sec", [[0, 1], [2]])  # camnode-0 hosts 0 and 1: --per-process 2
    argv = ["launch", *SMALL, "--out", str(used_out), *[a.replace("AUTH", str(auth)) for a in extra]]
    if "--per-process" not in extra:
        argv += ["--per-process", "2"]
    msg = _refused(argv, tmp_path, used_out)
    assert msg.startswith(want.replace("AUTH", str(auth))), msg


def test_profile_writes_nothing_when_a_run_is_refused(tmp_path: Path) -> None:
    out = tmp_path / "prof"
    port = free_port()
    msg = _refused(["profile", *SMALL, "--floor", "--out", str(out), "--router",
                    f"tcp/127.0.0.1:{port}", "--insecure"], tmp_path, out)
    assert msg.startswith(f"cannot reach zenoh router tcp/127.0.0.1:{port}"), msg
    assert not out.exists()


def test_rate_auto_checks_the_router_before_its_search(tmp_path: Path, used_out: Path) -> None:
    """--rate auto's probes write DIR/capacity/: a closed --router port is refused before them."""
    port = free_port()
    msg = _refused(["launch", "--cameras", "3", "--markers", "5", "--frames", "3", "--rate", "auto",
                    "--out", str(used_out), "--router", f"tcp/127.0.0.1:{port}", "--insecure"],
                   tmp_path, used_out)
    assert msg == f"cannot reach zenoh router tcp/127.0.0.1:{port}: nothing accepts connections there"


def test_zenoh_error_text_loses_its_source_paths() -> None:
    """zconf.error_text: zenoh's own text, its first line, without the `at <file>.rs:L:C` that
    zenoh appends (a hand-written message as zenoh 1.10 words them)."""
    from camsel.zconf import error_text

    raw = ("Unable to connect to any of [Single(tcp/127.0.0.1:9)]. Timeout! at "
           "/home/runner/.cargo/registry/src/index.crates.io/zenoh-1.10.2/src/net/runtime/"
           "orchestrator.rs:512:13.\nsecond line")
    assert error_text(RuntimeError(raw)) == \
        "Unable to connect to any of [Single(tcp/127.0.0.1:9)]. Timeout!"
    assert error_text(RuntimeError("")) == "RuntimeError"


def test_a_take_that_cannot_reconstruct_is_refused_before_it_starts(tmp_path: Path,
                                                                   used_out: Path) -> None:
    msg = _refused(["launch", *SMALL, "--reconstruct", "geometry", "--floor", "--out",
                    str(used_out)], tmp_path, used_out)
    assert msg == ("launch: --reconstruct geometry needs every frame's blobs, and the bus floor "
                   "(--floor) computes none"), msg
