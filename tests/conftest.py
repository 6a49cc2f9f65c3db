"""Fixtures shared by the tests."""

from __future__ import annotations

import pytest
from _procs import Procs


@pytest.fixture
def procs():
    """The processes a test starts (each its own process group); all stopped at the end, and
    the test fails if any group is still alive after that."""
    ps = Procs()
    try:
        yield ps
    finally:
        left = ps.stop_all()
        assert not left, f"process groups left running: {left}"
