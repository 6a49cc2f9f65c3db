"""The wire (camsel.wire, schema v2) and the Zenoh configs (camsel.zconf), including one real-zenoh
round.

Expected values are written out by hand (or computed independently), never read back from the
message under test.
"""

from __future__ import annotations

import logging
import socket
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from camsel import wire, zconf
from camsel.errors import InputError
from camsel.wire import WireError

RUN = "t1"
N, M, V = 4, 6, 13  # cameras, markers, voxels of the test rig
LIMITS = {"n_cameras": N, "n_markers": M, "n_voxels": V, "run": RUN}
REPO = Path(__file__).resolve().parents[1]


def f8(*x) -> np.ndarray:
    return np.array(x, dtype="<f8")


def i8(*x) -> np.ndarray:
    return np.array(x, dtype="<i8")


# ------------------------------------------------------------------ valid messages of every kind

def tree4() -> dict:
    """N=4: {0,2} and lone {1}, {3} at level 0, then {0,2,1} + lone {3}, then everyone."""
    return {"n_cameras": 4, "first_level": "greedy", "cost": "quantity", "levels": [
        [{"children": [0, 2], "cameras": [0, 2], "score": 1.5},
         {"children": [1], "cameras": [1], "score": 0.0},
         {"children": [3], "cameras": [3], "score": 0}],
        [{"children": [0, 1], "cameras": [0, 2, 1], "score": 0.25},
         {"children": [2], "cameras": [3], "score": 0.0}],
        [{"children": [0, 1], "cameras": [0, 2, 1, 3], "score": 3.0}]]}


ROWS = f8([0.0, 0.0, 2.5, 1.0], [4.0, 0.5, 0.0, 0.0])  # cams 1 and 3: zero at [0,1] and [1,3]


def cases() -> dict[str, tuple[str, dict, dict]]:
    """name → (kind, message from its builder, hand-written fields it must decode to)."""
    preds = np.arange(18.0).reshape(6, 3)
    xy = f8([1.0, 2.0], [3.0, 4.0], [5.5, 6.5])
    return {
        "frame": ("frame", wire.make_frame(RUN, 4, 6, due_ns=10, budget_ns=20, pace="lockstep",
                                           stamps={"frame_pub": 7}),
                  {"frame": 4, "cam": -1, "n_markers": 6, "due_ns": 10, "budget_ns": 20,
                   "pace": "lockstep", "stamps": {"frame_pub": 7}}),
        # host 1 runs cameras 1 and 3: camera 1 has blobs 0..1, camera 3 blob 2
        "input": ("input", wire.make_input(RUN, 4, [1, 3], preds, [0, 2, 3], xy, 10, 20),
                  {"frame": 4, "cam": 1, "cams": [1, 3], "offsets": [0, 2, 3],
                   "predictions": np.arange(18.0).reshape(6, 3),
                   "centroids": f8([1.0, 2.0], [3.0, 4.0], [5.5, 6.5]), "pace": "realtime",
                   "due_ns": 10, "budget_ns": 20, "stamps": {}}),
        # camera 3's segment starts lower (2) than camera 1's ends (4): allowed
        "tables": ("tables", wire.make_tables(
            RUN, 4, [1, 3], [(np.array([0, 4]), np.array([1.0, 0.5])), (np.array([2]), [0.25])],
            [1, 0], [1, 2], 10, 20, stamps={"table_pub": 9}),
            {"frame": 4, "cam": 1, "cams": [1, 3], "offsets": [0, 2, 3], "ids": i8(0, 4, 2),
             "p": f8(1.0, 0.5, 0.25), "n_certain": [1, 0], "n_probable": [1, 2],
             "due_ns": 10, "budget_ns": 20, "stamps": {"table_pub": 9}}),
        # to host 1, tables of cameras 0, 2, 3 (the middle one empty): cams do not start at 1
        "bundle": ("bundle", wire.make_bundle(
            RUN, 4, 1, [0, 2, 3], [(i8(1, 5), f8(0.5, 1.0)), (i8(), f8()), (i8(0), f8(0.125))],
            [0, 2, 1], [1, 0, 0], [100, 200, 300], 10, 20),
            {"frame": 4, "cam": 1, "cams": [0, 2, 3], "offsets": [0, 2, 2, 3], "ids": i8(1, 5, 0),
             "p": f8(0.5, 1.0, 0.125), "n_certain": [0, 2, 1], "n_probable": [1, 0, 0],
             "table_pub": [100, 200, 300], "due_ns": 10, "budget_ns": 20}),
        "rows": ("rows", wire.make_rows(RUN, 4, [1, 3], ROWS, "quality", 10, 20),
                 {"frame": 4, "cam": 1, "cams": [1, 3], "rows": ROWS.copy(), "cost": "quality",
                  "due_ns": 10, "budget_ns": 20}),
        "static_rows": ("rows", wire.make_rows(RUN, -1, [2], f8([1.0, 2.0, 0.0, 3.0]), "static"),
                        {"frame": -1, "cam": 2, "cams": [2], "rows": f8([1.0, 2.0, 0.0, 3.0]),
                         "cost": "static", "due_ns": 0, "budget_ns": 1}),
        "host": ("host", wire.make_host(RUN, [1, 3], [0, 2]),
                 {"frame": -1, "cam": 1, "cams": [1, 3], "needs": [0, 2], "stamps": {}}),
        # bits 0, 3, 6 | 9, 12 set, MSB first: 1001 0010, 0100 1000
        "voxels": ("voxels", wire.make_voxels(RUN, 2, np.arange(13) % 3 == 0),
                   {"frame": -1, "cam": 2, "n_voxels": 13,
                    "voxels": np.array([0x92, 0x48], dtype=np.uint8)}),
        "tree": ("tree", wire.make_tree(RUN, 4, tree4(), missing=[2], disagreements=1,
                                        due_ns=10, budget_ns=20),
                 {"frame": 4, "cam": -1, "tree": tree4(), "missing": [2], "disagreements": 1,
                  "due_ns": 10, "budget_ns": 20}),
        # tree4's 3 levels reconstruct markers 0, 2, 4; markers 1, 3, 5 are seen by < 2 cameras
        "scene": ("scene", wire.make_scene(
            RUN, 4, N, 2, np.arange(18.0).reshape(6, 3), [2, 1, 3, 0, 2, 0], [0, -1, 1, -1, 2, -1],
            [{"level": 0, "new": 1, "rate": 1 / 6, "unmatched": 5, "cumulative_share": 1 / 3,
              "groups": 3}, {"level": 1, "new": 1, "rate": 0.2, "unmatched": 4,
                             "cumulative_share": 2 / 3}, {"level": 2, "new": 1, "rate": 0.25,
                                                          "unmatched": 3, "cumulative_share": 1.0}],
            3), {"frame": 4, "cam": -1, "n_cameras": 4, "rays": 2, "reconstructable": 3,
                 "truth": np.arange(18.0).reshape(6, 3),
                 "seen_by": np.array([2, 1, 3, 0, 2, 0], dtype="<i4"),
                 "status": np.array([0, -1, 1, -1, 2, -1], dtype="<i4"),
                 "levels": [{"level": 0, "new": 1, "rate": 1 / 6, "unmatched": 5,
                             "cumulative_share": 1 / 3},
                            {"level": 1, "new": 1, "rate": 0.2, "unmatched": 4,
                             "cumulative_share": 2 / 3},
                            {"level": 2, "new": 1, "rate": 0.25, "unmatched": 3,
                             "cumulative_share": 1.0}]}),
        "points": ("points", wire.make("points", RUN, 4, n_cameras=N, mode="identity",
                                       points=np.arange(6.0).reshape(2, 3), n_rays=[2, 4],
                                       residual_mm=[0.25, 1.5], ray_tests=7, reconstruct_ms=0.5,
                                       missing=[3]),
                   {"frame": 4, "cam": -1, "mode": "identity", "points": np.arange(6.0).reshape(2, 3),
                    "n_rays": i8(2, 4), "residual_mm": np.array([0.25, 1.5]), "ray_tests": 7,
                    "reconstruct_ms": 0.5, "missing": [3]}),
        "control": ("control", wire.make_control(RUN, "start", {"frames": 10}),
                    {"frame": -1, "cam": -1, "cmd": "start", "args": {"frames": 10}}),
        "stats": ("stats", wire.make_stats(RUN, {"drops": 0, "frames": 10}, cpu_s=1.25, cam=0),
                  {"frame": -1, "cam": 0, "counters": {"drops": 0, "frames": 10}, "cpu_s": 1.25}),
        "report": ("stats", wire.make_report(
            RUN, "camnode", 3, {"frames": 3}, 1.5, 20.0, ["frame_rx", "tree_rx"], [0, 1, 2],
            [[5, 6], [7, 0], [8, 9]], cpu_ready_s=0.5),
            {"cam": 3, "role": "camnode", "ident": "3", "counters": {"frames": 3}, "cpu_s": 1.5,
             "rss_mb": 20.0, "cpu_ready_s": 0.5, "stages": ["frame_rx", "tree_rx"],
             "frames": i8(0, 1, 2), "table": np.array([[5, 6], [7, 0], [8, 9]], dtype="<i8")}),
    }


