"""Every input of `camsel launch` (and the node CLIs, and `camsel simulate`) is checked before
anything starts: one line on stderr naming the option, exit 2, no child process, nothing written to
--out; memory needs are estimated up front and refused with the estimate; a reused --out never
shows an earlier run's results.json as the result of a run that then failed.

The refusals run `.venv/bin/camsel` as a subprocess and start no take; one tiny take (3 cameras,
3 frames) shows the reused --out.
"""

from __future__ import annotations

import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from camsel import wire
from camsel.errors import InputError
from camsel.rigio import rig_to_dict, save_rig
from camsel.zconf import free_port
from camsel_cli.commands._checks import MAX_SESSIONS, RUN_OUTPUTS, prepare_out
from sim.frames import rig_rng
from sim.rig import generate_rig

CAMSEL = str(Path(sys.executable).with_name("camsel"))
SMALL = ["--cameras", "3", "--markers", "5", "--frames", "3", "--pace", "lockstep",
         "--tree-timeout", "5"]
GIB = float(1 << 30)


def _camsel(*argv: str, cwd: Path, timeout: float = 60.0,
            env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([CAMSEL, *argv], cwd=cwd, capture_output=True, text=True,
                          timeout=timeout, stdin=subprocess.DEVNULL,
                          env=None if env is None else {**os.environ, **env})


def _one_error_line(r: subprocess.CompletedProcess, option: str) -> str:
    assert r.returncode == 2, (r.returncode, r.stderr)
    lines = r.stderr.splitlines()
    assert len(lines) == 1, r.stderr
    assert "error:" in lines[0] and "Traceback" not in r.stderr
    assert option in lines[0], lines[0]
    return lines[0]


def _mem_available() -> float:
    with open("/proc/meminfo") as f:
        for line in f:
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024.0
    pytest.skip("no MemAvailable in /proc/meminfo")


def _estimate(line: str) -> tuple[float, float]:
    """(needed, available) bytes of a memory refusal."""
    m = re.search(r"needs ~([0-9.e+]+) GiB.*?([0-9.]+) GiB available", line)
    assert m, line
    return float(m[1]) * GIB, float(m[2]) * GIB


@pytest.fixture(scope="module")
def rig_dict() -> dict:
    return rig_to_dict(generate_rig(3, rig_rng(0)))


def _rig_file(tmp_path: Path, data: dict, name: str = "rig.json") -> Path:
    path = tmp_path / name
    path.write_text(json.dumps(data))
    return path


BAD_LAUNCH = [
    (["--table-wait-ms", "-5"], "--table-wait-ms"),
    (["--table-wait-ms", "inf"], "--table-wait-ms"),
    (["--startup-timeout", "0"], "--startup-timeout"),
    (["--rate", "inf"], "--rate"),
    (["--rate", "nan"], "--rate"),
    (["--tree-timeout", "-1"], "--tree-timeout"),
    (["--deadline-ms", "0"], "--deadline-ms"),
    (["--deadline-ms", "nan"], "--deadline-ms"),
    (["--budget-ms", "-1"], "--budget-ms"),
    (["--run-id", ""], "--run-id"),
    (["--per-process", "0"], "--per-process"),
    (["--max-restarts", "-1"], "--max-restarts"),
    (["--absent", ""], "--absent"),
    (["--absent", "0-2"], "--absent"),
    (["--router", "tcp/x"], "--router"),
    (["--seed", "-1"], "--seed"),
    (["--dropout", "2"], "--dropout"),
    # Relations: the lockstep budget is the 5 s tree timeout.
    (["--deadline-ms", "6000"], "--deadline-ms"),
    (["--table-wait-ms", "4500"], "--table-wait-ms"),  # default deadline 0.85 × 5000 ms
    (["--markers", "1e9"], "--markers"),
    (["--points-workers", "x"], "--points-workers"),
    (["--points-workers", "70"], "points_workers must be auto or an integer from 0 to 64"),
    # A take's length: a week of real time at most, and per-frame files that fit on the disk.
    (["--pace", "realtime", "--rate", "120", "--frames", "1e12"], "--frames"),
    (["--frames", "1e15"], "--frames"),
]


@pytest.mark.parametrize(("bad", "option"), BAD_LAUNCH, ids=[" ".join(b) for b, _ in BAD_LAUNCH])
def test_bad_launch_value_refused_before_anything(tmp_path: Path, bad: list[str], option: str):
    out = tmp_path / "out"
    r = _camsel("launch", *SMALL, "--out", str(out), *bad, cwd=tmp_path)
    _one_error_line(r, option)
    assert list(tmp_path.iterdir()) == []  # no --out, so no pids.json or logs/: no child started


def test_empty_out_is_not_replaced_by_the_default(tmp_path: Path):
    r = _camsel("launch", *SMALL, "--out", "", cwd=tmp_path)
    _one_error_line(r, "--out")
    assert list(tmp_path.iterdir()) == []  # no results/launch-<run> either


def test_unusable_out_refused(tmp_path: Path):
    afile = tmp_path / "afile"
    afile.write_text("keep me\n")
    for out, why in ((afile, "not a directory"), (afile / "sub", "is a file")):
        line = _one_error_line(_camsel("launch", *SMALL, "--out", str(out), cwd=tmp_path), "--out")
        assert why in line
    assert afile.read_text() == "keep me\n"
    # Not creatable: as root only a file system that refuses shows it; else a read-only directory.
    if os.geteuid() == 0:
        target = Path("/proc/camsel-test-out/x")
    else:
        ro = tmp_path / "ro"
        ro.mkdir(mode=0o500)
        target = ro / "x"
    _one_error_line(_camsel("launch", *SMALL, "--out", str(target), cwd=tmp_path), "--out")
    assert not target.exists()


def test_markers_above_the_wire_limit_refused(tmp_path: Path):
    """--markers 1e9: past the marker count the wire's payload limits are sized for, refused
    before any memory is touched."""
    for cmd in (["launch", *SMALL], ["simulate", "--cameras", "3", "--frames", "1"]):
        out = tmp_path / "out"
        line = _one_error_line(_camsel(*cmd, "--markers", "1e9", *(["--out", str(out)] if
                               cmd[0] == "launch" else []), cwd=tmp_path), "--markers")
        assert f"1..{wire.MAX_MARKERS}" in line
        assert not out.exists()


def test_markers_memory_estimate(monkeypatch: pytest.MonkeyPatch):
    """Many markers on many cameras: refused with an estimate at least the sim's own projections
    of every marker into every camera (N × M × 3 float64), against the memory available."""
    from sim import limits
    from sim.simulate import RunParams

    p = RunParams(cameras=500, markers=wire.MAX_MARKERS, frames=1)
    monkeypatch.setattr(limits, "available_memory", lambda: 2**30)
    with pytest.raises(InputError, match=r"needs ~.* GiB.*1.0 GiB available") as err:
        limits.check_simulate(p)
    need = float(re.search(r"needs ~([0-9.e+]+) GiB", str(err.value))[1]) * 2**30
    assert need >= 500 * wire.MAX_MARKERS * 3 * 8


def test_rig_voxel_too_small_refused_with_estimate(tmp_path: Path, rig_dict: dict):
    data = {**rig_dict, "voxel": 0.001}
    rig = _rig_file(tmp_path, data)
    n_vox = math.prod(math.floor(s / 0.001 + 1e-9) for s in data["volume"])
    for cmd in (["launch", "--markers", "5", "--frames", "1", "--out", str(tmp_path / "out")],
                ["simulate", "--markers", "5", "--frames", "1"]):
        line = _one_error_line(_camsel(*cmd, "--rig", str(rig), cwd=tmp_path), "voxel")
        need, _ = _estimate(line.replace("per camnode process, ", ""))
        assert need >= n_vox * 3  # at least the partition itself: one bool per camera and voxel
        assert not (tmp_path / "out").exists()


def test_rig_voxel_larger_than_volume_refused(tmp_path: Path, rig_dict: dict):
    rig = _rig_file(tmp_path, {**rig_dict, "voxel": 7.0})
    line = _one_error_line(_camsel("launch", "--markers", "5", "--rig", str(rig), "--out",
                                   str(tmp_path / "out"), cwd=tmp_path), "voxel")
    assert "larger than the volume" in line
    assert not (tmp_path / "out").exists()


def test_camera_far_outside_the_volume_warned(tmp_path: Path, rig_dict: dict):
    data = json.loads(json.dumps(rig_dict))
    data["cameras"][1]["T_wc"] = [105.0, 2.5, 2.5]  # 100 m beyond the x = 5 m wall
    rig = _rig_file(tmp_path, data)
    r = _camsel("simulate", "--rig", str(rig), "--markers", "5", "--frames", "1", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    lines = r.stderr.splitlines()
    # Far outside (from the rig load), and so blind (from the space partition): one line each.
    assert len(lines) == 2 and all(ln.startswith("warning:") for ln in lines), r.stderr
    assert "100 m outside" in lines[0] and "camera 1" in lines[0]
    assert "1 of" in lines[1] and "see no voxel" in lines[1] and "camera 1" in lines[1]
    # An ordinary rig: no warning.
    r = _camsel("simulate", "--rig", str(_rig_file(tmp_path, rig_dict, "ok.json")), "--markers",
                "5", "--frames", "1", cwd=tmp_path)
    assert r.returncode == 0 and r.stderr == ""


def test_too_many_processes_suggests_per_process(tmp_path: Path):
    n = 479
    line = _one_error_line(_camsel("launch", "--cameras", str(n), "--markers", "5", "--out",
                                   str(tmp_path / "out"), cwd=tmp_path), "--per-process")
    k = int(re.search(r"--per-process (\d+)", line)[1])
    # The suggestion fits the router's sessions (camnodes + coordinator + sim), one less does not.
    assert math.ceil(n / k) + 2 <= MAX_SESSIONS < math.ceil(n / (k - 1)) + 2
    assert not (tmp_path / "out").exists()


@pytest.fixture(scope="module")
def node_rig(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("rig") / "rig.json"
    save_rig(generate_rig(3, rig_rng(0)), path)
    return path


# (node and its own arguments, a bad field of its run spec, the words the line names it by).
NODE_BAD = [
    (["camnode.node", "--id", "0"], {"table_wait_ms": -5}, "table_wait_ms"),
    (["camnode.node", "--id", "0"], {"table_wait_ms": float("nan")}, "table_wait_ms"),
    (["camnode.node", "--id", "0"], {"startup_timeout_s": 0}, "startup_timeout_s"),
    (["camnode.node", "--id", "0"], {"params": {"sigma": "wide"}}, "sigma"),
    (["coordinator.node"], {"deadline_ms": float("nan")}, "deadline_ms"),
    (["coordinator.node"], {"deadline_ms": 0}, "deadline_ms"),
    (["coordinator.node"], {"params": {"rebuild_every": 0.5}}, "rebuild_every"),
    (["sim.node"], {"rate": float("inf")}, "rate"),
    (["sim.node"], {"tree_timeout_s": -1}, "tree_timeout_s"),
    (["sim.node"], {"params": {"dropout": 2}}, "--dropout"),
    (["sim.node"], {"params": {"markers": 1_000_000_000}}, "markers"),
]


@pytest.mark.parametrize(("argv", "change", "option"), NODE_BAD,
                         ids=[f"{a[0]} {c}" for a, c, _ in NODE_BAD])
def test_node_cli_refuses_bad_value(tmp_path: Path, node_rig: Path, argv: list[str], change: dict,
                                    option: str):
    from _procs import write_spec
    spec = write_spec(tmp_path / "run.json", node_rig, params={"markers": 5})
    data = json.loads(spec.read_text())
    data.update({k: ({**data[k], **v} if isinstance(v, dict) else v) for k, v in change.items()})
    spec.write_text(json.dumps(data))
    # Port 9 (discard) on loopback: nothing listens; the check must come before any connect.
    r = subprocess.run([sys.executable, "-m", *argv, "--spec", str(spec), "--connect",
                        "tcp/127.0.0.1:9"], capture_output=True, text=True, timeout=30,
                       stdin=subprocess.DEVNULL, cwd=tmp_path)
    line = _one_error_line(r, option)
    assert "cannot reach" not in line


@pytest.mark.parametrize("value", ["", "(rx: 1)", "(tx: (worker_threads: two))"])
def test_a_zenoh_runtime_zenoh_cannot_read_is_one_line(tmp_path: Path, node_rig: Path,
                                                       value: str) -> None:
    """A ZENOH_RUNTIME that zenoh cannot parse (it would panic, with a Rust backtrace, in every
    process at its first session): launch and a node started by hand say so in one line, exit 2,
    before anything starts."""
    from _procs import write_spec
    env = {"ZENOH_RUNTIME": value, "RUST_BACKTRACE": "1"}
    r = _camsel("launch", *SMALL, "--out", str(tmp_path / "o"), cwd=tmp_path, env=env)
    line = _one_error_line(r, f"ZENOH_RUNTIME={value!r}: zenoh cannot start with it (")
    assert "panicked" not in r.stderr and not (tmp_path / "o").exists(), line
    spec = write_spec(tmp_path / "run.json", node_rig, params={"markers": 5})
    r = subprocess.run([sys.executable, "-m", "camnode.node", "--id", "0", "--spec", str(spec),
                        "--connect", "tcp/127.0.0.1:9"], capture_output=True, text=True,
                       timeout=60, stdin=subprocess.DEVNULL, cwd=tmp_path,
                       env={**os.environ, **env})
    _one_error_line(r, f"ZENOH_RUNTIME={value!r}")


def test_a_zenoh_runtime_zenoh_reads_is_not_refused(tmp_path: Path) -> None:
    """The check refuses only what zenoh cannot read: with a readable ZENOH_RUNTIME (a user's
    wins over the nodes' own default) the take runs."""
    out = tmp_path / "o"
    r = _camsel("launch", *SMALL, "--out", str(out), cwd=tmp_path,
                env={"ZENOH_RUNTIME": "(rx: (worker_threads: 3))"})
    assert r.returncode == 0 and "panicked" not in r.stderr, r.stderr[-2000:]
    assert json.loads((out / "results.json").read_text())["status"] == "complete"


@pytest.mark.parametrize("flag", ["--rig", "--rate", "--cost", "--run", "--startup-timeout"])
def test_node_cli_has_no_run_flags(tmp_path: Path, flag: str):
    """A run's settings come from its spec only: a node refuses the old flags with one line."""
    r = subprocess.run([sys.executable, "-m", "camnode.node", "--id", "0", "--spec", "run.json",
                        "--connect", "tcp/127.0.0.1:9", flag, "1"], capture_output=True, text=True,
                       timeout=30, stdin=subprocess.DEVNULL, cwd=tmp_path)
    assert "unknown flag " + flag in _one_error_line(r, flag)


def test_prepare_out_moves_previous_outputs(tmp_path: Path):
    out = tmp_path / "o"
    assert prepare_out(out) is None and out.is_dir() and list(out.iterdir()) == []
    (out / "results.json").write_text("old\n")
    (out / "logs").mkdir()
    (out / "logs" / "sim.log").write_text("old log\n")
    (out / "notes.txt").write_text("the user's\n")
    prev = prepare_out(out)
    assert prev == out / "previous"
    assert (prev / "results.json").read_text() == "old\n"
    assert (prev / "logs" / "sim.log").read_text() == "old log\n"
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt", "previous"]
    (out / "results.json").write_text("newer\n")
    prepare_out(out)  # only the run just before is kept
    assert (out / "previous" / "results.json").read_text() == "newer\n"
    assert not (out / "previous" / "logs").exists()
    assert set(RUN_OUTPUTS) >= {"results.json", "levels.csv", "latency.csv", "logs", "pids.json"}
    with pytest.raises(InputError, match="--out"):
        prepare_out(out / "notes.txt" / "x")


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(") ", 1)[1][0] != "Z"
    except (FileNotFoundError, ProcessLookupError):
        return False


def test_reused_out_never_shows_an_old_result(tmp_path: Path):
    """A tiny take writes results; a refused run on the same --out leaves them as they are (they
    are still the latest), a router not reachable at --router included: it is checked before
    anything is written or moved."""
    out = tmp_path / "out"
    r = _camsel("launch", *SMALL, "--out", str(out), "--json", cwd=tmp_path, timeout=240)
    assert r.returncode == 0, r.stderr[-2000:]
    first = (out / "results.json").read_bytes()
    assert json.loads(first)["params"]["frames"] == 3
    pids = json.loads((out / "pids.json").read_text())
    assert pids and not any(_alive(p) for p in pids.values())
    before = sorted(p.relative_to(out) for p in out.rglob("*"))

    _one_error_line(_camsel("launch", *SMALL, "--out", str(out), "--rate", "inf", cwd=tmp_path),
                    "--rate")
    assert sorted(p.relative_to(out) for p in out.rglob("*")) == before
    assert (out / "results.json").read_bytes() == first

    port = free_port()  # nothing listens there
    r = _camsel("launch", *SMALL, "--out", str(out), "--router", f"tcp/127.0.0.1:{port}",
                "--insecure", cwd=tmp_path)
    line = _one_error_line(r, f"127.0.0.1:{port}")
    assert "cannot reach" in line
    assert sorted(p.relative_to(out) for p in out.rglob("*")) == before
    assert (out / "results.json").read_bytes() == first


def test_count_options_take_integral_floats(tmp_path: Path):
    """--frames 1e0 is 1 frame; --frames 1.5 is an argparse error (exit 2), not a traceback."""
    r = _camsel("simulate", "--cameras", "3", "--markers", "5", "--frames", "1e0", "--json",
                cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["params"]["frames"] == 1
    r = _camsel("simulate", "--cameras", "3", "--frames", "1.5", cwd=tmp_path)
    assert r.returncode == 2 and "--frames" in r.stderr and "Traceback" not in r.stderr


def test_memory_refusal_names_a_per_process_that_fits(monkeypatch: pytest.MonkeyPatch):
    """A grid that 40 camnode processes cannot each hold fits in fewer: the refusal names the
    smallest --per-process K whose estimate fits, and its estimate is at least the 40 copies of
    the partition itself (one bool per camera and voxel in every process)."""
    from camsel_cli.commands import _checks
    from sim.limits import launch_needs
    from sim.simulate import RunParams

    n, n_vox, p = 40, 200**3, RunParams(cameras=40, markers=300)
    one_each = sum(launch_needs(p, n, n_vox, [1] * n, 1000).values())
    assert one_each >= n * n * n_vox
    avail = int(one_each / 3)
    monkeypatch.setattr(_checks, "available_memory", lambda: avail)
    with pytest.raises(InputError, match=r"needs ~.* GiB.*GiB available") as err:
        _checks._check_launch_memory(p, n, n_vox, list(range(n)), 1, 1000)
    k = int(re.search(r"--per-process (\d+)", str(err.value))[1])

    def total(kk: int) -> float:
        sizes = [min(kk, n - i) for i in range(0, n, kk)]
        return sum(launch_needs(p, n, n_vox, sizes, 1000).values())

    assert total(k) <= avail < total(k - 1)
    assert _checks._check_launch_memory(p, n, n_vox, list(range(n)), k, 1000) == total(k)


def test_a_take_whose_c3d_files_would_not_fit_is_refused_before_it_starts(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """--reconstruct writes truth.c3d and markers.c3d whole at the end: a long take whose files
    would not fit is refused up front (not after an hour of take), the C3D files named as the
    largest part, with what to change; without --reconstruct the same take fits."""
    from camsel_cli.commands import _checks
    from sim.limits import c3d_bytes, launch_needs
    from sim.simulate import RunParams

    p, n = RunParams(cameras=4, markers=300, frames=200_000), 4
    without = sum(launch_needs(p, n, 1000, [4], 1000).values())
    assert c3d_bytes(p) > 10 * without  # the files dominate such a take
    avail = int(2 * without)
    monkeypatch.setattr(_checks, "available_memory", lambda: avail)
    assert _checks._check_launch_memory(p, n, 1000, list(range(n)), 4, 1000) == without
    with pytest.raises(InputError, match=r"needs ~.* GiB of memory \(C3D files ~.* GiB.*fewer --frames"):
        _checks._check_launch_memory(p, n, 1000, list(range(n)), 4, 1000, c3d=True)


def test_the_c3d_estimate_covers_writing_the_files(tmp_path: Path) -> None:
    """:data:`sim.limits.C3D_BYTES` per frame × marker is at least what keeping a run's frames
    and writing its larger file takes, measured in a fresh process (its peak RSS growth)."""
    from sim.limits import C3D_BYTES
    code = """
import resource, sys, tempfile
from pathlib import Path
import numpy as np
from sim.c3d import RunC3D, marker_labels
F, M = 4000, 300
rss = lambda: resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
base = rss()
c = RunC3D(F, M, marker_labels(M))
truth = np.random.default_rng(0).uniform(-1, 1, (M, 3))
fp = {"points": truth[:250], "residual_mm": np.ones(250), "assigned": np.r_[np.arange(248), -1, -2]}
for t in range(F):
    c.add(truth, fp)
c.write(Path(sys.argv[1]), 100.0)
print((rss() - base) / F / M)
"""
    r = subprocess.run([sys.executable, "-c", code, str(tmp_path)], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    assert 56 <= float(r.stdout) <= C3D_BYTES, r.stdout  # ≥ the float32 frames + one float64 copy


@pytest.mark.parametrize("per_process,processes,want", [(4, 2, "mesh"), (2, 4, "mesh"),
                                                        (1, 8, "forward"), (8, 1, "mesh")])
def test_exchange_auto_is_mesh_for_few_camnode_processes(tmp_path, per_process: int,
                                                         processes: int, want: str) -> None:
    """launch's default --exchange auto is resolved once the processes are known: mesh up to
    topology.MESH_MAX_PROCESSES camnode processes (here 1, 2 and 4 of 8 cameras), forward for
    more (8); the run spec, which every process reads, holds the resolved one. A given
    exchange is kept whatever the processes."""
    from camsel_cli.cli import build_parser
    from camsel_cli.commands._checks import check_launch

    args = build_parser("launch").parse_args(
        ["launch", "--cameras", "8", "--markers", "20", "--per-process", str(per_process),
         "--out", str(tmp_path / "take")])
    plan = check_launch(args)
    assert len(plan.groups) == processes
    assert args.exchange == plan.spec.exchange == want
    given = build_parser("launch").parse_args(
        ["launch", "--cameras", "8", "--markers", "20", "--per-process", str(per_process),
         "--exchange", "forward", "--out", str(tmp_path / "take2")])
    assert check_launch(given).spec.exchange == "forward"
