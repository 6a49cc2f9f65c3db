"""Generate the credentials and access-control rules of one run for a secured Zenoh router.

Writes into --out (mode 0700, every file 0600): router.json5 (the router's config fragment:
user/password dictionary and access_control rules derived from `camsel topology`), passwords.txt
(the dictionary; it stays on the router host) and one <user>.json credentials file per process:
camnode-<h> for every camnode process (h = its lowest camera id), coordinator, sim and operator.
Give each host only the files of the processes it runs (deploy/run-host.sh --auth-dir DIR picks
each child's file by name), start the router with `camsel router --auth-dir DIR`. Passwords are
new on every call: regenerate for every run. (A one-host `camsel launch` makes its own in
DIR/auth/; `camsel launch --router ENDPOINT --auth-dir DIR --run-id RUN` runs a take on a router
started with these.)

--cameras is one host's camera ids, repeatable (one per camera host), grouped into camnode
processes of --per-process K cameras as deploy/run-host.sh groups them on that host.

Examples:
  camsel secure --run take7 --out auth/ --cameras 0-9 --cameras 10-19 --per-process 5
  camsel secure --run take7 --out auth/ --cameras 0-24 --exchange mesh
  camsel secure --run take7 --out auth/ --cameras 0-24 --tls-host 192.168.10.1   # + TLS
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from camsel import security, wire
from camsel.errors import InputError
from camsel.runtime import parse_ids

HELP = "generate per-role credentials and access-control rules of a run (secured router)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--run", required=True, help="run id the rules are for (camsel/<run>/...)")
    p.add_argument("--out", required=True, metavar="DIR", help="directory to write the files to")
    p.add_argument("--cameras", required=True, action="append", metavar="IDS",
                   help="one host's camera ids, e.g. 0-9 (repeatable: one per camera host)")
    p.add_argument("--per-process", type=int, default=1, metavar="K",
                   help="cameras per camnode process on each host (default 1)")
    p.add_argument("--exchange", choices=wire.EXCHANGES, default=None,
                   help="only the routes of this exchange (default: both)")
    p.add_argument("--tls-host", action="append", default=None, metavar="HOST",
                   help="also make a CA and the router's TLS certificate for this address (the IP "
                        "or name in the clients' tls/HOST:PORT endpoint; repeatable); links are "
                        "then encrypted (openssl needed)")


def run(args: argparse.Namespace) -> int:
    wire.check_run(args.run)
    processes = [p for ids in args.cameras
                 for p in security.group_cameras(parse_ids(ids), args.per_process)]
    seen = [j for p in processes for j in p]
    if len(seen) != len(set(seen)):
        raise InputError("a camera id is given for two hosts")
    files = security.generate(args.out, args.run, processes, args.exchange, args.tls_host)
    if args.json:
        print(json.dumps({"run": args.run, "router": str(Path(args.out) / security.ROUTER_FILE),
                          "credentials": {u: str(f) for u, f in files.items()}}))
    else:
        print(f"camsel secure: run {args.run}: {len(files)} users ({len(processes)} camnode "
              f"processes, coordinator, sim, operator) in {args.out}")
        proto = "tls" if args.tls_host else "tcp"
        print(f"  router: camsel router --listen {proto}/HOST:7447 --auth-dir {args.out}")
        print("  hosts:  deploy/run-host.sh ... --auth-dir DIR  (copy only that host's <user>.json)")
    return 0