def valid(name: str) -> dict:
    return cases()[name][1]


def kind_of(name: str) -> str:
    return cases()[name][0]


def check(msg: dict, kind: str, **limits) -> dict:
    """encode → decode_validated with the test limits."""
    return wire.decode_validated(wire.encode(msg), kind, **{**LIMITS, **limits})


def rejects(msg: dict, kind: str, **limits) -> WireError:
    with pytest.raises(WireError) as info:
        check(msg, kind, **limits)
    text = str(info.value)
    assert text and "\n" not in text
    return info.value


def assert_field(got, want, name: str) -> None:
    if isinstance(want, np.ndarray):
        assert isinstance(got, np.ndarray), name
        assert got.dtype == want.dtype and got.shape == want.shape, name
        assert np.array_equal(got, want), name
        assert got.flags.writeable, name
    else:
        assert type(got) is type(want) and got == want, name
        if isinstance(want, list):  # small int lists stay plain ints, not numpy scalars
            assert all(type(a) is type(b) for a, b in zip(got, want, strict=True)), name


@pytest.mark.parametrize("name", sorted(cases()))
def test_every_kind_round_trips_unchanged(name: str) -> None:
    kind, msg, want = cases()[name]
    out = check(msg, kind)
    assert out["v"] == 2 and out["kind"] == kind and out["run"] == RUN
    for field, value in want.items():
        assert_field(out[field], value, field)


def test_every_kind_has_a_case() -> None:
    assert {k for k, _, _ in cases().values()} == set(wire.KINDS)


@pytest.mark.parametrize("kind", ["frame", "input", "tables", "bundle", "rows", "tree"])
def test_timed_kinds_carry_due_and_budget(kind: str) -> None:
    assert kind in wire.TIMED_KINDS
    for field in ("due_ns", "budget_ns"):
        msg = valid(kind)
        del msg[field]
        assert rejects(msg, kind).reason == "field"


def test_untimed_kinds_need_no_due_or_budget() -> None:
    for name in ("host", "voxels", "control", "stats", "report"):
        msg = valid(name)
        assert "due_ns" not in msg and "budget_ns" not in msg
        check(msg, kind_of(name))


def test_split_tables_hands_back_each_cameras_table() -> None:
    got = wire.split_tables(check(valid("bundle"), "bundle"))
    assert list(got) == [0, 2, 3]
    want = {0: ([1, 5], [0.5, 1.0]), 2: ([], []), 3: ([0], [0.125])}
    for cam, (ids, p) in want.items():
        assert np.array_equal(got[cam][0], ids) and np.array_equal(got[cam][1], p)


def test_voxels_unpack_to_the_input_set() -> None:
    msg = check(valid("voxels"), "voxels")
    assert np.array_equal(wire.unpack_voxels(msg), [i % 3 == 0 for i in range(13)])


def test_empty_bundle_is_valid() -> None:
    msg = wire.make_bundle(RUN, 4, 2, [], [], [], [], [], 10, 20)
    out = check(msg, "bundle")
    assert out["cams"] == [] and out["offsets"] == [0] and out["ids"].shape == (0,)
    assert wire.split_tables(out) == {}


def test_n_one_tree_is_valid() -> None:
    tree = {"n_cameras": 1, "first_level": "max", "cost": "static",
            "levels": [[{"children": [0], "cameras": [0], "score": 0}]]}
    check(wire.make_tree(RUN, 0, tree), "tree", n_cameras=1)


def test_limits_are_optional() -> None:
    for kind, msg, _ in cases().values():
        wire.decode_validated(wire.encode(msg), kind)


def test_extra_fields_are_ignored() -> None:
    msg = valid("host")
    msg["future_field"] = [1, 2]
    check(msg, "host")


def test_validate_refuses_programming_errors_with_value_error() -> None:
    with pytest.raises(ValueError):
        wire.validate(valid("host"), "blobs")  # a v1 kind
    for bad in (-1, True, 1.5):
        with pytest.raises(ValueError):
            wire.validate(valid("host"), "host", n_cameras=bad)


# ------------------------------------------------------------------ targeted corruptions

def with_(name: str, /, **fields) -> dict:
    msg = valid(name)
    msg.update(fields)
    return msg


def without(name: str, field: str) -> dict:
    msg = valid(name)
    del msg[field]
    return msg


def tree_with(**fields) -> dict:
    return with_("tree", tree={**tree4(), **fields})


def levels_with(li: int, gi: int, **group) -> dict:
    levels = tree4()["levels"]
    levels[li][gi] = {**levels[li][gi], **group}
    return tree_with(levels=levels)


