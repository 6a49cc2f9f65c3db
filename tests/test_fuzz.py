"""Bad input on every key the processes listen to: nothing crashes, every drop is counted by reason.

Unit level: for every kind a process receives, malformed payloads (random bytes, truncated msgpack,
valid msgpack of wrong types, wrong shapes, NaN/inf, unknown ids, another run, frames out of range,
oversize) go through ``wire.decode_or_drop`` as a receiver calls it: it returns None, counts one
drop ``<kind>/<reason>`` and never raises. Integration: a real take while a hostile client on the
same router (no credentials) publishes garbage, replays of earlier frames' real messages and a
flood on every such key; the take's trees equal the offline run's and the drops are in
results.json. And a second run with the same run id on the same router is refused.
"""

from __future__ import annotations

import asyncio
import contextlib
import io
import json
import os
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
import zenoh
from hypothesis import given, settings
from hypothesis import strategies as st

from camsel import topology, wire
from camsel.rigio import load_rig
from camsel.zconf import EmbeddedRouter, client_config
from coordinator.tree import association_tree
from sim.simulate import RunParams, simulate_frames

RUN, N, M, V = "fz1", 6, 40, 100


def valid_cases() -> dict[str, tuple[dict, str | None, dict]]:
    """kind → (a valid message, the key it arrives on (per-host kinds), the receiver's limits)."""
    rng = np.random.default_rng(0)
    C = np.triu(rng.random((N, N)), 1)
    rows = rng.random((1, N))
    rows[0, 2] = 0.0
    report = wire.make_report(RUN, "camnode", 2, {"frames": 3}, 1.5, 20.0, ["frame_rx", "tree_rx"],
                              [0, 1, 2], [[5, 6], [7, 0], [8, 9]])
    return {
        "frame": (wire.make_frame(RUN, 5, M, 10, 1000, "lockstep", {"frame_pub": 7}), None, {}),
        "input": (wire.make_input(RUN, 5, [2, 3], rng.random((M, 3)), [0, 2, 3],
                                  rng.random((3, 2)) * 1000, 10, 1000, "lockstep"),
                  wire.input_key(RUN, 2), {"n_cameras": N}),
        "tables": (wire.make_tables(RUN, 5, [1], [(np.array([0, 4, 9]), np.array([1.0, 0.5, 0.25]))],
                                    [1], [2], 10, 1000, {"table_pub": 9}),
                   wire.tables_key(RUN, 1), {"n_cameras": N, "n_markers": M}),
        "bundle": (wire.make_bundle(RUN, 5, 0, [1, 3], [(np.array([1, 5]), np.array([0.5, 1.0])),
                                                       (np.array([0]), np.array([0.125]))],
                                    [0, 1], [1, 0], [100, 200], 10, 1000),
                   wire.bundle_key(RUN, 0), {"n_cameras": N, "n_markers": M}),
        "rows": (wire.make_rows(RUN, 5, [2], rows, "quantity", 10, 1000), wire.rows_key(RUN, 2),
                 {"n_cameras": N}),
        "tree": (wire.make_tree(RUN, 5, association_tree(C + C.T), missing=[1], due_ns=10,
                                budget_ns=1000), None, {"n_cameras": N}),
        "control": (wire.make_control(RUN, "stop"), None, {}),
        "host": (wire.make_host(RUN, [2, 3], [0, 1, 4]), wire.host_key(RUN, 2), {"n_cameras": N}),
        "voxels": (wire.make_voxels(RUN, 2, np.arange(V) % 3 == 0), wire.voxels_key(RUN, 2),
                   {"n_cameras": N, "n_voxels": V}),
        "stats": (report, None, {"n_cameras": N}),
        "scene": (scene_case(rng, C), None, {"n_cameras": N, "n_markers": M}),
        "points": (wire.make("points", RUN, 5, n_cameras=N, mode="geometry",
                             points=rng.random((3, 3)), n_rays=[2, 3, 6], residual_mm=[0.5, 0, 1],
                             ray_tests=40, reconstruct_ms=0.25, missing=[4]),
                   None, {"n_cameras": N}),
    }


