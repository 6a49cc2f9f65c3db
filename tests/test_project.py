"""The project file (`--config camsel.toml`, `camsel init`): the same run as the same flags, flags
win, every bad file is one line and exit 2, and init's file is every command's defaults."""

from __future__ import annotations

import json
import re
import shutil
import tomllib
from pathlib import Path

import pytest

from camsel_cli.cli import build_parser, main, parse
from camsel_cli.project import COMMANDS, settings_of, subparsers

TAKE = Path(__file__).resolve().parent / "data" / "vicon-nexus-51markers-100hz.c3d"


def write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def without_config(args: object) -> dict:
    d = dict(vars(args))
    d.pop("config", None)
    d.pop("_parser", None)  # the same sub-parser, but a fresh object each parse
    return d


def test_a_config_run_is_the_flags_run(tmp_path: Path) -> None:
    # The take is named relative to the file's folder; launch --prepare writes run.json, the
    # description every node reads, and starts nothing.
    proj = tmp_path / "proj"
    proj.mkdir()
    shutil.copy(TAKE, proj / "take.c3d")
    cfg = write(proj / "camsel.toml", 'markers_from = "take.c3d"\nframes = 40\nrate = 50.0\n'
                'cameras = 7\ncost = "quality"\nfirst_level = "max"\nrays = 3\nseed = 5\n'
                'pixel_noise = 0.5\nmarkers_loop = true\nexchange = "mesh"\nper_process = 2\n'
                'tree_timeout_s = 7\nrun = "rcfg"\n')
    flags = ["--markers-from", str(proj / "take.c3d"), "--frames", "40", "--rate", "50",
             "--cameras", "7", "--cost", "quality", "--first-level", "max", "--rays", "3",
             "--seed", "5", "--pixel-noise", "0.5", "--markers-loop", "--exchange", "mesh",
             "--per-process", "2", "--tree-timeout", "7", "--run-id", "rcfg"]
    a, b = tmp_path / "a", tmp_path / "b"
    assert main(["launch", "--prepare", "--config", str(cfg), "--out", str(a)]) == 0
    assert main(["launch", "--prepare", *flags, "--out", str(b)]) == 0
    spec_a, spec_b = (json.loads((d / "run.json").read_text()) for d in (a, b))
    for spec in (spec_a, spec_b):  # each take's own fresh token (camsel.trust), no setting
        spec.pop("token", None)
    assert spec_a == spec_b
    assert spec_a["params"]["cost"] == "quality" and spec_a["tree_timeout_s"] == 7.0
    assert spec_a["pace"] == "realtime" and spec_a["rate"] == 50.0  # untouched: the defaults


def test_a_config_simulate_writes_the_flags_results(tmp_path: Path) -> None:
    cfg = write(tmp_path / "c.toml", 'cameras = 5\nmarkers = 25\nframes = 3\nseed = 2\n'
                'out = "run"\n[simulate]\nmatch = "off"\n')
    assert main(["simulate", "--config", str(cfg), "--no-progress"]) == 0
    assert main(["simulate", "--cameras", "5", "--markers", "25", "--frames", "3", "--seed", "2",
                 "--match", "off", "--out", str(tmp_path / "flags"), "--no-progress"]) == 0
    by_cfg = json.loads((tmp_path / "run" / "results.json").read_text())  # out: beside the file
    by_flags = json.loads((tmp_path / "flags" / "results.json").read_text())
    assert by_cfg == by_flags and "reconstruction" not in by_cfg


def test_flags_win_and_a_command_table_wins_over_the_top(tmp_path: Path) -> None:
    cfg = write(tmp_path / "c.toml", 'cameras = 7\nframes = 9\nmin_rate = 5.0\n'
                '[capacity]\nframes = 300\n[simulate]\nmarkers = 40\n')
    sim = parse(["simulate", "--config", str(cfg), "--cameras", "8"])
    assert (sim.cameras, sim.frames, sim.markers) == (8, 9, 40)  # flag, top level, own table
    cap = parse(["capacity", "--config", str(cfg)])
    assert (cap.cameras, cap.frames, cap.min_rate, cap.markers) == (7, 300, 5.0, None)
    assert parse(["capacity", "--config", str(cfg), "--frames", "20"]).frames == 20
    # launch has no min_rate: the top-level key is capacity's, left alone here
    assert not hasattr(parse(["launch", "--config", str(cfg)]), "min_rate")


