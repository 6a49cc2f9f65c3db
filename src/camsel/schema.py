"""The message schema of the wire (SPEC §10; docs/protocol.md §3–§5), declared once per kind.

:data:`SCHEMAS` maps each message kind to its :class:`camsel.fields.Kind`: the envelope bounds
(frame id, payload id, timed or not), the body's fields with their types, shapes and limits, in
the order a receiver checks them, the rules across fields, and the largest payload. From it come
:func:`validate` (what every receiver applies), :func:`max_payload`, and the field tables of
docs/protocol.md (:func:`doc_tables`; ``python -m camsel.schema docs/protocol.md`` rewrites them,
and a test fails when the page and this module disagree).

A new message kind is one entry here, one row of :data:`camsel.topology.ROUTES` and its handler:
:func:`camsel.messages.make` builds it from this entry, :func:`camsel.topology.route_key` names its
key from that row, and the validator, the payload limit and the doc's tables follow.
"""

from __future__ import annotations

import functools
import math
import operator
import re
import sys
from typing import Any

import numpy as np

from camsel.clock import STAGES
from camsel.codec import MAX_PAYLOAD, WireError
from camsel.config import COSTS, FIRST_LEVELS
from camsel.fields import (
    INT64_MAX,
    Array,
    Choice,
    Ctx,
    Custom,
    Doc,
    Flag,
    Group,
    IdSet,
    IdStr,
    Int,
    IntList,
    Kind,
    Map,
    Number,
    Offsets,
    Records,
    Rule,
    StrList,
    int_in,
    is_int,
)
from camsel.topology import ALL_HOSTS, KEY_CHUNK, ROLES
from camsel.treecheck import check_tree

__all__ = [
    "SCHEMA_VERSION", "SCHEMAS", "KINDS", "TIMED_KINDS", "PACES", "COMMANDS", "MAX_CAMERAS",
    "MAX_MARKERS", "MAX_BLOBS", "MAX_VOXELS", "MAX_POINTS", "RECONSTRUCT_MODES", "SCENE_ABSENT",
    "SCENE_FEW_RAYS", "SCENE_LEVEL_KEYS",
    "SCENE_RIG_KEYS", "TIMING", "ENVELOPE", "validate", "max_payload", "doc_tables", "sync_doc",
]

SCHEMA_VERSION = 2
PACES = ("realtime", "lockstep")
COMMANDS = ("start", "stop")
#: The largest rig and world the per-kind payload limits (:func:`max_payload`) are sized for:
#: cameras, markers, blobs per camera (every marker and as many spurious ones), voxels per camera.
MAX_CAMERAS = 500
MAX_MARKERS = 10_000
MAX_BLOBS = 2 * MAX_MARKERS
MAX_VOXELS = 2**24
#: Points of one frame's reconstruction: every marker and as many ghosts.
MAX_POINTS = 2 * MAX_MARKERS
#: How a reconstruction matches rays (coordinator.reconstruct.MODES; the kernel cannot import it).
RECONSTRUCT_MODES = ("geometry", "identity")
_HEAD = 4096  # envelope, stamps, names and scalars of any kind, with room to spare
_INT = 9  # the largest msgpack int
#: Status of a marker in a scene message that is not a level: absent from the frame (a gap of
#: a recorded take), or seen by fewer than ``rays`` cameras (never reconstructed).
SCENE_ABSENT, SCENE_FEW_RAYS = -2, -1
SCENE_LEVEL_KEYS = ("level", "new", "rate", "unmatched", "cumulative_share")
SCENE_RIG_KEYS = ("rig_T", "rig_R", "rig_K", "rig_size", "volume", "origin")
_STAGE_SET = frozenset(STAGES)


def _lists(n: int) -> int:
    """Bytes of the id lists of a message for n cameras: cams, offsets, n_certain, n_probable,
    table_pub / needs."""
    return 5 * _INT * (n + 1)


def _levels(n: int) -> int:
    """Tree levels of n cameras at most: ⌈log₂ n⌉ + 1."""
    return math.ceil(math.log2(n)) + 1


# --------------------------------------------------------------------------------------------
# Rules across fields (each docstring is the rule)
# --------------------------------------------------------------------------------------------

