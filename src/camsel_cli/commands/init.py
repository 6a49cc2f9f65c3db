"""Write a commented project file: every setting of `camsel launch`, `simulate`, `profile` and
`capacity`, its meaning and its default, made from the commands' own options (so it is never out
of date). Each setting is commented out at its default; uncomment and edit the ones the project
sets (the rig, the take, the run's options), then run a command with ``--config FILE``: the file's
settings are its defaults, and a flag given on the command line wins (a switch set true in the
file is turned off by its undoing flag: ``--no-markers-loop``, ``--progress``).

Examples:
  camsel init                       # ./camsel.toml
  camsel init rigs/mouse/camsel.toml
  camsel launch --config camsel.toml --frames 600
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from camsel.errors import InputError

HELP = "write a commented project file (camsel.toml) with every run option and its default"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("path", nargs="?", default="camsel.toml", metavar="PATH",
                   help="file to write (default camsel.toml)")
    p.add_argument("--force", action="store_true", help="overwrite PATH if it exists")


def run(args: argparse.Namespace) -> int:
    from camsel_cli.cli import build_parser
    from camsel_cli.project import template

    path = Path(args.path)
    if path.is_dir():
        raise InputError(f"{path} is a directory: name the file, e.g. {path / 'camsel.toml'}")
    if path.exists() and not args.force:
        raise InputError(f"{path} exists: give --force to overwrite it")
    text = template(build_parser(), path.name)
    try:
        path.write_text(text)
    except OSError as exc:
        raise InputError(f"cannot write {path} ({exc.strerror or exc})") from None
    settings = sum(1 for line in text.splitlines() if line.startswith("#") and " = " in line
                   and not line.startswith("# "))
    if args.json:
        print(json.dumps({"path": str(path), "settings": settings}))
    else:
        print(f"camsel init: wrote {path} ({settings} settings with a default, each commented out "
              f"at it); use it with: camsel launch --config {path}")
    return 0
