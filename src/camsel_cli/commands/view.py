"""A live web page of a running take, on this host only (127.0.0.1).

It subscribes to the take's tree and ready tokens over Zenoh and shows the latest frame: the
association tree, each level's groups and scores, the cameras missing, the latency per stage from
the tree's stamps, the frame counter and the nodes up, updated a few times a second whatever the
frame rate. A form on the page starts a new take (`camsel launch` as a child process on its own
embedded router, results in --out/<run>) and shows it; a button stops it; the child is stopped
when the view exits (Ctrl-C, SIGTERM, or even SIGKILL). The form can take a rig file and a C3D
take (paths on this host, checked before the take starts).

Given a run folder (`camsel launch --out`, `camsel simulate --out`), it replays the take: a
timeline to scrub, step and play at the take's rate, each frame's scene (its world made again
from the run's seed), tree, outcome and latency, and above it the kept / partial / late frames and
the latency over the take. A folder whose take is still running is watched live until its
results.json comes, then replayed; so is a take started from the form once it ends.

Examples:
  camsel view results/take                                        (replay a finished take)
  camsel view --connect tcp/127.0.0.1:41937 --run r7c6acf4705     (from a take's router.json)
  camsel view --port 8080                                         (start takes from the page)
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
from pathlib import Path

import uvicorn

from camsel import wire
from camsel.clock import Clock
from camsel.errors import InputError
from camsel_cli.runfolder import take_router
from camsel_cli.view import HOST, Hub, bind_local, finished_run, server_config

HELP = "web page of a take (127.0.0.1): live, or replayed from its run folder; a form starts one"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run_dir", nargs="?", default=None, metavar="RUN_DIR",
                   help="a run folder to replay (camsel launch --out, camsel simulate --out); "
                        "watched live first if its take is still running")
    p.add_argument("--connect", default=None, metavar="ENDPOINT",
                   help="Zenoh router of the take to show, e.g. tcp/127.0.0.1:7447 (router.json)")
    p.add_argument("--run", default=None, help="run id of that take (router.json)")
    p.add_argument("--port", type=int, default=0, help="port on 127.0.0.1 (default: a free one)")
    p.add_argument("--auth", default=None, metavar="FILE",
                   help="credentials file for a secured router (a take's DIR/auth/operator.json, "
                        "or `camsel secure`'s operator file): the operator may read the run")
    p.add_argument("--hz", type=float, default=4.0,
                   help="page updates per second at most, 0.2..30 (default 4)")
    p.add_argument("--out", default="results/view", metavar="DIR",
                   help="where takes started from the page write their results, DIR/<run> "
                        "(default results/view)")
    p.add_argument("--clock", choices=("monotonic", "wall"), default="monotonic",
                   help="the take's stamp clock, for the delay to this view (default monotonic)")


class _Server(uvicorn.Server):
    """uvicorn, which also tells the event streams to end when it is asked to exit."""

    def __init__(self, config: uvicorn.Config, hub: Hub) -> None:
        super().__init__(config)
        self.hub = hub

    def handle_exit(self, sig: int, frame: object) -> None:
        self.hub.closing.set()
        super().handle_exit(sig, frame)


def _interrupt(_signum: int, _frame: object) -> None:
    raise KeyboardInterrupt


def _open_run_dir(hub: Hub, run_dir: Path) -> str:
    """Replay the folder's finished take, or watch its running take (DIR/router.json) and
    replay it when it ends; what the view shows, for the terminal. InputError otherwise."""
    if not run_dir.is_dir():
        raise InputError(f"{run_dir} is not a directory")
    if finished_run(run_dir, None) is not None:
        if not hub.load_replay(run_dir, None) or hub.replay is None:
            raise InputError(f"{run_dir}: {hub.ended or 'no take to replay'}")
        return f"replay of {run_dir} ({hub.replay.frames} frames)"
    got = take_router(run_dir)
    if got is None:
        raise InputError(f"{run_dir} is not a run folder: no results.json, and no router.json of "
                         "a running take")
    endpoint, run_id, auth = got
    hub.watch(endpoint, run_id, auth, run_dir)  # its operator's credentials, its clock
    hub.follow(run_dir, run_id)
    return f"run {run_id} on {endpoint}, live; its replay when it ends"


def run(args: argparse.Namespace) -> int:
    if args.run_dir is not None and (args.connect is not None or args.run is not None):
        raise InputError("give a run folder or --connect and --run, not both")
    if (args.connect is None) != (args.run is None):
        raise InputError("give --connect and --run together (or neither, to start takes from the page)")
    if not 0.2 <= args.hz <= 30:
        raise InputError(f"--hz must be in 0.2..30, not {args.hz:g}")
    if args.run is not None:
        wire.check_run(args.run)
    if args.auth is not None and args.connect is None:
        raise InputError("--auth needs --connect and --run (a run folder's take and one "
                         "started from the page are read with their own operator's credentials)")
    hub = Hub(Path(args.out), args.hz, Clock(args.clock))
    sock = bind_local(args.port)
    try:
        shows = None
        if args.connect is not None:
            hub.watch(args.connect, args.run, args.auth)
            shows = f"run {args.run} on {args.connect}"
        elif args.run_dir is not None:
            shows = _open_run_dir(hub, Path(args.run_dir))
        url = f"http://{HOST}:{sock.getsockname()[1]}/"
        if args.json:
            print(json.dumps({"url": url, "port": sock.getsockname()[1], "run": args.run,
                              "endpoint": args.connect, "run_dir": args.run_dir}), flush=True)
        else:
            print(f"camsel view: {url}" + (f" ({shows})" if shows else ""), flush=True)
        # uvicorn re-raises the signal that stopped it: as KeyboardInterrupt, so that the
        # finally below still stops the child take and closes the session.
        signal.signal(signal.SIGTERM, _interrupt)
        _Server(server_config(hub), hub).run(sockets=[sock])
    finally:
        hub.close()
        sock.close()
    print("camsel view: stopped", file=sys.stderr)
    return 0