def _table_entries(msg: dict[str, Any], ctx: Ctx) -> None:
    """``ids`` strictly ascending within each camera's segment; every id in 0..M−1; every p in
    (0, 1] (which NaN fails)."""
    ids, p, o = msg["ids"], msg["p"], msg["offsets"]
    if ids.size > 1:
        up = ids[1:] > ids[:-1]
        if ctx["K"] > 1:
            starts = [x - 1 for x in o[1:-1] if 0 < x < ids.size]
            up[starts] = True  # a new camera's segment may start lower
        if not up.all():
            raise WireError("table ids are not strictly ascending per camera", "field")
    # The offsets cover every id, so the array's extremes are the segments' extremes.
    lo, hi = (int(ids.min()), int(ids.max())) if ids.size else (0, 0)
    n_markers = ctx["M"]
    if lo < 0 or (n_markers is not None and ids.size and hi >= n_markers):
        raise WireError(f"table marker id outside 0..{'M' if n_markers is None else n_markers}"
                        "-1", "range")
    if p.size and not ((p > 0) & (p <= 1)).all():  # NaN fails both comparisons
        raise WireError("table p outside (0, 1] or not finite", "range")


def _table_counts(msg: dict[str, Any], ctx: Ctx) -> None:
    """Per camera: its entries + n_certain + n_probable ≤ M."""
    o, n_markers = msg["offsets"], ctx["M"]
    # Per camera: its table's entries + certainly + probably occluded markers (in C).
    if n_markers is not None and ctx["K"] and max(map(
            operator.add, map(operator.sub, o[1:], o),
            map(operator.add, msg["n_certain"], msg["n_probable"]))) > n_markers:
        raise WireError(f"a table accounts for more than {n_markers} markers", "range")


def _row_values(msg: dict[str, Any], ctx: Ctx) -> None:
    """More than ``cams[-1]`` columns; every cost ≥ 0; ``rows[i, cams[i]] == 0``."""
    rows, cams = msg["rows"], msg["cams"]
    if rows.shape[1] <= cams[-1]:
        raise WireError(f"rows of {rows.shape[1]} entries for camera {cams[-1]}", "shape")
    if rows.size and rows.min() < 0:
        raise WireError("rows have negative costs", "range")
    if (rows[np.arange(len(cams)), cams] != 0).any():
        raise WireError("a row's diagonal entry is not zero", "range")


def _blob_labels(msg: dict[str, Any], ctx: Ctx) -> None:
    """Every label in −1..M−1."""
    lab = msg.get("blob_labels")
    if lab is None or not lab.size:
        return
    hi = ctx["M"]
    if lab.min() < -1 or (hi is not None and lab.max() >= hi):
        raise WireError(f"field 'blob_labels' outside -1..{'M' if hi is None else hi}-1", "range")


def _point_values(msg: dict[str, Any], ctx: Ctx) -> None:
    """Every ``n_rays`` in 2..``n_cameras``; every ``residual_mm`` ≥ 0."""
    n_rays, nc = msg["n_rays"], ctx["n_cameras"]
    if n_rays.size and (n_rays.min() < 2 or n_rays.max() > nc):
        raise WireError(f"field 'n_rays' outside 2..{nc}", "range")
    if msg["residual_mm"].size and msg["residual_mm"].min() < 0:
        raise WireError("field 'residual_mm' is negative", "range")


def _voxel_padding(msg: dict[str, Any], ctx: Ctx) -> None:
    """The padding bits of the last byte are zero."""
    nv, bits = msg["n_voxels"], msg["voxels"]
    if nv % 8 and bits[-1] & ((1 << (8 - nv % 8)) - 1):
        raise WireError("voxels padding bits are not zero", "field")


def _scene_truth(msg: dict[str, Any], ctx: Ctx) -> None:
    """m ≤ M; each row of ``truth`` finite or all NaN (an absent marker)."""
    m, n_markers = ctx["m"], ctx["M"]
    if n_markers is not None and m > n_markers:
        raise WireError(f"scene has {m} markers, expected at most {n_markers}", "range")
    truth = msg["truth"]
    nan = np.isnan(truth)
    absent = nan.all(axis=1)
    if (nan.any(axis=1) != absent).any() or np.isinf(truth).any():
        raise WireError("field 'truth' has inf or a partly NaN row", "nonfinite")
    ctx["absent"] = absent


