"""The live view of a running take: a Zenoh client that keeps the latest tree of a run and asks
the sim for its latest scored frame (the ``scene`` queryable) at the view's own rate, a child
`camsel launch` started from the page, and the starlette app that serves both to a browser
(server-sent events at a fixed rate, the latest state winning whatever the frame rate)."""

from __future__ import annotations

import asyncio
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
from starlette.applications import Starlette
from starlette.requests import Request
from starlette.responses import FileResponse, HTMLResponse, JSONResponse, Response, StreamingResponse
from starlette.routing import Route

from app.report import camera_pairs, level_figures, scene_figure, templates
from camsel import wire
from camsel.config import COSTS, FIRST_LEVELS, RAYS
from camsel.errors import InputError
from camsel.runtime import Presence, parent_death_signal
from camsel.zconf import client_config

HOST = "127.0.0.1"  # never another address: the page can start processes
PLOTLY = Path(__file__).parent / "static" / "plotly.min.js"
WINDOW = 200  # trees kept for the per-stage medians
TREES_KEPT = 64  # recent trees by frame: the scene's cameras are coloured by its own frame's tree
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
                 "cost": COSTS[0], "first_level": FIRST_LEVELS[0], "rays": RAYS[0]}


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
            "fig": fig, "base": base, "rates": rates}


class LiveState:
    """The latest tree of one run and what has been counted about the trees; written on Zenoh's
    threads, read by the event streams."""

    def __init__(self, run: str) -> None:
        self.run = run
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
                self._scenes += 1
                if self._base is None or self._base["rev"] != rev:
                    self._base = {"rev": rev, "data": base}

    def on_tree(self, sample: zenoh.Sample) -> None:
        rx_ns = wire.now_ns()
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
                    "scene": self._scene, "scenes": self._scenes}


class Feed:
    """A client session on one router watching one run: the tree and the ready tokens, and the
    sim's scene asked for every ``period_s`` (one query at a time: the latest frame wins).
    ``auth_file``: credentials for a secured router (the operator's, which may read the run)."""

    def __init__(self, endpoint: str, run: str, period_s: float = 0.25,
                 auth_file: str | Path | None = None) -> None:
        self.endpoint = endpoint
        self.run = run
        self.period_s = period_s
        self.state = LiveState(wire.check_run(run))
        try:
            self.session = zenoh.open(client_config([endpoint], timeout_ms=5_000,
                                                    auth_file=auth_file))
        except zenoh.ZError as exc:
            raise InputError(f"cannot reach zenoh router {endpoint}: "
                             f"{str(exc).splitlines()[0][:120] if str(exc) else 'no answer'}") from None
        self._sub = self.session.declare_subscriber(wire.tree_key(run), self.state.on_tree)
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

    def close(self) -> None:
        self._stop.set()
        self._poller.join(timeout=SCENE_TIMEOUT_S + 5)
        self._sub.undeclare()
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
        elif name in FORM_CHOICES:
            choices = FORM_CHOICES[name]
            x = int(value) if choices is RAYS and str(value).isdigit() else value
            if x not in choices:
                raise InputError(f"{name} must be one of {', '.join(map(str, choices))}")
            out[name] = x
        else:
            raise InputError(f"unknown take option {name!r}")
    return out


def launch_argv(opts: dict[str, Any], run: str, out: Path) -> list[str]:
    """`camsel launch` with the form's options, on its own embedded router."""
    return [sys.executable, "-m", "app.cli", "launch", "--cameras", str(opts["cameras"]),
            "--markers", str(opts["markers"]), "--cost", opts["cost"],
            "--first-level", opts["first_level"], "--rays", str(opts["rays"]),
            "--rate", repr(float(opts["rate"])), "--frames", str(opts["frames"]),
            "--run-id", run, "--out", str(out)]


class Take:
    """One `camsel launch` child started from the page, in its own process group."""

    def __init__(self, opts: dict[str, Any], run: str, out: Path) -> None:
        self.opts, self.run, self.out = opts, run, out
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
        path = self.out / "router.json"
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise InputError(f"camsel launch exited ({self.proc.returncode}): {self.last_line()}")
            try:
                info = json.loads(path.read_text())
                if info.get("run") == self.run:
                    return str(info["endpoint"])
            except (OSError, ValueError, KeyError):
                pass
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


class Hub:
    """What the page shows: the current feed, the child take, and whether the view is closing."""

    def __init__(self, takes_dir: Path, hz: float) -> None:
        self.takes_dir = takes_dir
        self.period_s = 1.0 / hz
        self.feed: Feed | None = None
        self.take: Take | None = None
        self.closing = threading.Event()
        self.lock = asyncio.Lock()  # one start / stop at a time

    def watch(self, endpoint: str, run: str, auth_file: str | Path | None = None) -> None:
        """Follow ``run`` on ``endpoint`` from now on (closing the previous feed)."""
        feed = Feed(endpoint, run, self.period_s, auth_file)
        old, self.feed = self.feed, feed
        if old is not None:
            old.close()

    def snapshot(self) -> dict[str, Any]:
        live = self.feed.state.snapshot() if self.feed is not None else None
        return {"endpoint": None if self.feed is None else self.feed.endpoint, "live": live,
                "take": None if self.take is None else self.take.status(), "note": LIVE_NOTE}

    async def start_take(self, opts: dict[str, Any]) -> dict[str, Any]:
        await self.stop_take()
        run = f"v{os.urandom(5).hex()}"
        self.take = Take(opts, run, self.takes_dir / run)
        endpoint = await self.take.endpoint()
        await asyncio.to_thread(self.watch, endpoint, run)
        return {**self.take.status(), "endpoint": endpoint}

    async def stop_take(self) -> None:
        if self.take is not None:
            await asyncio.to_thread(self.take.stop)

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
    """The page (app/templates/view.html.j2), the take form's defaults and choices in it."""
    config = {"defaults": FORM_DEFAULTS, "choices": FORM_CHOICES, "note": LIVE_NOTE}
    return templates().get_template("view.html.j2").render(config=config)


def make_app(hub: Hub) -> Starlette:
    """The view's routes: the page, its event stream, the state as JSON, the rig's traces of the
    scene, the vendored plotly.js, start and stop a take."""

    async def page(_: Request) -> Response:
        return HTMLResponse(_page())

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

    return Starlette(routes=[Route("/", page), Route("/events", events), Route("/state", state),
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
    ``run`` on ``endpoint``; ``close()`` stops it, any take started from it, and its session."""

    def __init__(self, endpoint: str, run: str, port: int, takes_dir: Path, hz: float = 4.0,
                 auth_file: str | Path | None = None) -> None:
        self.hub = Hub(takes_dir, hz)
        self.sock = bind_local(port)
        try:
            self.hub.watch(endpoint, run, auth_file)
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
        self.hub.closing.set()
        self.server.should_exit = True
        self.thread.join(timeout=10)
        self.hub.close()
        self.sock.close()
