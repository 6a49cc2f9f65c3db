"""The blobs a camnode process sends on with its rows, for the coordinator's reconstruction
(SPEC §9b, §10; docs/protocol.md §4 ``rows``).

With the run spec's ``reconstruct`` on, the cameras' blob centroids ride on the ``rows`` message
the process sends each frame anyway (no message more per camera per frame), exactly as their
``input`` carried them (same order, same float64 values: the coordinator's rays are then the
offline run's bit for bit); with ``identity`` also each blob's im_overlap marker id. Off, nothing
rides: the rows are as they always were.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from camnode.im_overlap import OverlapTable, hosted_overlaps

#: What rides on a rows message: (offsets (K+1,), centroids (B, 2) px, labels (B,) or None).
Riding = tuple[list[int], np.ndarray, np.ndarray | None]


def blob_labels(tables: list[OverlapTable], offsets: list[int]) -> np.ndarray:
    """(B,) int64 im_overlap's marker id of each blob (−1: given to no marker), the hosted
    cameras' blobs concatenated as ``offsets`` (K+1,) says."""
    labels = np.full(int(offsets[-1]), -1, dtype=np.int64)
    for start, t in zip(offsets, tables, strict=False):  # one assignment per camera
        labels[start + np.asarray(t.blob, dtype=np.int64)] = t.ids
    return labels


def overlaps_riding(rig: Any, cams: list[int], predictions: np.ndarray, sigma: float,
                    centroids: np.ndarray, offsets: list[int], assign: str, reconstruct: str
                    ) -> tuple[list[OverlapTable], Riding | None]:
    """:func:`camnode.im_overlap.hosted_overlaps` of the hosted cameras ``cams``, and what rides
    on their rows: None when ``reconstruct`` is ``off``; else the frame's ``offsets`` and
    ``centroids`` (B, 2) px as received, and for ``identity`` their :func:`blob_labels`."""
    res = hosted_overlaps(rig, cams, predictions, sigma, centroids, offsets, assign=assign)
    if reconstruct == "off":
        return res, None
    labels = blob_labels(res, offsets) if reconstruct == "identity" else None
    return res, (offsets, centroids, labels)