BAD = [
    # envelope
    ("rows", with_("rows", v=1), "version"),
    ("rows", with_("rows", v=True), "version"),
    ("rows", with_("rows", v="2"), "version"),
    ("rows", without("rows", "v"), "version"),
    ("rows", with_("rows", kind="tables"), "kind"),
    ("rows", with_("rows", kind=None), "kind"),
    ("rows", with_("rows", run="other"), "run"),
    ("rows", with_("rows", run="a/b"), "run"),
    ("rows", with_("rows", cam=4), "range"),  # host id beyond N = 4
    ("rows", with_("rows", cam=-1), "range"),
    ("rows", with_("rows", cam=1.0), "field"),
    ("rows", with_("rows", frame=-2), "range"),
    ("rows", with_("rows", frame="4"), "field"),
    ("rows", with_("rows", stamps={"bogus": 1}), "field"),
    ("rows", with_("rows", stamps={"row_pub": -5}), "field"),
    ("rows", with_("rows", stamps={"row_pub": 1.5}), "field"),
    ("rows", with_("rows", stamps=[]), "field"),
    ("rows", with_("rows", due_ns=-1), "range"),
    ("rows", with_("rows", budget_ns=0), "range"),
    ("rows", with_("rows", due_ns=1.0), "field"),
    # frame
    ("frame", with_("frame", cam=0), "range"),
    ("frame", with_("frame", frame=-1), "range"),
    ("frame", with_("frame", n_markers=5), "range"),  # M = 6 expected
    ("frame", with_("frame", n_markers=0), "range"),
    ("frame", with_("frame", pace="fast"), "field"),
    # input
    ("input", with_("input", frame=-1), "range"),
    ("input", with_("input", cams=[3, 1]), "field"),  # first cam is not the host id 1
    ("input", with_("input", cams=[1, 1]), "field"),
    ("input", with_("input", cams=[1, 4]), "range"),
    ("input", with_("input", cams=[]), "field"),
    ("input", with_("input", cams=np.array([1, 3])), "field"),  # a list of ints, not an array
    ("input", with_("input", cams=[1, True]), "field"),
    ("input", with_("input", predictions=np.zeros((5, 3))), "shape"),
    ("input", with_("input", predictions=np.zeros(18)), "shape"),
    ("input", with_("input", predictions=np.zeros((6, 3), dtype="<f4")), "dtype"),
    ("input", with_("input", centroids=np.zeros((3, 3))), "shape"),
    ("input", with_("input", offsets=[0, 2]), "shape"),
    ("input", with_("input", offsets=[0, 2, 2]), "field"),  # does not end at the 3 blobs
    ("input", with_("input", offsets=[1, 2, 3]), "field"),
    ("input", with_("input", offsets=[0, 2, 4]), "range"),
    ("input", with_("input", pace="slow"), "field"),
    # tables
    ("tables", with_("tables", cams=[3]), "field"),
    ("tables", with_("tables", ids=i8(0, 6, 2)), "range"),  # marker 6 of M = 6
    ("tables", with_("tables", ids=i8(-1, 4, 2)), "range"),
    ("tables", with_("tables", ids=i8(4, 0, 2)), "field"),  # descending within camera 1
    ("tables", with_("tables", ids=i8(4, 4, 2)), "field"),
    ("tables", with_("tables", ids=np.array([0, 4, 2], dtype="<i4")), "dtype"),
    ("tables", with_("tables", ids=i8(0, 4, 2).reshape(3, 1)), "shape"),
    ("tables", with_("tables", p=f8(1.0, 0.5)), "shape"),
    ("tables", with_("tables", p=f8(1.0, 0.0, 0.5)), "range"),
    ("tables", with_("tables", p=f8(1.0, 1.5, 0.5)), "range"),
    ("tables", with_("tables", p=f8(1.0, -0.5, 0.5)), "range"),
    ("tables", with_("tables", offsets=[0, 3, 3]), "field"),  # camera 1's segment [0 4 2]
    ("tables", with_("tables", offsets=[0, 2, 2]), "field"),
    ("tables", with_("tables", offsets=[0, 2, 3, 3]), "shape"),
    ("tables", with_("tables", n_certain=[1]), "shape"),
    ("tables", with_("tables", n_certain=[1, -1]), "range"),
    ("tables", with_("tables", n_probable=[True, 2]), "field"),
    ("tables", with_("tables", n_certain=[4, 0]), "range"),  # 2 ids + 4 + 1 > 6 markers
    # bundle
    ("bundle", with_("bundle", table_pub=[100, 200]), "shape"),
    ("bundle", with_("bundle", table_pub=[100, -1, 300]), "range"),
    ("bundle", with_("bundle", cams=[0, 3, 2]), "field"),
    ("bundle", with_("bundle", cams=[0, 2, 4]), "range"),
    ("bundle", with_("bundle", offsets=[0, 2, 1, 3]), "field"),  # not non-decreasing
    ("bundle", with_("bundle", ids=i8(5, 1, 0)), "field"),
    ("bundle", with_("bundle", cam=4), "range"),
    # rows
    ("rows", with_("rows", cams=[1]), "shape"),  # 2 rows for 1 camera
    ("rows", with_("rows", rows=ROWS[:, :3]), "shape"),
    ("rows", with_("rows", rows=ROWS[:1]), "shape"),
    ("rows", with_("rows", rows=f8([0.0, 0.0, 2.5, 1.0], [4.0, 0.5, 0.0, -1.0])), "range"),
    ("rows", with_("rows", rows=f8([0.0, 0.0, 2.5, 1.0], [4.0, 0.5, 0.0, 7.0])), "range"),  # [1,3]
    ("rows", with_("rows", rows=f8([0.0, 2.0, 2.5, 1.0], [4.0, 0.5, 0.0, 0.0])), "range"),  # [0,1]
    ("rows", with_("rows", rows=ROWS.astype("<i8")), "dtype"),
    ("rows", with_("rows", rows=ROWS.tolist()), "field"),
    ("rows", with_("rows", cost="cheap"), "field"),
    # host
    ("host", with_("host", needs=[0, 3]), "field"),  # 3 is one of its own cameras
    ("host", with_("host", needs=[2, 0]), "field"),
    ("host", with_("host", needs=[0, 4]), "range"),
    ("host", with_("host", cams=[3, 1]), "field"),
    ("host", with_("host", frame=0), "range"),
    # voxels
    ("voxels", with_("voxels", n_voxels=12), "range"),
    ("voxels", with_("voxels", voxels=np.zeros(3, dtype=np.uint8)), "shape"),
    ("voxels", with_("voxels", voxels=np.array([0x92, 0x49], dtype=np.uint8)), "field"),  # padding
    ("voxels", with_("voxels", voxels=np.zeros(13, dtype=bool)), "dtype"),
    ("voxels", with_("voxels", frame=3), "range"),
    # tree
    ("tree", with_("tree", frame=-1), "range"),
    ("tree", with_("tree", missing=[4]), "field"),
    ("tree", with_("tree", missing=[2, 1]), "field"),
    ("tree", with_("tree", missing=[2, 2]), "field"),
    ("tree", with_("tree", missing=[-1]), "field"),
    ("tree", with_("tree", disagreements=-1), "range"),
    ("tree", with_("tree", tree="tree"), "field"),
    ("tree", tree_with(n_cameras=5), "range"),
    ("tree", tree_with(cost="x"), "field"),
    ("tree", tree_with(first_level="x"), "field"),
    ("tree", tree_with(levels=[]), "field"),
    ("tree", tree_with(levels=tree4()["levels"][:2]), "field"),  # last level has two groups
    # otherwise valid trees: only the child count is wrong
    ("tree", tree_with(levels=[[{"children": [0, 1, 2], "cameras": [0, 1, 2], "score": 1.0},
                                {"children": [3], "cameras": [3], "score": 0.0}],
                               [{"children": [0, 1], "cameras": [0, 1, 2, 3], "score": 2.0}]]),
     "field"),
    ("tree", tree_with(levels=[tree4()["levels"][0] + [{"children": [], "cameras": [], "score": 0}],
                               *tree4()["levels"][1:]]), "field"),
    ("tree", levels_with(0, 1, score=0.5), "range"),  # a lone child scores 0
    ("tree", levels_with(0, 0, score=-1.0), "range"),
    ("tree", levels_with(0, 0, score=float("nan")), "range"),
    ("tree", levels_with(0, 0, score=float("inf")), "range"),
    ("tree", levels_with(0, 0, score=True), "range"),
    ("tree", levels_with(0, 1, children=[2], cameras=[2]), "range"),  # 2 twice, 1 never
    ("tree", levels_with(0, 1, children=[1.0], cameras=[1.0]), "field"),  # not a camera id
    ("tree", levels_with(1, 0, cameras=[0, 1, 2]), "field"),  # not its children's cameras
    ("tree", levels_with(1, 0, children=[0, 3]), "range"),  # level 0 has groups 0..2
    ("tree", levels_with(0, 0, extra=1), "field"),  # a group is exactly children, cameras, score
    ("tree", levels_with(1, 0, children=[True, 1]), "field"),
    ("tree", levels_with(0, 0, cameras=[0.0, 2]), "field"),  # equal to the children, not ints
    # a level that merges nothing (every group passes up alone) above level 1
    ("tree", tree_with(levels=[*tree4()["levels"][:2],
                               [{"children": [0], "cameras": [0, 2, 1], "score": 0.0},
                                {"children": [1], "cameras": [3], "score": 0.0}],
                               tree4()["levels"][2]]), "field"),
    # one group below the last level: a whole tree, then a lone pass-up of it
    ("tree", tree_with(levels=[*tree4()["levels"],
                               [{"children": [0], "cameras": [0, 2, 1, 3], "score": 0.0}]]),
     "field"),
    # control, stats, report
    ("control", with_("control", cmd="reboot"), "field"),
    ("control", with_("control", args=[1]), "field"),
    ("stats", with_("stats", counters={"a": 1.5}), "field"),
    ("stats", with_("stats", cpu_s=-1.0), "range"),
    ("stats", with_("stats", cam=-2), "range"),
    ("stats", with_("report", role="router"), "field"),
    ("stats", with_("report", ident="a/b"), "field"),
    ("stats", with_("report", stages=["frame_rx", 3]), "field"),
    ("stats", with_("report", frames=np.array([0, 1, 2], dtype="<i4")), "dtype"),
    ("stats", with_("report", table=np.zeros((2, 2), dtype="<i8")), "shape"),
]


