"""Debian's chromium and chromedriver for the browser tests: installed once if missing (as root,
with apt), under a machine-wide file lock, so that the test workers and `make test`'s early
background install (``python3 tests/browsers.py``) install them once; whoever comes second
waits for the lock and finds them installed.

`make test` starts this script before it sets up the virtual environment, so that the download
and unpack (about a minute on a fresh machine) overlap the pip install and the first tests
instead of holding up the browser tests."""

from __future__ import annotations

import contextlib
import fcntl
import os
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path

CHROMIUM, CHROMEDRIVER = "/usr/bin/chromium", "/usr/bin/chromedriver"
LOCK = Path(tempfile.gettempdir()) / "camsel-chromium-install.lock"
RUN_LOCK = Path(tempfile.gettempdir()) / "camsel-chromium-run.lock"


@contextlib.contextmanager
def turn() -> Iterator[None]:
    """The machine's one browser turn: a machine-wide file lock held while a page loads and
    renders, so that parallel test workers do not render WebGL pages side by side on a 2-core
    machine until a page-load timeout."""
    with open(RUN_LOCK, "a") as held:
        fcntl.flock(held, fcntl.LOCK_EX)  # released when the file closes, whatever happens
        yield


def ensure() -> str | None:
    """Install chromium and chromium-driver unless both are there; None when they are, else
    why they cannot be (not root, no apt, apt failed or timed out)."""
    with open(LOCK, "a") as held:
        fcntl.flock(held, fcntl.LOCK_EX)  # released when the file closes, whatever happens
        if shutil.which(CHROMIUM) and shutil.which(CHROMEDRIVER):
            return None
        if os.geteuid() != 0 or shutil.which("apt-get") is None:
            return "chromium/chromium-driver missing and cannot be installed (not root or no apt)"
        env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
        for cmd in (["apt-get", "update"],
                    ["apt-get", "install", "-y", "chromium", "chromium-driver"]):
            try:
                r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=900)
            except subprocess.TimeoutExpired:
                return f"{' '.join(cmd)} timed out"
            if r.returncode != 0:
                return f"{' '.join(cmd)} failed: {r.stderr.strip()[-300:]}"
    return None


if __name__ == "__main__":
    why = ensure()
    if why is not None:
        print(f"tests/browsers.py: {why} (the browser tests will say so)", file=sys.stderr)
    sys.exit(0)
