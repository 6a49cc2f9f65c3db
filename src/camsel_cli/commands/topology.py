"""Print the topology of a run: every key under camsel/<run>/, who sends it and who receives it.

The table is `camsel.topology.ROUTES`, the one declaration the nodes are held to (the node runtime
refuses anything not in it). Use it to write access-control rules for a shared router, or to see
what a process of a role will subscribe to before starting it on a host.

Examples:
  camsel topology                      # both exchanges
  camsel topology --exchange forward --run take7 --json
  camsel topology --role camnode       # what a camera process sends and receives
  camsel topology --spec results/demo/run.json --role sim
"""

from __future__ import annotations

import argparse
import json

from camsel import topology, wire

HELP = "print every key of a run with its sender and receivers (the topology the nodes keep)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--exchange", choices=wire.EXCHANGES, default=None,
                   help="only the routes in force with this exchange (default: both)")
    p.add_argument("--run", default="<run>", help="run id to put in the keys (default <run>)")
    p.add_argument("--role", action="append", choices=wire.ROLES, default=None,
                   help="only the routes this role sends or receives (repeatable)")
    p.add_argument("--spec", default=None, metavar="FILE",
                   help="take the run id and the exchange from this run spec (run.json)")


def run(args: argparse.Namespace) -> int:
    if args.spec is not None:
        from camsel.runspec import RunSpec

        spec = RunSpec.load(args.spec)
        args.run, args.exchange = spec.run, spec.exchange
    if args.run != "<run>":
        wire.check_run(args.run)
    rows = topology.as_dicts(args.exchange)
    if args.role:
        rows = [r for r in rows if r["sender"] in args.role or set(r["receivers"]) & set(args.role)]
    for r in rows:
        r["key"] = f"{wire.PREFIX}/{args.run}/{r['key']}"
    if args.json:
        print(json.dumps(rows))
        return 0
    print(f"{'key':<34} {'how':<6} {'sender':<12} {'receivers':<28} {'exchange':<8} what")
    for r in rows:
        print(f"{r['key']:<34} {r['how']:<6} {r['sender']:<12} {', '.join(r['receivers']) or '-':<28} "
              f"{r['exchange'] or 'both':<8} {r['what']}")
    return 0