@pytest.mark.parametrize(("kind", "msg", "reason"), BAD)
def test_bad_messages_are_rejected_with_a_reason(kind: str, msg: dict, reason: str) -> None:
    assert rejects(msg, kind).reason == reason


# every float that must be finite, with where it sits and the reason a NaN/inf gets
FINITE = [
    ("input", "predictions", (2, 1), "nonfinite"),
    ("input", "centroids", (1, 0), "nonfinite"),
    ("rows", "rows", (0, 2), "nonfinite"),
    ("tables", "p", (1,), "range"),  # p's (0, 1] check is what NaN fails
    ("bundle", "p", (2,), "range"),
]


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
@pytest.mark.parametrize(("name", "field", "where", "reason"), FINITE)
def test_non_finite_floats_are_rejected(name, field, where, reason, bad) -> None:
    msg = valid(name)
    msg[field] = msg[field].copy()
    msg[field][where] = bad
    assert rejects(msg, kind_of(name)).reason == reason


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
@pytest.mark.parametrize(("name", "field"), [("stats", "cpu_s"), ("report", "rss_mb"),
                                             ("report", "cpu_ready_s")])
def test_non_finite_scalars_are_rejected(name, field, bad) -> None:
    assert rejects(with_(name, **{field: bad}), "stats").reason == "nonfinite"


def test_second_cameras_segment_may_start_lower_but_each_must_ascend() -> None:
    def tables(*segments):
        return wire.make_tables(RUN, 0, [0, 1, 3], [(i8(*s), f8(*[1.0] * len(s))) for s in segments],
                                [0, 0, 0], [0, 0, 0], 0, 1)
    check(tables([3, 5], [0, 1, 2], [4]), "tables")  # 5 → 0 and 2 → 4 are camera boundaries
    check(tables([5], [], [1, 2]), "tables")  # boundary across an empty segment
    check(tables([], [], [0, 5]), "tables")
    assert rejects(tables([3, 5], [1, 0], [4]), "tables").reason == "field"
    assert rejects(tables([3, 5], [0, 1], [4, 4]), "tables").reason == "field"
    assert rejects(tables([5, 3], [], [0]), "tables").reason == "field"


def test_key_id_must_match_payload_id() -> None:
    err = rejects(valid("rows"), "rows", cam=2)
    assert err.reason == "range" and "key id" in str(err)


def test_tree_with_array_children_is_a_field_error() -> None:
    levels = [[{"children": [np.array([0, 1])], "cameras": [np.array([0, 1])], "score": 0}]]
    assert rejects(tree_with(n_cameras=2, levels=levels), "tree", n_cameras=2).reason == "field"


# ------------------------------------------------------------------ hypothesis: tables

NC, NM = 8, 10  # a larger rig for the property


@st.composite
def tables_layout(draw):
    cams = sorted(draw(st.sets(st.integers(0, NC - 1), min_size=1, max_size=5)))
    tables, nc, npb = [], [], []
    for _ in cams:
        ids = sorted(draw(st.sets(st.integers(0, NM - 1), max_size=NM)))
        p = [draw(st.floats(0.0, 1.0, exclude_min=True)) for _ in ids]
        left = NM - len(ids)
        c = draw(st.integers(0, left))
        tables.append((ids, p))
        nc.append(c)
        npb.append(draw(st.integers(0, left - c)))
    return cams, tables, nc, npb


@settings(max_examples=150, deadline=None)
@given(tables_layout(), st.integers(0, 10**6), st.booleans())
def test_random_tables_round_trip_and_split(layout, frame: int, as_bundle: bool) -> None:
    cams, tables, nc, npb = layout
    arrays = [(np.array(ids, dtype=np.int64), np.array(p)) for ids, p in tables]
    if as_bundle:  # the same body addressed to some host, with per-table stamps
        pubs = [7 * i for i in range(len(cams))]
        msg = wire.make_bundle(RUN, frame, NC - 1, cams, arrays, nc, npb, pubs, 5, 6)
    else:
        msg = wire.make_tables(RUN, frame, cams, arrays, nc, npb, 5, 6)
    kind = "bundle" if as_bundle else "tables"
    out = wire.decode_validated(wire.encode(msg), kind, n_cameras=NC, n_markers=NM, run=RUN)
    assert out["frame"] == frame and out["cams"] == cams
    assert out["n_certain"] == nc and out["n_probable"] == npb
    if as_bundle:
        assert out["table_pub"] == pubs
    split = wire.split_tables(out)
    assert list(split) == cams
    for cam, (ids, p) in zip(cams, tables, strict=True):
        got_ids, got_p = split[cam]
        assert got_ids.dtype == np.int64 and got_ids.tolist() == ids
        assert got_p.dtype == np.float64 and got_p.tolist() == p


# ------------------------------------------------------------------ codec

WIRE_DTYPES = [np.dtype(d) for d in wire.DTYPES]


@settings(max_examples=150, deadline=None)
@given(hnp.arrays(st.sampled_from(WIRE_DTYPES), hnp.array_shapes(min_dims=0, max_dims=4,
                                                                 min_side=0, max_side=6)))