def scene_case(rng: np.random.Generator, C: np.ndarray) -> dict:
    """A scene reply with its rig: the sim's own builder on a random frame of a 6-camera rig."""
    from sim.evaluate import evaluate_tree
    from sim.frames import rig_rng
    from sim.node import scene_message
    from sim.rig import generate_rig
    observed = rng.random((N, M)) < 0.3
    tree = association_tree(C + C.T)
    evaluation = evaluate_tree(tree, observed, 2)
    return scene_message(RUN, (5, tree, observed, rng.random((M, 3)), evaluation), 2,
                         generate_rig(N, rig_rng(0)))


CASES = valid_cases()


def received_kinds() -> set[str]:
    """Every message kind some process takes in by a put or a query reply (camsel.topology)."""
    return {r.kind for r in topology.ROUTES if r.receivers and r.kind in wire.KINDS}


def drop_one(kind: str, payload: bytes) -> tuple[dict | None, wire.DropCounter]:
    """``payload`` through decode_or_drop as a receiver of ``kind`` calls it."""
    _, key, limits = CASES[kind]
    drops = wire.DropCounter("fuzz", log_first=0)
    out = wire.decode_or_drop(payload, kind, drops, key=key, run=RUN, **limits)
    return out, drops


def assert_dropped(kind: str, payload: bytes, reason: str | None = None) -> str:
    """Dropped, counted once under ``<kind>/...`` (and ``reason`` if given); returns the reason."""
    out, drops = drop_one(kind, payload)
    assert out is None, (kind, payload[:80])
    (got,) = drops.as_dict()  # one reason, counted once
    assert drops.total == 1 and got.startswith(f"{kind}/"), got
    if reason is not None:
        assert got == f"{kind}/{reason}", got
    return got


def test_cases_cover_every_received_kind_and_are_valid() -> None:
    assert received_kinds() <= set(CASES)
    assert set(CASES) == set(wire.KINDS)
    for kind, (msg, _key, _limits) in CASES.items():
        out, drops = drop_one(kind, wire.encode(msg))
        assert out is not None and drops.total == 0, (kind, drops.as_dict())


KINDS = sorted(CASES)


