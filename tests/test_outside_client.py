"""docs/protocol.md §10's minimal outside client, as the page prints it, against a real take.

An outside client is written from the page alone: the code block is taken from the page and run
as it is, with nothing of camsel importable beside it. Against a secured take (launch's default)
it prints one tree and one rows message given the operator's credentials file that router.json
names; without it the router refuses its session.
"""

from __future__ import annotations

import ast
import json
import re
import subprocess
import sys
from pathlib import Path

import pytest
from _procs import Procs, wait_until

from camsel.runspec import DEFAULT_TREE_TIMEOUT_S

REPO = Path(__file__).resolve().parent.parent
DOC = REPO / "docs" / "protocol.md"
CAMERAS, RATE = 4, 30.0


def documented_client() -> str:
    """The Python block of the page's "Minimal outside client" section."""
    page = DOC.read_text()
    section = page.split("## 10. Minimal outside client", 1)
    assert len(section) == 2, "docs/protocol.md has no section 10, the minimal outside client"
    return section[1].split("```python\n", 1)[1].split("```", 1)[0]


def test_the_documented_client_imports_nothing_of_camsel() -> None:
    tree = ast.parse(documented_client())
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
        # Long enough to outlast the client on a loaded machine; stopped below.
        launch = procs.start([sys.executable, "-m", "camsel_cli.cli", "launch", "--cameras",
                              str(CAMERAS), "--markers", "50", "--frames", "100000", "--rate",
                              f"{RATE:g}", "--no-progress", "--out", str(out)],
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
    finally:
        assert procs.stop_all() == []