def test_array_round_trip(a: np.ndarray) -> None:
    out = wire.decode(wire.encode({"a": a, "n": 3, "x": 1.5, "s": "y"}))
    b = out["a"]
    assert isinstance(b, np.ndarray) and b.dtype.str == a.dtype.str and b.shape == a.shape
    assert b.tobytes() == a.tobytes()  # bit exact, NaN payloads included
    assert out["n"] == 3 and out["x"] == 1.5 and out["s"] == "y"


@pytest.mark.parametrize("dtype", wire.DTYPES)
def test_zero_d_and_empty_arrays_of_every_dtype(dtype: str) -> None:
    scalar = np.array(1, dtype=dtype)
    out = wire.decode(wire.encode({"s": scalar, "e": np.zeros((0,), dtype), "z": np.zeros((2, 0, 3), dtype)}))
    assert out["s"].shape == () and out["s"].dtype.str == dtype and out["s"].item() == 1
    assert out["e"].shape == (0,) and out["e"].dtype.str == dtype
    assert out["z"].shape == (2, 0, 3) and out["z"].dtype.str == dtype


def test_array_extension_layout_is_the_documented_form() -> None:
    raw = msgpack.unpackb(wire.encode({"a": np.array([[1, 2, 3], [4, 5, 6]], dtype="<i4"),
                                       "s": np.array(0.5)}), raw=False)
    want = (b"<i4" + b"\x02" + b"\x02\x00\x00\x00" + b"\x03\x00\x00\x00"
            + b"".join(bytes([v, 0, 0, 0]) for v in range(1, 7)))
    assert raw["a"] == msgpack.ExtType(1, want)
    assert raw["s"] == msgpack.ExtType(1, b"<f8\x00" + b"\x00\x00\x00\x00\x00\x00\xe0\x3f")


def test_encode_normalises_byte_order_numpy_scalars_and_views() -> None:
    a = np.arange(6, dtype=">f8").reshape(2, 3)[:, ::2]  # big-endian, non-contiguous
    fortran = np.asfortranarray(np.array([[1, 2], [3, 4]], dtype="<i8"))
    out = wire.decode(wire.encode({"a": a, "f": fortran, "i": np.int64(3), "b": np.bool_(True)}))
    assert out["a"].dtype.str == "<f8" and out["a"].tolist() == [[0.0, 2.0], [3.0, 5.0]]
    assert out["f"].tolist() == [[1, 2], [3, 4]]
    assert out["i"] == 3 and type(out["i"]) is int and out["b"] is True


def test_decode_accepts_little_endian_spelling_of_one_byte_dtypes() -> None:
    def ext(dt: bytes, data: bytes) -> bytes:
        return msgpack.packb({"a": msgpack.ExtType(1, dt + b"\x01\x02\x00\x00\x00" + data)})
    u = wire.decode(ext(b"<u1", b"\x07\xff"))["a"]
    b = wire.decode(ext(b"<b1", b"\x01\x00"))["a"]
    assert u.dtype.str == "|u1" and u.tolist() == [7, 255]
    assert b.dtype.str == "|b1" and b.tolist() == [True, False]


@pytest.mark.parametrize(("bad", "reason"), [
    (np.array([1, 2], dtype=np.int16), "dtype"), (np.array(["x"]), "dtype"),
    (np.array([1 + 2j]), "dtype"), (np.array([1.0], dtype="<f2"), "dtype"),
    (np.array([1], dtype="<u8"), "dtype"), (np.array(["2020-01-01"], dtype="datetime64[D]"), "dtype"),
    (np.array([None]), "dtype"), (np.zeros((1,) * 5), "shape"), (object(), "field"),
    (2**70, "field"),
])
def test_encode_refuses_what_the_wire_cannot_carry(bad, reason: str) -> None:
    with pytest.raises(WireError) as info:
        wire.encode({"a": bad})
    assert info.value.reason == reason


def ext(data: bytes, code: int = 1) -> bytes:
    return msgpack.packb({"a": msgpack.ExtType(code, data)})


def head(dt: bytes, *dims: int) -> bytes:
    return dt + bytes([len(dims)]) + np.array(dims, dtype="<u4").tobytes()


@pytest.mark.parametrize(("payload", "reason"), [
    (ext(head(b">f8", 1) + bytes(8)), "dtype"),
    (ext(head(b"<f2", 1) + bytes(2)), "dtype"),
    (ext(head(b"|O8", 1) + bytes(8)), "dtype"),
    (ext(b"xyz\x00"), "dtype"),
    (ext(b""), "dtype"),
    (ext(b"<f8"), "decode"),  # no ndim byte
    (ext(b"<f8\x02\x01\x00\x00\x00"), "decode"),  # second dimension cut off
    (ext(head(b"<f8", 1, 1, 1, 1, 1) + bytes(8)), "decode"),  # 5 dimensions
    (ext(head(b"<f8", 2) + bytes(8)), "decode"),  # 8 bytes for 2 elements
    (ext(head(b"<f8", 1) + bytes(9)), "decode"),
    (ext(head(b"<i4") + bytes(8)), "decode"),  # 0-d needs exactly 4 bytes
    (ext(head(b"<f8", 2**32 - 1, 2**32 - 1)), "decode"),  # huge shape, no data
    (ext(head(b"|b1", 2) + b"\x00\x02"), "decode"),
    (ext(head(b"|b1", 1) + b"\xff"), "decode"),
    (ext(head(b"<f8", 1) + bytes(8), code=2), "decode"),
    (ext(b"", code=127), "decode"),
    (b"\x81\xa1a\xd4\xfe\x00", "decode"),  # fixext1 with the negative code -2
])
def test_malformed_array_extensions(payload: bytes, reason: str) -> None:
    with pytest.raises(WireError) as info:
        wire.decode(payload)
    assert info.value.reason == reason and "\n" not in str(info.value)


def test_payload_size_limit() -> None:
    at_limit = msgpack.packb({"a": bytes(wire.MAX_PAYLOAD - 8)})  # 1 + 2 + 5 header bytes
    assert len(at_limit) == wire.MAX_PAYLOAD
    assert len(wire.decode(at_limit)["a"]) == wire.MAX_PAYLOAD - 8
    over = at_limit[:3] + b"\xc6" + (wire.MAX_PAYLOAD - 7).to_bytes(4, "big") + bytes(wire.MAX_PAYLOAD - 7)
    assert len(over) == wire.MAX_PAYLOAD + 1
    for payload in (over, bytearray(over), memoryview(over)):
        with pytest.raises(WireError) as info:
            wire.decode(payload)
        assert info.value.reason == "decode" and "exceeds" in str(info.value)


@pytest.mark.parametrize("payload", [
    b"", b"\xc1", b"\x91\x01", msgpack.packb([1, 2]), msgpack.packb(3), msgpack.packb({1: 2}),
    msgpack.packb({"a": 1}) + b"\x00",  # trailing bytes
    msgpack.packb({"a": {"__nd__": True, "dtype": "<f8", "shape": [0], "data": b""}})[:-1],
    b"\xdb\xff\xff\xff\xff",  # str32 with a 4 GB length
    b"\xc9\xff\xff\xff\xff\x01",  # ext32 with a 4 GB length
    b"\x91" * 5000,  # nesting deeper than msgpack's stack
])
def test_decode_garbage_raises_wire_error(payload: bytes) -> None:
    with pytest.raises(WireError) as info:
        wire.decode(payload)
    assert info.value.reason == "decode" and str(info.value) and "\n" not in str(info.value)


