"""camsel.spawner: a forked process is what Popen(start_new_session=True) would give the caller."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from camsel.spawner import Spawner, available

pytestmark = pytest.mark.skipif(not available(), reason="fork spawning is Linux only")


WAITER = "import os, select\nprint('up', os.getpid(), flush=True)\nselect.select([], [], [])\n"
# A module with an entry point, as the node modules have: its body says when it runs.
ENTRY = ("import sys\nprint('body runs', flush=True)\n"
         "def main():\n    print('main', sys.argv[1:], flush=True)\n    return 3\n"
         "if __name__ == '__main__':\n    sys.exit(main())\n")


def _env(tmp_path: Path) -> dict[str, str]:
    """The environment, with a module ``waiter`` (prints, then blocks forever) on the path."""
    (tmp_path / "mods").mkdir(exist_ok=True)
    (tmp_path / "mods" / "waiter.py").write_text(WAITER)
    (tmp_path / "mods" / "entry.py").write_text(ENTRY)
    path = os.pathsep.join(filter(None, [str(tmp_path / "mods"), os.environ.get("PYTHONPATH")]))
    return {**os.environ, "PYTHONPATH": path}


@pytest.fixture
def spawner(tmp_path: Path):
    with open(tmp_path / "spawner.log", "w") as log:
        s = Spawner(["json"], _env(tmp_path), log)
        try:
            yield s
        finally:
            s.close()
    assert s.proc.returncode == 0, (tmp_path / "spawner.log").read_text()


def _ppid(pid: int) -> int:
    # /proc/PID/stat: "pid (comm) state ppid ..."; comm may hold spaces, so split after ')'.
    return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])


def test_a_module_runs_as_python_m_would_with_its_output_in_the_log(spawner, tmp_path):
    doc = tmp_path / "doc.json"
    doc.write_text('{"b": [1, 2], "a": null}')
    with open(tmp_path / "node.log", "w") as log:
        child = spawner.spawn(["json.tool", "--sort-keys", "--compact", str(doc)], log)
        assert child.wait(timeout=30) == 0
    # What `python -m json.tool` prints for the same file, run as a new interpreter.
    expected = subprocess.run([sys.executable, "-m", "json.tool", "--sort-keys", "--compact",
                               str(doc)], capture_output=True, text=True, check=True).stdout
    assert (tmp_path / "node.log").read_text() == expected == '{"a":null,"b":[1,2]}\n'


def test_a_failing_module_exits_with_its_code_and_its_error_in_the_log(spawner, tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with open(tmp_path / "node.log", "w") as log:
        child = spawner.spawn(["json.tool", str(bad)], log)
        assert child.wait(timeout=30) == 1
    assert "Expecting property name" in (tmp_path / "node.log").read_text()
    assert child.poll() == 1 and child.returncode == 1


def test_the_child_is_ours_in_its_own_session_and_dies_by_the_signal_sent(spawner, tmp_path):
    with open(tmp_path / "node.log", "w") as log:
        child = spawner.spawn(["waiter"], log)
    try:
        with pytest.raises(subprocess.TimeoutExpired):
            child.wait(timeout=0.5)
        assert _ppid(child.pid) == os.getpid()  # re-parented to us, not the spawner
        assert os.readlink(f"/proc/{child.pid}/fd/1") == str(tmp_path / "node.log")
        assert os.readlink(f"/proc/{child.pid}/fd/2") == str(tmp_path / "node.log")
        assert os.getsid(child.pid) == child.pid and os.getpgid(child.pid) == child.pid
        os.killpg(child.pid, signal.SIGTERM)
        assert child.wait(timeout=30) == -signal.SIGTERM
    finally:
        if child.poll() is None:
            os.killpg(child.pid, signal.SIGKILL)
            child.wait(timeout=30)


def test_a_bad_request_is_refused_and_the_spawner_serves_on(spawner, tmp_path):
    import socket
    line = (json.dumps({"argv": "json.tool"}) + "\n").encode()  # argv must be a list
    with open(tmp_path / "node.log", "w") as log:
        socket.send_fds(spawner._sock, [line], [log.fileno()])
        assert "bad request" in json.loads(spawner._reader.readline())["error"]
        doc = tmp_path / "doc.json"
        doc.write_text("[]")
        assert spawner.spawn(["json.tool", str(doc)], log).wait(timeout=30) == 0


def test_the_spawner_exits_when_closed_and_its_children_go_on(tmp_path):
    with open(tmp_path / "spawner.log", "w") as log, open(tmp_path / "node.log", "w") as nlog:
        s = Spawner([], _env(tmp_path), log)
        child = s.spawn(["waiter"], nlog)
        s.close()
    try:
        assert s.proc.returncode == 0
        assert child.poll() is None  # the node does not depend on the spawner
    finally:
        os.killpg(child.pid, signal.SIGKILL)
        assert child.wait(timeout=30) == -signal.SIGKILL


def test_a_preloaded_module_runs_its_entry_point_once_and_not_its_body_again(tmp_path):
    # Preloaded, its body ran in the spawner (the spawner's log); the node runs main() only.
    with open(tmp_path / "spawner.log", "w") as log, open(tmp_path / "node.log", "w") as nlog:
        s = Spawner(["entry"], _env(tmp_path), log)
        try:
            assert s.spawn(["entry", "a", "b"], nlog).wait(timeout=30) == 3
        finally:
            s.close()
    assert (tmp_path / "node.log").read_text() == "main ['a', 'b']\n"
    assert (tmp_path / "spawner.log").read_text() == "body runs\n"
    # Not preloaded: the module runs as `python -m entry a b` would, body and all.
    with open(tmp_path / "spawner.log", "w") as log, open(tmp_path / "node2.log", "w") as nlog:
        s = Spawner([], _env(tmp_path), log)
        try:
            assert s.spawn(["entry", "a", "b"], nlog).wait(timeout=30) == 3
        finally:
            s.close()
    assert (tmp_path / "node2.log").read_text() == "body runs\nmain ['a', 'b']\n"


DRIVER = """
import atexit, json, os, signal, sys, time
from pathlib import Path
from camsel.spawner import Forked, Spawner