@pytest.mark.parametrize(("text", "message"), [
    ("camras = 3\n", "c.toml: unknown key camras (did you mean cameras?)"),
    ("first-level = 'max'\n", "c.toml: unknown key first-level (did you mean first_level?)"),
    ("cameras = 'six'\n", 'c.toml: cameras must be an integer, got "six"'),
    ("cameras = 2.5\n", "c.toml: cameras: expected an integer, got '2.5'"),
    ("sigma = [1, 2]\n", "c.toml: sigma must be a number, got [1, 2]"),
    ("markers_loop = 1\n", "c.toml: markers_loop must be true or false, got 1"),
    ("rig = 3\n", "c.toml: rig must be a string, got 3"),
    ("cost = 'quantty'\n", 'c.toml: cost must be one of "quantity", "quality", "static", got '
                           '"quantty" (did you mean quantity?)'),
    ("rate = 'auto'\n", 'c.toml: rate must be a number, got "auto"'),  # simulate has no auto
    ("[capacity]\nprobes = 2\n", "c.toml [capacity]: unknown key probes (did you mean probe_s?)"),
    ("[launch]\nmin_rate = 5\n", "c.toml [launch]: unknown key min_rate"),  # capacity's
    ("match = 'off'\nreconstruct = 'off'\n", "c.toml: match and reconstruct set one option: keep one"),
    ("run = 'a'\nrun_id = 'b'\n", "c.toml: run and run_id set one option: keep one"),
    ("cameras = \n", "not TOML (Invalid value (at line 1, column 11))"),
    ("cameras = 3\ncameras = 4\n", "not TOML"),
])
def test_a_bad_file_is_one_line_and_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                           text: str, message: str) -> None:
    cfg = write(tmp_path / "c.toml", text)
    with pytest.raises(SystemExit) as exc:
        main(["simulate", "--config", str(cfg)])
    assert exc.value.code == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and err[0].startswith("camsel simulate: error: ")
    assert message in err[0]


def test_a_file_that_is_not_there_or_not_text(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "bin.toml").write_bytes(b"\xff\xfe\x00cameras = 3")
    for name, why in (("none.toml", "cannot read it (No such file or directory)"),
                      (".", "cannot read it (Is a directory)"), ("bin.toml", "not TOML")):
        with pytest.raises(SystemExit) as exc:
            main(["launch", "--config", str(tmp_path / name)])
        assert exc.value.code == 2
        err = capsys.readouterr().err.splitlines()
        assert len(err) == 1 and why in err[0], err