def test_v1_array_map_is_no_array() -> None:
    # A v1 sender's {"__nd__": ...} map decodes as a plain map, which validation refuses.
    v1 = valid("rows")
    v1["rows"] = {"__nd__": True, "dtype": "<f8", "shape": [2, 4], "data": ROWS.tobytes()}
    assert rejects(v1, "rows").reason == "field"


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=200), st.sampled_from(wire.KINDS))
def test_random_bytes_never_raise_anything_but_wire_error(payload: bytes, kind: str) -> None:
    try:
        wire.decode(payload)
    except WireError as exc:
        assert exc.reason in ("decode", "dtype"), exc
    try:
        wire.decode_validated(payload, kind, **LIMITS)
    except WireError as exc:
        assert exc.reason != "internal", exc


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(sorted(cases())), st.data())
def test_mutated_payloads_never_raise_anything_but_wire_error(name: str, data) -> None:
    buf = bytearray(wire.encode(valid(name)))
    for _ in range(data.draw(st.integers(1, 4))):
        i = data.draw(st.integers(0, len(buf) - 1))
        buf[i] = data.draw(st.integers(0, 255))
    cut = data.draw(st.integers(0, len(buf)))
    for payload in (bytes(buf), bytes(buf[:cut])):
        try:
            wire.decode_validated(payload, kind_of(name), **LIMITS)
        except WireError as exc:
            assert exc.reason != "internal", exc


JUNK = st.recursive(
    st.none() | st.booleans() | st.integers(-2**63, 2**64 - 1) | st.floats() | st.text(max_size=5)
    | st.binary(max_size=5)
    | hnp.arrays(st.sampled_from(WIRE_DTYPES), hnp.array_shapes(min_dims=0, max_dims=3,
                                                                max_side=4)),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=5), inner,
                                                                 max_size=3),
    max_leaves=8)


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.sampled_from(sorted(cases())), st.data(), JUNK)
def test_any_field_replaced_by_junk_gives_wire_error_or_valid(name: str, data, junk) -> None:
    msg = valid(name)
    field = data.draw(st.sampled_from(sorted(msg)))
    msg[field] = junk
    try:
        check(msg, kind_of(name))
    except WireError as exc:
        assert exc.reason != "internal", exc  # the safety net must not be what catches it


# ------------------------------------------------------------------ keys

def test_keys() -> None:
    assert wire.frame_key(RUN) == "camsel/t1/frame"
    assert wire.input_key(RUN, 3) == "camsel/t1/input/3"
    assert wire.tables_key(RUN, 0) == "camsel/t1/tables/0"
    assert wire.bundle_key(RUN, 5) == "camsel/t1/bundle/5"
    assert wire.rows_key(RUN, np.int64(12)) == "camsel/t1/rows/12"
    assert wire.host_key(RUN, 7) == "camsel/t1/host/7"
    assert wire.voxels_key(RUN, 4) == "camsel/t1/voxels/4"
    assert wire.tree_key(RUN) == "camsel/t1/tree"
    assert wire.control_key(RUN) == "camsel/t1/control"
    assert wire.alive_key(RUN, "camnode", 7) == "camsel/t1/alive/camnode/7"
    assert wire.alive_key(RUN, "sim", "main") == "camsel/t1/alive/sim/main"
    assert wire.ready_key(RUN, "coordinator", 0) == "camsel/t1/ready/coordinator/0"
    assert wire.stats_key(RUN, "sim", 0) == "camsel/t1/stats/sim/0"
    assert wire.run_wildcard(RUN) == "camsel/t1/**"
    assert wire.alive_wildcard(RUN) == "camsel/t1/alive/**"
    assert wire.alive_wildcard(RUN, "camnode") == "camsel/t1/alive/camnode/*"
    assert wire.ready_wildcard(RUN) == "camsel/t1/ready/**"
    assert wire.ready_wildcard(RUN, "sim") == "camsel/t1/ready/sim/*"
    assert wire.stats_wildcard(RUN) == "camsel/t1/stats/**"
    for kind in ("input", "tables", "bundle", "rows", "host", "voxels"):
        assert wire.kind_wildcard(RUN, kind) == f"camsel/t1/{kind}/*"
    for kind in ("frame", "tree", "control", "stats", "blobs", "table"):
        with pytest.raises(ValueError):
            wire.kind_wildcard(RUN, kind)


def test_key_builders_refuse_bad_input() -> None:
    for bad in ("", "a/b", "a*", "$x", "a b", "x?", "x" * 65, 3, None):
        with pytest.raises(InputError):
            wire.frame_key(bad)
        with pytest.raises(InputError):
            wire.kind_wildcard(bad, "rows")
    for builder in (wire.input_key, wire.tables_key, wire.bundle_key, wire.rows_key, wire.host_key,
                    wire.voxels_key):
        for bad_id in (-1, True, 1.0, "3", np.int64(-1), None):
            with pytest.raises(InputError):
                builder(RUN, bad_id)
    for bad_id in (-1, True, "a/b", "*", 1.5):
        with pytest.raises(InputError):
            wire.alive_key(RUN, "camnode", bad_id)
    for builder in (wire.alive_key, wire.ready_key, wire.stats_key):
        with pytest.raises(InputError):
            builder(RUN, "router", 0)
    with pytest.raises(InputError):
        wire.alive_wildcard(RUN, "router")


PER_ID_KEYS = {"input": wire.input_key, "tables": wire.tables_key, "bundle": wire.bundle_key,
               "rows": wire.rows_key, "host": wire.host_key, "voxels": wire.voxels_key}


@pytest.mark.parametrize("kind", sorted(PER_ID_KEYS))
def test_parse_id_of_every_per_id_kind(kind: str) -> None:
    for ident in (0, 9, 499, 999_999_999):
        key = PER_ID_KEYS[kind](RUN, ident)
        assert wire.parse_id(key, kind) == ident
        assert wire.parse_id(key) == ident
        assert wire.parse_id(zenoh.KeyExpr(key), kind) == ident
    other = "rows" if kind != "rows" else "tables"
    with pytest.raises(WireError) as info:
        wire.parse_id(PER_ID_KEYS[kind](RUN, 1), other)
    assert info.value.reason == "key"


@pytest.mark.parametrize("bad", [
    "camsel/t1/rows/-1", "camsel/t1/rows/01", "camsel/t1/rows/x", "camsel/t1/rows/1/2",
    "camsel/t1/rows/", "camsel/t1/rows/1234567890", "camsel/t1/rows/+1", "camsel/t1/rows/ 1",
    "other/t1/rows/1", "camsel/a*b/rows/1", "camsel//rows/1", "camsel/t1/tree", "camsel/t1/frame/1",
    "camsel/t1/row/1", "camsel/t1/table/1", "camsel/t1/blobs/1", "camsel/t1/control/1", "",
])
def test_parse_id_refuses_bad_keys(bad: str) -> None:
    with pytest.raises(WireError) as info:
        wire.parse_id(bad)
    assert info.value.reason == "key"


