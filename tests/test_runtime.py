"""The node runtime's own measurements."""

from __future__ import annotations

import subprocess
import sys

import pytest


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="VmHWM is Linux's")
def test_peak_rss_is_the_process_own_not_its_launcher() -> None:
    """ru_maxrss survives fork + exec on Linux: a node started by a large launcher must still
    report its own peak (a fresh interpreter is well under the 150 MiB held here)."""
    held = bytearray(150 * 1024 * 1024)
    held[::4096] = b"\x01" * len(held[::4096])  # touch every page: resident, not just reserved
    out = subprocess.run(
        [sys.executable, "-c",
         "import resource; from camsel.runtime import rss_mb; "
         "print(rss_mb(), resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)"],
        capture_output=True, text=True, timeout=60, check=True).stdout.split()
    own, inherited = float(out[0]), float(out[1])
    assert inherited > 150  # the launcher's peak, as the kernel reports it to the child
    assert own < 100, own
    del held
