"""A tree built from rows that lack the table of a camera present in the same frame is partial
(coordinator.frames.FrameRows), and a camnode says which neighbours' tables its rows lack."""

import numpy as np

from coordinator.frames import FrameRows


def _slot(n: int) -> FrameRows:
    return FrameRows(rows=np.zeros((n, n)), reported=np.zeros(n, dtype=bool), due=0, budget=1,
                     deadline=1)


def test_rows_lacking_a_present_camera_make_the_tree_partial() -> None:
    slot = _slot(5)
    slot.reported[[0, 1, 2, 3]] = True  # camera 4 sent no rows: it is missing, not present
    slot.without = [([0, 1], [2]), ([3], [4])]  # 0 and 1 made theirs without camera 2's table
    slot.flag_lacking_present_tables()
    assert slot.partial_rows == [0, 1]  # 3 lacked only camera 4's, which is missing anyway


def test_already_partial_rows_are_not_listed_twice_and_none_lacking_changes_nothing() -> None:
    slot = _slot(3)
    slot.reported[:] = True
    slot.partial_rows = [1]
    slot.without = [([1], [0]), ([1], [2])]
    slot.flag_lacking_present_tables()
    assert slot.partial_rows == [1]
    clean = _slot(3)
    clean.reported[:] = True
    clean.flag_lacking_present_tables()
    assert clean.partial_rows == []