def test_parse_role_id() -> None:
    assert wire.parse_role_id(wire.alive_key(RUN, "camnode", 5)) == ("camnode", "5")
    assert wire.parse_role_id(wire.ready_key(RUN, "sim", "s0")) == ("sim", "s0")
    assert wire.parse_role_id(zenoh.KeyExpr(wire.stats_key(RUN, "coordinator", 0))) == (
        "coordinator", "0")
    for bad in ("camsel/t1/alive/router/0", "camsel/t1/alive/camnode", "camsel/t1/alive/camnode/1/2",
                "camsel/t1/host/camnode/1", "other/t1/alive/camnode/1", "camsel/t1/alive/camnode/*",
                "camsel/t*/ready/sim/0", ""):
        with pytest.raises(WireError) as info:
            wire.parse_role_id(bad)
        assert info.value.reason == "key"


# ------------------------------------------------------------------ stamps, drops

def test_stamp_uses_the_monotonic_clock() -> None:
    msg = valid("tables")
    t = wire.stamp(msg, "tables_in")
    assert msg["stamps"]["tables_in"] == t and abs(t - time.monotonic_ns()) < 10**9
    assert abs(wire.now_ns() - time.monotonic_ns()) < 10**9
    assert msg["stamps"]["table_pub"] == 9  # the builder's stamp is kept
    with pytest.raises(ValueError):
        wire.stamp(msg, "nope")
    check(msg, "tables")
    fresh = wire.make_host(RUN, [0], [])
    wire.stamp(fresh, "frame_rx")  # creates the stamps map when the builder left none
    assert set(fresh["stamps"]) == {"frame_rx"}


def test_a_clock_is_a_value_its_owner_passes_on() -> None:
    from camsel.clock import Clock
    from camsel.runtime import Node
    wall, mono = Clock("wall"), Clock("monotonic")
    # the two sources are decades apart, so one second tells them apart
    assert abs(wall.now_ns() - time.time_ns()) < 10**9
    assert abs(mono.now_ns() - time.monotonic_ns()) < 10**9
    msg: dict = {}
    t = wall.stamp(msg, "row_pub")
    assert msg == {"stamps": {"row_pub": t}} and abs(t - time.time_ns()) < 10**9
    with pytest.raises(ValueError):
        wall.stamp(msg, "nope")
    for bad in ("gps", "", None, 1):
        with pytest.raises(InputError):
            Clock(bad)
    assert Node("n", RUN, clock=wall).clock is wall  # injected
    assert Node("n", RUN).clock.name == "monotonic"  # one host's, unless a spec says otherwise
    assert not any(hasattr(wire, n) for n in ("set_clock", "get_clock", "default_clock"))


def test_wire_re_exports_each_job_modules_own_objects() -> None:
    from camsel import clock, codec, drops, messages, schema, topology, treecheck
    for mod in (clock, codec, drops, messages, schema, topology, treecheck):
        shared = set(wire.__all__) & set(mod.__all__)
        assert all(getattr(wire, n) is getattr(mod, n) for n in shared), mod.__name__
    covered = set().union(*(m.__all__ for m in (clock, codec, drops, messages, schema, topology,
                                                treecheck)))
    assert set(wire.__all__) - covered == {"ENCODING", "now_ns", "stamp"}