def _scene_status(msg: dict[str, Any], ctx: Ctx) -> None:
    """``seen_by`` in 0..N; ``status`` in −2..L−1: exactly −2 on the NaN rows of ``truth``,
    exactly −1 where a present marker has ``seen_by`` < ``rays``, and ``levels[ℓ].new`` markers
    at each level ℓ."""
    seen, status, levels, nc = msg["seen_by"], msg["status"], msg["levels"], ctx["N"]
    if ctx["m"] and (seen.min() < 0 or seen.max() > nc):
        raise WireError(f"field 'seen_by' outside 0..{nc}", "range")
    if ctx["m"] and (status.min() < SCENE_ABSENT or status.max() >= len(levels)):
        raise WireError(f"field 'status' outside {SCENE_ABSENT}..{len(levels) - 1}", "range")
    # The statuses are the levels' counts: absent exactly where truth is NaN, too few rays exactly
    # where fewer than `rays` cameras see a present marker, and each level's `new` markers.
    absent = ctx["absent"]
    few = ~absent & (seen < msg["rays"])
    if ((status == SCENE_ABSENT) != absent).any() or ((status == SCENE_FEW_RAYS) != few).any() \
            or (seen[absent] != 0).any():
        raise WireError("field 'status' does not match 'truth' and 'seen_by'", "field")
    got = np.bincount(status[status >= 0], minlength=len(levels))
    if got.tolist() != [e["new"] for e in levels]:
        raise WireError("field 'status' does not match the levels' 'new' counts", "field")


def _rig_sizes(msg: dict[str, Any], ctx: Ctx) -> None:
    """Every image size ≥ 1 px."""
    if msg["rig_size"].min() < 1:
        raise WireError("field 'rig_size' has an image size below 1 px", "range")


def _rig_volume(msg: dict[str, Any], ctx: Ctx) -> None:
    """Every edge of the volume > 0."""
    if (msg["volume"] <= 0).any():
        raise WireError("field 'volume' is not > 0", "range")


# --------------------------------------------------------------------------------------------
# The kinds
# --------------------------------------------------------------------------------------------

#: Checked first in every timed kind (before its body).
TIMING = (
    Int("due_ns", "when frame t was due, ns on the stamp clock (§6)", lo=0),
    Int("budget_ns", "the frame's latency budget, ns after `due_ns` (§6)", lo=1),
)
#: The envelope's fields the validator checks in code of its own (:func:`_check_envelope`).
ENVELOPE = (
    Doc("v", f"`{SCHEMA_VERSION}`", kind="int"),
    Doc("kind", "{kinds}", kind="str"),
    Doc("run", "the run id; must equal the receiver's", kind="str"),
    Doc("frame", "frame id t ≥ 0 for per-frame messages; **−1** for start-up and out-of-frame "
        "messages (`host`, `voxels`, static `rows`, `control`, `stats`)", kind="int"),
    Doc("cam", "the host id for `input`, `tables`, `rows`, `host`; the destination host id for "
        "`bundle` (−1 for the shared `bundle/all`); the camera id for `voxels`; for `stats` the "
        "camera id of a camnode report, else −1; −1 for `frame`, `tree`, `points`, `control`, `scene`. For "
        "keyed kinds it equals the id in the key", kind="int"),
    Doc("stamps", "stage stamps in ns (§7), each an int 0..2⁶³−1 of a known stage; may be empty",
        kind="map str → int"),
)



def _host_cams(whose: str) -> IntList:
    """Field ``cams`` of a per-host kind: the cameras of the process named by the key."""
    return IntList("cams", f"{whose}, ascending; `cams[0]` is its host id", hi="N-1", bind="K",
                   first="cam", increasing=True)


_PACE = Choice("pace", "`realtime`: frames due on the clock; `lockstep`: each frame after the "
               "previous tree", allowed=PACES)


def _table_body(what: str) -> tuple[Any, ...]:
    """The fields of a tables or bundle message after its ``cams`` (``what``: whose cameras)."""
    same = "as in tables" if what == "bundle" else ""
    return (
        Array("ids", same or "identified marker ids, ascending within each camera", dtype="<i8",
              shape=("n",)),
        Array("p", same or "identification probability of each id, in (0, 1]", dtype="<f8",
              shape=("n",), finite=False),
        Offsets("offsets", same or "camera `cams[i]`'s entries are `ids/p[offsets[i]:offsets[i+1]]`",
                length="K+1", hi="n"),
        Rule(_table_entries),
        IntList("n_certain", same or "per camera: predicted-in-view markers with no blob in their "
                "circle", length="K"),
        IntList("n_probable", same or "per camera: predicted-in-view markers whose blobs were "
                "taken by others", length="K"),
        Rule(_table_counts),
    )


def _kind(name: str, body: tuple[Any, ...], *, timed: bool = False, **bounds: Any) -> Kind:
    return Kind(name, body, timed=timed, head=TIMING if timed else (), **bounds)


