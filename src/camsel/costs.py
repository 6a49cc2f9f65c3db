"""The cost functions' names and their formula (SPEC §7), in one place for every caller.

With I_jk the markers in both cameras' tables and θ_jk = arccos(u_zj · u_zk):

- ``quantity``: c(j, k) = |sin θ_jk| · Σ_{i ∈ I_jk} p(i, j) p(i, k)
- ``quality``:  c(j, k) = quantity(j, k) / |I_jk|   (0 when I_jk is empty)
- ``static``:   c(j, k) = |sin θ_jk| · |V_j ∩ V_k|   (once, from the voxel sets)

:func:`dynamic_cost` is the last step of the two per-frame costs, shared by the camnodes' rows
(:mod:`camnode.cost`) and the coordinator's memory of matches (:mod:`coordinator.memory`), so
both make the same float64 operations in the same order.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

QUANTITY, QUALITY, STATIC = "quantity", "quality", "static"
#: Every cost name, as ``--cost`` takes them.
COSTS = (QUANTITY, QUALITY, STATIC)
#: The costs computed per frame from the camnodes' tables.
DYNAMIC_COSTS = (QUANTITY, QUALITY)

__all__ = ["QUANTITY", "QUALITY", "STATIC", "COSTS", "DYNAMIC_COSTS", "is_static", "averaged",
           "check_dynamic", "dynamic_cost", "tree_from_rows"]


def is_static(cost: str) -> bool:
    """Whether ``cost`` is computed once at start-up (static) rather than per frame."""
    return cost == STATIC


def tree_from_rows(cost: str, rebuild_every: int, t: int) -> bool:
    """Whether frame ``t``'s tree is built from its rows (SPEC §10): a per-frame cost, on a
    build frame (t % rebuild_every == 0). Else it is the static tree or a reused one, and a
    reconstructing take's rows of frame t carry the cameras' blobs only."""
    return not is_static(cost) and t % rebuild_every == 0


def averaged(cost: str) -> bool:
    """Whether ``cost`` divides the common-marker sum by the number of common markers."""
    return cost == QUALITY


def check_dynamic(cost: str) -> None:
    """ValueError unless ``cost`` is one of :data:`DYNAMIC_COSTS`."""
    if cost not in DYNAMIC_COSTS:
        raise ValueError(f"cost must be one of {DYNAMIC_COSTS}, got {cost!r}")


def dynamic_cost(cost: str, sines: np.ndarray, total: np.ndarray,
                 count: Callable[[], np.ndarray]) -> np.ndarray:
    """c(j, k) of a per-frame cost from |sin θ_jk| ``sines``, Σ p(i, j) p(i, k) ``total`` and
    |I_jk| (``count()``, called for ``quality`` only), all of one shape: ``sines · total``, then
    for ``quality`` divided by the count (0 where it is 0). ValueError for another cost."""
    check_dynamic(cost)
    qty = sines * total
    if not averaged(cost):
        return qty
    n = count()
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(n > 0, qty / n, 0.0)