def test_the_job_modules_do_not_import_the_facade() -> None:
    import subprocess
    import sys
    code = ("import sys, camsel.topology, camsel.codec, camsel.clock, camsel.fields, camsel.schema, "
            "camsel.messages, camsel.drops; print('camsel.wire' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                         check=True).stdout
    assert out.strip() == "False"


def test_route_key_builds_every_routes_key_as_its_builder_does() -> None:
    from camsel import topology
    ids = {"host": 3, "cam": 3, "role": "camnode", "id": 3}
    for r in topology.ROUTES:
        parts = {p: ids[p] for p in ("host", "cam", "role", "id") if f"<{p}>" in r.key}
        want = f"camsel/{RUN}/" + r.key.replace("<host>", "3").replace("<cam>", "3") \
            .replace("<role>", "camnode").replace("<id>", "3")
        assert wire.route_key(RUN, r.key, **parts) == want, r.key
    assert wire.route_key(RUN, "rows/<host>", host=3) == wire.rows_key(RUN, 3)
    assert wire.route_key(RUN, "stats/<role>/<id>", role="sim", id=0) == wire.stats_key(RUN, "sim", 0)
    for template, parts in (("rows/<host>", {"host": -1}), ("alive/<role>/<id>",
                                                            {"role": "router", "id": 0})):
        with pytest.raises(InputError):
            wire.route_key(RUN, template, **parts)
    for template, parts in (("rows/<host>", {}), ("rows/<host>", {"host": 1, "cam": 1}),
                            ("rows/<x>", {})):
        with pytest.raises(ValueError):
            wire.route_key(RUN, template, **parts)


def test_make_converts_each_field_as_the_schema_declares() -> None:
    # the fields in make_rows' order, so the bytes can be compared with the hand-written builder
    msg = wire.make("rows", RUN, frame=4, cam=1, due_ns=np.int64(10), budget_ns=20,
                    cams=np.array([1, 3]), rows=[[0, 0, 2.5, 1], [4, 0.5, 0, 0]], cost="quality",
                    partial=False)
    assert msg["cams"] == [1, 3] and all(type(c) is int for c in msg["cams"])
    assert type(msg["due_ns"]) is int and msg["rows"].dtype.str == "<f8"
    assert wire.encode(msg) == wire.encode(wire.make_rows(RUN, 4, [1, 3], ROWS, "quality", 10, 20))
    assert np.array_equal(check(msg, "rows")["rows"], ROWS)


def test_a_new_kind_is_one_schema_entry(monkeypatch: pytest.MonkeyPatch) -> None:
    from camsel import schema
    from camsel.fields import Choice, Int, Kind
    ping = Kind("ping", (Int("seq", "how many pings before this one", lo=0, hi="N"),
                         Choice("mood", "how the sender is", allowed=("ok", "busy"))),
                frame_lo=-1, doc="anyone → anyone")
    monkeypatch.setitem(schema.SCHEMAS, "ping", ping)
    msg = wire.make("ping", RUN, seq=np.int64(3), mood="ok")  # the schema's own builder
    assert msg == {"v": 2, "kind": "ping", "run": RUN, "frame": -1, "cam": -1, "stamps": {},
                   "seq": 3, "mood": "ok"} and type(msg["seq"]) is int
    assert wire.decode_validated(wire.encode(msg), "ping", n_cameras=3, run=RUN) == msg
    with pytest.raises(ValueError):
        wire.make("ping", RUN, seq=1, colour="red")  # not a field of ping
    for bad, reason in (({"seq": 4}, "range"), ({"seq": "3"}, "field"), ({"mood": "x"}, "field"),
                        ({"frame": -2}, "range"), ({"cam": 0}, "range")):
        with pytest.raises(WireError) as info:
            wire.validate({**msg, **bad}, "ping", n_cameras=3, run=RUN)
        assert info.value.reason == reason, bad
    assert ("| ping | `seq` | int 0..N |  | how many pings before this one |"
            in schema.doc_tables()["bodies"].splitlines())


def test_drop_counter_counts_and_logs_first_few(caplog: pytest.LogCaptureFixture) -> None:
    drops = wire.DropCounter("test", log_first=2)
    with caplog.at_level(logging.WARNING, logger="test"):
        for _ in range(5):
            drops.drop("rows/shape", "detail")
        drops.drop("tree/run")
    assert drops.as_dict() == {"rows/shape": 5, "tree/run": 1}
    assert drops.count("rows/shape") == 5 and drops.count("x") == 0 and drops.total == 6
    assert len(caplog.records) == 3


def test_decode_or_drop() -> None:
    drops = wire.DropCounter("test")
    good = wire.encode(valid("rows"))  # host 1
    out = wire.decode_or_drop(good, "rows", drops, key=wire.rows_key(RUN, 1), **LIMITS)
    assert out is not None and out["cams"] == [1, 3]
    assert wire.decode_or_drop(good, "rows", drops, **LIMITS) is not None  # no key: no id check
    assert wire.decode_or_drop(good, "rows", drops, key=wire.rows_key(RUN, 3), **LIMITS) is None
    assert wire.decode_or_drop(good, "rows", drops, key="camsel/t1/rows/x", **LIMITS) is None
    assert wire.decode_or_drop(good, "rows", drops, key=wire.tables_key(RUN, 1), **LIMITS) is None
    assert wire.decode_or_drop(b"junk", "rows", drops) is None
    frame = wire.encode(valid("frame"))  # not a per-id kind: the key's id is not looked at
    assert wire.decode_or_drop(frame, "frame", drops, key=wire.frame_key(RUN), **LIMITS) is not None
    assert drops.as_dict() == {"rows/decode": 1, "rows/key": 2, "rows/range": 1}


@pytest.mark.parametrize("name", ["input", "tables", "bundle", "rows", "host", "voxels"])
def test_decode_or_drop_matches_key_id_of_every_per_id_kind(name: str) -> None:
    kind, msg, want = cases()[name]
    payload = wire.encode(msg)
    drops = wire.DropCounter("test")
    ident = want["cam"]
    assert wire.decode_or_drop(payload, kind, drops, key=PER_ID_KEYS[kind](RUN, ident),
                               **LIMITS) is not None
    assert wire.decode_or_drop(payload, kind, drops, key=PER_ID_KEYS[kind](RUN, ident + 1),
                               **LIMITS) is None
    assert drops.as_dict() == {f"{kind}/range": 1}


# ------------------------------------------------------------------ zenoh configs

def test_check_endpoint() -> None:
    for good in ("tcp/127.0.0.1:7447", "tcp/localhost:1", "tcp/[::1]:65535", "tcp/router.lan:80"):
        assert zconf.check_endpoint(good) == good
    for bad in ("127.0.0.1:7447", "udp/127.0.0.1:7447", "tcp/127.0.0.1", "tcp/127.0.0.1:0",
                "tcp/127.0.0.1:70000", "tcp/300.1.1.1:7447", "tcp/[zz]:1", "tcp/-a:1",
                "tcp/127.0.0.1:7447#iface=lo", "", None):
        with pytest.raises(InputError) as info:
            zconf.check_endpoint(bad)
        assert "\n" not in str(info.value)


def test_configs_have_scouting_off_and_explicit_endpoints() -> None:
    r = zconf.router_config(["tcp/127.0.0.1:7447"])
    c = zconf.client_config(["tcp/127.0.0.1:7447"], timeout_ms=500)
    for conf, mode in ((r, "router"), (c, "client")):
        assert conf.get_json("mode") == f'"{mode}"'
        assert conf.get_json("scouting/multicast/enabled") == "false"
        assert conf.get_json("scouting/gossip/enabled") == "false"
        assert conf.get_json("transport/shared_memory/enabled") == "false"
        assert conf.get_json("scouting/delay") == "0"
    assert c.get_json("listen/endpoints") == "[]"
    assert c.get_json("connect/endpoints") == '["tcp/127.0.0.1:7447"]'
    with pytest.raises(InputError):
        zconf.client_config([])
    with pytest.raises(InputError):
        zconf.router_config(["tcp/0.0.0.0"])


@pytest.mark.parametrize("name", ["zenoh-router.json5", "zenoh-node.json5",
                                  "zenohd-multihost.json5"])
def test_deploy_configs_load_with_scouting_off(name: str) -> None:
    conf = zconf.load_config(REPO / "deploy" / name)
    assert conf.get_json("scouting/multicast/enabled") == "false"
    assert conf.get_json("scouting/gossip/enabled") == "false"
    assert conf.get_json("scouting/delay") == "0"


def test_load_config_errors(tmp_path: Path) -> None:
    with pytest.raises(InputError):
        zconf.load_config(tmp_path / "none.json5")
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: ")
    with pytest.raises(InputError) as info:
        zconf.load_config(bad)
    assert "\n" not in str(info.value)


def test_free_port_is_bindable() -> None:
    port = zconf.free_port()
    assert 1024 <= port <= 65535
    # Bind it for real (no SO_REUSEADDR): this raises OSError if the port is in use.
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", port))
        assert sock.getsockname() == ("127.0.0.1", port)


# ------------------------------------------------------------------ real zenoh

def wait_until(event: threading.Event, action, timeout: float = 10.0) -> bool:
    """Repeat ``action`` until ``event`` is set (routes propagate asynchronously) or timeout."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        action()
        if event.wait(0.05):
            return True
    return False


def test_put_and_liveliness_through_embedded_router() -> None:
    with zconf.EmbeddedRouter() as router:
        assert zconf.check_endpoint(router.endpoint).startswith("tcp/127.0.0.1:")
        conf = zconf.client_config([router.endpoint], timeout_ms=5000)
        with zenoh.open(conf) as a, zenoh.open(zconf.client_config([router.endpoint])) as b:
            got: list[tuple[str, dict]] = []
            received = threading.Event()

            def on_rows(sample: zenoh.Sample) -> None:
                msg = wire.decode_or_drop(sample.payload.to_bytes(), "rows", drops,
                                          key=sample.key_expr, **LIMITS)
                if msg is not None:
                    got.append((str(sample.key_expr), msg))
                    received.set()

            drops = wire.DropCounter("test")
            sub = b.declare_subscriber(wire.kind_wildcard(RUN, "rows"), on_rows)
            payload = wire.encode(valid("rows"))
            assert wait_until(received, lambda: a.put(wire.rows_key(RUN, 1), payload))
            key, msg = got[0]
            assert wire.parse_id(key, "rows") == 1 and np.array_equal(msg["rows"], ROWS)
            a.put(wire.rows_key(RUN, 1), b"garbage")  # dropped and counted, the callback survives
            sub.undeclare()

            # Liveliness: a token declared by a, seen by b by query and by a history subscriber.
            token = a.liveliness().declare_token(wire.alive_key(RUN, "camnode", 1))
            found = threading.Event()

            def query() -> None:
                for reply in b.liveliness().get(wire.alive_wildcard(RUN), timeout=1.0):
                    if reply.ok is not None and wire.parse_role_id(reply.ok.key_expr) == (
                            "camnode", "1"):
                        found.set()

            assert wait_until(found, query)

            events: list[tuple[str, zenoh.SampleKind]] = []
            put_seen, delete_seen = threading.Event(), threading.Event()

            def on_alive(sample: zenoh.Sample) -> None:
                events.append((str(sample.key_expr), sample.kind))
                (put_seen if sample.kind == zenoh.SampleKind.PUT else delete_seen).set()

            lsub = b.liveliness().declare_subscriber(wire.alive_wildcard(RUN, "camnode"),
                                                     on_alive, history=True)
            assert put_seen.wait(10.0)  # history=True: the token existed before the subscriber
            token.undeclare()
            assert delete_seen.wait(10.0)
            assert events[0] == (wire.alive_key(RUN, "camnode", 1), zenoh.SampleKind.PUT)
            lsub.undeclare()
    assert router.session is None