_SCENE_FIELDS = (
    Int("n_cameras", "N", lo=1, hi="N", hi_default=MAX_CAMERAS, eq="N",
        eq_msg="scene has n_cameras {x}, expected {want}", bind="N"),
    Int("rays", "r of the take", lo=1, hi=3),
    Array("truth", "marker positions of the frame, m; a NaN row for a marker absent from it (a gap "
          "of a recorded take); m ≤ M", dtype="<f8", shape=("m", 3), finite=False),
    Rule(_scene_truth),
    Array("seen_by", "how many cameras truly see each marker (0 for an absent one)", dtype="<i4",
          shape=("m",)),
    Array("status", "ℓ ≥ 0: reconstructed first at tree level ℓ (SPEC §9); −1: seen by fewer "
          "than `rays` cameras; −2: absent. Exactly −2 on the NaN rows, exactly −1 where "
          "`seen_by` < `rays`, and level ℓ holds `levels[ℓ].new` markers", dtype="<i4",
          shape=("m",)),
    Records("levels", "the frame's evaluation (sim.evaluate), one map per tree level",
            keys=SCENE_LEVEL_KEYS, fields=(
                Int("level", "its index", eq="#", eq_msg="scene level {want} is numbered {x}"),
                Int("new", "markers first reconstructed at this level", hi="m"),
                Int("unmatched", "markers left unmatched after it", hi="m"),
                Number("rate", "`new` / unmatched before it", hi=1.0,
                       hi_msg="scene rate or cumulative_share above 1"),
                Number("cumulative_share", "share of the reconstructable markers done by it",
                       hi=1.0, hi_msg="scene rate or cumulative_share above 1"))),
    Int("reconstructable", "markers seen by ≥ `rays` cameras", hi="m"),
    Rule(_scene_status),
    Group((
        Array("rig_T", "only on `scene/rig`: every camera's centre, m", shape=("N", 3)),
        Array("rig_R", "only on `scene/rig`: every camera's rotation camera → world (SPEC §3)",
              shape=("N", 3, 3)),
        Array("rig_K", "only on `scene/rig`: every camera's intrinsics, px", shape=("N", 3, 3)),
        Array("rig_size", "only on `scene/rig`: image width, height in px, ≥ 1", dtype="<i8",
              shape=("N", 2)),
        Rule(_rig_sizes),
        Array("volume", "only on `scene/rig`: the capture volume's size, m, > 0", shape=(3,)),
        Rule(_rig_volume),
        Array("origin", "only on `scene/rig`: the capture volume's corner, m", shape=(3,)),
    ), together=SCENE_RIG_KEYS, need_msg=f"a scene's rig needs all of {', '.join(SCENE_RIG_KEYS)}"),
)

_REPORT = Group((
    Choice("role", "the reporting process's role", allowed=ROLES),
    IdStr("ident", "the `<id>` of its key (`\"3\"`, `\"0\"`)", what="report field"),
    Number("rss_mb", "peak resident memory, MiB"),
    Number("cpu_ready_s", "`cpu_s` when the process became ready", optional=True),
    Doc("rss_ready_mb", "current resident memory (VmRSS), MiB, when the process became ready "
        "(not checked)", kind="number ≥ 0, optional"),
    Doc("rss_end_mb", "VmRSS, MiB, when it built this report (not checked)",
        kind="number ≥ 0, optional"),
    Doc("rss_trace", "VmRSS (MiB) at frame 0 and every 250 frames after (spacing doubles past "
        "128 points), `[frame, MiB]` (not checked)", kind="list of [int, number], optional"),
    Doc("history", "the most frames of stamps the node keeps (`--history`; not checked)",
        kind="int ≥ 1, optional"),
    Doc("take_frames", "the sim's report only: frames in the take (not checked)",
        kind="int ≥ 1, optional"),
    StrList("stages", "column names of `table`", bind="S", what="report field"),
    Array("frames", "ascending frame ids this node has a record of: its last `history` frames "
          "at most", dtype="<i8", shape=("F",)),
    Array("table", "per frame, each column's value (stamps in ns, 0 = not reached; `*_ns` "
          "columns are durations)", dtype="<i8", shape=("F", "S")),
), when="role", label="report (a stats message with `role`)")

