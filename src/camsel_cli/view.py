"""The live view of a running take: a Zenoh client that keeps the latest tree of a run and asks
the sim for its latest scored frame (the ``scene`` queryable) at the view's own rate, and (a take
that reconstructs) the coordinator's points of the last few frames drawn over that scene, a child
`camsel launch` started from the page, and the starlette app that serves both to a browser
(server-sent events at a fixed rate, the latest state winning whatever the frame rate). When a
take whose run folder the view knows ends, the view serves its replay (:mod:`camsel_cli.replay`)."""

from __future__ import annotations

import asyncio
import atexit
import json
import os
import signal
import socket
import statistics
import subprocess
import sys
import threading
import time
from collections import OrderedDict, deque
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import numpy as np
import uvicorn
import zenoh
from anyio import to_thread
from starlette.applications import Starlette
from starlette.requests import Request
from starlette.responses import FileResponse, HTMLResponse, JSONResponse, Response, StreamingResponse
from starlette.routing import Route

from camsel import wire
from camsel.clock import Clock
from camsel.config import COSTS, FIRST_LEVELS, RAYS
from camsel.errors import InputError
from camsel.runtime import Presence, parent_death_signal
from camsel.zconf import client_config, open_error
from camsel_cli.replay import Replay, point_overlay
from camsel_cli.report import camera_pairs, level_figures, scene_figure, templates
from camsel_cli.runfolder import take_router
from camsel_cli.signals import StopSignals

HOST = "127.0.0.1"  # never another address: the page can start processes
PLOTLY = Path(__file__).parent / "static" / "plotly.min.js"
WINDOW = 200  # trees kept for the per-stage medians
TREES_KEPT = 64  # recent trees by frame: the scene's cameras are coloured by its own frame's tree
POINTS_KEPT = 16  # recent frames' reconstructed points: the scene shown lags the coordinator
SCENE_TIMEOUT_S = 2.0  # one scene query's wait for the sim's reply
LIVE_NOTE = ("Markers are drawn as circles: whether a camera identified one with p < 1 is in the "
            "camnodes' tables, which the sim does not keep (the take's report shows it).")
# (stage shown, start stamp, end stamp); "view_rx" is this process's receive time.
STAGES = (("sim → coordinator (frame)", "frame_pub", "frame_rx"),
          ("frame → all rows in", "frame_pub", "rows_in"),
          ("rows in → tree built", "rows_in", "tree_built"),
          ("tree built → this view", "tree_built", "view_rx"),
          ("frame → this view", "frame_pub", "view_rx"))
# The take form: field → (type, low, high); choices come from camsel.config.
FORM_NUMBERS = {"cameras": (int, 1, 500), "markers": (int, 1, 10_000), "rate": (float, 0.1, 1000.0),
                "frames": (int, 1, 10_000_000)}
FORM_CHOICES = {"cost": COSTS, "first_level": FIRST_LEVELS, "rays": RAYS}
FORM_DEFAULTS = {"cameras": 4, "markers": 30, "rate": 10.0, "frames": 100_000,
                 "cost": COSTS[0], "first_level": FIRST_LEVELS[0], "rays": RAYS[0],
                 "rig": "", "markers_from": ""}
FORM_PATHS = ("rig", "markers_from")  # files on this host, checked before launch starts
RESULTS_POLL_S = 0.25  # how often a view whose take ended looks for the run's results.json
RESULTS_WAIT_S = 120.0  # how long it looks before it says the take left no results


def _ms(ns: float) -> float:
    return round(ns / 1e6, 3)


def stage_latencies(msg: dict[str, Any], rx_ns: int) -> dict[str, float]:
    """Per stage of STAGES, ms between the tree's stamps (and its receipt here); stages whose
    stamps the tree lacks are left out."""
    stamps = {**msg.get("stamps", {}), "view_rx": rx_ns}
    return {name: _ms(stamps[b] - stamps[a]) for name, a, b in STAGES if a in stamps and b in stamps}


def tree_summary(msg: dict[str, Any]) -> dict[str, Any]:
    """What the page draws of one tree message: its levels, who was missing, its timing."""
    tree = msg["tree"]
    built = msg.get("stamps", {}).get("tree_built")
    return {"frame": msg["frame"], "n_cameras": tree["n_cameras"], "cost": tree["cost"],
            "first_level": tree["first_level"], "levels": tree["levels"],
            "missing": msg["missing"], "absent": msg.get("absent", []),
            "partial_rows": msg.get("partial_rows", []), "disagreements": msg["disagreements"],
            "budget_ms": _ms(msg["budget_ns"]),
            "built_after_due_ms": None if built is None else _ms(built - msg["due_ns"])}