def test_a_value_goes_through_the_later_checks_as_a_flag_does(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # -3 is an integer (the file's check) but no camera count (the run's check, as for --cameras -3)
    cfg = write(tmp_path / "c.toml", "cameras = -3\n")
    assert main(["simulate", "--config", str(cfg)]) == 2
    by_file = capsys.readouterr().err
    assert main(["simulate", "--cameras", "-3"]) == 2
    assert by_file == capsys.readouterr().err and by_file.count("\n") == 1


def _uncommented(text: str) -> str:
    """init's file with every setting line (``#key = value``, ``#[table]``) uncommented."""
    return "\n".join(line[1:] if re.match(r"#(\w+ = |\[\w+\]$)", line) else line
                     for line in text.splitlines())


def test_init_writes_every_option_at_every_commands_default(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "camsel.toml"
    assert main(["init", str(path)]) == 0
    assert str(path) in capsys.readouterr().out
    text = path.read_text()
    assert tomllib.loads(text) == {}  # as written, everything is commented out
    live = tmp_path / "live.toml"
    live.write_text(_uncommented(text))
    doc = tomllib.loads(live.read_text())
    assert {"cameras", "cost", "pace", "secure", "capacity", "simulate"} <= set(doc)
    parsers = subparsers(build_parser())
    for command in COMMANDS:
        # the file's defaults are the parser's own, for each command (capacity's frames in its table)
        base = parse([command])
        assert without_config(parse([command, "--config", str(live)])) == without_config(base)
        for dest, action in settings_of(parsers[command]).items():  # each default is in the file
            if action.default is not None:
                assert dest in doc or dest in doc.get(command, {}), (command, dest)
                assert text.count(f"\n#{dest} = ") >= 1
    assert main(["init", str(path)]) == 2  # not over an existing file
    assert "exists: give --force" in capsys.readouterr().err
    assert main(["init", str(path), "--force"]) == 0


def test_every_switch_set_true_in_the_file_is_turned_off_by_its_no_flag(tmp_path: Path) -> None:
    from camsel_cli.project import NO_NEGATIVE

    parsers = subparsers(build_parser())
    checked = 0
    for command in COMMANDS:
        for dest, action in settings_of(parsers[command]).items():
            if action.nargs != 0 or action.const is not True or dest in NO_NEGATIVE:
                continue  # not a store_true switch
            cfg = write(tmp_path / f"{command}-{dest}.toml", f"[{command}]\n{dest} = true\n")
            name = action.option_strings[0][2:]
            flag = "--" + name[3:] if name.startswith("no-") else "--no-" + name
            assert getattr(parse([command, "--config", str(cfg)]), dest) is True, (command, dest)
            assert getattr(parse([command, "--config", str(cfg), flag]), dest) is False, flag
            assert getattr(parse([command, flag]), dest) is False  # and without a file, the default
            checked += 1
    assert checked >= 4 * 3  # each command has several (--json, --strict, --markers-loop, ...)
    sim = parse(["simulate", "--config", str(write(tmp_path / "c.toml", "save_trees = true\n")),
                 "--no-save-trees", "--save-trees"])
    assert sim.save_trees is True  # the last flag given wins, as argparse's own


def test_help_and_init_say_how_to_turn_a_true_off(tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["launch", "--help"])
    help_text = " ".join(capsys.readouterr().out.split())
    assert "--markers-loop loop the take" in help_text
    assert "(--no-markers-loop undoes it, over a project file's markers_loop = true)" in help_text
    assert "(--progress undoes it, over a project file's no_progress = true)" in help_text
    assert "--no-secure" not in help_text  # --secure is a no-op: --no-secure would read as --insecure
    assert main(["init", str(tmp_path / "camsel.toml")]) == 0
    text = " ".join((tmp_path / "camsel.toml").read_text().replace("#", " ").split())
    assert "a switch set true here is turned off by its --no- flag" in text
    assert "(--no-markers-loop undoes it, over a project file's markers_loop = true) " \
           "markers_loop = false" in text


def test_absent_takes_an_array_as_its_flag_takes_a_comma_list(tmp_path: Path) -> None:
    cfg = write(tmp_path / "c.toml", 'cameras = 6\nframes = 2\nrun = "ab"\nabsent = [0, "2-3"]\n')
    a, b = tmp_path / "a", tmp_path / "b"
    assert main(["launch", "--prepare", "--config", str(cfg), "--out", str(a)]) == 0
    assert main(["launch", "--prepare", "--cameras", "6", "--frames", "2", "--run-id", "ab",
                 "--absent", "0,2-3", "--out", str(b)]) == 0
    spec_a, spec_b = (json.loads((d / "run.json").read_text()) for d in (a, b))
    for spec in (spec_a, spec_b):
        spec.pop("token", None)
    assert spec_a == spec_b
    assert parse(["launch", "--config", str(write(tmp_path / "one.toml", "absent = 4\n"))]).absent == "4"


@pytest.mark.parametrize(("value", "message"), [
    ("[true]", 'absent must be a string or an array of camera ids (e.g. "0-2,7" or [0, 1, 2, 7]), '
               "got [True]"),
    ("[]", "absent must be a string or an array of camera ids"),
    ("[1.5]", "absent must be a string or an array of camera ids"),
    ("[[1]]", "absent must be a string or an array of camera ids"),
    ('["x"]', "--absent: bad camera ids 'x': expected e.g. 3, 0-24 or 0-9,20"),  # the flag's check
])
def test_a_bad_absent_array_is_one_line_and_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                   value: str, message: str) -> None:
    cfg = write(tmp_path / "c.toml", f"cameras = 4\nabsent = {value}\n")
    try:
        code = main(["launch", "--prepare", "--config", str(cfg), "--out", str(tmp_path / "o")])
    except SystemExit as exc:
        code = exc.code
    assert code == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and err[0].startswith("camsel launch: error: ") and message in err[0], err
    assert not (tmp_path / "o").exists()


def test_simulate_and_launch_take_each_others_name_for_the_reconstruction() -> None:
    # simulate calls it --match, launch --reconstruct: either name reaches the same setting.
    for command, dest in (("simulate", "match"), ("launch", "reconstruct")):
        for flag in ("--match", "--reconstruct"):
            assert getattr(parse([command, flag, "identity"]), dest) == "identity"
    assert parse(["simulate"]).match == "geometry" and parse(["launch"]).reconstruct == "off"


def test_a_project_file_takes_either_name_for_the_reconstruction(tmp_path: Path) -> None:
    # As on the command line: a top-level key reaches both commands, a table's its own.
    for key in ("match", "reconstruct"):
        cfg = write(tmp_path / f"{key}.toml", f'{key} = "identity"\n')
        assert parse(["simulate", "--config", str(cfg)]).match == "identity"
        assert parse(["launch", "--config", str(cfg)]).reconstruct == "identity"
    cfg = write(tmp_path / "t.toml", '[launch]\nmatch = "geometry"\n[simulate]\nreconstruct = "off"\n')
    assert parse(["launch", "--config", str(cfg)]).reconstruct == "geometry"
    assert parse(["simulate", "--config", str(cfg)]).match == "off"