#: Every message kind, in the order of :data:`KINDS`.
SCHEMAS: dict[str, Kind] = {k.name: k for k in (
    _kind("frame", (
        Int("n_markers", "M", lo=1, hi="M", eq="M", eq_msg="frame has {x} markers, expected {want}"),
        _PACE,
    ), timed=True, size=lambda n: 0, size_doc="H", doc="sim → coordinator: frame t is out"),
    _kind("input", (
        _host_cams("the cameras of the destination process"),
        Array("predictions", "x̂_m(t\\|t−1) in metres, world frame; row m is marker m",
              shape=("M", 3)),
        Array("centroids", "blob centroids (u, v) in pixels, each camera's in the shuffled order "
              "sent; B may be 0", shape=("B", 2)),
        Offsets("offsets", "camera `cams[i]`'s blobs are `centroids[offsets[i]:offsets[i+1]]`",
                length="K+1", hi="B"),
        _PACE,
    ), timed=True, cam_lo=0, cam_hi="N-1",
        size=lambda n: 24 * MAX_MARKERS + 16 * n * MAX_BLOBS + _lists(n),
        size_doc="H + 24·M + 16·N·MAX_BLOBS + L", doc="sim → one camnode process"),
    _kind("tables", (_host_cams("the sender's cameras"), *_table_body("tables")), timed=True,
          cam_lo=0, cam_hi="N-1", size=lambda n: 16 * n * MAX_MARKERS + _lists(n), size_doc="H + 16·N·M + L",
          doc="camnode process → neighbours (mesh) or the relay (forward)"),
    _kind("bundle", (
        IntList("cams", "the *other* processes' cameras whose tables follow, ascending; may be "
                "empty", hi="N-1", bind="K", increasing=True),
        IntList("table_pub", "per camera, the `table_pub` stamp of the tables message it came in",
                length="K"),
        *_table_body("bundle"),
    ), timed=True, cam_lo=ALL_HOSTS, cam_hi="N-1",
        size=lambda n: 16 * n * MAX_MARKERS + _lists(n), size_doc="H + 16·N·M + L",
        doc="relay → camnode process"),
    _kind("rows", (
        _host_cams("the sender's cameras"),
        Array("rows", "row i is the cost row c(cams[i], ·), ≥ 0, zero at its own camera and for "
              "non-neighbours", shape=("K", "N")),
        Rule(_row_values),
        Choice("cost", "the cost function (SPEC §7)", allowed=COSTS),
        Flag("partial", "default false: the rows were computed without some awaited neighbour's "
             "table (its table wait ran out)", optional=True),
        IdSet("without", "default `[]`: the neighbours of `cams` whose tables the rows were "
              "computed without (not awaited: down or restarting; or their wait ran out); a tree "
              "is partial when one of them has rows in the same frame", within="N",
              increasing=True, optional=True),
        Group((
            Array("blobs", "only with `--reconstruct` (run spec `reconstruct`): the cameras' blob "
                  "centroids (u, v) px as their `input` carried them, in its order; B may be 0",
                  shape=("B", 2), optional=True),
            Offsets("blob_offsets", "with `blobs` (both or neither): camera `cams[i]`'s blobs "
                    "are `blobs[blob_offsets[i]:blob_offsets[i+1]]`", length="K+1", hi="B",
                    optional=True),
            Array("blob_labels", "only with `reconstruct` = `identity`: each blob's im_overlap "
                  "marker id, −1 unassigned, in −1..M−1", dtype="<i8", shape=("B",),
                  optional=True),
            Rule(_blob_labels),
        ), together=("blobs", "blob_offsets"),
            need_msg="a rows message's blobs need both blobs and blob_offsets"),
    ), timed=True, frame_lo=-1, cam_lo=0, cam_hi="N-1",
        size=lambda n: 8 * n * n + 24 * n * MAX_BLOBS + _lists(n),
        size_doc="H + 8·N² + 24·N·MAX_BLOBS + L", doc="camnode process → coordinator"),
    _kind("host", (
        _host_cams("the cameras the process hosts"),
        IntList("needs", "other processes' cameras whose tables its cameras need (their "
                "overlap-graph neighbours); only final once the process's `ready` tokens are up "
                "(before, it is `[]`)", hi="N-1", increasing=True, disjoint="cams",
                order_msg="field 'needs' is not ascending ids of other cameras"),
    ), frame_lo=-1, frame_fixed=-1, cam_lo=0, cam_hi="N-1", size=_lists, size_doc="H + L",
        doc="a camnode process's queryable"),
    _kind("voxels", (
        Int("n_voxels", "V", eq="V", eq_msg="n_voxels {x}, expected {want}", bind="V"),
        Array("voxels", "V_cam as packed bits, `np.packbits(mask, bitorder=\"big\")`: voxel 0 is "
              "the top bit of byte 0; padding bits 0", dtype="|u1", shape=("⌈V/8⌉",)),
        Rule(_voxel_padding),
    ), frame_lo=-1, frame_fixed=-1, cam_lo=0, cam_hi="N-1", size=lambda n: MAX_VOXELS // 8,
        size_doc="H + MAX_VOXELS / 8", doc="a camera's voxel set (start-up queryable)"),
    _kind("tree", (
        Custom("tree", "the SPEC §8 tree: `n_cameras` (= N if given), `first_level` ("
               + "/".join(f"`{x}`" for x in FIRST_LEVELS) + "), `cost` ("
               + "/".join(f"`{x}`" for x in COSTS) + "), `levels` (§5, `camsel.treecheck`); "
               "with `--memory` also `\"memory\": true` (higher levels scored by the markers not "
               "yet reconstructed, `coordinator.memory`)",
               checker=lambda tree, ctx: check_tree(tree, ctx["N"]), bind="n_cameras",
               kind="map"),
        IdSet("missing", "cameras whose rows did not arrive by the time the tree was built (their "
              "rows counted as zero); static: those that did not answer the start-up `rows/*` get",
              within="n_cameras", increasing=True),
        IdSet("absent", "default `[]`: the cameras of `missing` that were not ready for the whole "
              "frame (down, restarting, or their `ready` token went mid-frame)", subset="missing",
              optional=True),
        IdSet("partial_rows", "default `[]`: cameras whose rows came with `partial` set",
              within="n_cameras", optional=True),
        Int("disagreements", "pairs of reported cameras whose c(j,k) and c(k,j) differ in this "
            "frame (static: 0)"),
        Int("reused_from", "default: the frame itself; the earlier frame whose rows built this "
            "tree, sent again (`--rebuild-every`, §2)", hi="frame", optional=True),
    ), timed=True, size=lambda n: _levels(n) * n * (64 + _INT) + _lists(n),
        size_doc="H + (⌈log₂N⌉ + 1) · N · 73 + L", doc="coordinator → all"),
    _kind("control", (
        Choice("cmd", "`stop` is sent and acted on; `start` is valid and ignored", allowed=COMMANDS),
        Map("args", "free-form, str keys; the sim sends `{}`"),
    ), frame_lo=-1, size=lambda n: 60 * 1024, size_doc="H + 60 KiB (free-form `args`)",
        doc="start / stop, operator or sim → all"),
    _kind("stats", (
        Map("counters", "§9", counts=True),
        Number("cpu_s", "process CPU time (user + system), s"),
        _REPORT,
    ), frame_lo=-1, cam_hi="N-1", size=lambda n: MAX_PAYLOAD,
        size_doc="64 MiB (end-of-run reports)", doc="a node's report"),
    _kind("points", (
        Int("n_cameras", "N", lo=1, hi="N", hi_default=MAX_CAMERAS, eq="N",
            eq_msg="points of {x} cameras, expected {want}", bind="n_cameras"),
        Choice("mode", "how the rays were matched (SPEC §9b): `geometry`, or `identity` "
               "(im_overlap's labels propose, geometry confirms)", allowed=RECONSTRUCT_MODES),
        Array("points", "the frame's reconstructed 3D points after the tree's last level, world "
              "frame, metres (the rig's units, SPEC §2); P may be 0", shape=("P", 3)),
        Array("n_rays", "rays (cameras) each point was triangulated from, 2..N", dtype="<i8",
              shape=("P",)),
        Array("residual_mm", "RMS distance of each point to its rays, mm, ≥ 0 (a C3D point's "
              "residual)", shape=("P",)),
        Rule(_point_values),
        Int("ray_tests", "ray-pair and ray-point tests the matching made"),
        Number("reconstruct_ms", "the coordinator's time for back-projection, matching and "
               "triangulation, ms"),
        IdSet("missing", "cameras whose blobs did not arrive (their rows were missing from the "
              "tree): the points are made without them", within="n_cameras", increasing=True),
    ), size=lambda n: 40 * MAX_POINTS + _lists(n), size_doc="H + 40·MAX_POINTS + L",
        doc="coordinator → sim and any client: a frame's 3D points (`--reconstruct`)"),
    _kind("scene", _SCENE_FIELDS,
          size=lambda n: 32 * MAX_MARKERS + _levels(n) * 128 + n * 200 + 128,
          size_doc="H + 32·M + (⌈log₂N⌉ + 1) · 128 + 200·N + 128",
          doc="the sim's queryable of its latest scored frame"),
)}
KINDS = tuple(SCHEMAS)
#: Per-frame kinds that carry the frame's due time and latency budget.
TIMED_KINDS = tuple(k for k, s in SCHEMAS.items() if s.timed)