def rig_of_scene(msg: dict[str, Any]) -> dict[str, Any]:
    """The rig of a scene message with its rig, as the rig.json dict the report draws."""
    cams = [{"id": j, "T_wc": msg["rig_T"][j].tolist(), "R_wc": msg["rig_R"][j].tolist(),
             "K": msg["rig_K"][j].tolist(), "width": int(msg["rig_size"][j, 0]),
             "height": int(msg["rig_size"][j, 1])} for j in range(msg["n_cameras"])]
    return {"cameras": cams, "volume": msg["volume"].tolist(), "origin": msg["origin"].tolist()}


#: Traces of the report's scene figure that depend on the rig alone (volume, optical axes, view
#: pyramids): the page loads them once per rig (/scene/base), each scene carries the others.
BASE_TRACES = (0, 2, 3)


def scene_view(msg: dict[str, Any], rig: dict[str, Any], tree: dict[str, Any] | None,
               run: str) -> dict[str, Any]:
    """What the page draws of one scene message: the report's 3D figure (cameras coloured by
    ``tree``'s level-0 pairs, markers by status; ``base`` holds its BASE_TRACES, ``fig`` the
    others) and its per-level rate and unmatched plots."""
    status = msg["status"]
    truth = np.round(msg["truth"], 4)  # 0.1 mm: what a page can show, a third of the JSON
    present = ~np.isnan(truth).any(axis=1)
    levels = [None if s < 0 else int(s) for s in status.tolist()]
    view = {"frame": msg["frame"], "truth": truth.tolist(), "seen_by": msg["seen_by"].tolist(),
            "p_min": [None] * truth.shape[0], "levels": levels, "tree": tree}
    fig = scene_figure(rig, tree, view, msg["rays"])
    fig["layout"].update(height=560, uirevision=run)  # a new frame keeps the user's camera
    base = [fig["data"][i] for i in BASE_TRACES]
    fig["data"] = [t for i, t in enumerate(fig["data"]) if i not in BASE_TRACES]
    rates = level_figures({}, {"levels": msg["levels"]})
    for f in rates:
        for trace in f["data"]:
            trace["name"] = f"frame {msg['frame']}"
        f["layout"].update(height=300, uirevision=run)
    pairs = camera_pairs(tree, msg["n_cameras"])
    return {"frame": msg["frame"], "tree_frame": None if tree is None else tree.get("frame"),
            "markers": int(truth.shape[0]), "present": int(present.sum()),
            "reconstructable": msg["reconstructable"], "levels": msg["levels"],
            "level0_groups": len({g for g in pairs if g is not None}),
            "fig": fig, "base": base, "rates": rates, "points": None}


def with_points(shown: dict[str, Any], truth: np.ndarray, able: np.ndarray, points: np.ndarray,
                radius: float) -> dict[str, Any]:
    """``shown`` (a :func:`scene_view`) with its frame's reconstructed points (P, 3) m over its
    ``truth`` (M, 3) m, marked as the replay marks them (:func:`camsel_cli.report.mark_points`
    within ``radius`` m, ``able`` (M,) the markers owed a point): their traces appended to its
    figure, and "points" as the replay's frame JSON carries them. A new dict: ``shown`` may be
    being sent."""
    from sim.c3d import marker_labels

    traces, shown_points = point_overlay(points, truth, able, radius,
                                         marker_labels(truth.shape[0]))
    return {**shown, "fig": {**shown["fig"], "data": shown["fig"]["data"] + traces},
            "points": {**shown_points, "radius_mm": round(1e3 * radius, 3)}}


def _run_spec(run_dir: str | Path | None) -> Any:
    """The run spec of the take in ``run_dir`` (its run.json); None: no folder known, or no
    readable spec in it."""
    from camsel.runspec import FILE_NAME, RunSpec

    if run_dir is not None:
        try:
            return RunSpec.load(Path(run_dir) / FILE_NAME)
        except InputError:
            pass
    return None


def marker_radius(run_dir: str | Path | None) -> float:
    """The take's marker radius (m): its run folder's run.json params, else the RunParams
    default (no folder known, or no readable spec in it)."""
    from camsel.runspec import RunParams

    spec = _run_spec(run_dir)
    return float((RunParams if spec is None else spec.params).marker_radius)


