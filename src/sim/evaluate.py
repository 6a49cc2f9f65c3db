"""Scoring an association tree against the ground truth, level by level (SPEC §9).

The simulator knows which camera truly has a blob of which marker (``observed``, O_j = row j).
A marker is *reconstructed at level ℓ* when some group of level ℓ holds at least ``rays``
cameras observing it and it was not reconstructed at a lower level. The work the tree implies is
counted in ray-pair comparisons: merging groups A and B at level ℓ compares every still-unmatched
ray of A with every still-unmatched ray of B.

Conventions fixed here (SPEC §9 leaves them open):

- ``rate`` = new_ℓ / unmatched after ℓ−1 (unmatched before level 0 is the number of markers
  present in the frame: M, less the markers a recorded take lacks in that frame). When that denominator
  is 0 (every marker already reconstructed) the rate is defined as 0.0: the level added nothing.
- ``cumulative_share`` = reconstructed up to ℓ / reconstructable. When nothing is reconstructable
  (no marker seen by ≥ r cameras) the share is defined as 1.0: all there was to do is done, so the
  share of a complete tree always ends at 1.0.
- A group's *unmatched rays* at level ℓ = Σ over its cameras of the number of markers the camera
  observes that were not reconstructed below ℓ. At level 0 the children are single cameras.
- ``unmatched`` counts every present marker not yet reconstructed, including those no r cameras
  see; a marker absent from the frame (a gap of a recorded take) counts nowhere.
"""

from __future__ import annotations

from typing import Any

import numpy as np


def membership(groups: list[dict[str, Any]], n_cameras: int) -> np.ndarray:
    """(G, N) float64 0/1 matrix: row g marks the cameras of group g.

    float64 so that ``membership @ observed`` uses BLAS; the products are counts ≤ N, exact in
    float64, so the result is the same integer whatever the summation order.
    """
    sizes = np.fromiter((len(g["cameras"]) for g in groups), dtype=np.int64, count=len(groups))
    cams = np.fromiter((c for g in groups for c in g["cameras"]), dtype=np.int64,
                       count=int(sizes.sum()))
    out = np.zeros((len(groups), n_cameras))
    out[np.repeat(np.arange(len(groups)), sizes), cams] = 1.0
    return out


def _merge_children(groups: list[dict[str, Any]]) -> tuple[np.ndarray, np.ndarray]:
    """Child indices (A, B) of the groups that merge two children, in group order."""
    pairs = [g["children"] for g in groups if len(g["children"]) == 2]
    arr = np.array(pairs, dtype=np.int64).reshape(-1, 2)
    return arr[:, 0], arr[:, 1]


def all_pairs_ray_comparisons(observed: np.ndarray) -> int:
    """Σ_{j<k} |O_j|·|O_k|: the ray pairs compared when every camera is matched with every other."""
    s = np.asarray(observed, dtype=bool).sum(axis=1).astype(np.int64)
    return int((int(s.sum()) ** 2 - int((s * s).sum())) // 2)


def present_markers(truth: np.ndarray) -> int:
    """Markers present in a frame: rows of ``truth`` (M, 3) without NaN (a recorded take's gaps
    are NaN rows)."""
    return int(np.count_nonzero(~np.isnan(np.asarray(truth, float)).any(axis=1)))


def evaluate_tree(tree: dict[str, Any], observed: np.ndarray, rays: int,
                  n_present: int | None = None) -> dict[str, Any]:
    """Per-level reconstruction and work of ``tree`` against ground truth ``observed`` (SPEC §9).

    Parameters
    ----------
    tree : the SPEC §8 tree object (``n_cameras``, ``levels``: lists of groups with ``children``
        and ``cameras``).
    observed : (N, M) bool, ``observed[j, m]`` = camera j truly has a blob of marker m.
    rays : r, the number of observing cameras a group needs to reconstruct a marker (2 or 3).
    n_present : markers present in the frame (default M); the absent ones must observe nowhere.

    Returns
    -------
    ``{"reconstructable": int, "levels": [{"level", "groups", "merges", "new", "rate",
    "unmatched", "cumulative_share", "ray_comparisons"}, ...], "all_pairs_ray_comparisons": int,
    "group_comparisons": N−1, "all_pairs_group_comparisons": N(N−1)/2}``; counts are ints, rate
    and share floats (conventions in the module docstring).
    """
    obs = np.asarray(observed, dtype=bool)
    if obs.ndim != 2:
        raise ValueError(f"observed must be (N, M), got shape {obs.shape}")
    n, m = obs.shape
    if int(tree["n_cameras"]) != n:
        raise ValueError(f"tree has {tree['n_cameras']} cameras, observed has {n}")
    if rays < 1:
        raise ValueError(f"rays must be >= 1, got {rays}")

    obs_f = obs.astype(np.float64)
    reconstructable = int((obs.sum(axis=0) >= rays).sum())
    done = np.zeros(m, dtype=bool)           # reconstructed at a lower level
    prev_member: np.ndarray | None = None    # membership of level ℓ−1 (None: children are cameras)
    unmatched = m if n_present is None else int(n_present)
    if not 0 <= unmatched <= m or obs.any(axis=0).sum() > unmatched:
        raise ValueError(f"n_present {n_present} is not the markers present among {m}")
    present = unmatched
    levels = []
    for ell, groups in enumerate(tree["levels"]):
        member = membership(groups, n)
        # Unmatched rays per camera before this level, then per child group.
        cam_rays = (obs & ~done).sum(axis=1).astype(np.int64)
        child_rays = cam_rays if prev_member is None else \
            np.rint(prev_member @ cam_rays.astype(np.float64)).astype(np.int64)
        a, b = _merge_children(groups)
        ray_comp = int((child_rays[a] * child_rays[b]).sum())

        counts = member @ obs_f                                  # (G, M) observing cameras
        hit = (counts >= rays - 0.5).any(axis=0) & ~done         # counts are exact integers
        new = int(hit.sum())
        rate = new / unmatched if unmatched > 0 else 0.0
        done |= hit
        unmatched -= new
        cum = present - unmatched
        share = cum / reconstructable if reconstructable > 0 else 1.0
        levels.append({"level": ell, "groups": len(groups), "merges": int(a.size), "new": new,
                       "rate": float(rate), "unmatched": unmatched,
                       "cumulative_share": float(share), "ray_comparisons": ray_comp})
        prev_member = member
    return {"reconstructable": reconstructable, "levels": levels,
            "all_pairs_ray_comparisons": all_pairs_ray_comparisons(obs),
            "group_comparisons": n - 1, "all_pairs_group_comparisons": n * (n - 1) // 2}
