"""`camsel`: the command line of the project (one subcommand per module in camsel_cli.commands).

Each command module exports ``HELP`` (one line), ``add_arguments(parser)`` and ``run(args) -> int``.
Every subcommand gets ``--seed``, ``--json`` and ``--no-progress`` (the long ones draw a progress
bar on a terminal's stderr, camsel_cli.progress); bad input ends with a one-line error and exit 2.
The run commands also take ``--config FILE``, a project file (camsel_cli.project) whose settings
become their defaults: the command line is parsed again over them, so a flag given wins.
"""

from __future__ import annotations

import argparse
import atexit
import importlib
import sys
from typing import NoReturn

from camsel.argparsing import Parser
from camsel.errors import InputError
from camsel.process import run_and_exit
from camsel.zconf import check_zenoh_runtime
from camsel_cli import project
from camsel_cli.commands.record import add_record_argument

COMMANDS = ("rig", "costs", "tree", "simulate", "experiment", "launch", "capacity", "router",
            "profile", "topology", "secure", "report", "view", "status", "record", "init")

RECORDS = ("launch", "simulate")  # --record FILE.rrd: the take as a Rerun recording at its end


def build_parser(only: str | None = None) -> Parser:
    """The parser of every command; with ``only`` (a command's name) that command's module alone
    is imported and given its options, the others are listed bare (a process runs one command,
    and importing all of them cost every `camsel` process about 0.1 s of CPU)."""
    parser = Parser(
        prog="camsel",
        description="Camera association trees for optical motion capture: offline simulation, "
                    "experiments, and the distributed run over Eclipse Zenoh.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMANDS:
        if only in COMMANDS and name != only:
            sub.add_parser(name)
            continue
        mod = importlib.import_module(f"camsel_cli.commands.{name}")
        p = sub.add_parser(name, help=mod.HELP, description=mod.__doc__,
                           formatter_class=argparse.RawDescriptionHelpFormatter)
        p.add_argument("--seed", type=int, default=0, help="seed of every random choice (default 0)")
        p.add_argument("--json", action="store_true", help="print machine-readable JSON on stdout")
        p.add_argument("--no-progress", action="store_true",
                       help="no progress bar on stderr (there is none with --json or off a terminal)")
        mod.add_arguments(p)
        if name in project.COMMANDS:
            project.add_config_argument(p)
        if name in RECORDS:
            add_record_argument(p)
        p.set_defaults(_run=mod.run)
    return parser


def _glue_negative_axes(argv: list[str]) -> list[str]:
    """`--up -y` → `--up=-y`: argparse would read a value starting with '-' as an option."""
    out: list[str] = []
    for arg in argv:
        if out and out[-1] == "--up" and arg in ("-x", "-y", "-z"):
            out[-1] = f"--up={arg}"
        else:
            out.append(arg)
    return out


def parse(argv: list[str]) -> argparse.Namespace:
    """Parsed ``argv``; with ``--config FILE`` parsed again over the file's settings (its
    command's defaults now), so that a flag given wins. A usage error or a bad project file:
    one line on stderr, SystemExit 2."""
    parser = build_parser(argv[0] if argv else None)
    args = parser.parse_args(argv)
    if getattr(args, "config", None) is not None:
        parser = build_parser()  # a project file's keys are checked against every command's
        try:
            project.apply_config(parser, args)
        except InputError as exc:
            parser.exit(2, f"camsel {args.command}: error: {exc}\n")
        args = parser.parse_args(argv)
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse(_glue_negative_axes(list(sys.argv[1:] if argv is None else argv)))
    try:
        check_zenoh_runtime()  # what every command's sessions (and its children's) start with
        return int(args._run(args) or 0)
    except InputError as exc:
        print(f"camsel {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"camsel {args.command}: interrupted", file=sys.stderr)
        return 130


def entry() -> NoReturn:
    """The `camsel` command as a process: :func:`main`, then what it left for the process's exit
    (atexit: the live view serving a take's replay), and exit with main's code without the
    interpreter's finalisation (:func:`camsel.process.run_and_exit`), as the nodes do: launch, view
    and status hold Zenoh sessions, whose threads outlive them."""
    def main_then_exit_hooks() -> int:
        try:
            return main()
        finally:
            atexit._run_exitfuncs()

    run_and_exit(main_then_exit_hooks)


if __name__ == "__main__":
    entry()