def take_clock(run_dir: str | Path | None) -> Clock | None:
    """The stamp clock of the take in ``run_dir`` (its run.json), None if there is no readable
    spec there."""
    spec = _run_spec(run_dir)
    return None if spec is None else Clock(spec.clock)


class LiveState:
    """The latest tree of one run, its latest scene (with that frame's reconstructed points once
    they are in) and what has been counted; written on Zenoh's threads and the scene poller's,
    read by the event streams."""

    def __init__(self, run: str, radius: float | None = None, clock: Clock | None = None) -> None:
        self.run = run
        self.clock = clock if clock is not None else Clock("monotonic")  # the take's stamp clock
        self.radius = marker_radius(None) if radius is None else radius  # m: points' tolerance
        self.drops = wire.DropCounter("camsel.view")
        self._lock = threading.Lock()
        self._latest: dict[str, Any] | None = None
        self._trees = 0
        self._with_missing = 0
        self._rx: deque[float] = deque(maxlen=WINDOW)
        self._stages: dict[str, deque[float]] = {name: deque(maxlen=WINDOW) for name, _, _ in STAGES}
        self._now: dict[str, float] = {}
        self._nodes: set[str] = set()
        self._tree_of: OrderedDict[int, dict[str, Any]] = OrderedDict()  # frame → tree
        self._rig: dict[str, Any] | None = None
        self._scene: dict[str, Any] | None = None
        self._scenes = 0
        self._rigs = 0  # rigs received: the base traces' revision
        self._base: dict[str, Any] | None = None
        self._owed: tuple[np.ndarray, np.ndarray] | None = None  # the scene's (truth, owed a point)
        self._points: OrderedDict[int, np.ndarray] = OrderedDict()  # frame → its points (P, 3) m
        self._points_in = 0  # points messages kept

    def base(self) -> dict[str, Any] | None:
        """The rig's own traces of the scene drawn, with their revision (``base_rev``)."""
        with self._lock:
            return self._base

    def needs_rig(self) -> bool:
        with self._lock:
            return self._rig is None

    def on_scene(self, payload: bytes) -> None:
        """One reply of the sim's scene queryable: kept if newer than the scene shown (or the
        first with the rig); a bad one is a counted drop."""
        with self._lock:
            n = None if self._latest is None else self._latest["n_cameras"]
        msg = wire.decode_or_drop(payload, "scene", self.drops, run=self.run, n_cameras=n)
        if msg is None:
            return
        with self._lock:
            if "rig_T" in msg:
                self._rig = rig_of_scene(msg)
                self._rigs += 1
            rig, rev = self._rig, f"{self.run}:{self._rigs}"
            if rig is None or (self._scene is not None and msg["frame"] <= self._scene["frame"]):
                return
            if len(rig["cameras"]) != msg["n_cameras"]:  # another rig: ask for it again
                self._rig = None
                self.drops.drop("scene/rig", f"{msg['n_cameras']} cameras, the rig has "
                                f"{len(rig['cameras'])}")
                return
            tree = self._tree_of.get(msg["frame"])
            if tree is None and self._latest is not None:
                tree = dict(self._latest)
        shown = scene_view(msg, rig, tree, self.run)  # outside the lock: trees keep coming
        base = shown.pop("base")
        shown["base_rev"] = rev
        with self._lock:
            if self._scene is None or shown["frame"] > self._scene["frame"]:
                self._scene = shown
                self._owed = (msg["truth"], msg["seen_by"] >= msg["rays"])
                self._scenes += 1
                if self._base is None or self._base["rev"] != rev:
                    self._base = {"rev": rev, "data": base}
        self.attach_points()

    def on_points(self, sample: zenoh.Sample) -> None:
        """One frame's reconstructed points from the coordinator, kept (the last POINTS_KEPT
        frames) for :meth:`attach_points`; a bad payload is a counted drop. Nothing is computed
        here: a Zenoh callback that takes long holds up the session's other deliveries."""
        with self._lock:
            n = None if self._latest is None else self._latest["n_cameras"]
        msg = wire.decode_or_drop(sample.payload.to_bytes(), "points", self.drops, run=self.run,
                                  n_cameras=n)
        if msg is None:
            return
        with self._lock:
            self._points[msg["frame"]] = msg["points"]
            self._points.move_to_end(msg["frame"])
            while len(self._points) > POINTS_KEPT:
                self._points.popitem(last=False)
            self._points_in += 1

    def attach_points(self) -> None:
        """Draw its frame's points on the scene shown, marked, once both are in (the scene
        poller's thread calls it after each scene and each period)."""
        with self._lock:
            shown, owed = self._scene, self._owed
            if shown is None or owed is None or shown["points"] is not None:
                return
            points = self._points.get(shown["frame"])
        if points is None:
            return
        marked = with_points(shown, *owed, points, self.radius)  # outside the lock
        with self._lock:
            if self._scene is shown:
                self._scene = marked

    def on_tree(self, sample: zenoh.Sample) -> None:
        rx_ns = self.clock.now_ns()
        msg = wire.decode_or_drop(sample.payload.to_bytes(), "tree", self.drops, run=self.run)
        if msg is None:
            return
        lat = stage_latencies(msg, rx_ns)
        with self._lock:
            self._latest = tree_summary(msg)
            self._tree_of[msg["frame"]] = {**msg["tree"], "frame": msg["frame"]}
            while len(self._tree_of) > TREES_KEPT:
                self._tree_of.popitem(last=False)
            self._trees += 1
            self._with_missing += bool(msg["missing"])
            self._rx.append(time.monotonic())
            self._now = lat
            for name, v in lat.items():
                self._stages[name].append(v)

    def on_node(self, key: str, up: bool) -> None:
        with self._lock:
            (self._nodes.add if up else self._nodes.discard)(key)

    def _rate(self) -> float:
        recent = [t for t in self._rx if t > time.monotonic() - 2.0]
        return round(len(recent) / 2.0, 1)

    def _nodes_up(self) -> dict[str, Any]:
        cams, coordinator = [], False
        for key in self._nodes:
            role, ident = wire.parse_role_id(key)
            if role == "camnode":
                cams.append(int(ident))
            coordinator |= role == "coordinator"
        return {"camnodes": sorted(cams), "coordinator": coordinator}

    def snapshot(self) -> dict[str, Any]:
        with self._lock:
            stages = [{"stage": name, "now_ms": self._now.get(name),
                       "p50_ms": round(statistics.median(v), 3) if v else None, "n": len(v)}
                      for name, v in self._stages.items()]
            return {"run": self.run, "tree": self._latest, "trees": self._trees,
                    "trees_with_missing": self._with_missing, "trees_per_s": self._rate(),
                    "stages": stages, "nodes": self._nodes_up(), "drops": self.drops.as_dict(),
                    "scene": self._scene, "scenes": self._scenes, "points_in": self._points_in}


