"""The wire (camsel.wire) and the Zenoh configs (camsel.zconf), including one real-zenoh round."""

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
REPO = Path(__file__).resolve().parents[1]


# ------------------------------------------------------------------ valid messages of every kind

def small_tree() -> dict:
    return {"n_cameras": 3, "first_level": "greedy", "cost": "quantity", "levels": [
        [{"children": [0, 2], "cameras": [0, 2], "score": 1.5},
         {"children": [1], "cameras": [1], "score": 0.0}],
        [{"children": [0, 1], "cameras": [0, 2, 1], "score": 0.25}]]}


def valid_messages() -> dict[str, dict]:
    """One valid message per kind for N=3 cameras, M=5 markers, V=13 voxels."""
    return {
        "frame": wire.make_frame(RUN, 4, np.arange(15.0).reshape(5, 3), due_ns=10, pace="realtime",
                                 stamps={"frame_pub": 7}),
        "blobs": wire.make_blobs(RUN, 4, 1, np.array([[1.0, 2.0], [3.0, 4.0]])),
        "table": wire.make_table(RUN, 4, 1, np.array([0, 3]), np.array([1.0, 0.5]), 1, 1),
        "voxels": wire.make_voxels(RUN, 2, np.arange(13) % 3 == 0),
        "row": wire.make_row(RUN, 4, 1, np.array([0.5, 0.0, 2.0]), "quality"),
        "tree": wire.make_tree(RUN, 4, small_tree(), missing=[2], disagreements=1),
        "ack": wire.make_ack(RUN, 4, 2, stamps={"tree_rx": 99}),
        "control": wire.make_control(RUN, "start", {"frames": 10}),
        "stats": wire.make_stats(RUN, {"drops": 0, "frames": 10}, cpu_s=1.25, cam=0),
    }


LIMITS = {"n_cameras": 3, "n_markers": 5, "n_voxels": 13, "run": RUN}


def check(msg: dict, kind: str, **limits) -> dict:
    """encode → decode_validated with the test limits."""
    return wire.decode_validated(wire.encode(msg), kind, **{**LIMITS, **limits})


def rejects(msg: dict, kind: str, **limits) -> WireError:
    with pytest.raises(WireError) as info:
        check(msg, kind, **limits)
    text = str(info.value)
    assert text and "\n" not in text
    return info.value


@pytest.mark.parametrize("kind", wire.KINDS)
def test_every_kind_round_trips_and_validates(kind: str) -> None:
    msg = valid_messages()[kind]
    out = check(msg, kind)
    assert out["v"] == wire.SCHEMA_VERSION and out["kind"] == kind and out["run"] == RUN
    for name, value in msg.items():
        if isinstance(value, np.ndarray):
            assert out[name].dtype == value.dtype and np.array_equal(out[name], value)
            assert out[name].flags.writeable
        else:
            assert out[name] == value


def test_voxels_are_packed_bits() -> None:
    vox = np.arange(13) % 3 == 0
    msg = check(wire.make_voxels(RUN, 2, vox), "voxels")
    assert msg["voxels"].dtype.str == "|u1" and msg["voxels"].shape == (2,)
    assert np.array_equal(wire.unpack_voxels(msg), vox)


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


def test_encode_normalises_byte_order_numpy_scalars_and_views() -> None:
    a = np.arange(6, dtype=">f8").reshape(2, 3)[:, ::2]  # big-endian, non-contiguous
    out = wire.decode(wire.encode({"a": a, "i": np.int64(3), "b": np.bool_(True)}))
    assert out["a"].dtype.str == "<f8" and np.array_equal(out["a"], a)
    assert out["i"] == 3 and type(out["i"]) is int and out["b"] is True


def test_array_map_layout_is_documented_form() -> None:
    raw = msgpack.unpackb(wire.encode({"a": np.array([1, 2], dtype="<i4")}), raw=False)
    assert raw["a"] == {"__nd__": True, "dtype": "<i4", "shape": [2],
                        "data": np.array([1, 2], dtype="<i4").tobytes()}


