"""The run description every process reads (camsel.runspec): the file round-trips, every bad field
is a one-line InputError naming it, and relative paths are taken from the file's folder."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import pytest

from camsel.errors import InputError
from camsel.runspec import (
    DEADLINE_FRACTION,
    SPEC_VERSION,
    TABLE_WAIT_FRACTION,
    Outputs,
    RunParams,
    RunSpec,
    default_budget_ms,
)


def _spec(**kw) -> RunSpec:
    params = RunParams(cameras=6, markers=40, cost="quality", first_level="max", rays=3,
                       frames=7, sigma=0.03, seed=5, cap=3, dropout=0.1, spurious=0.5,
                       occluders=2, pixel_noise=0.4, memory=True, rebuild_every=2, assign="global")
    base = dict(run="r-1", rig="rig.json", params=params, rate=60.0, pace="lockstep",
                budget_ms=900.0, deadline_ms=400.0, table_wait_ms=200.0, exchange="mesh",
                expect=(0, 2, 5), per_process=2, history=100, floor=True, clock="wall",
                startup_timeout_s=9.0, tree_timeout_s=3.0,
                outputs=Outputs("sim-result.json", "frames.jsonl", "trees.jsonl"))
    return RunSpec(**{**base, **kw})


def test_round_trip_through_the_file(tmp_path: Path) -> None:
    spec = _spec(rig=str(tmp_path / "rig.json"),
                 outputs=Outputs(*(str(tmp_path / n) for n in ("a.json", "f.jsonl", "t.jsonl"))))
    path = spec.save(tmp_path / "run.json")
    assert RunSpec.load(path) == spec
    data = json.loads(path.read_text())
    assert data["spec"] == SPEC_VERSION and data["expect"] == [0, 2, 5]
    assert data["params"]["assign"] == "global" and data["outputs"]["trees"].endswith("t.jsonl")
    # A take's own fields are written only for a take (as RunParams.as_dict always did).
    assert "markers_from" not in data["params"]
    take = replace(spec, params=replace(spec.params, markers_from=str(tmp_path / "take.json"),
                                        markers_loop=True, markers_rate=60.0))
    assert RunSpec.load(take.save(tmp_path / "take-run.json")) == take


def test_a_minimal_file_takes_the_defaults() -> None:
    spec = RunSpec.from_dict({"spec": 1, "run": "r", "rig": "rig.json", "params": {}})
    assert spec.params == RunParams()
    assert spec.expect == () and spec.expected(4) == [0, 1, 2, 3]
    # The default budget: 3 periods of the rate in real time, the tree timeout in lockstep.
    assert spec.budget_ms == pytest.approx(3 * 1000 / spec.rate)
    lock = RunSpec.from_dict({"spec": 1, "run": "r", "rig": "x", "params": {}, "pace": "lockstep",
                              "tree_timeout_s": 2.5, "rate": 10})
    assert lock.budget_ms == 2500.0
    assert default_budget_ms(50.0, "realtime", 9.0) == 60.0
    assert default_budget_ms(50.0, "lockstep", 9.0) == 9000.0
    # A file that leaves out the timeouts waits as long as `camsel launch` does by default.
    from camsel_cli.cli import build_parser
    launch = build_parser().parse_args(["launch"])
    assert (spec.startup_timeout_s, spec.tree_timeout_s) == \
        (launch.startup_timeout, launch.tree_timeout) == (180.0, 25.0)


def test_relative_paths_are_taken_from_the_files_folder(tmp_path: Path) -> None:
    sub = tmp_path / "take"
    sub.mkdir()
    spec = _spec(params=replace(_spec().params, markers_from="walk.json", rig="../lab/rig.json"),
                 outputs=Outputs("sim-result.json", None, "/abs/trees.jsonl"))
    loaded = RunSpec.load(spec.save(sub / "run.json"))
    assert loaded.rig == str(sub / "rig.json")
    assert loaded.outputs == Outputs(str(sub / "sim-result.json"), None, "/abs/trees.jsonl")
    assert loaded.params.markers_from == str(sub / "walk.json")
    assert loaded.params.rig == str(sub / "../lab/rig.json")
    # Read from another working directory, the same files.
    assert RunSpec.load(Path(str(sub)) / "run.json") == loaded


def test_expected_refuses_an_id_outside_the_rig() -> None:
    assert _spec().expected(6) == [0, 2, 5]
    with pytest.raises(InputError, match="camera id 5 .*not in the rig"):
        _spec().expected(5)


GOOD = _spec().to_dict()

# (where in the JSON, the bad value, words of the message). None as a value: the key is removed.
BAD = [
    ((), "[]", "expected a JSON object"),
    (("spec",), 2, "spec version 2"),
    (("spec",), None, "spec version None"),
    (("run",), None, "missing field 'run'"),
    (("run",), "a/b", "bad run id"),
    (("rig",), "", "rig must name a rig file"),
    (("rig",), 3, "rig must name a rig file"),
    (("params",), None, "missing field 'params'"),
    (("params",), [1], "params: expected an object"),
    (("colour",), "red", "unknown field 'colour'"),
    (("params", "colour"), 1, "params: unknown field 'colour'"),
    (("rate",), 0, "rate must be a number of Hz > 0"),
    (("rate",), "fast", "rate must be a number"),
    (("rate",), float("inf"), "rate must be a number"),
    (("budget_ms",), -1, "budget_ms must be a number of ms > 0"),
    (("budget_ms",), True, "budget_ms must be a number"),
    (("deadline_ms",), -5, "deadline_ms must be a number of ms >= 0 or null"),
    (("deadline_ms",), 0, "deadline_ms must be > 0"),
    (("deadline_ms",), 1000.0, "deadline_ms (1000) exceeds budget_ms (900)"),
    (("table_wait_ms",), "x", "table_wait_ms must be a number"),
    (("table_wait_ms",), 400.0, "table_wait_ms (400) must be below the deadline (400 ms)"),
    (("relay_wait_ms",), -1, "relay_wait_ms must be a number of ms >= 0 or null"),
    (("pace",), "fast", "pace must be one of realtime, lockstep"),
    (("exchange",), "bus", "exchange must be one of mesh, forward"),
    (("clock",), "sun", "clock must be one of"),
    (("expect",), [0, -1], "expect: expected a list of camera ids >= 0"),
    (("expect",), "0-3", "expect: expected a list of camera ids"),
    (("expect",), [2, 0], "expect: camera ids must be ascending, each once"),
    (("expect",), [1, 1], "expect: camera ids must be ascending, each once"),
    (("per_process",), 0, "per_process must be an integer >= 1"),
    (("per_process",), 1.5, "per_process must be an integer >= 1"),
    (("history",), 0, "history must be an integer >= 1 and <= 10000000"),
    (("floor",), "yes", "floor must be true or false"),
    (("startup_timeout_s",), 0, "startup_timeout_s must be a number of s > 0"),
    (("tree_timeout_s",), -1, "tree_timeout_s must be a number of s > 0"),
    (("outputs",), "x", "outputs: expected an object"),
    (("outputs", "result"), "", "outputs: result must be a path or null"),
    (("outputs", "plots"), "p", "outputs: unknown field 'plots'"),
    (("params", "cameras"), 2.5, "params: cameras must be an integer"),
    (("params", "markers"), "40", "params: markers must be an integer"),
    (("params", "sigma"), "0.05", "params: sigma must be a finite number"),
    (("params", "dropout"), None, "params: dropout must be a finite number"),
    (("params", "memory"), 1, "params: memory must be true or false"),
    (("params", "cost"), "cheap", "params: cost must be one of quantity, quality, static"),
    (("params", "first_level"), "min", "params: first_level must be one of"),
    (("params", "assign"), "best", "params: assign must be one of greedy, global"),
    (("params", "rays"), 4, "params: rays must be one of 2, 3"),
    (("params", "rays"), True, "params: rays must be one of 2, 3"),
    (("params", "cap"), 0, "params: cap must be an integer >= 1 or null"),
    (("params", "markers_from"), 7, "params: markers_from must be a non-empty string or null"),
    (("params", "markers_rate"), 0, "params: markers_rate must be a number of Hz > 0 or null"),
]


def _with(data: dict, where: tuple[str, ...], value: object) -> object:
    if not where:
        return json.loads(value) if isinstance(value, str) else value
    out = json.loads(json.dumps(data))
    node = out
    for k in where[:-1]:
        node = node[k]
    if value is None and where[-1] not in ("spec", "dropout", "markers_from"):
        del node[where[-1]]
    else:
        node[where[-1]] = value
    return out


@pytest.mark.parametrize(("where", "value", "words"), BAD, ids=[f"{'.'.join(w)}={v!r}" for w, v, _ in BAD])
def test_every_bad_field_is_a_one_line_error(where, value, words) -> None:
    with pytest.raises(InputError) as err:
        RunSpec.from_dict(_with(GOOD, where, value), "run.json")
    message = str(err.value)
    assert message.startswith("run.json: ") and words in message, message
    assert "\n" not in message


def test_an_unreadable_or_broken_file_is_one_line(tmp_path: Path) -> None:
    with pytest.raises(InputError, match=r"cannot read run spec .*missing\.json") as err:
        RunSpec.load(tmp_path / "missing.json")
    broken = tmp_path / "run.json"
    broken.write_text('{"spec": 1, ')
    with pytest.raises(InputError, match="not valid JSON") as err:
        RunSpec.load(broken)
    assert "\n" not in str(err.value)


def test_default_deadlines_are_shares_of_the_budget() -> None:
    """No deadline or table wait in the file: the defaults are shares of the budget, and the
    relation between them is checked with those shares (wait 0.5 < deadline 0.85 × budget)."""
    assert TABLE_WAIT_FRACTION < DEADLINE_FRACTION <= 1
    spec = _spec(deadline_ms=None, table_wait_ms=None)
    assert RunSpec.from_dict(spec.to_dict()) == spec
    with pytest.raises(InputError, match=r"table_wait_ms \(800\) must be below the deadline \(765 ms\)"):
        RunSpec.from_dict({**spec.to_dict(), "table_wait_ms": 800.0})


def test_run_params_has_one_home() -> None:
    from sim.simulate import RunParams as FromSim
    assert FromSim is RunParams


def test_launch_builds_the_spec_its_options_say(tmp_path: Path) -> None:
    """`camsel launch`'s checked options become the spec every node reads: each setting is the
    option of its name, the defaults resolved once (budget = 3 periods of --rate), the cameras
    that take part are those not --absent, the rig and the sim's files sit beside run.json."""
    from camsel_cli.cli import build_parser
    from camsel_cli.commands._checks import check_launch

    args = build_parser().parse_args([
        "launch", "--cameras", "5", "--markers", "40", "--frames", "3", "--rate", "60",
        "--absent", "2", "--exchange", "mesh", "--deadline-ms", "30", "--run-id", "abc",
        "--clock", "wall", "--save-trees", "--history", "50", "--relay-wait-ms", "5",
        "--out", str(tmp_path / "o")])
    spec = check_launch(args).spec
    assert (spec.run, spec.rig, spec.rate, spec.budget_ms) == ("abc", "rig.json", 60.0, 50.0)
    assert spec.expect == (0, 1, 3, 4) and spec.exchange == "mesh" and spec.deadline_ms == 30.0
    # A deadline given alone: the cameras' wait is its default share of it (30 × 0.75 / 0.85 ms)
    assert spec.table_wait_ms == pytest.approx(30 * 0.75 / 0.85)
    assert spec.clock == "wall" and spec.history == 50
    assert spec.relay_wait_ms == 5.0  # an option of a setting's name needs no code in launch
    assert spec.startup_timeout_s == args.startup_timeout and spec.tree_timeout_s == args.tree_timeout
    assert spec.outputs == Outputs("sim-result.json", "frames.jsonl", "trees.jsonl")
    assert spec.params == RunParams(cameras=5, markers=40, frames=3)
    assert RunSpec.from_dict(spec.to_dict()) == spec
    assert not (tmp_path / "o").exists()  # checking writes nothing