# --------------------------------------------------------------------------------------------
# Validation
# --------------------------------------------------------------------------------------------

def _limit(name: str, x: int | None) -> int | None:
    if x is not None and (not is_int(x) or x < 0):
        raise ValueError(f"limit {name} must be an int >= 0 or None, got {x!r}")
    return x


def validate(msg: Any, kind: str, n_cameras: int | None = None, n_markers: int | None = None,
             n_voxels: int | None = None, *, run: str | None = None,
             cam: int | None = None) -> dict[str, Any]:
    """Check a decoded message of ``kind``, return it unchanged; else WireError (one line).

    Checks the envelope (schema version, kind, run id — equal to ``run`` if given —, frame id,
    camera / host id — equal to ``cam`` if given, e.g. from :func:`camsel.topology.parse_id`, and
    in 0..n_cameras−1 —, stamps: known stage → int ns ≥ 0) and the kind's body as
    :data:`SCHEMAS` declares it: dtypes, shapes, ids in range (markers in 0..n_markers−1), finite
    numbers, value bounds. Limits left None are not checked. Unknown extra fields are allowed and
    ignored (additive changes need no new version). A ``kind`` that is not a message kind, or a
    bad limit, is a programming error: ValueError.
    """
    spec = SCHEMAS.get(kind) if isinstance(kind, str) else None
    if spec is None:
        raise ValueError(f"unknown message kind {kind!r}")
    if ((n_cameras is not None and (type(n_cameras) is not int or n_cameras < 0))
            or (n_markers is not None and (type(n_markers) is not int or n_markers < 0))
            or (n_voxels is not None and (type(n_voxels) is not int or n_voxels < 0))):
        for name, x in (("n_cameras", n_cameras), ("n_markers", n_markers), ("n_voxels", n_voxels)):
            _limit(name, x)  # the one that is not an int >= 0 (or None) raises
    if not isinstance(msg, dict):
        raise WireError(f"message is {type(msg).__name__}, not a map", "decode")
    try:
        ctx = _check_envelope(msg, spec, n_cameras, run, cam)
        ctx["M"], ctx["V"] = n_markers, n_voxels
        for check in spec.checks:
            check(msg, ctx)
        return msg
    except WireError:
        raise
    except Exception as exc:  # noqa: BLE001 — defence in depth: a payload must never crash a node
        raise WireError(f"unexpected {type(exc).__name__} while validating {kind}", "internal"
                        ) from None