@pytest.mark.parametrize("bad", [np.array([1, 2], dtype=np.int16), np.array(["x"]),
                                 np.array([1 + 2j]), np.zeros((1,) * 5), object()])
def test_encode_refuses_what_the_wire_cannot_carry(bad) -> None:
    with pytest.raises(WireError):
        wire.encode({"a": bad})


def nd(dtype="<f8", shape=(2,), data=None) -> bytes:
    data = bytes(8 * 2) if data is None else data
    return msgpack.packb({"a": {"__nd__": True, "dtype": dtype, "shape": shape, "data": data}})


@pytest.mark.parametrize("payload", [
    b"", b"\xc1", b"\x91\x01", msgpack.packb([1, 2]), msgpack.packb(3), msgpack.packb({1: 2}),
    msgpack.packb({"a": 1}) + b"\x00",  # trailing bytes
    nd(dtype=">f8"), nd(dtype="<f2"), nd(dtype="|O"), nd(dtype=5), nd(shape=(3,)),
    nd(shape=(-1,)), nd(shape="2"), nd(shape=[2.0]), nd(shape=[1] * 5), nd(data="text"),
    nd(dtype="|b1", shape=(2,), data=b"\x00\x02"),
    msgpack.packb({"a": {"__nd__": True, "dtype": "<f8"}}),
    msgpack.packb({"a": {"__nd__": 1, "dtype": "<f8", "shape": [0], "data": b""}}),
    b"\xdb\xff\xff\xff\xff",  # str32 with a 4 GB length
    b"\x91" * 5000,  # nesting deeper than msgpack's stack
])
def test_decode_garbage_raises_wire_error(payload: bytes) -> None:
    with pytest.raises(WireError) as info:
        wire.decode(payload)
    assert str(info.value) and "\n" not in str(info.value)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=200), st.sampled_from(wire.KINDS))
def test_random_bytes_never_raise_anything_but_wire_error(payload: bytes, kind: str) -> None:
    try:
        wire.decode_validated(payload, kind, **LIMITS)
    except WireError as exc:
        assert exc.reason != "internal", exc


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(wire.KINDS), st.data())
def test_mutated_payloads_never_raise_anything_but_wire_error(kind: str, data) -> None:
    buf = bytearray(wire.encode(valid_messages()[kind]))
    for _ in range(data.draw(st.integers(1, 4))):
        i = data.draw(st.integers(0, len(buf) - 1))
        buf[i] = data.draw(st.integers(0, 255))
    cut = data.draw(st.integers(0, len(buf)))
    for payload in (bytes(buf), bytes(buf[:cut])):
        try:
            wire.decode_validated(payload, kind, **LIMITS)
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
@given(st.sampled_from(wire.KINDS), st.data(), JUNK)
def test_any_field_replaced_by_junk_gives_wire_error_or_valid(kind: str, data, junk) -> None:
    msg = valid_messages()[kind]
    field = data.draw(st.sampled_from(sorted(msg)))
    msg[field] = junk
    try:
        check(msg, kind)
    except WireError as exc:
        assert exc.reason != "internal", exc  # the safety net must not be what catches it


def with_(which: str, /, **fields) -> dict:
    msg = valid_messages()[which]
    msg.update(fields)
    return msg


def without(kind: str, field: str) -> dict:
    msg = valid_messages()[kind]
    del msg[field]
    return msg