def test_a_spec_can_hold_its_rig(tmp_path: Path) -> None:
    """``rig`` may be the rig's SPEC §3 object itself: the file is then all a host needs (read
    from any folder), the rig comes back bit for bit, and a bad rig inside is one line."""
    import numpy as np

    from camsel.rigio import rig_to_dict
    from sim.frames import rig_rng
    from sim.rig import generate_rig

    rig = generate_rig(6, rig_rng(3))
    spec = _spec(rig=rig_to_dict(rig))
    (tmp_path / "host").mkdir()
    loaded = RunSpec.load(spec.save(tmp_path / "host" / "run.json"))
    assert loaded == spec.relative_to(tmp_path / "host")  # the outputs, not the rig, are paths
    assert loaded.rig == spec.rig
    back = loaded.load_rig()
    for name in ("K", "R_wc", "T_wc", "volume"):
        assert np.array_equal(getattr(back, name), getattr(rig, name)), name
    broken = {**spec.to_dict(), "rig": {**rig_to_dict(rig), "voxel": -1}}
    with pytest.raises(InputError) as err:
        RunSpec.from_dict(broken, "run.json")
    assert str(err.value).startswith("run.json: rig: ") and "\n" not in str(err.value)


def test_relay_wait_must_come_before_the_cameras_table_wait() -> None:
    """The forward exchange's bundle time: a bundle sent after the cameras stopped waiting for
    tables is never used, so a relay wait at or past the table wait (200 ms here) is refused;
    with the mesh exchange there is no relay and the field is not related to anything."""
    ok = _spec(exchange="forward", relay_wait_ms=150.0)
    assert RunSpec.from_dict(ok.to_dict()) == ok
    assert RunSpec.from_dict({**ok.to_dict(), "relay_wait_ms": None}).relay_wait_ms is None
    with pytest.raises(InputError, match=r"relay_wait_ms \(200\) must be below the cameras' table "
                                         r"wait \(200 ms\)"):
        RunSpec.from_dict({**ok.to_dict(), "relay_wait_ms": 200.0})
    mesh = _spec(exchange="mesh", relay_wait_ms=500.0)
    assert RunSpec.from_dict(mesh.to_dict()) == mesh