class Feed:
    """A client session on one router watching one run: the tree, the points (a take that
    reconstructs) and the ready tokens, and the sim's scene asked for every ``period_s`` (one
    query at a time: the latest frame wins). ``radius``: the points' marker radius (m).
    ``auth_file``: credentials for a secured router (the operator's, which may read the run).
    ``clock``: the take's stamp clock, for the trees' delay to this view."""

    def __init__(self, endpoint: str, run: str, period_s: float = 0.25,
                 auth_file: str | Path | None = None, radius: float | None = None,
                 clock: Clock | None = None) -> None:
        self.endpoint = endpoint
        self.run = run
        self.period_s = period_s
        self.state = LiveState(wire.check_run(run), radius, clock)
        try:
            self.session = zenoh.open(client_config([endpoint], timeout_ms=5_000,
                                                    auth_file=auth_file))
        except zenoh.ZError as exc:  # nothing there, or credentials refused: which one
            raise open_error(endpoint, exc, auth_file is not None) from None
        self._sub = self.session.declare_subscriber(wire.tree_key(run), self.state.on_tree)
        # Only a take that reconstructs publishes points: otherwise this one stays quiet.
        self._points_sub = self.session.declare_subscriber(wire.route_key(run, "points"),
                                                           self.state.on_points)
        self._presence = Presence(self.session, wire.ready_wildcard(run), self.state.on_node)
        self._stop = threading.Event()
        self._poller = threading.Thread(target=self._poll, name="camsel-view-scene", daemon=True)
        self._poller.start()

    def _poll(self) -> None:
        while not self._stop.wait(self.period_s):
            key = wire.scene_key(self.run, rig=self.state.needs_rig())
            try:
                # No consolidation: every reply is judged, so another client answering on the
                # key (garbage included) cannot displace the sim's.
                for reply in self.session.get(key, timeout=SCENE_TIMEOUT_S,
                                              consolidation=zenoh.ConsolidationMode.NONE):
                    if reply.ok is not None:
                        self.state.on_scene(reply.ok.payload.to_bytes())
            except zenoh.ZError:  # the session is closing
                return
            self.state.attach_points()  # points that came after their scene

    def close(self) -> None:
        self._stop.set()
        self._poller.join(timeout=SCENE_TIMEOUT_S + 5)
        self._sub.undeclare()
        self._points_sub.undeclare()
        self._presence.undeclare()
        self.session.close()


