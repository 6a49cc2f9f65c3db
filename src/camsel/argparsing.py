"""The argument parser of every camsel command and node: whole flags only, one-line usage errors.

``argparse`` as it ships takes any unambiguous prefix of a flag (``--camera 8`` is read as
``--cameras 8``) and answers a mistake with the whole usage block. :class:`Parser` takes whole
flags only, and a usage error is one line on stderr, exit code 2::

    camsel launch: error: unknown flag --camras (did you mean --cameras?); see --help

The line names the flag, says what is wrong and points to ``--help``.
"""

from __future__ import annotations

import argparse
import difflib
import re
from collections.abc import Iterable
from typing import NoReturn

USAGE_EXIT = 2


def suggest(word: str, choices: Iterable[str]) -> str:
    """`` (did you mean X?)`` for the closest of ``choices`` to ``word``, or ``""``."""
    flag = word.split("=", 1)[0]
    close = difflib.get_close_matches(flag, sorted(set(choices)), n=1, cutoff=0.7)
    return f" (did you mean {close[0]}?)" if close else ""


class Parser(argparse.ArgumentParser):
    """:class:`argparse.ArgumentParser` without abbreviations, whose usage errors are one line.

    Sub-parsers made with ``add_subparsers`` are of this class too (argparse's ``parser_class``).
    """

    def __init__(self, *args, **kwargs) -> None:  # noqa: ANN002, ANN003 (argparse's signature)
        kwargs.setdefault("allow_abbrev", False)
        super().__init__(*args, **kwargs)

    def flags(self) -> list[str]:
        """Every long flag this parser takes."""
        return [s for s in self._option_string_actions if s.startswith("--")]

    def parse_args(self, args=None, namespace=None):  # noqa: ANN001, ANN201 (argparse's signature)
        ns, extras = self.parse_known_args(args, namespace)
        if extras:
            self.unknown(extras, getattr(ns, "_parser", self))
        return ns

    def unknown(self, extras: list[str], parser: Parser) -> NoReturn:
        """One line for the first argument no flag takes, with the closest flag of ``parser``."""
        word = extras[0]
        if word.startswith("-"):
            parser.error(f"unknown flag {word.split('=', 1)[0]}{suggest(word, parser.flags())}")
        parser.error(f"unexpected argument {word!r}")

    def error(self, message: str) -> NoReturn:
        message = message.replace("unrecognized arguments:", "unknown flag")
        bad = re.search(r"invalid choice: '([^']*)' \(choose from (.*)\)$", message)
        if bad:  # a mistyped sub-command or choice: the closest one first
            message += suggest(bad.group(1), re.findall(r"'([^']*)'", bad.group(2)))
        self.exit(USAGE_EXIT, f"{self.prog}: error: {message}; see --help\n")

    def add_subparsers(self, **kwargs):  # noqa: ANN003, ANN201 (argparse's signature)
        action = super().add_subparsers(**kwargs)
        add = action.add_parser

        def add_parser(name: str, **kw) -> Parser:  # noqa: ANN003
            sub = add(name, **kw)
            sub.set_defaults(_parser=sub)  # the sub-command's own flags, for "did you mean"
            return sub

        action.add_parser = add_parser
        return action

