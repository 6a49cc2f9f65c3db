"""What a camnode process keeps and computes of one frame (SPEC §6, §10, §11): its :class:`Slot`,
the tables of an ``input`` for every hosted camera, and the row of stamps it reports.

Pure state and functions; :class:`camnode.node.CamNode` is the I/O shell that calls them.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from camnode.blobs import Riding, blob_labels, overlaps_riding
from camnode.im_overlap import hosted_overlaps
from camsel.geometry import Rig

# Per-frame stamps a camnode reports for each camera (SPEC §11), then the CPU time (ns) of its
# handlers' thread for the frame, and the slowest neighbour table's time on the wire.
CAM_STAGES = ("frame_rx", "overlap_done", "table_pub", "tables_in", "row_pub", "tree_rx",
              "input_cpu_ns", "row_cpu_ns", "table_wire_ns")

Table = tuple[np.ndarray, np.ndarray]  # im_overlap's marker ids (int64) and probabilities


@dataclass
class Slot:
    """What this process has of one frame."""

    due: int
    budget: int
    tables: dict[int, Table] = field(default_factory=dict)
    waiting: set[int] = field(default_factory=set)  # needed, alive cameras whose table is not in
    own_done: bool = False
    rows_sent: bool = False
    bundle_in: bool = False
    wait_until: int = 0
    frame_pub: int = 0
    rec: dict[str, int] = field(default_factory=dict)
    overlap_done: dict[int, int] = field(default_factory=dict)
    blobs: Riding | None = None  # what rides on the rows with --reconstruct (camnode.blobs)


def input_tables(rig: Rig, ids: list[int], msg: dict[str, Any], sigma: float, assign: str,
                 reconstruct: str, floor: bool
                 ) -> tuple[list[Table], list[int], list[int], Riding | None]:
    """The hosted cameras' im_overlap tables of one validated ``input`` message (every camera in
    one pass, :func:`camnode.blobs.overlaps_riding`), their counts of certainly and probably
    occluded markers, and what rides on the rows. ``floor`` (the bus floor): tables of the size
    the real ones have, nothing computed."""
    pred, offsets = msg["predictions"], msg["offsets"]
    if floor:
        sizes = (min(offsets[i + 1] - offsets[i], len(pred)) for i in range(len(ids)))
        zeros = [0] * len(ids)
        return [(np.arange(n, dtype=np.int64), np.ones(n)) for n in sizes], zeros, zeros, None
    res, blobs = overlaps_riding(rig, ids, pred, sigma, msg["centroids"], offsets, assign,
                                 reconstruct)
    return ([(r.ids, r.p) for r in res], [r.certainly_occluded.size for r in res],
            [r.probably_occluded.size for r in res], blobs)


def blobs_riding(rig: Rig, ids: list[int], msg: dict[str, Any], sigma: float, assign: str,
                 reconstruct: str) -> Riding:
    """What rides on the rows of a frame whose tree is not made from rows (a static cost, a
    frame between two builds): the hosted cameras' blobs of a validated ``input`` as received,
    and for ``identity`` their im_overlap labels (:func:`camnode.blobs.blob_labels`; im_overlap
    runs only then). No table, no row."""
    offsets, centroids = msg["offsets"], msg["centroids"]
    if reconstruct != "identity":
        return offsets, centroids, None
    res = hosted_overlaps(rig, ids, msg["predictions"], sigma, centroids, offsets, assign=assign)
    return offsets, centroids, blob_labels(res, offsets)


def stamp_row(slot: Slot, ids: list[int], tree_rx: int) -> list[int]:
    """The frame's row of the process's stamp ring: :data:`CAM_STAGES` (``overlap_done``, per
    camera, left 0), then each hosted camera's ``overlap_done``."""
    rec = slot.rec
    return [rec.get("frame_rx", 0), 0, rec.get("table_pub", 0), rec.get("tables_in", 0),
            rec.get("row_pub", 0), tree_rx, rec.get("input_cpu_ns", 0), rec.get("row_cpu_ns", 0),
            rec.get("table_wire_ns", 0), *(slot.overlap_done.get(j, 0) for j in ids)]