def _check_envelope(msg: dict[str, Any], spec: Kind, n_cameras: int | None, run: str | None,
                    cam: int | None) -> Ctx:
    """Check the envelope of every kind; return the context of the body's checks: ``N``,
    ``frame`` and ``cam``."""
    v = msg.get("v")
    # Type checks before comparisons: a decoded field may be an array, whose == is elementwise.
    if (v.__class__ is not int and not is_int(v)) or v != SCHEMA_VERSION:
        raise WireError(f"schema version {str(v)[:16]!r}, expected {SCHEMA_VERSION}", "version")
    k = msg.get("kind")
    if not isinstance(k, str) or k != spec.name:
        raise WireError(f"kind {str(k)[:16]!r}, expected {spec.name!r}", "kind")
    r = msg.get("run")
    if not isinstance(r, str) or (r != run if run is not None else not KEY_CHUNK.fullmatch(r)):
        raise WireError(f"run {str(r)[:70]!r}, expected {run or 'a run id'!r}", "run")
    frame = int_in(msg, "frame", spec.frame_lo)
    if spec.frame_fixed is not None and frame != spec.frame_fixed:
        raise WireError(f"{spec.name} message has frame {frame}, expected {spec.frame_fixed}",
                        "range")
    hi = spec.cam_hi
    if hi.__class__ is not int:  # "N-1"
        hi = INT64_MAX if n_cameras is None else n_cameras - 1
    c = int_in(msg, "cam", spec.cam_lo, hi)
    if cam is not None and c != cam:
        raise WireError(f"payload id {c} does not match key id {cam}", "range")
    stamps = msg.get("stamps")
    if not isinstance(stamps, dict):
        raise WireError(f"field 'stamps' is {type(stamps).__name__}, expected map", "field")
    # Fast path first (a handful of stamps on every message); the loop only names the culprit.
    if not (_STAGE_SET.issuperset(stamps)
            and all(type(t) is int and 0 <= t <= INT64_MAX for t in stamps.values())):
        for st, t in stamps.items():
            if st not in _STAGE_SET:
                raise WireError(f"unknown stamp stage {str(st)[:24]!r}", "field")
            if not is_int(t) or not 0 <= t <= INT64_MAX:
                raise WireError(f"stamp {st!r} is not an int ns >= 0", "field")
    return {"N": n_cameras, "frame": frame, "cam": c}


