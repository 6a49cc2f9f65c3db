"""The project file: one TOML file (``camsel.toml``) with the rig, the take and every run option of
`camsel launch`, `simulate`, `profile` and `capacity` (``--config FILE``), like anipose's config.toml.

Its keys are the options' Python names (``--first-level`` → ``first_level``; an option with two
names takes either, as launch's ``--reconstruct``/``--match`` and simulate's ``--match``/
``--reconstruct`` do; the RunSpec names ``startup_timeout_s``, ``tree_timeout_s`` and ``run`` name
their options too). Each value goes
through its option's own argparse type and choices and becomes that option's default, so a flag
given on the command line wins and every later check (RunParams, RunSpec, launch's checks) is the
one a flag meets: the file is another way to write the command line, not a second description.

* Relative paths in it (the options whose value is a FILE or DIR: rig, markers_from, out, ...)
  are relative to the file's folder.
* A switch set ``true`` in the file is turned off by its ``--no-`` flag (:func:`add_negatives`).
* An option taking a comma list of camera ids (``absent``) takes a TOML array too: ``[0, "4-6"]``.
* A table named after a command (``[capacity]``) holds settings of that command only; they win
  over the top-level ones, which each command takes where it has the option.
* A key no command has, a value of the wrong type, a file that cannot be read or is not TOML: one
  line naming the file and the key, exit 2.

:func:`template` writes the commented file of `camsel init` from the parsers themselves.
"""

from __future__ import annotations

import argparse
import json
import textwrap
import tomllib
from pathlib import Path
from typing import Any

from camsel.argparsing import suggest
from camsel.errors import InputError
from camsel_cli.commands._params import _count

COMMANDS = ("launch", "simulate", "profile", "capacity")  # the commands that take --config
ALIASES = {"startup_timeout_s": "startup_timeout", "tree_timeout_s": "tree_timeout", "run": "run_id"}
PATH_METAVARS = frozenset({"FILE", "DIR", "FILE.rrd"})  # an option naming a path, as --help shows it
LIST_METAVARS = frozenset({"IDS"})  # an option taking a comma list (--absent 0-2,7): a TOML array too
SKIP = frozenset({"help", "config"})  # options that are no setting of a project
# switches given no --no- form: launch's --secure is a no-op kept for older command lines, and a
# --no-secure would read as --insecure
NO_NEGATIVE = frozenset({"secure"})
_NUMBER_TYPES = {int: "an integer", _count: "an integer", float: "a number"}
_SWITCHES = (argparse._StoreTrueAction, argparse._StoreFalseAction)


class Negative(argparse._StoreFalseAction):
    """``--no-X`` of a switch ``--X`` (``--X`` of ``--no-X``): sets the same setting false, so
    that a project file's ``X = true`` can be turned off from the command line (not a setting of
    its own)."""


def add_config_argument(p: argparse.ArgumentParser) -> None:
    """``--config FILE`` on a command of :data:`COMMANDS`, and a ``--no-X`` beside each of its
    switches ``--X`` (the command line always wins over the file, a true in it included)."""
    p.add_argument("--config", default=None, metavar="FILE",
                   help="project file (TOML, `camsel init` writes one): its settings are this "
                        "command's defaults; a flag given here wins (a switch set true there is "
                        "turned off by its --no- form)")
    add_negatives(p)


def add_negatives(p: argparse.ArgumentParser) -> None:
    """``--no-X`` (hidden in --help; ``--X``'s own help names it) for every ``--X`` store_true
    option of ``p`` that is a project setting and has no such form yet (``--X`` for a
    ``--no-X`` switch: ``--progress`` undoes ``--no-progress``)."""
    for group in p._action_groups:
        for action in list(group._group_actions):
            if not isinstance(action, argparse._StoreTrueAction) or action.dest in SKIP | NO_NEGATIVE:
                continue
            flag = next((s for s in action.option_strings if s.startswith("--")), None)
            if flag is None:
                continue
            neg = "--" + flag[5:] if flag.startswith("--no-") else "--no-" + flag[2:]
            if neg in p._option_string_actions:
                continue
            group.add_argument(neg, dest=action.dest, action=Negative, default=action.default,
                               help=argparse.SUPPRESS)
            action.help = f"{action.help or ''} ({neg} undoes it, over a project file's " \
                          f"{action.dest} = true)"