@pytest.mark.parametrize(("kind", "msg", "reason"), [
    ("row", with_("row", v=2), "version"),
    ("row", with_("row", v=True), "version"),
    ("row", without("row", "v"), "version"),
    ("row", with_("row", kind="table"), "kind"),
    ("row", with_("row", run="other"), "run"),
    ("row", with_("row", run="a/b"), "run"),
    ("row", with_("row", cam=3), "range"),  # unknown camera id for N = 3
    ("row", with_("row", cam=-1), "range"),
    ("row", with_("row", cam=1.0), "field"),
    ("row", with_("row", frame=-2), "range"),
    ("row", with_("row", frame="4"), "field"),
    ("row", with_("row", row=np.array([0.5, 0.0])), "shape"),
    ("row", with_("row", row=np.array([[0.5, 0.0, 1.0]])), "shape"),
    ("row", with_("row", row=np.array([0.5, 0.0, np.nan])), "nonfinite"),
    ("row", with_("row", row=np.array([np.inf, 0.0, 1.0])), "nonfinite"),
    ("row", with_("row", row=np.array([-1.0, 0.0, 1.0])), "range"),
    ("row", with_("row", row=np.array([1.0, 0.5, 1.0])), "range"),  # diagonal not zero
    ("row", with_("row", row=np.array([1, 0, 1], dtype="<i8")), "dtype"),
    ("row", with_("row", row=[1.0, 0.0, 1.0]), "field"),  # a list of floats is not typed binary
    ("row", with_("row", cost="cheap"), "field"),
    ("row", with_("row", stamps={"bogus": 1}), "field"),
    ("row", with_("row", stamps={"row_pub": -5}), "field"),
    ("row", with_("row", stamps={"row_pub": 1.5}), "field"),
    ("row", with_("row", stamps=[]), "field"),
    ("frame", with_("frame", predictions=np.zeros((4, 3))), "shape"),  # M = 5 expected
    ("frame", with_("frame", predictions=np.full((5, 3), np.nan)), "nonfinite"),
    ("frame", with_("frame", predictions=np.zeros((5, 3), dtype="<f4")), "dtype"),
    ("frame", with_("frame", n_markers=4), "range"),
    ("frame", with_("frame", pace="fast"), "field"),
    ("frame", with_("frame", frame=-1), "range"),
    ("frame", with_("frame", cam=0), "range"),
    ("frame", without("frame", "due_ns"), "field"),
    ("blobs", with_("blobs", centroids=np.zeros((2, 3))), "shape"),
    ("blobs", with_("blobs", centroids=np.array([[np.inf, 0.0]])), "nonfinite"),
    ("table", with_("table", ids=np.array([0, 5])), "range"),  # unknown marker id for M = 5
    ("table", with_("table", ids=np.array([-1, 3])), "range"),
    ("table", with_("table", ids=np.array([3, 0])), "field"),
    ("table", with_("table", ids=np.array([3, 3])), "field"),
    ("table", with_("table", p=np.array([1.0])), "shape"),
    ("table", with_("table", p=np.array([1.0, 0.0])), "range"),
    ("table", with_("table", p=np.array([1.5, 0.5])), "range"),
    ("table", with_("table", p=np.array([1.0, np.nan])), "nonfinite"),
    ("table", with_("table", n_certain=4), "range"),  # 2 + 4 + 1 > 5 markers
    ("table", with_("table", n_probable=True), "field"),
    ("voxels", with_("voxels", n_voxels=12), "range"),
    ("voxels", with_("voxels", voxels=np.zeros(3, dtype=np.uint8)), "shape"),
    ("voxels", with_("voxels", voxels=np.array([0, 1], dtype=np.uint8)), "field"),  # padding
    ("voxels", with_("voxels", voxels=np.zeros(13, dtype=bool)), "dtype"),
    ("voxels", with_("voxels", frame=3), "range"),
    ("tree", with_("tree", missing=[3]), "field"),
    ("tree", with_("tree", missing=[2, 1]), "field"),
    ("tree", with_("tree", disagreements=-1), "range"),
    ("tree", with_("tree", tree={**small_tree(), "n_cameras": 4}), "range"),
    ("tree", with_("tree", tree={**small_tree(), "cost": "x"}), "field"),
    ("tree", with_("tree", tree={**small_tree(), "levels": []}), "field"),
    ("tree", with_("tree", tree={**small_tree(), "levels": small_tree()["levels"][:1]}), "field"),
    ("tree", with_("tree", tree={**small_tree(), "levels": [[
        {"children": [0, 1], "cameras": [0, 1], "score": 1.0},
        {"children": [1], "cameras": [1], "score": 0.0}]]}), "range"),  # not a partition
    ("tree", with_("tree", tree={**small_tree(), "levels": [[
        {"children": [0, 1, 2], "cameras": [0, 1, 2], "score": float("nan")}]]}), "range"),
    ("tree", with_("tree", tree="tree"), "field"),
    ("control", with_("control", cmd="reboot"), "field"),
    ("control", with_("control", args=[1]), "field"),
    ("stats", with_("stats", counters={"a": 1.5}), "field"),
    ("stats", with_("stats", cpu_s=float("inf")), "nonfinite"),
    ("stats", with_("stats", cpu_s=-1.0), "range"),
    ("ack", with_("ack", cam=-1), "range"),
])
def test_bad_messages_are_rejected_with_a_reason(kind: str, msg: dict, reason: str) -> None:
    assert rejects(msg, kind).reason == reason


