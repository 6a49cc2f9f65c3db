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

from collections.abc import Sequence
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


# ---------------------------------------------------------------- identification (SPEC §5–§6)
#
# How well im_overlap names the blobs, against the truth of the images (a camera never sees it).
# For camera j in one frame, with T_j its im_overlap table and P_j the markers predicted in its
# view (T_j's identified ∪ certainly ∪ probably occluded ids):
# - identified_j = the (marker, blob) pairs of T_j;
# - correct_j = those whose blob's truth is that marker;
# - relevant_j = camera j's blobs whose truth is a marker of P_j (spurious blobs, truth −1, and
#   blobs of markers not predicted in view can never be identified correctly; a dropped-out or
#   merged-away marker has no blob and counts nowhere).
# precision = correct / identified (1.0 when nothing is identified: nothing claimed is wrong);
# recall = correct / relevant (1.0 when nothing is relevant). correct ≤ relevant always.

_ID_FIELDS = ("identified", "correct", "relevant")


def identification_counts(tables: Sequence[Any], images: Any) -> np.ndarray:
    """(N, 3) int64 per camera: identified, correct, relevant (definitions above) of one frame.

    ``tables[j]``: camera j's :class:`camnode.im_overlap.OverlapTable` (``ids``, ``blob``,
    ``certainly_occluded``, ``probably_occluded``); ``images``: the frame's
    :class:`sim.render.Images` (blob order as the cameras received it).
    """
    n = images.n_cameras
    if len(tables) != n:
        raise ValueError(f"{len(tables)} tables for {n} cameras")
    out = np.zeros((n, 3), dtype=np.int64)
    for j, t in enumerate(tables):
        truth = images.truth_of(j)
        ids = np.asarray(t.ids, dtype=np.int64)
        blob = np.asarray(t.blob, dtype=np.int64)
        predicted = np.concatenate([ids, np.asarray(t.certainly_occluded, dtype=np.int64),
                                    np.asarray(t.probably_occluded, dtype=np.int64)])
        out[j] = (ids.size, int(np.count_nonzero(truth[blob] == ids)),
                  int(np.count_nonzero(np.isin(truth, predicted))))
    return out


def _ratios(c: np.ndarray) -> tuple[float, float]:
    """(precision, recall) of summed counts (identified, correct, relevant)."""
    ident, corr, rel = (int(x) for x in c)
    return (corr / ident if ident else 1.0), (corr / rel if rel else 1.0)


def identification_summary(sums: np.ndarray, frames: int) -> dict[str, Any]:
    """The identification object of ``frames`` frames from their summed (N, 3) counts.

    ``{"precision", "recall", "identified", "correct", "relevant", "per_camera": [{"camera",
    "precision", "recall", "identified", "correct", "relevant"}, ...]}``: counts are per-frame
    means (float; ints for one frame), precision and recall the ratios of the sums over frames
    (= ratios of the means; pooled over cameras for the overall figures). Integer sums make the
    result independent of the order frames were added in.
    """
    s = np.asarray(sums, dtype=np.int64).reshape(-1, 3)
    if frames < 1:
        raise ValueError(f"frames must be >= 1, got {frames}")

    def row(c: np.ndarray) -> dict[str, Any]:
        pr, rc = _ratios(c)
        counts = {k: (int(v) if frames == 1 else int(v) / frames) for k, v in zip(_ID_FIELDS, c,
                                                                                    strict=True)}
        return {"precision": pr, "recall": rc, **counts}

    return {**row(s.sum(axis=0)),
            "per_camera": [{"camera": j, **row(s[j])} for j in range(s.shape[0])]}


def identification(tables: Sequence[Any], images: Any) -> dict[str, Any]:
    """Identification precision and recall of one frame, overall and per camera (see
    :func:`identification_counts`, :func:`identification_summary`)."""
    return identification_summary(identification_counts(tables, images), 1)


class IdentificationMean:
    """Identification over many frames, accumulated one frame at a time (exact integer sums)."""

    def __init__(self) -> None:
        self.n = 0
        self._sums: np.ndarray | None = None

    def add_counts(self, counts: np.ndarray) -> None:
        """One frame's :func:`identification_counts`. Raises ValueError on a different N."""
        c = np.asarray(counts, dtype=np.int64)
        if self._sums is None:
            self._sums = np.zeros_like(c)
        elif c.shape != self._sums.shape:
            raise ValueError(f"counts of shape {c.shape}, expected {self._sums.shape}")
        self._sums += c
        self.n += 1

    def add(self, tables: Sequence[Any], images: Any) -> None:
        """One frame's im_overlap tables and images."""
        self.add_counts(identification_counts(tables, images))

    def mean(self) -> dict[str, Any]:
        """:func:`identification_summary` of the frames added."""
        if self._sums is None:
            raise ValueError("no frame to average")
        return identification_summary(self._sums, self.n)