def subparsers(root: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    """Each sub-command's parser of the root parser, by name."""
    action = next(a for a in root._actions if isinstance(a, argparse._SubParsersAction))
    return dict(action.choices)


def settings_of(parser: argparse.ArgumentParser) -> dict[str, argparse.Action]:
    """The actions a project file may set, by dest."""
    return {a.dest: a for a in parser._actions if a.dest not in SKIP and not isinstance(a, Negative)}


def is_path(action: argparse.Action) -> bool:
    """Whether ``action``'s value names a file or folder (its metavar says so)."""
    return action.metavar in PATH_METAVARS


def _show(value: Any) -> str:
    return json.dumps(value) if isinstance(value, str | bool) else repr(value)


def _kind(action: argparse.Action) -> str:
    if isinstance(action, _SWITCHES):
        return "true or false"
    if action.metavar in LIST_METAVARS:
        return 'a string or an array of camera ids (e.g. "0-2,7" or [0, 1, 2, 7])'
    if action.choices is not None:
        return "one of " + ", ".join(_show(c) for c in action.choices)
    if action.type is None:
        return "a string"
    return _NUMBER_TYPES.get(action.type, "a string or a number")


def check_value(action: argparse.Action, value: Any, where: str) -> Any:
    """``value`` (from TOML) converted by ``action``'s type and checked against its choices, as
    argparse does a flag's text; InputError naming ``where`` (``FILE: key``) otherwise."""
    wrong = InputError(f"{where} must be {_kind(action)}, got {_show(value)}")
    if isinstance(action, _SWITCHES):
        if not isinstance(value, bool):
            raise wrong
        return value
    if action.metavar in LIST_METAVARS:
        value = _comma_list(value, wrong)
    if isinstance(value, bool) or not isinstance(value, str | int | float):
        raise wrong  # a table, an array or a date is no option's value
    if isinstance(value, str) and action.type in _NUMBER_TYPES or \
            action.type is None and not isinstance(value, str):
        raise wrong
    out = value
    if action.type is not None:
        try:
            out = action.type(str(value))
        except argparse.ArgumentTypeError as exc:
            raise InputError(f"{where}: {exc}") from None
        except (TypeError, ValueError):
            raise wrong from None
    if action.choices is not None and out not in action.choices:
        close = suggest(str(out), [str(c) for c in action.choices])
        raise InputError(f"{where} must be {_kind(action)}, got {_show(value)}{close}")
    return out


def _comma_list(value: Any, wrong: InputError) -> Any:
    """A TOML array of ids or ranges (``[0, 1, "4-6"]``) as the comma list its flag takes
    (``"0,1,4-6"``), or an integer as its text; any other value as it is."""
    items = value if isinstance(value, list) else [value] if isinstance(value, int) else None
    if items is None:
        return value
    if not items or any(isinstance(v, bool) or not isinstance(v, int | str) for v in items):
        raise wrong
    return ",".join(str(v) for v in items)


def read_file(path: str | Path) -> dict[str, Any]:
    """The TOML document at ``path``; InputError (one line) if it cannot be read or parsed."""
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except OSError as exc:
        raise InputError(f"--config {path}: cannot read it ({exc.strerror or exc})") from None
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"--config {path}: not TOML ({exc})") from None
    except UnicodeDecodeError:
        raise InputError(f"--config {path}: not TOML (not UTF-8 text)") from None


def names_of(parser: argparse.ArgumentParser) -> dict[str, str]:
    """The keys a project file may give ``parser``'s settings, each to its dest: the dest, and
    the Python name of each long option (launch's ``--match`` is its ``reconstruct`` too)."""
    out: dict[str, str] = {}
    for dest, action in settings_of(parser).items():
        out[dest] = dest
        for flag in action.option_strings:
            if flag.startswith("--"):
                out.setdefault(flag[2:].replace("-", "_"), dest)
    return out


def _key(key: str, known: dict[str, str], where: str) -> str:
    """``key``'s dest (an alias resolved); InputError with the closest known key if it is none."""
    name = ALIASES.get(key, key)
    if name not in known:
        raise InputError(f"{where}: unknown key {key}{suggest(key, set(known) | set(ALIASES))}")
    return known[name]