def max_payload(kind: str, n_cameras: int | None = None) -> int:
    """The largest payload of ``kind`` a receiver takes (bytes; docs/protocol.md §3).

    The size of the largest legitimate message of that kind in a rig of ``n_cameras`` (default
    :data:`MAX_CAMERAS`) with :data:`MAX_MARKERS` markers, :data:`MAX_BLOBS` blobs per camera and
    :data:`MAX_VOXELS` voxels, assuming one process hosts every camera; at most
    :data:`camsel.codec.MAX_PAYLOAD`. Larger payloads are dropped unread as ``<kind>/oversize``.
    """
    if kind not in KINDS:
        raise ValueError(f"unknown message kind {kind!r}")
    return _max_payload(kind, MAX_CAMERAS if n_cameras is None
                        else max(1, min(int(n_cameras), MAX_CAMERAS)))


@functools.lru_cache(maxsize=256)  # asked for on every message received; a pure function
def _max_payload(kind: str, n: int) -> int:
    return min(MAX_PAYLOAD, _HEAD + SCHEMAS[kind].size(n))


# --------------------------------------------------------------------------------------------
# The field tables of docs/protocol.md
# --------------------------------------------------------------------------------------------

def _table(head: tuple[str, ...], rows: list[tuple[str, ...]]) -> str:
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def _envelope_table() -> str:
    kinds = ", ".join(f"`{k}`" for k in KINDS)
    rows = [(name, kind, doc.format(kinds=kinds)) for name, kind, _, doc in
            (r for f in ENVELOPE for r in f.rows())]
    timed = ", ".join(f"`{k}`" for k in TIMED_KINDS)
    rows += [(name, kind, f"only the timed kinds {timed}: {doc}") for name, kind, _, doc in
             (r for f in TIMING for r in f.rows())]
    return _table(("field", "type", "meaning"), rows)


def _bounds_table() -> str:
    rows = []
    for s in SCHEMAS.values():
        frame = str(s.frame_fixed) if s.frame_fixed is not None else f"≥ {s.frame_lo}"
        cam = s.cam_hi if isinstance(s.cam_hi, int) and s.cam_hi == s.cam_lo else \
            f"{s.cam_lo}..{s.cam_hi}"
        rows.append((s.name, frame.replace("-", "−"), str(cam).replace("-", "−"),
                     "yes" if s.timed else "", s.size_doc, s.doc))
    return _table(("kind", "`frame`", "`cam`", "timed", "largest payload", "what"), rows)


def _bodies_table() -> str:
    rows: list[tuple[str, ...]] = []
    for spec in SCHEMAS.values():
        last = None
        for label, row in spec.rows():
            rows.append((label if label != last else "", *row))
            last = label
    return _table(("kind", "field", "type", "shape", "meaning"), rows)


def doc_tables() -> dict[str, str]:
    """The generated tables of docs/protocol.md §4 by block name: ``envelope`` (the fields every
    message carries), ``kinds`` (each kind's frame and payload id bounds, timing, payload limit)
    and ``bodies`` (each kind's fields with type, limits, shape and meaning)."""
    return {"envelope": _envelope_table(), "kinds": _bounds_table(), "bodies": _bodies_table()}


def _block(name: str) -> re.Pattern[str]:
    return re.compile(rf"(<!-- schema:{name} [^>]*-->\n)(.*?)(\n<!-- /schema:{name} -->)", re.S)


def sync_doc(text: str) -> str:
    """``text`` (docs/protocol.md) with every generated block replaced by :func:`doc_tables`'
    table of that name: the lines between ``<!-- schema:NAME … -->`` and
    ``<!-- /schema:NAME -->``. ValueError if a block is missing."""
    for name, table in doc_tables().items():
        pattern = _block(name)
        if not pattern.search(text):
            raise ValueError(f"no <!-- schema:{name} --> block in the text")
        text = pattern.sub(lambda m, t=table: m[1] + t + m[3], text, count=1)
    return text


def _main(argv: list[str]) -> int:
    """``python -m camsel.schema DOC [--check]``: rewrite DOC's tables, or say if they differ."""
    if not argv or argv[0].startswith("-"):
        print("usage: python -m camsel.schema docs/protocol.md [--check]", file=sys.stderr)
        return 2
    with open(argv[0], encoding="utf-8") as f:
        text = f.read()
    new = sync_doc(text)
    if "--check" in argv[1:]:
        print(f"{argv[0]}: field tables {'up to date' if new == text else 'differ from the schema'}")
        return int(new != text)
    with open(argv[0], "w", encoding="utf-8") as f:
        f.write(new)
    return 0


if __name__ == "__main__":
    sys.exit(_main(sys.argv[1:]))