here = Path(sys.argv[1])
atexit.register(lambda: open(here / "exits", "a").write(f"{os.getpid()}\\n"))
signal.signal(signal.SIGTERM, lambda *_: None)  # the caller's handler: not the spawner's
out = {"pid": os.getpid()}
held_r, held_w = os.pipe()  # the caller's own: not the nodes'
held = f"pipe:[{os.fstat(held_w).st_ino}]"
with open(here / "spawner.log", "w") as log:
    s = Spawner(["entry"], dict(os.environ), log)
    out["forked"] = isinstance(s.proc, Forked)
    with open(here / "entry.log", "w") as nlog:
        out["entry"] = s.spawn(["entry", "a", "b"], nlog).wait(30)
    (here / "bad.json").write_text("{not json")
    with open(here / "bad.log", "w") as nlog:
        out["bad"] = s.spawn(["json.tool", str(here / "bad.json")], nlog).wait(30)
    with open(here / "waiter.log", "w") as nlog:
        w = s.spawn(["waiter"], nlog)
    while "up" not in (here / "waiter.log").read_text():
        time.sleep(0.01)
    stat = Path(f"/proc/{w.pid}/stat").read_text().rsplit(")", 1)[1].split()
    links = [os.readlink(f"/proc/{w.pid}/fd/{fd}") for fd in os.listdir(f"/proc/{w.pid}/fd")]
    out["waiter"] = {"ours": int(stat[1]) == os.getpid(), "session": os.getsid(w.pid) == w.pid,
                     "held": held in links,
                     "fds": sorted(set(links) - {os.devnull, str(here / "waiter.log")})}
    os.killpg(w.pid, signal.SIGTERM)
    out["waiter"]["exit"] = w.wait(30)
    s.close()
    out["spawner"] = s.proc.returncode
print(json.dumps(out))
"""


def test_a_single_threaded_caller_forks_itself_as_the_spawner(tmp_path):
    """A caller with one thread and the spawner's environment (as `camsel launch` before its
    router) forks itself instead of starting an interpreter; what it spawns is what a new
    spawner gives: a preloaded module's entry point only, a module's exit code and error, a
    child of ours in its own session that dies by the signal sent (TERM's default, not the
    caller's handler) and holds none of the caller's files or pipes, and neither the spawner
    nor its nodes run the caller's exit handlers."""
    env = _env(tmp_path)  # the driver's own: the spawner's is the same
    r = subprocess.run([sys.executable, "-c", DRIVER, str(tmp_path)], env=env, capture_output=True,
                       text=True, timeout=120, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    pid = out.pop("pid")
    assert out == {"forked": True, "entry": 3, "bad": 1, "spawner": 0,
                   "waiter": {"ours": True, "session": True, "held": False, "fds": [],
                              "exit": -signal.SIGTERM}}, out
    assert (tmp_path / "entry.log").read_text() == "main ['a', 'b']\n"
    assert (tmp_path / "spawner.log").read_text() == "body runs\n"
    assert "Expecting property name" in (tmp_path / "bad.log").read_text()
    assert (tmp_path / "exits").read_text().split() == [str(pid)]  # the driver's only
