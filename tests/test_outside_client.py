"""docs/protocol.md §10's minimal outside client, as the page prints it, against a real take.

An outside client is written from the page alone: the code block is taken from the page and run
as it is, with nothing of camsel importable beside it. Against a secured take (launch's default)
it prints one tree and one rows message given the operator's credentials file that router.json
names; without it the router refuses its session. The page's points client, against the same
take (run with --reconstruct), prints 5 frames' points, which are the take's markers.c3d.
"""

from __future__ import annotations

import ast
import json
import re
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from _procs import Procs, wait_until

from camsel.runspec import DEFAULT_TREE_TIMEOUT_S

REPO = Path(__file__).resolve().parent.parent
DOC = REPO / "docs" / "protocol.md"
CAMERAS, RATE = 4, 30.0


POINTS = "**The rig's output, the points.**"


def documented_client(after: str = "## 10. Minimal outside client") -> str:
    """The first Python block of the page after ``after``: the "Minimal outside client" section
    (its tree and rows client), or its points client (``after`` = POINTS)."""
    page = DOC.read_text()
    section = page.split(after, 1)
    assert len(section) == 2, f"docs/protocol.md has no {after!r}"
    return section[1].split("```python\n", 1)[1].split("```", 1)[0]


@pytest.mark.parametrize("after", ["## 10. Minimal outside client", POINTS])
def test_the_documented_clients_import_nothing_of_camsel(after: str) -> None:
    tree = ast.parse(documented_client(after))
    imported = {a.name.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.Import)
                for a in n.names}
    imported |= {n.module.split(".")[0] for n in ast.walk(tree)
                 if isinstance(n, ast.ImportFrom) and n.module}
    assert imported <= {"json", "pathlib", "struct", "sys", "threading", "msgpack", "zenoh"}, imported


@pytest.mark.integration
def test_the_documented_client_reads_a_secured_take(tmp_path: Path) -> None:
    client = tmp_path / "tree_client.py"
    client.write_text(documented_client())
    out = tmp_path / "take"
    procs = Procs()
    try:
        # Long enough to outlast the clients on a loaded machine; stopped below. It rebuilds
        # its points, for the points client.
        launch = procs.start([sys.executable, "-m", "camsel_cli.cli", "launch", "--cameras",
                              str(CAMERAS), "--markers", "50", "--frames", "100000", "--rate",
                              f"{RATE:g}", "--reconstruct", "geometry", "--no-progress",
                              "--out", str(out)],
                             log=tmp_path / "launch.txt", cwd=REPO)
        wait_until(lambda: (out / "router.json").is_file() or launch.poll() is not None, 120,
                   "the take's router.json")
        info = json.loads((out / "router.json").read_text())
        assert info["secured"], info
        # Run from its own folder with -I: camsel is not importable there, as for an outsider
        # (zenoh and msgpack, installed, are).
        argv = [sys.executable, "-I", str(client), info["endpoint"], info["run"]]
        r = subprocess.run([*argv, info["auth"]], capture_output=True, text=True, timeout=120,
                           cwd=tmp_path)
        assert r.returncode == 0, (r.stderr[-1500:], (tmp_path / "launch.txt").read_text()[-1500:])
        tree_line, rows_line = r.stdout.splitlines()
        run = re.escape(info["run"])
        m = re.fullmatch(rf"camsel/{run}/tree \[application/msgpack\] frame (\d+): \d+ levels, "
                         r"level 0 children .*, root cameras \[0, 1, 2, 3\], missing \[\], budget "
                         r"([0-9.]+) ms", tree_line)
        assert m, tree_line
        # Three periods; frame 0 goes alone first with the lock-step budget, the tree timeout.
        want_ms = DEFAULT_TREE_TIMEOUT_S * 1e3 if m[1] == "0" else 3 * 1000.0 / RATE
        assert float(m[2]) == pytest.approx(want_ms), tree_line
        m = re.fullmatch(rf"camsel/{run}/rows/(\d+) \[application/msgpack\] frame \d+: cams \[(\d+)\], "
                         rf"rows <f8 \[1, {CAMERAS}\], row of camera (\d+) = \[(.*)\]", rows_line)
        assert m, rows_line
        host, cam, row_cam = int(m[1]), int(m[2]), int(m[3])
        assert host == cam == row_cam, rows_line  # one camera per process: the key names it
        row = [float(x) for x in m[4].split(", ")]
        assert len(row) == CAMERAS and row[cam] == 0.0, row  # no cost of a camera to itself
        # The same client without the credentials: the secured router refuses its session.
        refused = subprocess.run(argv, capture_output=True, text=True, timeout=120, cwd=tmp_path)
        assert refused.returncode != 0 and "Unable to connect" in refused.stderr, refused
        got = _points_client(tmp_path, info)
        launch.send_signal(signal.SIGTERM)  # the take stops, cut short, and writes markers.c3d
        assert launch.wait(timeout=120) == 128 + signal.SIGTERM, \
            (tmp_path / "launch.txt").read_text()[-1500:]
        # Its summary says which frames the stop left unplayed.
        said = (tmp_path / "launch.txt").read_text()
        assert re.search(r"\d+ no tree \(\d+ of them not played: the take was stopped\)", said), said
    finally:
        assert procs.stop_all() == []
    # What the outside client got is what the rig recorded: each frame's points in markers.c3d
    # (read with ezc3d), as many and with the same mean.
    from sim.c3d import read_points
    xyz, _, _ = read_points(out / "markers.c3d")
    for t, n, mean in got:
        there = xyz[t][~np.isnan(xyz[t]).any(axis=1)]
        assert there.shape[0] == n, (t, n, there.shape)
        if n:
            assert np.abs(there.mean(axis=0) * 1e3 - mean).max() <= 0.051, (t, mean)


def _points_client(tmp_path: Path, info: dict) -> list[tuple[int, int, np.ndarray]]:
    """The page's points client against the take of router.json ``info``, from its own folder:
    (frame, points, their mean in mm) of each of the 5 frames it prints."""
    client = tmp_path / "points_client.py"
    client.write_text(documented_client(POINTS))
    r = subprocess.run([sys.executable, "-I", str(client), info["endpoint"], info["run"],
                        info["auth"]], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-1500:]
    got = []
    for line in r.stdout.splitlines():
        m = re.fullmatch(r"frame (\d+): (\d+) points \(geometry matching, cameras missing \[\]\), "
                         r"their mean at (\[.*\]|-) mm", line)
        assert m, line
        mean = np.array(json.loads(m[3])) if m[3] != "-" else None
        got.append((int(m[1]), int(m[2]), mean))
    frames = [t for t, _, _ in got]
    assert len(got) == 5 and frames == sorted(set(frames)), r.stdout  # 5 frames, in frame order
    assert sum(n for _, n, _ in got) > 0, r.stdout
    return got