@pytest.mark.parametrize("kind", KINDS)
def test_truncated_payloads_are_dropped(kind: str) -> None:
    payload = wire.encode(CASES[kind][0])
    cuts = sorted({*range(0, min(len(payload), 64)), *range(0, len(payload), max(1, len(payload) // 97))})
    for k in cuts:
        assert_dropped(kind, payload[:k], "decode")
    assert_dropped(kind, payload + b"\x00", "decode")  # trailing bytes


@pytest.mark.parametrize("kind", KINDS)
def test_msgpack_that_is_not_a_message_is_dropped(kind: str) -> None:
    for obj in (None, 1, -1.5, "frame", b"\x00" * 8, [1, 2, 3], [], {1: 2}, {"v": 2}, {}):
        assert_dropped(kind, msgpack.packb(obj, use_bin_type=True))
    assert_dropped(kind, b"\xc1", "decode")  # a byte msgpack never uses
    assert_dropped(kind, msgpack.packb({"v": 2, "kind": kind, "x": msgpack.ExtType(7, b"abc")}),
                   "decode")


def wrong_types(value: Any) -> list[Any]:
    """Values of another type than ``value`` that no field of that type accepts."""
    if isinstance(value, np.ndarray):
        other = "<i8" if value.dtype.str != "<i8" else "<f8"
        return [value.tolist(), "x", None, value.astype(other), value.astype("<f4")]
    if isinstance(value, bool):
        return ["x", None, [1]]
    if isinstance(value, int):
        return ["1", None, 1.5, True, [value], {"a": 1}]
    if isinstance(value, float):
        return ["1.0", None, True, [value]]
    if isinstance(value, str):
        return [1, None, [value], b"bin"]
    if isinstance(value, list):
        return ["x", 3, None, {"a": 1}, [*value, "x"] if value else ["x"]]
    if isinstance(value, dict):
        return ["x", 3, None, [1, 2]]
    raise AssertionError(type(value))


@pytest.mark.parametrize("kind", KINDS)
def test_every_field_of_a_wrong_type_is_dropped(kind: str) -> None:
    msg = CASES[kind][0]
    seen = set()
    for field, value in msg.items():
        for bad in wrong_types(value):
            seen.add(assert_dropped(kind, wire.encode({**msg, field: bad})))
    # the reasons name what was wrong (type, dtype, or for the envelope its own reason)
    assert {f"{kind}/field", f"{kind}/version", f"{kind}/kind", f"{kind}/run"} <= seen, seen


ENVELOPE = ("v", "kind", "run", "frame", "cam", "stamps")
REQUIRED = {  # the body fields docs/protocol.md §4 lists (a stats without "role" is no report)
    "frame": ("n_markers", "pace", "due_ns", "budget_ns"),
    "input": ("cams", "predictions", "centroids", "offsets", "pace", "due_ns", "budget_ns"),
    "tables": ("cams", "ids", "p", "offsets", "n_certain", "n_probable", "due_ns", "budget_ns"),
    "bundle": ("cams", "ids", "p", "offsets", "n_certain", "n_probable", "table_pub", "due_ns",
               "budget_ns"),
    "rows": ("cams", "rows", "cost", "due_ns", "budget_ns"),
    "host": ("cams", "needs"),
    "voxels": ("n_voxels", "voxels"),
    "tree": ("tree", "missing", "disagreements", "due_ns", "budget_ns"),
    "control": ("cmd", "args"),
    "stats": ("counters", "cpu_s", "ident", "rss_mb", "stages", "frames", "table"),
    "scene": ("n_cameras", "rays", "truth", "seen_by", "status", "levels", "reconstructable"),
    "points": ("n_cameras", "mode", "points", "n_rays", "residual_mm", "ray_tests",
               "reconstruct_ms", "missing"),
}


@pytest.mark.parametrize("kind", KINDS)
def test_every_required_field_missing_is_dropped(kind: str) -> None:
    msg = CASES[kind][0]
    for field in ENVELOPE + REQUIRED[kind]:
        assert field in msg, field
        assert_dropped(kind, wire.encode({k: v for k, v in msg.items() if k != field}))


@pytest.mark.parametrize("kind", KINDS)
def test_arrays_of_a_wrong_shape_are_dropped(kind: str) -> None:
    msg = CASES[kind][0]
    arrays = [f for f, v in msg.items() if isinstance(v, np.ndarray)]
    for field in arrays:
        a = msg[field]
        for bad in (a.reshape(-1, 1) if a.ndim == 1 else a.reshape(-1), a[None],
                    np.zeros((0,) * a.ndim + (1,), a.dtype)):
            assert_dropped(kind, wire.encode({**msg, field: bad}))


FLOAT_ARRAYS = [(k, f) for k in KINDS for f, v in CASES[k][0].items()
                if isinstance(v, np.ndarray) and v.dtype.kind == "f" and v.size]


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
@pytest.mark.parametrize(("kind", "field"), FLOAT_ARRAYS)
def test_nan_and_inf_in_float_arrays_are_dropped(kind: str, field: str, bad: float) -> None:
    msg = CASES[kind][0]
    for where in (0, -1):
        a = msg[field].copy()
        a.reshape(-1)[where] = bad
        assert assert_dropped(kind, wire.encode({**msg, field: a})) in (
            f"{kind}/nonfinite", f"{kind}/range")  # p's (0, 1] check is what NaN fails


def test_nan_and_inf_in_float_scalars_are_dropped() -> None:
    for bad in (float("nan"), float("inf"), -float("inf")):
        for field in ("cpu_s", "rss_mb"):
            assert_dropped("stats", wire.encode({**CASES["stats"][0], field: bad}), "nonfinite")
        tree = json.loads(json.dumps(CASES["tree"][0]["tree"]))
        tree["levels"][0][0]["score"] = bad
        assert_dropped("tree", wire.encode({**CASES["tree"][0], "tree": tree}), "range")


@pytest.mark.parametrize("kind", KINDS)
def test_unknown_ids_another_run_and_frames_out_of_range_are_dropped(kind: str) -> None:
    msg, key, _ = CASES[kind]
    for cam in (N, 10**6, -2, 2**63 - 1):
        assert_dropped(kind, wire.encode({**msg, "cam": cam}), "range")
    for run in ("fz2", "", "a/b", "x" * 65):
        assert_dropped(kind, wire.encode({**msg, "run": run}), "run")
    for frame in (-2, -10**9, 2**63, 2**64 - 1):  # before the first frame; past int64
        assert_dropped(kind, wire.encode({**msg, "frame": frame}), "range")
    if "cams" in msg and msg["cams"]:
        cams = sorted({*msg["cams"], N + 3})
        assert_dropped(kind, wire.encode({**msg, "cams": cams}))
    if key is not None:  # the payload of another host than its key says
        drops = wire.DropCounter(log_first=0)
        assert wire.decode_or_drop(wire.encode(msg), kind, drops, key=key.rsplit("/", 1)[0] + "/5",
                                   run=RUN, **CASES[kind][2]) is None
        assert drops.as_dict() == {f"{kind}/range": 1}
        for bad_key in (key + "/x", key.rsplit("/", 1)[0] + "/01", "camsel/fz1/other/2"):
            drops = wire.DropCounter(log_first=0)
            assert wire.decode_or_drop(wire.encode(msg), kind, drops, key=bad_key, run=RUN,
                                       **CASES[kind][2]) is None
            assert drops.as_dict() == {f"{kind}/key": 1}


def test_ids_out_of_range_inside_bodies_are_dropped() -> None:
    t = CASES["tables"][0]
    assert_dropped("tables", wire.encode({**t, "ids": np.array([0, 4, M])}), "range")
    assert_dropped("tables", wire.encode({**t, "ids": np.array([-1, 4, 9])}), "range")
    tree = CASES["tree"][0]
    assert_dropped("tree", wire.encode({**tree, "missing": [N]}), "field")
    assert_dropped("tree", wire.encode({**tree, "tree": {**tree["tree"], "n_cameras": N + 1}}),
                   "range")
    # a receiver without an N limit: a huge n_cameras is refused without building anything of it
    huge = {**tree["tree"], "n_cameras": 10**15}
    with pytest.raises(wire.WireError) as err:
        wire.check_tree(huge)
    assert err.value.reason == "range"
    h = CASES["host"][0]
    assert_dropped("host", wire.encode({**h, "needs": [0, 1, N]}), "range")
    v = CASES["voxels"][0]
    assert_dropped("voxels", wire.encode({**v, "n_voxels": V + 1}), "range")


@pytest.mark.parametrize("kind", KINDS)
def test_oversize_payloads_are_dropped_unread(kind: str) -> None:
    msg = CASES[kind][0]
    limit = wire.max_payload(kind, N)
    assert len(wire.encode(msg)) <= limit
    pad = limit - len(wire.encode({**msg, "pad": b""})) + 1  # one byte over, once framed
    big = wire.encode({**msg, "pad": b"\x00" * max(0, pad)})
    while len(big) <= limit:  # the bin header may grow by a few bytes
        pad += 1
        big = wire.encode({**msg, "pad": b"\x00" * pad})
    assert_dropped(kind, big, "oversize")
    # at the limit, a payload with an unknown extra field is a message like any other
    if kind != "stats":
        fit = wire.encode({**msg, "pad": b"\x00" * max(0, pad - (len(big) - limit))})
        assert len(fit) <= limit
        out, drops = drop_one(kind, fit)
        assert out is not None and drops.total == 0


def test_payload_limits_hold_the_largest_legitimate_messages() -> None:
    """At the rig size the limits are made for, what the processes send fits."""
    n = wire.MAX_CAMERAS
    rng = np.random.default_rng(1)
    C = np.triu(rng.random((n, n)), 1)
    for first in ("greedy", "max"):
        tree = wire.make_tree(RUN, 10**9, association_tree(C + C.T, first), missing=range(n),
                              due_ns=2**62, budget_ns=2**62)
        assert len(wire.encode(tree)) <= wire.max_payload("tree", n)
    rows = wire.make_rows(RUN, 10**9, range(n), rng.random((n, n)), "quality", 2**62, 2**62)
    assert len(wire.encode(rows)) <= wire.max_payload("rows", n)
    k, m = 6, wire.MAX_MARKERS  # every marker in every table of a small rig
    ids = np.arange(m)
    tables = wire.make_tables(RUN, 10**9, range(k), [(ids, np.full(m, 0.5))] * k, [0] * k, [0] * k,
                              2**62, 2**62, {s: 2**62 for s in wire.STAGES})
    assert len(wire.encode(tables)) <= wire.max_payload("tables", k)
    inp = wire.make_input(RUN, 10**9, range(k), rng.random((m, 3)), np.arange(k + 1) * wire.MAX_BLOBS,
                          rng.random((k * wire.MAX_BLOBS, 2)), 2**62, 2**62)
    assert len(wire.encode(inp)) <= wire.max_payload("input", k)
    vox = wire.make_voxels(RUN, n - 1, np.ones(wire.MAX_VOXELS, bool))
    assert len(wire.encode(vox)) <= wire.max_payload("voxels", n)
    assert all(wire.max_payload(kind) <= wire.MAX_PAYLOAD for kind in wire.KINDS)


@settings(max_examples=300, deadline=None)
@given(kind=st.sampled_from(KINDS), data=st.binary(max_size=2048))
def test_random_bytes_are_dropped(kind: str, data: bytes) -> None:
    assert_dropped(kind, data)


@settings(max_examples=300, deadline=None)
@given(kind=st.sampled_from(KINDS), flips=st.lists(st.tuples(st.integers(0, 10**6),
                                                             st.integers(0, 255)), min_size=1,
                                                   max_size=8))
def test_corrupted_real_payloads_never_raise(kind: str, flips: list[tuple[int, int]]) -> None:
    """Bytes of a real message overwritten at random: either still a valid message (a changed
    number, say), or one counted drop; never an exception."""
    payload = bytearray(wire.encode(CASES[kind][0]))
    for at, byte in flips:
        payload[at % len(payload)] = byte
    out, drops = drop_one(kind, bytes(payload))
    if out is None:
        assert drops.total == 1 and next(iter(drops.as_dict())).startswith(f"{kind}/")
    else:
        assert drops.total == 0
        wire.validate(out, kind, run=RUN, **CASES[kind][2])  # it really is a valid message


# --------------------------------------------------------------------------------------------
# integration: a hostile client during a real take

def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(") ", 1)[1][0] != "Z"
    except (ProcessLookupError, OSError):
        return False


async def run_launch(out: Path, *args: str, timeout: float = 120.0, on_ready=None
                     ) -> tuple[int, str, str]:
    """`camsel launch ... --out OUT`: (exit code, stdout, stderr); every child it started is gone
    afterwards (killed and reported if not). ``on_ready`` runs once launch says all are ready."""
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "camsel_cli.cli", "launch", *args, "--out", str(out),
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE, start_new_session=True)
    err_lines: list[bytes] = []
    try:
        if on_ready is not None:
            while line := await asyncio.wait_for(proc.stderr.readline(), timeout):
                err_lines.append(line)
                if b"ready in" in line:
                    await on_ready()
                    break
        stdout, rest = await asyncio.wait_for(proc.communicate(), timeout)
    except BaseException:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGTERM)  # launch stops its children on SIGTERM
        await asyncio.wait_for(proc.wait(), 30)
        raise
    finally:
        pids = out / "pids.json"
        if pids.exists():
            left = {n: p for n, p in json.loads(pids.read_text()).items() if _alive(p)}
            for p in left.values():
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p, signal.SIGKILL)
            assert not left, f"processes left running after launch: {sorted(left)}"
    return proc.returncode, stdout.decode(), (b"".join(err_lines) + rest).decode()


def simulate_json(args: list[str]) -> dict:
    """`camsel simulate --json` in-process, without the rays' matching (its levels and trees
    are what a take is compared with)."""
    from camsel_cli.cli import main
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert main(["simulate", "--json", "--match", "off", *args]) == 0
    return json.loads(buf.getvalue())


def canon(x: Any) -> str:
    return json.dumps(x, sort_keys=True)


def offline_trees(out: Path) -> list[dict]:
    full = json.loads((out / "results.json").read_text())
    return [r.tree for r in simulate_frames(RunParams(**full["params"]), load_rig(out / "rig.json"))]


def listened_keys(run: str, n: int, exchange: str) -> list[tuple[str, str]]:
    """(kind, key) of every put a process of this run subscribes to (camsel.topology), one host
    per camera (one camera per process)."""
    out = []
    for r in topology.routes(exchange):
        if r.how != "put" or not r.receivers:
            continue
        if "<host>" in r.key:
            out += [(r.kind, f"camsel/{run}/{r.key.replace('<host>', str(h))}") for h in range(n)]
        else:
            out.append((r.kind, f"camsel/{run}/{r.key}"))
    return out


class Hostile:
    """A plain Zenoh client on the take's router: records the run's real messages, and publishes
    garbage, replays of earlier frames' real messages and a short flood on every listened key;
    answers the start-up queries (host, voxels, stats) with garbage too."""

    def __init__(self, endpoint: str, run: str, n: int, exchange: str,
                 future: tuple[str, ...] = ("rows", "tables", "bundle", "tree")) -> None:
        self.run, self.n, self.future = run, n, future
        self.keys = listened_keys(run, n, exchange)
        self.stop = threading.Event()
        self.captured: dict[str, list[tuple[int, bytes]]] = {}  # key → [(frame, payload)]
        self.newest_tree = -1
        self.sent = {"garbage": 0, "replay": 0, "future": 0, "flood": 0, "replies": 0}
        self.lock = threading.Lock()
        self.session = zenoh.open(client_config([endpoint]))
        self.decls = [self.session.declare_subscriber(wire.run_wildcard(run), self._capture)]
        for kind in ("host", "voxels"):
            self.decls.append(self.session.declare_queryable(
                wire.kind_wildcard(run, kind), self._answer))
        self.decls.append(self.session.declare_queryable(wire.stats_wildcard(run), self._answer))
        self.thread = threading.Thread(target=self._attack, daemon=True)

    def _capture(self, sample: zenoh.Sample) -> None:
        key, payload = str(sample.key_expr), sample.payload.to_bytes()
        kind = key.split("/")[2] if key.count("/") >= 2 else ""
        if kind not in wire.KINDS:
            return
        try:  # the real messages only: our own garbage must not move newest_tree
            msg = wire.validate(wire.decode(payload), kind, run=self.run)
        except wire.WireError:
            return
        frame = msg["frame"]
        if frame < 0:
            return
        with self.lock:
            if msg.get("kind") == "tree":
                self.newest_tree = max(self.newest_tree, frame)
            if msg.get("kind") != "control":  # a replayed stop would end the take: not garbage
                self.captured.setdefault(key, []).append((frame, payload))
                del self.captured[key][:-4]

    def _answer(self, query: zenoh.Query) -> None:
        key = str(query.key_expr).replace("*", "0")
        for payload in (b"\xc1garbage", msgpack.packb({"v": 2, "kind": "host"}), b""):
            with contextlib.suppress(Exception):
                query.reply(key, payload)
        self.sent["replies"] += 1

    def garbage(self, kind: str, key: str, i: int, big: bool = False) -> bytes:
        """A malformed payload for ``key``, a different flavour each time (``big``: one byte
        above the kind's size limit)."""
        msg = dict(CASES[kind][0], run=self.run)
        flavours = [
            lambda: os.urandom(1 + i % 200),
            lambda: wire.encode(msg)[: 5 + i % 20],
            lambda: wire.encode({**msg, "frame": "five"}),
            lambda: wire.encode({**msg, "cam": 10**6}),
            lambda: wire.encode({**msg, "run": "someone-else"}),
            lambda: wire.encode({**msg, "v": 1}),
            lambda: wire.encode({**msg, "frame": -7}),
            lambda: wire.encode({**msg, "frame": 2**64 - 1}),
            lambda: msgpack.packb([1, 2, 3]),
            # NaN in every array (a kind without arrays: a bad stamp instead; never a valid message)
            lambda: wire.encode({**msg, **{f: np.full(3, np.nan) for f, v in msg.items()
                                           if isinstance(v, np.ndarray)}}
                                if any(isinstance(v, np.ndarray) for v in msg.values())
                                else {**msg, "stamps": {"frame_pub": -1}}),
        ]
        if big or i % 40 == 7:  # now and then one byte above the limit (MBs for input, tables)
            return b"\x00" * (wire.max_payload(kind, self.n) + 1)
        return flavours[i % len(flavours)]()

    def _attack(self) -> None:
        # REMOTE: our own puts never reach our capture (a replay a million frames ahead would
        # otherwise pass for the newest tree)
        pubs = {key: self.session.declare_publisher(key, allowed_destination=zenoh.Locality.REMOTE)
                for _, key in self.keys}
        i = 0
        flood_until = None
        big_once = False  # one oversize round once trees flow: every receiver is subscribed
        while not self.stop.is_set():
            with self.lock:
                big = not big_once and self.newest_tree >= 1
            big_once |= big
            for kind, key in self.keys:
                if big:  # blocking, not dropped if the queue is full of the MBs just sent
                    self.session.put(key, self.garbage(kind, key, i, big),
                                     congestion_control=zenoh.CongestionControl.BLOCK,
                                     allowed_destination=zenoh.Locality.REMOTE)
                else:
                    pubs[key].put(self.garbage(kind, key, i, big))
                self.sent["garbage"] += 1
            with self.lock:  # replays of frames whose tree is out: every receiver is past them
                # per key, one of its last few messages (in turn) of a frame already done
                old = [(k, done[i % len(done)]) for k, caps in self.captured.items()
                       if (done := [p for f, p in caps if f < self.newest_tree])]
                newest = self.newest_tree
            for key, payload in old:
                if key in pubs:
                    pubs[key].put(payload)
                    self.sent["replay"] += 1
                    msg = wire.decode(payload)
                    if msg["kind"] in self.future:  # the same, a million frames ahead
                        pubs[key].put(wire.encode({**msg, "frame": msg["frame"] + 10**6}))
                        self.sent["future"] += 1
            if newest >= 5 and flood_until is None:
                flood_until = time.monotonic() + 0.3
            if flood_until is not None and time.monotonic() < flood_until:
                junk = b"\xc1" * 64
                for _ in range(200):  # a short flood of small garbage on every key
                    for _, key in self.keys:
                        pubs[key].put(junk)
                        self.sent["flood"] += 1
            i += 1
            self.stop.wait(0.02)
        for p in pubs.values():
            p.undeclare()

    def __enter__(self) -> Hostile:
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        self.thread.join(20)
        for d in self.decls:
            with contextlib.suppress(Exception):
                d.undeclare()
        self.session.close()


def drop_reasons(full: dict) -> dict[str, int]:
    """A take's results.json drops summed by reason over every process."""
    reasons: dict[str, int] = {}
    for by_reason in full["drops"]["by_process"].values():
        for r, c in by_reason.items():
            reasons[r] = reasons.get(r, 0) + c
    return reasons


@pytest.mark.integration
@pytest.mark.parametrize("exchange", ["mesh", "forward"])
async def test_hostile_client_during_a_take(tmp_path: Path, exchange: str) -> None:
    run = f"fuzz-{exchange}"
    n, frames = 6, 25
    args = ["--cameras", str(n), "--markers", "60", "--frames", str(frames), "--cost", "quantity",
            "--seed", "7"]
    t0 = time.monotonic()
    with EmbeddedRouter() as router, Hostile(router.endpoint, run, n, exchange) as hostile:
        code, out, err = await run_launch(
            tmp_path, *args, "--pace", "lockstep", "--run-id", run, "--exchange", exchange,
            "--router", router.endpoint, "--insecure", "--tree-timeout", "10", "--startup-timeout", "30",
            "--restart", "never", "--save-trees", "--reconstruct", "geometry", "--json", timeout=60)
    assert code == 0, err[-3000:]
    assert time.monotonic() - t0 < 60
    got = json.loads(out)
    full = json.loads((tmp_path / "results.json").read_text())
    assert not full.get("faults", {}).get("exits"), full.get("faults")  # every process exited 0
    assert min(hostile.sent.values()) > 0, hostile.sent
    # the take is the offline run's: same scores, same trees, every frame whole
    want = simulate_json(args)
    assert canon(got["levels"]) == canon(want["levels"])
    assert [canon(t) for t in full["trees"]] == [canon(t) for t in offline_trees(tmp_path)]
    assert full["latency"]["take"]["kept"] == frames, full["latency"]["take"]
    assert full["reconstruction"]["frames"] == frames  # every frame's points, forged ones refused
    # every attacked kind shows up as counted drops in results.json, by reason
    reasons = drop_reasons(full)
    attacked = {kind for kind, _ in hostile.keys}
    unread = {"tree", "bundle", "points"}  # taken only from the coordinator's session: unread
    for kind in attacked - unread:
        for why in ("decode", "oversize", "run", "range", "version", "field"):
            assert reasons.get(f"{kind}/{why}", 0) > 0, (kind, why, sorted(reasons))
    for kind in attacked & unread:
        assert reasons.get(f"{kind}/wrong_sender", 0) > 0, (kind, sorted(reasons))
    # replays of finished frames: dropped as late / stale / unexpected, never taken; the same a
    # million frames ahead: dropped as from the future (the sim's frame and input messages set
    # the frame clock: forging those is for access control)
    assert reasons.get("rows/late", 0) > 0 and reasons.get("tree/wrong_sender", 0) > 0, reasons
    assert reasons.get("rows/unknown-frame", 0) > 0 and reasons.get("tables/future", 0) > 0, reasons
    if exchange == "forward":
        assert reasons.get("bundle/wrong_sender", 0) > 0, reasons
    assert full["drops"]["total"] == sum(reasons.values())
    (tmp_path / "fuzz-reasons.json").write_text(json.dumps(reasons, indent=1, sort_keys=True))


@pytest.mark.integration
async def test_second_run_with_the_same_run_id_is_refused(tmp_path: Path) -> None:
    """While a take runs, `camsel launch` with its run id on its router exits 2 at once, as does
    each node started by hand with that run id; the first take's result is the offline run's."""
    run, n, frames = "dup-run", 4, 50
    args = ["--cameras", str(n), "--markers", "40", "--frames", str(frames), "--seed", "8"]
    first = tmp_path / "first"
    second = tmp_path / "second"
    refused: dict[str, tuple[int, str]] = {}

    async def while_running() -> None:
        endpoint = json.loads((first / "router.json").read_text())["endpoint"]
        # The first take's own spec: the same run id, read by each node started by hand.
        common = ["--spec", str(first / "run.json"), "--connect", endpoint]
        argvs = {
            "launch": ["camsel_cli.cli", "launch", *args, "--run-id", run, "--router", endpoint, "--insecure",
                       "--out", str(second)],
            "camnode": ["camnode.node", "--id", "3", *common],
            "coordinator": ["coordinator.node", *common],
            "sim": ["sim.node", *common],
        }

        async def one(name: str, argv: list[str]) -> None:
            p = await asyncio.create_subprocess_exec(
                sys.executable, "-m", *argv, stdout=asyncio.subprocess.DEVNULL,
                stderr=asyncio.subprocess.PIPE, start_new_session=True)
            try:
                _, e = await asyncio.wait_for(p.communicate(), 60)
            finally:
                if p.returncode is None:
                    os.killpg(p.pid, signal.SIGKILL)
                    await p.wait()
            refused[name] = (p.returncode, e.decode())

        await asyncio.gather(*(one(k, v) for k, v in argvs.items()))

    # Real time, slow and with a budget far above any stall of a busy machine (four processes
    # start beside the take's), so that the take outlasts the refusals and keeps every frame.
    code, out, err = await run_launch(first, *args, "--insecure", "--run-id", run, "--rate", "5",
                                      "--budget-ms", "5000", "--pace", "realtime",
                                      "--save-trees", on_ready=while_running)
    assert code == 0, err[-3000:]
    for name, (rc, text) in refused.items():
        lines = text.strip().splitlines()
        assert rc == 2, (name, rc, text[-2000:])
        assert lines and "error:" in lines[-1], (name, text[-2000:])
        assert not any("Traceback" in x for x in lines), (name, text[-2000:])
    for name, who in (("camnode", "camera 3"), ("coordinator", "coordinator 0"), ("sim", "sim 0")):
        assert f"{who} of run {run} is already running on this router" in refused[name][1], \
            refused[name][1]
    assert run in refused["launch"][1].strip().splitlines()[-1]
    assert not (second / "results.json").exists()
    # the first take is untouched: the offline run's scores and trees, every frame kept
    assert set(refused) == {"launch", "camnode", "coordinator", "sim"}
    full = json.loads((first / "results.json").read_text())
    assert canon(full["levels"]) == canon(simulate_json(args)["levels"])
    assert [canon(t) for t in full["trees"]] == [canon(t) for t in offline_trees(first)]
    assert full["latency"]["take"]["kept"] == frames, full["latency"]["take"]
