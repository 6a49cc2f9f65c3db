"""Progress bars of the long commands: a tqdm bar on a terminal's stderr, nothing otherwise, and the
callbacks the pure loops call once per frame / per world."""

from __future__ import annotations

import json
import os
import pty
import signal
import subprocess
import sys
import threading
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CAMSEL = [sys.executable, "-m", "camsel_cli.cli"]
TIMEOUT_S = 120


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(ROOT / "src")}


def _run(argv: list[str], tty: bool, cwd: Path) -> tuple[int, str, str]:
    """Run ``argv`` with stderr on a fresh pseudo-terminal (``tty``) or a pipe; return the exit
    code, stdout and stderr. The child runs in its own process group, killed whole on a timeout."""
    if not tty:
        proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                stdin=subprocess.DEVNULL, start_new_session=True, env=_env(),
                                cwd=cwd, text=True)
        try:
            out, err = proc.communicate(timeout=TIMEOUT_S)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate()
            raise
        return proc.returncode, out, err
    master, slave = pty.openpty()
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=slave, stdin=subprocess.DEVNULL,
                            start_new_session=True, env=_env(), cwd=cwd)
    os.close(slave)
    chunks: list[bytes] = []

    def read() -> None:  # drain the terminal so the child never blocks on a full pty buffer
        while True:
            try:
                b = os.read(master, 4096)
            except OSError:  # EIO: every writer closed the terminal
                return
            if not b:
                return
            chunks.append(b)

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        out, _ = proc.communicate(timeout=TIMEOUT_S)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
        raise
    finally:
        reader.join(10)
        os.close(master)
    return proc.returncode, out.decode(), b"".join(chunks).decode(errors="replace")


def _last_bar(err: str) -> str:
    """The last state tqdm drew (it redraws the line after a carriage return)."""
    states = [s.strip() for s in err.replace("\r\n", "\n").replace("\n", "\r").split("\r")]
    return [s for s in states if "|" in s][-1]


# The rays' matching is off: the bar counts frames whatever each frame computes.
SIM = ["simulate", "--cameras", "6", "--markers", "30", "--match", "off", "--frames", "200"]


def test_simulate_bar_on_a_terminal_reaches_the_frame_count(tmp_path):
    code, out, err = _run([*CAMSEL, *SIM], True, tmp_path)
    assert code == 0, err
    last = _last_bar(err)
    assert last.startswith("camsel simulate") and "200/200" in last and "100%" in last
    assert "frame/s" in last  # the rate
    assert "camsel simulate:" in out  # the table still goes to stdout


def test_simulate_quiet_off_a_terminal_and_with_json(tmp_path):
    quiet = [*SIM[:-1], "20"]  # no bar at all: a short take shows that as well as a long one
    code, out, err = _run([*CAMSEL, *quiet], False, tmp_path)
    assert code == 0 and err == ""
    code, out, err = _run([*CAMSEL, *quiet, "--json"], True, tmp_path)
    assert code == 0 and err == ""
    assert len(json.loads(out)["frames"]) == 20
    code, out, err = _run([*CAMSEL, *quiet, "--no-progress"], True, tmp_path)
    assert code == 0 and err == ""


def test_run_simulation_calls_back_once_per_frame():
    from sim.simulate import RunParams, run_simulation

    seen: list[int] = []
    result = run_simulation(RunParams(cameras=6, markers=30, frames=17), on_frame=seen.append)
    assert seen == list(range(17))
    assert [f["frame"] for f in result["frames"]] == seen


@pytest.mark.parametrize("jobs", [1, 2])
def test_experiment_calls_back_once_per_world(tmp_path, jobs):
    from sim.experiment import GRIDS, run_experiment

    calls = []
    summary = run_experiment("small", 1, tmp_path, jobs=jobs, on_task=lambda: calls.append(1))
    g = GRIDS["small"]
    assert len(calls) == len(g["markers"]) * len(g["cameras"]) == summary["worlds"]


def test_experiment_bar_on_a_terminal_counts_worlds(tmp_path):
    code, _, err = _run([*CAMSEL, "experiment", "--grid", "small", "--repeats", "1", "--jobs", "1",
                         "--out", str(tmp_path / "exp")], True, tmp_path)
    assert code == 0, err
    assert "4/4" in _last_bar(err) and "world" in _last_bar(err)
    code, _, err = _run([*CAMSEL, "experiment", "--grid", "small", "--repeats", "1", "--jobs", "1",
                         "--out", str(tmp_path / "exp2")], False, tmp_path)
    assert code == 0 and err == ""


class _Payload:
    def __init__(self, b: bytes) -> None:
        self.payload = b


def test_take_progress_counts_played_frames_and_ignores_garbage():
    from camsel import wire
    from camsel_cli.progress import TakeProgress

    tp = TakeProgress(None, "r1", 10, False)  # off: no subscriber; fed by hand below
    seen = []
    tp.bar.update = seen.append  # type: ignore[method-assign]
    for t in (0, 1, 3, 2, 9, 12):  # out of order, and one beyond the take
        tp._on_sample(_Payload(wire.encode(wire.make_frame("r1", t, 5, 0, 1, "lockstep"))))
    tp._on_sample(_Payload(b"\xc1 not msgpack"))
    tp._on_sample(_Payload(wire.encode({"kind": "frame", "frame": "7"})))
    tp._on_sample(_Payload(wire.encode({"kind": "tree", "frame": 5})))
    tp.close()
    assert sum(seen) == 10 and tp._played == 10  # highest frame id + 1, never past the total


@pytest.mark.integration
def test_launch_bar_on_a_terminal_reaches_the_take(tmp_path):
    argv = [*CAMSEL, "launch", "--cameras", "4", "--markers", "30", "--frames", "20",
            "--pace", "lockstep", "--out", str(tmp_path / "run")]
    code, out, err = _run(argv, True, tmp_path)
    assert code == 0, err
    last = _last_bar(err)
    assert last.startswith("camsel launch") and "20/20" in last and "frame/s" in last
    result = json.loads((tmp_path / "run" / "results.json").read_text())
    assert result["status"] == "complete"
    code, out, err = _run([*argv, "--json"], True, tmp_path)
    assert code == 0 and "frame/s" not in err and "|" not in err
    code, out, err = _run(argv, False, tmp_path)  # its status lines, but no bar
    assert code == 0 and "ready" in err and "frame/s" not in err and "\r" not in err


@pytest.mark.integration
def test_profile_bar_per_run(tmp_path):
    code, _, err = _run([*CAMSEL, "profile", "--cameras", "4", "--markers", "30", "--frames", "20",
                         "--pace", "lockstep", "--floor", "--out", str(tmp_path / "prof")], True,
                        tmp_path)
    assert code == 0, err
    done = {s.split(":")[0].strip() for s in err.replace("\n", "\r").split("\r") if "20/20" in s}
    assert len(done) == 2 and all(d.startswith("camsel launch") for d in done)  # floor, real