def test_key_camera_must_match_payload_camera() -> None:
    err = rejects(valid_messages()["row"], "row", cam=2)
    assert "key camera" in str(err)


def test_limits_are_optional() -> None:
    for kind, msg in valid_messages().items():
        wire.decode_validated(wire.encode(msg), kind)


def test_extra_fields_are_ignored() -> None:
    check(with_("ack", future_field=[1, 2]), "ack")


def test_n_one_tree_is_valid() -> None:
    tree = {"n_cameras": 1, "first_level": "max", "cost": "static",
            "levels": [[{"children": [0], "cameras": [0], "score": 0}]]}
    check(wire.make_tree(RUN, -1, tree), "tree", n_cameras=1)


# ------------------------------------------------------------------ keys, stamps, drops

def test_keys() -> None:
    assert wire.frame_key(RUN) == "camsel/t1/frame"
    assert wire.blobs_key(RUN, 3) == "camsel/t1/blobs/3"
    assert wire.table_key(RUN, 0) == "camsel/t1/table/0"
    assert wire.row_key(RUN, np.int64(12)) == "camsel/t1/row/12"
    assert wire.voxels_key(RUN, 4) == "camsel/t1/voxels/4"
    assert wire.tree_key(RUN) == "camsel/t1/tree"
    assert wire.alive_key(RUN, "camnode", 7) == "camsel/t1/alive/camnode/7"
    assert wire.ack_key(RUN, 7) == "camsel/t1/ack/7"
    assert wire.control_key(RUN) == "camsel/t1/control"
    assert wire.stats_key(RUN, "sim", 0) == "camsel/t1/stats/sim/0"
    assert wire.run_wildcard(RUN) == "camsel/t1/**"
    assert wire.table_wildcard(RUN) == "camsel/t1/table/*"
    assert wire.row_wildcard(RUN) == "camsel/t1/row/*"
    assert wire.blobs_wildcard(RUN) == "camsel/t1/blobs/*"
    assert wire.voxels_wildcard(RUN) == "camsel/t1/voxels/*"
    assert wire.ack_wildcard(RUN) == "camsel/t1/ack/*"
    assert wire.alive_wildcard(RUN) == "camsel/t1/alive/**"
    assert wire.alive_wildcard(RUN, "camnode") == "camsel/t1/alive/camnode/*"
    assert wire.stats_wildcard(RUN) == "camsel/t1/stats/**"
    for bad in ("", "a/b", "a*", "$x", "a b", "x" * 65, 3):
        with pytest.raises(InputError):
            wire.frame_key(bad)
    for bad_cam in (-1, True, 1.0, "3"):
        with pytest.raises(InputError):
            wire.row_key(RUN, bad_cam)
    with pytest.raises(InputError):
        wire.alive_key(RUN, "router", 0)