def config_defaults(parsers: dict[str, argparse.ArgumentParser], command: str,
                    path: str | Path) -> dict[str, Any]:
    """The settings of project file ``path`` for ``command``, checked and converted: dest → value.

    Every key of the file is checked to be an option of some command (of its table's command in
    a table); the values ``command`` takes are converted by its own options' types."""
    doc, base = read_file(path), Path(path).resolve().parent
    mine, names = settings_of(parsers[command]), names_of(parsers[command])
    every = {k: k for c in COMMANDS if c in parsers for k in names_of(parsers[c])}
    top: dict[str, tuple[str, Any]] = {}  # dest → (where, value)
    own: dict[str, tuple[str, Any]] = {}
    named: dict[str, str] = {}  # name or dest → the top-level key that set it
    for key, value in doc.items():
        if isinstance(value, dict) and key in COMMANDS:
            if key not in parsers:
                continue  # a parser built without that command (tests build a few)
            where = f"{path} [{key}]"
            known = names_of(parsers[key])
            for k, v in value.items():
                dest = _key(k, known, where)
                if key == command:
                    own[dest] = (f"{where} {k}", v)
            continue
        name = _key(key, every, str(path))  # some command's setting (an alias resolved)
        dest = names.get(name)
        for one in {name, dest} - {None}:
            if one in named:
                raise InputError(f"{path}: {named[one]} and {key} set one option: keep one")
            named[one] = key
        if dest is not None:  # else another command's option
            top[dest] = (f"{path}: {key}", value)
    out: dict[str, Any] = {}
    for dest, (where, value) in {**top, **own}.items():
        if dest not in mine:
            continue  # another command's option
        value = check_value(mine[dest], value, where)
        if is_path(mine[dest]) and isinstance(value, str) and value and not Path(value).is_absolute():
            value = str(base / value)
        out[dest] = value
    return out


def apply_config(root: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Make the settings of ``args.config`` the defaults of ``args.command``'s parser; parse the
    command line again afterwards, so that its flags win."""
    parsers = subparsers(root)
    parsers[args.command].set_defaults(**config_defaults(parsers, args.command, args.config))


# ---- camsel init --------------------------------------------------------------------------------
def toml_value(value: Any) -> str:
    """``value`` (a default: bool, int, float or str) written as TOML."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(value)  # inf and nan are TOML too
    return json.dumps(str(value))  # a TOML basic string


def _comment(text: str) -> list[str]:
    return textwrap.wrap(text, 98, initial_indent="# ", subsequent_indent="# ") or ["#"]


def _entry(dest: str, action: argparse.Action, note: str = "") -> list[str]:
    """The commented lines of one setting: its help, then ``#key = default`` (or, with no
    default, what kind of value it takes)."""
    text = (action.help or "").replace("%(default)s", str(action.default))
    lines = _comment(text + note)
    if action.default is None:
        kind = "a path (relative to this file)" if is_path(action) else _kind(action)
        lines.append(f"# {dest}: {kind}; unset by default")
    else:
        lines.append(f"#{dest} = {toml_value(action.default)}")
    return lines


HEADER = """\
# camsel project file: the settings of camsel launch, simulate, profile and capacity
# (camsel COMMAND --config {name}). Written by camsel init from the commands' own options.
#
# Every setting is shown commented out at its default: uncomment a line to set it. The keys are
# the options' names (--first-level is first_level); a flag given on the command line wins over
# this file, and a switch set true here is turned off by its --no- flag (markers_loop = true:
# --no-markers-loop). Relative paths (a FILE or DIR: rig, markers_from, out, ...) are relative to this
# file's folder.
# Top-level settings apply to each command that has the option; a table named after a command
# (e.g. [capacity]) holds settings for that command only, over the top-level ones.
"""


def template(root: argparse.ArgumentParser, name: str = "camsel.toml") -> str:
    """The commented project file: launch's options at the top level (grouped as its --help
    groups them), then a table per other command with its own options and the defaults that
    differ from launch's."""
    parsers = subparsers(root)
    lead = parsers[COMMANDS[0]]
    lines = [HEADER.format(name=name)]
    groups: dict[str, list[str]] = {}
    lacking = {c: set(settings_of(lead)) - set(settings_of(parsers[c])) for c in COMMANDS[1:]}
    for group in lead._action_groups:
        for action in group._group_actions:
            if action.dest in SKIP or isinstance(action, Negative):
                continue
            without = [c for c, dests in lacking.items() if action.dest in dests]
            note = f" (not an option of {', '.join(without)})" if without else ""
            title = "general" if group.title == "options" else group.title
            groups.setdefault(title, []).extend(["", *_entry(action.dest, action, note)])
    for title, body in groups.items():
        lines += ["", f"# ---- {title} " + "-" * max(0, 92 - len(title)), *body]
    mine = settings_of(lead)
    for command in COMMANDS[1:]:
        body = []
        for dest, action in settings_of(parsers[command]).items():
            other = mine.get(dest)
            if other is None or other.default != action.default:
                body += ["", *_entry(dest, action)]
        if body:
            lines += ["", "", f"# ---- {command} only " + "-" * (86 - len(command)), "#",
                      f"#[{command}]", *body]
    return "\n".join(lines) + "\n"
