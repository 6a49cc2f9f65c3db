"""The live view of a running take: a Zenoh client that keeps the latest tree of a run, a child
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
from collections import deque
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import uvicorn
import zenoh
from starlette.applications import Starlette
from starlette.requests import Request
from starlette.responses import HTMLResponse, JSONResponse, Response, StreamingResponse
from starlette.routing import Route

from camsel import wire
from camsel.config import COSTS, FIRST_LEVELS, RAYS
from camsel.errors import InputError
from camsel.runtime import Presence, parent_death_signal
from camsel.zconf import client_config

HOST = "127.0.0.1"  # never another address: the page can start processes
PAGE = Path(__file__).parent / "static" / "view.html"
WINDOW = 200  # trees kept for the per-stage medians
NOT_LIVE = ("The per-level reconstruction rate and the unmatched markers need the ground truth, "
            "which only the sim has: they are in the take's results.json (and its report) once it ends.")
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

    def on_tree(self, sample: zenoh.Sample) -> None:
        rx_ns = wire.now_ns()
        msg = wire.decode_or_drop(sample.payload.to_bytes(), "tree", self.drops, run=self.run)
        if msg is None:
            return
        lat = stage_latencies(msg, rx_ns)
        with self._lock:
            self._latest = tree_summary(msg)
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
                    "stages": stages, "nodes": self._nodes_up(), "drops": self.drops.as_dict()}


class Feed:
    """A client session on one router watching one run: the tree and the ready tokens."""

    def __init__(self, endpoint: str, run: str) -> None:
        self.endpoint = endpoint
        self.state = LiveState(wire.check_run(run))
        try:
            self.session = zenoh.open(client_config([endpoint], timeout_ms=5_000))
        except zenoh.ZError as exc:
            raise InputError(f"cannot reach zenoh router {endpoint}: "
                             f"{str(exc).splitlines()[0][:120] if str(exc) else 'no answer'}") from None
        self._sub = self.session.declare_subscriber(wire.tree_key(run), self.state.on_tree)
        self._presence = Presence(self.session, wire.ready_wildcard(run), self.state.on_node)

    def close(self) -> None:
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

    def watch(self, endpoint: str, run: str) -> None:
        """Follow ``run`` on ``endpoint`` from now on (closing the previous feed)."""
        feed = Feed(endpoint, run)
        old, self.feed = self.feed, feed
        if old is not None:
            old.close()

    def snapshot(self) -> dict[str, Any]:
        live = self.feed.state.snapshot() if self.feed is not None else None
        return {"endpoint": None if self.feed is None else self.feed.endpoint, "live": live,
                "take": None if self.take is None else self.take.status(), "not_live": NOT_LIVE}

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
    config = {"defaults": FORM_DEFAULTS, "choices": FORM_CHOICES, "not_live": NOT_LIVE}
    return PAGE.read_text().replace("__CONFIG__", json.dumps(config))


def make_app(hub: Hub) -> Starlette:
    """The view's routes: the page, its event stream, the state as JSON, start and stop a take."""

    async def page(_: Request) -> Response:
        return HTMLResponse(_page())

    async def events(request: Request) -> Response:
        return StreamingResponse(_events(hub, request), media_type="text/event-stream",
                                 headers={"Cache-Control": "no-store"})

    async def state(_: Request) -> Response:
        return JSONResponse(hub.snapshot())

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

    def __init__(self, endpoint: str, run: str, port: int, takes_dir: Path, hz: float = 4.0) -> None:
        self.hub = Hub(takes_dir, hz)
        self.sock = bind_local(port)
        try:
            self.hub.watch(endpoint, run)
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
