"""camsel.files.write_atomic: a reader polling the file sees an old or a whole new version."""

from __future__ import annotations

import os
import stat
import threading
from pathlib import Path

import pytest

from camsel.files import write_atomic


def test_a_reader_never_sees_part_of_a_file(tmp_path: Path) -> None:
    path = tmp_path / "router.json"
    versions = ["a" * 4_000_000 + "\n", "b" * 3_000_000 + "\n"]
    write_atomic(path, versions[0])
    done = threading.Event()

    def writer() -> None:
        for i in range(40):
            write_atomic(path, versions[i % 2])
        done.set()

    t = threading.Thread(target=writer)
    t.start()
    while not done.is_set():
        text = path.read_text()
        assert text in versions, f"a read of {len(text)} characters"
    t.join()
    assert path.read_text() == versions[1]
    assert [p.name for p in tmp_path.iterdir()] == ["router.json"]  # nothing left beside it


def test_mode_and_a_failed_write_keep_the_old_file(tmp_path: Path) -> None:
    path = tmp_path / "secret.txt"
    write_atomic(path, "old\n", 0o600)
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o600
    with pytest.raises(TypeError):
        write_atomic(path, b"not text")  # type: ignore[arg-type]
    assert path.read_text() == "old\n"
    assert [p.name for p in tmp_path.iterdir()] == ["secret.txt"]
