"""Usage errors: whole flags only, one line naming the flag and what is wrong, exit 2."""

from __future__ import annotations

import pytest

from camsel.argparsing import Parser, suggest
from camsel_cli.cli import main


def usage_error(capsys: pytest.CaptureFixture[str], *argv: str) -> str:
    with pytest.raises(SystemExit) as exc:
        main(list(argv))
    assert exc.value.code == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    lines = captured.err.splitlines()
    assert len(lines) == 1, captured.err
    assert lines[0].endswith("; see --help")
    return lines[0]


def test_a_prefix_of_a_flag_is_not_that_flag(capsys: pytest.CaptureFixture[str]) -> None:
    # argparse's default would read --camera 8 as --cameras 8
    line = usage_error(capsys, "simulate", "--camera", "8")
    assert line == ("camsel simulate: error: unknown flag --camera (did you mean --cameras?); "
                    "see --help")


@pytest.mark.parametrize(("argv", "expect"), [
    (("launch", "--camras", "8"), "unknown flag --camras (did you mean --cameras?)"),
    (("launch", "--cost", "quantty"), "(did you mean quantity?)"),
    (("launch", "--cameras", "abc"), "argument --cameras"),
    (("lanch",), "(did you mean launch?)"),
    (("simulate", "stray"), "unexpected argument 'stray'"),
    (("simulate", "--zzzz=3"), "unknown flag --zzzz;"),
    ((), "required: COMMAND"),
])
def test_every_usage_error_is_one_line(capsys: pytest.CaptureFixture[str], argv: tuple[str, ...],
                                       expect: str) -> None:
    assert expect in usage_error(capsys, *argv)


def test_suggest_picks_the_closest_and_nothing_when_none_is_close() -> None:
    flags = ["--cameras", "--markers", "--cost", "--rate"]
    assert suggest("--marker", flags) == " (did you mean --markers?)"
    assert suggest("--rat=5", flags) == " (did you mean --rate?)"  # the value is not compared
    assert suggest("--xyzzy", flags) == ""


def test_a_sub_parser_suggests_its_own_flags_only(capsys: pytest.CaptureFixture[str]) -> None:
    root = Parser(prog="tool")
    sub = root.add_subparsers(dest="cmd")
    sub.add_parser("a").add_argument("--alpha")
    sub.add_parser("b").add_argument("--beta")
    with pytest.raises(SystemExit):
        root.parse_args(["b", "--alph"])  # --alpha belongs to "a": no suggestion from it
    assert capsys.readouterr().err == "tool b: error: unknown flag --alph; see --help\n"
    assert root.parse_args(["a", "--alpha", "1"]).alpha == "1"