def check_form(form: Any) -> dict[str, Any]:
    """The take options of a posted form (FORM_DEFAULTS for those left out); InputError on a bad
    one."""
    if not isinstance(form, dict):
        raise InputError("the take form must be a JSON object")
    out = dict(FORM_DEFAULTS)
    for name, value in form.items():
        if name in FORM_NUMBERS:
            kind, lo, hi = FORM_NUMBERS[name]
            try:
                x = kind(value)
            except (TypeError, ValueError):
                raise InputError(f"{name} must be a number, not {value!r}") from None
            if not lo <= x <= hi or (kind is int and x != float(value)):
                raise InputError(f"{name} must be {'an integer ' if kind is int else ''}in {lo}..{hi}")
            out[name] = x
        elif name in FORM_PATHS:
            out[name] = check_path(name, value)
        elif name in FORM_CHOICES:
            choices = FORM_CHOICES[name]
            x = int(value) if choices is RAYS and str(value).isdigit() else value
            if x not in choices:
                raise InputError(f"{name} must be one of {', '.join(map(str, choices))}")
            out[name] = x
        else:
            raise InputError(f"unknown take option {name!r}")
    return out


def check_path(name: str, value: Any) -> str:
    """A rig file (``rig``) or a C3D / JSON take (``markers_from``) of the form, a path on this
    host: "" for none, else the absolute path once the file reads as one; InputError (one line)
    otherwise."""
    if value is None or (isinstance(value, str) and not value.strip()):
        return ""
    if not isinstance(value, str):
        raise InputError(f"{name} must be a path on the view's host")
    path = Path(value.strip()).expanduser()
    what = "rig file" if name == "rig" else "take (--markers-from)"
    if not path.is_file():
        raise InputError(f"{what} {path}: no such file on the view's host")
    try:
        if name == "rig":
            from camsel.rigio import load_rig
            load_rig(path)
        else:
            from sim.motion import read_take
            read_take(str(path))
    except InputError as exc:
        raise InputError(str(exc).splitlines()[0]) from None
    except (OSError, ValueError, KeyError, RuntimeError) as exc:  # ezc3d raises plain errors
        raise InputError(f"{what} {path}: not readable ({str(exc).splitlines()[0][:160]})") from None
    return str(path.resolve())


def launch_argv(opts: dict[str, Any], run: str, out: Path) -> list[str]:
    """`camsel launch` with the form's options, on its own embedded router; a rig file decides
    the cameras, a take the markers."""
    argv = [sys.executable, "-m", "camsel_cli.cli", "launch", "--cameras", str(opts["cameras"]),
            "--cost", opts["cost"], "--first-level", opts["first_level"], "--rays", str(opts["rays"]),
            "--rate", repr(float(opts["rate"])), "--frames", str(opts["frames"]),
            "--run-id", run, "--out", str(out)]
    if opts.get("rig"):
        argv += ["--rig", opts["rig"]]
    if opts.get("markers_from"):
        return argv + ["--markers-from", opts["markers_from"]]
    return argv + ["--markers", str(opts["markers"])]


