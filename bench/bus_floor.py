"""The bus floor alone (issue 4 item 3): `python bench/bus_floor.py [--cameras N] [--markers M] ...`.

The same process topology, key expressions and message sizes as the real system (`camsel launch`)
with all compute removed — each stage forwards a payload of the real size at once:

* sim: renders frame 0 once and replays its blobs and predictions every frame; does not score;
* camnode: on frame + blobs, publishes a table with one entry per blob; on its neighbours' tables,
  a zero cost row of length N;
* coordinator: on all rows (or the deadline), a tree of the real shape built once at start-up.

Decoding and validating every payload stays in: that is messaging, not compute. What is left is the
floor that Zenoh and Python impose. `bench/latency.py` and `camsel profile --floor` run it side by
side with the real system; this script runs it on its own and accepts every `camsel launch` option.
"""

from __future__ import annotations

import sys

from camsel_cli.cli import main

if __name__ == "__main__":
    argv = sys.argv[1:]
    defaults = {"--cameras": "20", "--markers": "300", "--frames": "600", "--pace": "lockstep"}
    for opt, val in defaults.items():
        if opt not in argv:
            argv += [opt, val]
    sys.exit(main(["launch", "--floor", *argv]))