def test_parse_cam_and_role_id() -> None:
    for cam in (0, 9, 499):
        for key in (wire.blobs_key(RUN, cam), wire.table_key(RUN, cam), wire.row_key(RUN, cam),
                    wire.voxels_key(RUN, cam), wire.ack_key(RUN, cam)):
            assert wire.parse_cam(key) == cam
            assert wire.parse_cam(zenoh.KeyExpr(key)) == cam
    for bad in ("camsel/t1/row/-1", "camsel/t1/row/01", "camsel/t1/row/x", "camsel/t1/row/1/2",
                "other/t1/row/1", "camsel/t1/tree", "camsel/t1/frame/1", "camsel/t1/row/",
                "camsel/t1/row/99999999999", ""):
        with pytest.raises(WireError):
            wire.parse_cam(bad)
    assert wire.parse_role_id(wire.alive_key(RUN, "camnode", 5)) == ("camnode", "5")
    assert wire.parse_role_id(wire.stats_key(RUN, "coordinator", 0)) == ("coordinator", "0")
    with pytest.raises(WireError):
        wire.parse_role_id("camsel/t1/alive/router/0")


def test_stamp_uses_the_chosen_clock() -> None:
    msg = wire.make_ack(RUN, 0, 0)
    try:
        wire.set_clock("wall")
        t = wire.stamp(msg, "tree_rx")
        assert msg["stamps"]["tree_rx"] == t and abs(t - time.time_ns()) < 10**9
        wire.set_clock("monotonic")
        assert wire.get_clock() == "monotonic"
        t = wire.stamp(msg, "tree_rx")
        assert abs(t - time.monotonic_ns()) < 10**9
    finally:
        wire.set_clock("monotonic")
    with pytest.raises(ValueError):
        wire.stamp(msg, "nope")
    with pytest.raises(InputError):
        wire.set_clock("gps")
    check(msg, "ack")


def test_drop_counter_counts_and_logs_first_few(caplog: pytest.LogCaptureFixture) -> None:
    drops = wire.DropCounter("test", log_first=2)
    with caplog.at_level(logging.WARNING, logger="test"):
        for _ in range(5):
            drops.drop("row/shape", "detail")
        drops.drop("tree/run")
    assert drops.as_dict() == {"row/shape": 5, "tree/run": 1}
    assert drops.count("row/shape") == 5 and drops.count("x") == 0 and drops.total == 6
    assert len(caplog.records) == 3


def test_decode_or_drop() -> None:
    drops = wire.DropCounter("test")
    good = wire.encode(valid_messages()["row"])
    assert wire.decode_or_drop(good, "row", drops, key=wire.row_key(RUN, 1), **LIMITS) is not None
    assert wire.decode_or_drop(good, "row", drops, key=wire.row_key(RUN, 2), **LIMITS) is None
    assert wire.decode_or_drop(good, "row", drops, key="camsel/t1/row/x", **LIMITS) is None
    assert wire.decode_or_drop(b"junk", "row", drops) is None
    assert drops.as_dict() == {"row/range": 1, "row/key": 1, "row/decode": 1}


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

            def on_row(sample: zenoh.Sample) -> None:
                msg = wire.decode_or_drop(sample.payload.to_bytes(), "row", drops,
                                          key=sample.key_expr, **LIMITS)
                if msg is not None:
                    got.append((str(sample.key_expr), msg))
                    received.set()

            drops = wire.DropCounter("test")
            sub = b.declare_subscriber(wire.row_wildcard(RUN), on_row)
            payload = wire.encode(valid_messages()["row"])
            assert wait_until(received, lambda: a.put(wire.row_key(RUN, 1), payload))
            key, msg = got[0]
            assert wire.parse_cam(key) == 1 and np.array_equal(msg["row"], [0.5, 0.0, 2.0])
            a.put(wire.row_key(RUN, 1), b"garbage")  # dropped and counted, the callback survives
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