class Take:
    """One `camsel launch` child started from the page, in its own process group."""

    def __init__(self, opts: dict[str, Any], run: str, out: Path) -> None:
        self.opts, self.run, self.out = opts, run, out
        self.auth: str | None = None
        out.parent.mkdir(parents=True, exist_ok=True)
        self.log = open(out.parent / f"{run}.launch.log", "w")  # noqa: SIM115 — closed in stop
        self.proc = subprocess.Popen(launch_argv(opts, run, out), stdin=subprocess.DEVNULL,
                                     stdout=self.log, stderr=subprocess.STDOUT,
                                     start_new_session=True,
                                     # the take stops (SIGTERM) if the view dies, even by SIGKILL
                                     preexec_fn=parent_death_signal)

    async def endpoint(self, timeout_s: float = 60.0) -> str:
        """The router endpoint once launch has written DIR/router.json; InputError if the child
        exits or the file does not come in time."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise InputError(f"camsel launch exited ({self.proc.returncode}): {self.last_line()}")
            got = take_router(self.out)
            if got is not None and got[1] == self.run:
                self.auth = got[2]  # a secured take: its operator's credentials
                return got[0]
            await asyncio.sleep(0.1)
        raise InputError(f"camsel launch wrote no router.json in {timeout_s:.0f} s")

    def last_line(self) -> str:
        """The last line the child wrote (its one-line error when it refused the options)."""
        self.log.flush()
        lines = Path(self.log.name).read_text(errors="replace").strip().splitlines()
        return lines[-1][:300] if lines else f"no output; see {self.log.name}"

    def status(self) -> dict[str, Any]:
        code = self.proc.poll()
        return {"run": self.run, "pid": self.proc.pid, "out": str(self.out), "options": self.opts,
                "running": code is None, "exit": code}

    def stop(self, grace_s: float = 20.0) -> None:
        """SIGTERM to the group (launch stops the take cleanly and writes results), then KILL."""
        for sig, wait_s in ((signal.SIGTERM, grace_s), (signal.SIGKILL, 5.0)):
            if self.proc.poll() is not None:
                break
            try:
                os.killpg(self.proc.pid, sig)
            except ProcessLookupError:
                break
            try:
                self.proc.wait(timeout=wait_s)
            except subprocess.TimeoutExpired:
                pass
        self.log.close()


def finished_run(run_dir: Path, run: str | None) -> dict[str, Any] | None:
    """The results.json of ``run`` (any run if None) in ``run_dir`` once the take wrote it,
    else None (not there yet, torn, or another run's)."""
    try:
        results = json.loads((run_dir / "results.json").read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(results, dict):
        return None
    if run is not None and (results.get("run") or {}).get("id") != run:
        return None
    return results


class Hub:
    """What the page shows: the current feed (or the last state of a take that ended), the
    child take, the replay of a finished take, and whether the view is closing."""

    def __init__(self, takes_dir: Path, hz: float, clock: Clock | None = None) -> None:
        self.takes_dir = takes_dir
        self.clock = clock  # the stamp clock of the takes it watches (None: monotonic)
        self.period_s = 1.0 / hz
        self.feed: Feed | None = None
        self.take: Take | None = None
        self.replay: Replay | None = None
        self.ended: str | None = None  # what became of the take that ended, for the page
        self.closing = threading.Event()
        self.lock = asyncio.Lock()  # one start / stop at a time
        self._last: dict[str, Any] | None = None  # the live state when the feed closed
        self._follow = 0  # the run folder followed: a newer follow() ends the older

    def watch(self, endpoint: str, run: str, auth_file: str | Path | None = None,
              run_dir: str | Path | None = None) -> None:
        """Follow ``run`` on ``endpoint`` from now on (closing the previous feed); ``run_dir``, its
        folder if known, gives the points' marker radius and the take's stamp clock."""
        feed = Feed(endpoint, run, self.period_s, auth_file, marker_radius(run_dir),
                    take_clock(run_dir) or self.clock)
        self._follow += 1  # an older take's folder no longer decides what the page shows
        old, self.feed = self.feed, feed
        self.replay, self.ended, self._last = None, None, None
        if old is not None:
            old.close()

    def end_feed(self) -> None:
        """The take watched is over: keep its last state for the page, close the session."""
        feed, self.feed = self.feed, None
        if feed is not None:
            self._last = feed.state.snapshot()
            feed.close()

    def load_replay(self, run_dir: Path, run: str | None) -> bool:
        """Serve the replay of ``run`` in ``run_dir`` if its results.json is there; True once
        there is something to say (the replay, or why there is none)."""
        results = finished_run(run_dir, run)
        if results is None:
            return False
        try:
            replay = Replay(run_dir)
        except InputError as exc:
            self.ended = f"the take ended without a replay: {exc}"
            return True
        self.end_feed()
        self.replay, self.ended = replay, f"the take ended ({replay.results.get('status') or 'complete'})"
        return True

    def follow(self, run_dir: Path, run: str | None) -> threading.Thread:
        """From now on, look for ``run``'s results.json in ``run_dir`` and switch to its replay
        when it comes (a thread, ended by a later follow() or the view closing); the feed of that
        run takes its points' marker radius from the folder."""
        self._follow += 1
        mine = self._follow
        feed = self.feed
        if feed is not None and run in (None, feed.run):
            feed.state.radius = marker_radius(run_dir)

        def look() -> None:
            deadline = time.monotonic() + RESULTS_WAIT_S
            while mine == self._follow and not self.closing.wait(RESULTS_POLL_S):
                if self.load_replay(run_dir, run):
                    return
                if self.feed is None and time.monotonic() > deadline:
                    self.ended = f"the take ended; {run_dir / 'results.json'} never came"
                    return
                if self.feed is not None:
                    deadline = time.monotonic() + RESULTS_WAIT_S  # the take is still on

        thread = threading.Thread(target=look, name="camsel-view-results", daemon=True)
        thread.start()
        return thread

    def snapshot(self) -> dict[str, Any]:
        live = self.feed.state.snapshot() if self.feed is not None else self._last
        return {"endpoint": None if self.feed is None else self.feed.endpoint, "live": live,
                "take": None if self.take is None else self.take.status(), "note": LIVE_NOTE,
                "replay": None if self.replay is None else self.replay.page_config()["run"],
                "ended": self.ended}

    async def start_take(self, opts: dict[str, Any]) -> dict[str, Any]:
        await self.stop_take()
        run = f"v{os.urandom(5).hex()}"
        self.take = Take(opts, run, self.takes_dir / run)
        endpoint = await self.take.endpoint()
        await to_thread.run_sync(self.watch, endpoint, run, self.take.auth, self.take.out)
        self.follow(self.take.out, run)
        return {**self.take.status(), "endpoint": endpoint}

    async def stop_take(self) -> None:
        if self.take is not None:
            await to_thread.run_sync(self.take.stop)

    def close(self) -> None:
        """Stop the child take and close the Zenoh session (on the way out of the view)."""
        self.closing.set()
        if self.take is not None:
            self.take.stop()
        if self.feed is not None:
            self.feed.close()
            self.feed = None


async def _events(hub: Hub, request: Request) -> AsyncIterator[str]:
    """The state as server-sent events, at most once per period and only when it changed."""
    last, quiet = None, 0.0
    while not hub.closing.is_set() and not await request.is_disconnected():
        text = json.dumps(hub.snapshot())
        if text != last:
            last, quiet = text, 0.0
            yield f"data: {text}\n\n"
        elif (quiet := quiet + hub.period_s) > 10.0:
            quiet = 0.0
            yield ": idle\n\n"  # a comment: lets a closed connection be noticed
        await asyncio.sleep(hub.period_s)


def _page() -> str:
    """The page (camsel_cli/templates/view.html.j2), the take form's defaults and choices in it."""
    config = {"defaults": FORM_DEFAULTS, "choices": FORM_CHOICES, "note": LIVE_NOTE}
    return templates().get_template("view.html.j2").render(config=config)


def replay_page(replay: Replay) -> str:
    """The replay page of a finished take (camsel_cli/templates/replay.html.j2)."""
    return templates().get_template("replay.html.j2").render(config=replay.page_config(),
                                                             counts=replay.counts())


def make_app(hub: Hub) -> Starlette:
    """The view's routes: the page (the replay's once a take ended, the live one at /live), its
    event stream, the state as JSON, the rig's traces of the scene, the vendored plotly.js, start
    and stop a take, and a finished take's frames (/replay/frame/<t>)."""

    async def page(_: Request) -> Response:
        replay = hub.replay
        return HTMLResponse(_page() if replay is None else replay_page(replay))

    async def live_page(_: Request) -> Response:
        return HTMLResponse(_page())

    async def replay_frame(request: Request) -> Response:
        replay = hub.replay
        if replay is None:
            return JSONResponse({"error": "no finished take to replay"}, status_code=404)
        try:
            shown = await to_thread.run_sync(replay.frame, int(request.path_params["t"]))
        except InputError as exc:
            return JSONResponse({"error": str(exc)}, status_code=404)
        return JSONResponse(shown)

    async def events(request: Request) -> Response:
        return StreamingResponse(_events(hub, request), media_type="text/event-stream",
                                 headers={"Cache-Control": "no-store"})

    async def state(_: Request) -> Response:
        return JSONResponse(hub.snapshot())

    async def scene_base(_: Request) -> Response:
        base = hub.feed.state.base() if hub.feed is not None else None
        return JSONResponse(base or {"rev": None, "data": []})

    async def plotly(_: Request) -> Response:
        return FileResponse(PLOTLY, media_type="text/javascript")

    async def start(request: Request) -> Response:
        try:
            form = await request.json()
        except ValueError:
            return JSONResponse({"error": "the take form must be JSON"}, status_code=400)
        try:
            opts = check_form(form)
        except InputError as exc:
            return JSONResponse({"error": str(exc)}, status_code=400)
        async with hub.lock:
            try:
                return JSONResponse(await hub.start_take(opts))
            except InputError as exc:
                return JSONResponse({"error": str(exc)}, status_code=500)

    async def stop(_: Request) -> Response:
        async with hub.lock:
            await hub.stop_take()
        return JSONResponse({"take": None if hub.take is None else hub.take.status()})

    return Starlette(routes=[Route("/", page), Route("/live", live_page),
                             Route("/replay/frame/{t:int}", replay_frame),
                             Route("/events", events), Route("/state", state),
                             Route("/plotly.min.js", plotly), Route("/scene/base", scene_base),
                             Route("/take", start, methods=["POST"]),
                             Route("/take/stop", stop, methods=["POST"])])


def bind_local(port: int) -> socket.socket:
    """A listening socket on 127.0.0.1:port (0: a free one), bound before serving so that the
    port printed is the one served."""
    if not 0 <= port <= 65535:
        raise InputError(f"the view's port must be in 0..65535, not {port}")
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((HOST, port))
    except OSError as exc:
        sock.close()
        raise InputError(f"cannot listen on {HOST}:{port}: {exc.strerror}") from None
    sock.listen(64)
    return sock


def server_config(hub: Hub) -> uvicorn.Config:
    return uvicorn.Config(make_app(hub), log_level="warning", timeout_graceful_shutdown=2,
                          lifespan="off")


class InProcess:
    """The view served from a thread of another process (`camsel launch --view`), watching
    ``run`` on ``endpoint``, whose results go to ``run_dir`` (default: the parent of
    ``takes_dir``, as launch lays out its --out). ``close()`` (the take is over) closes its
    session and keeps the page: it switches to the replay of the run folder once results.json is
    written, and at the process's exit, if the take completed, serves it on until Ctrl-C or
    SIGTERM; a take stopped early (cut short, failed) stops the view with the process."""

    def __init__(self, endpoint: str, run: str, port: int, takes_dir: Path, hz: float = 4.0,
                 auth_file: str | Path | None = None, run_dir: Path | None = None,
                 clock: Clock | None = None) -> None:
        self.run = run
        self.run_dir = Path(run_dir) if run_dir is not None else Path(takes_dir).parent
        self.hub = Hub(takes_dir, hz, clock)
        self.sock = bind_local(port)
        try:
            self.hub.watch(endpoint, run, auth_file, self.run_dir)
        except InputError:
            self.sock.close()
            raise
        self.url = f"http://{HOST}:{self.sock.getsockname()[1]}/"
        # uvicorn installs no signal handlers off the main thread: the host process keeps its own.
        self.server = uvicorn.Server(server_config(self.hub))
        self.thread = threading.Thread(target=self.server.run, kwargs={"sockets": [self.sock]},
                                       name="camsel-view", daemon=True)
        self.thread.start()

    def close(self) -> None:
        """The take is over: the page keeps its last state, then shows the replay."""
        if self.hub.closing.is_set():
            return
        self.hub.end_feed()
        self.hub.follow(self.run_dir, self.run)
        atexit.register(self._linger)

    def _linger(self) -> None:
        """At the process's exit (main thread): serve a completed take's replay until SIGINT or
        SIGTERM, then stop."""
        if self.hub.replay is None:
            self.hub.load_replay(self.run_dir, self.run)
        replay = self.hub.replay
        if replay is None or replay.results.get("status") not in (None, "complete") \
                or not self.thread.is_alive():
            self.stop()
            return
        print(f"camsel launch: the take is over; its replay stays at {self.url} (Ctrl-C to stop)",
              file=sys.stderr, flush=True)
        with StopSignals() as stop:
            try:
                while not stop.wait(0.5) and self.thread.is_alive():
                    pass
            finally:
                self.stop()

    def stop(self) -> None:
        """Stop serving, any take started from the page, and the session."""
        self.hub.closing.set()
        self.server.should_exit = True
        self.thread.join(timeout=10)
        self.hub.close()
        self.sock.close()
