"""The one validator of a SPEC §8 association tree (SPEC §10; docs/protocol.md §5, "tree").

Receivers of ``tree`` messages use it through :func:`camsel.schema.validate`, the coordinator's
``validate_tree`` (JSON trees) directly. Failures are :class:`camsel.codec.WireError`: ``field``
for a type or a structure, ``range`` for a value out of bounds or a camera or index not used
exactly once.
"""

from __future__ import annotations

import math
from itertools import chain
from typing import Any

from camsel.codec import WireError
from camsel.config import COSTS, FIRST_LEVELS
from camsel.fields import Choice, Int

__all__ = ["check_tree"]

_INT_TYPE = frozenset((int,))
_N_CAMERAS = Int("n_cameras", lo=1)
_FIRST_LEVEL = Choice("first_level", allowed=FIRST_LEVELS)
_COST = Choice("cost", allowed=COSTS)


def check_tree(tree: Any, n_cameras: int | None = None) -> int:
    """Check a SPEC §8 association tree; return its n_cameras, else WireError (one line).

    Rules: ``n_cameras`` an int ≥ 1 (equal to ``n_cameras`` if given), ``first_level`` and
    ``cost`` known names, ``levels`` a non-empty list of non-empty lists; every group a map of
    exactly ``children``, ``cameras``, ``score``; 1 or 2 children, ints; ``score`` an int or
    float, finite, ≥ 0, and 0 for a lone child; level 0: children are camera ids, each once, and
    ``cameras == children``; level ℓ > 0: children index level ℓ−1, each once, and ``cameras``
    are the children's cameras in order; every level ℓ > 0 has fewer groups than ℓ−1; only the
    last level has one group. Extra top-level keys are allowed.
    """
    if type(tree) is not dict:
        raise WireError(f"field 'tree' is {type(tree).__name__}, expected map", "field")
    nc = _N_CAMERAS.check(tree, {})
    if n_cameras is not None and nc != n_cameras:
        raise WireError(f"tree has n_cameras {nc}, expected {n_cameras}", "range")
    _FIRST_LEVEL.check(tree, {})
    _COST.check(tree, {})
    levels = tree.get("levels")
    if type(levels) is not list or not levels:
        raise WireError("tree 'levels' is not a non-empty list", "field")
    last = len(levels) - 1
    prev: list[list[int]] | None = None  # cameras of each group of the level below
    for li, level in enumerate(levels):
        if type(level) is not list or not level:
            raise WireError(f"tree level {li} is not a non-empty list", "field")
        if len(level) == 1 and li != last:
            raise WireError(f"tree level {li} has one group but is not the last level", "field")
        width = nc if prev is None else len(prev)
        if prev is not None and len(level) >= width:
            raise WireError(f"tree level {li} merges nothing ({len(level)} groups above {width})",
                            "field")
        prev = _check_level(level, li, width, prev)
    if len(levels[-1]) != 1:
        raise WireError(f"tree's last level has {len(levels[-1])} groups, expected 1", "field")
    return nc


def _check_level(level: list[Any], li: int, width: int, prev: list[list[int]] | None
                 ) -> list[list[int]]:
    """Check level ``li`` over ``width`` cameras or groups below (``prev``: their cameras, None
    at level 0); return each group's cameras.

    One pass per group with only constant-time checks and one list comparison; the per-element
    type and "each exactly once" checks run after it over the whole level, in C (set/map/min/max).
    Indexing the level below with a child that is out of range, or comparing with a non-int
    element, raises inside the pass and is reported here.
    """
    chs: list[list[int]] = []
    cams_of: list[list[int]] = []
    inf = math.inf
    try:
        for gi, g in enumerate(level):
            if type(g) is not dict or len(g) != 3:  # 3 entries, all 3 keys found: exactly
                raise WireError(f"tree level {li} group {gi}: not a map of children, cameras, "
                                "score", "field")
            ch, cams, score = g["children"], g["cameras"], g["score"]
            if type(ch) is not list or type(cams) is not list or not 1 <= len(ch) <= 2:
                raise WireError(f"tree level {li} group {gi}: not a group of 1 or 2 children",
                                "field")
            ts = type(score)
            if (ts is not float and ts is not int) or not 0 <= score < inf:
                raise WireError(f"tree level {li} group {gi}: score {str(score)[:24]} is not "
                                "a finite number >= 0", "range")
            if len(ch) == 1:
                if score != 0:
                    raise WireError(f"tree level {li} group {gi}: a lone child must score 0",
                                    "range")
                a = ch[0]
                if type(a) is not int:
                    raise WireError(f"tree level {li} group {gi}: a child is not an int", "field")
                expect = ch if prev is None else prev[a]
            else:
                a, b = ch
                if type(a) is not int or type(b) is not int:
                    raise WireError(f"tree level {li} group {gi}: a child is not an int", "field")
                expect = ch if prev is None else prev[a] + prev[b]
            if cams != expect:
                raise WireError(f"tree level {li} group {gi}: cameras do not match its children",
                                "field")
            chs.append(ch)
            cams_of.append(cams)
    except WireError:
        raise
    except KeyError:
        raise WireError(f"tree level {li}: a group is not a map of children, cameras, score",
                        "field") from None
    except IndexError:
        raise WireError(f"tree level {li}: a child outside level {li - 1}", "range") from None
    except (TypeError, ValueError):
        raise WireError(f"tree level {li}: a group holds something other than ints",
                        "field") from None
    flat = list(chain.from_iterable(chs))
    # ints (checked above) of which `width` are distinct within 0..width-1: a permutation
    if len(flat) != width or len(set(flat)) != width or min(flat) != 0 or max(flat) != width - 1:
        what = "camera ids" if prev is None else f"indices into level {li - 1}"
        raise WireError(f"tree level {li}: children are not the {what} 0..{width - 1}, each "
                        "once", "range")
    if not set(map(type, chain.from_iterable(cams_of))) <= _INT_TYPE:
        raise WireError(f"tree level {li}: cameras are not ints", "field")
    return cams_of

