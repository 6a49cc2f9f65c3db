"""Run a standalone Zenoh router until SIGTERM or SIGINT: the router host of a multi-host run.

A stand-in for eclipse `zenohd` where that binary is not available (it is not on PyPI nor in
Debian): a zenoh-python session in router mode with multicast and gossip scouting off, listening
only on the given endpoints. Every camsel node (camnode, coordinator, sim) is a client of it:
`--connect tcp/<ROUTER_IP>:7447`. When it is up it prints one line, "router listening on
<endpoint>", on stdout.

With ``--auth-dir DIR`` (written by `camsel secure`) every client must authenticate with one of
the run's credentials and may only send and receive what its role's access rules allow. What the
access control refused is counted by user and by key (camsel.denials): the router answers a
query on ``camsel/<run>/router/refused`` with the counts so far (JSON; the run's operator may
ask), and says them on stderr when it stops.

Examples:
  camsel router --listen tcp/192.168.10.1:7447
  camsel router --listen tcp/192.168.10.1:7447 --auth-dir auth/   # secured (camsel secure)
  camsel router --config deploy/zenohd-multihost.json5     # with <ROUTER_IP> replaced
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from contextlib import nullcontext
from pathlib import Path

import zenoh

from camsel import security
from camsel.denials import Capture, refused_key
from camsel.denials import summary as refusals
from camsel.errors import InputError
from camsel.zconf import check_endpoint, error_text, load_config, router_config, secure_router
from camsel_cli.signals import StopSignals

HELP = "run a standalone Zenoh router (a zenohd stand-in) for a run across hosts"
# A client whose cable is cut ties up router receive workers until its TCP socket fails (zenoh
# issues #1876, #2709): with zenoh's 2 the whole router stalled for the rest of the cut (up to
# 10 s) once the client's lease expired; with 4 no stall was seen (tests/test_multihost.py).
ROUTER_RUNTIME = "(rx: (worker_threads: 4))"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                        help="tcp/HOST:PORT to listen on, e.g. tcp/192.168.10.1:7447 (repeatable; "
                             "overrides the config file's listen endpoints)")
    parser.add_argument("--config", type=Path, default=None, metavar="FILE",
                        help="zenoh json5 config (e.g. deploy/zenohd-multihost.json5); mode is "
                             "forced to router and scouting off")
    parser.add_argument("--auth-dir", type=Path, default=None, metavar="DIR",
                        help="require user/password authentication and enforce the access-control "
                             "rules of DIR/router.json5 and DIR/passwords.txt (camsel secure)")


def _config(args: argparse.Namespace) -> tuple[zenoh.Config, list[str]]:
    conf, listen = _plain_config(args)
    if getattr(args, "auth_dir", None) is not None:
        secure_router(conf, args.auth_dir)
    return conf, listen


def _plain_config(args: argparse.Namespace) -> tuple[zenoh.Config, list[str]]:
    listen = [check_endpoint(e) for e in (args.listen or [])]
    if args.config is None:
        if not listen:
            raise InputError("give --listen tcp/HOST:PORT (or --config FILE)")
        return router_config(listen), listen
    conf = load_config(args.config)
    conf.insert_json5("mode", json.dumps("router"))
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(listen))
        return conf, listen
    try:
        listen = list(json.loads(conf.get_json("listen/endpoints")))
    except Exception:  # noqa: BLE001 — a config without listen endpoints
        listen = []
    if not listen:
        raise InputError(f"{args.config}: no listen/endpoints; give --listen tcp/HOST:PORT")
    for e in listen:
        if "<" in str(e):
            raise InputError(f"{args.config}: replace the placeholder in listen endpoint {e!r}")
        check_endpoint(str(e).split("#", 1)[0])
    return conf, [str(e) for e in listen]


def run(args: argparse.Namespace) -> int:
    conf, listen = _config(args)
    run_id = None  # a secured router: the run its rules are for, whose refusals it counts
    if getattr(args, "auth_dir", None) is not None:
        run_id = security.run_of(security.load_router_settings(args.auth_dir)[1])
    # Handlers first: a TERM arriving while the router opens still ends it cleanly.
    with StopSignals() as stop, (Capture() if run_id else nullcontext(None)) as refused:
        try:
            os.environ.setdefault("ZENOH_RUNTIME", ROUTER_RUNTIME)  # read once, at the first open
            session = zenoh.open(conf)
        except zenoh.ZError as exc:
            raise InputError(f"cannot start the router on {', '.join(listen)}: "
                             f"{error_text(exc)}") from None
        with session:
            if refused is not None:  # its own session's queryable: not subject to the rules
                session.declare_queryable(
                    refused_key(run_id),
                    lambda q: q.reply(q.key_expr, json.dumps(refused.as_dict())))
            if args.json:
                print(json.dumps({"router": "listening", "endpoints": listen}), flush=True)
            else:
                print(f"router listening on {', '.join(listen)}", flush=True)
            stop.wait()
    if refused is not None:
        print(f"camsel router: {refusals(refused.as_dict())}", file=sys.stderr)
    print("camsel router: stopped", file=sys.stderr)
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m camsel_cli.commands.router ...``: the same as ``camsel router ...``."""
    parser = argparse.ArgumentParser(prog="camsel router", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seed", type=int, default=0, help="unused; accepted like every subcommand")
    parser.add_argument("--json", action="store_true", help="print machine-readable JSON on stdout")
    add_arguments(parser)
    args = parser.parse_args(argv)
    try:
        return run(args)
    except InputError as exc:
        print(f"camsel router: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
