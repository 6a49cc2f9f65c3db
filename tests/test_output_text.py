"""What the terminal shows a person: ms for latency, counts with their meaning, no cut lists."""

from __future__ import annotations

import numpy as np

from camsel.geometry import listed
from camsel.profiling import format_latency, ms_text
from camsel_cli.commands.launch import format_drops


def test_ms_text_reads_microseconds_as_milliseconds() -> None:
    assert ms_text(None) == "-"
    assert ms_text(1234.5) == "1.23"      # under 10 ms: two decimals
    assert ms_text(53595.3) == "53.6"     # under 100 ms: one
    assert ms_text(101071.7) == "101"     # above: none (the µs figure, as ms)


def test_latency_table_is_in_ms() -> None:
    p = {"p50_us": 2500.0, "p95_us": 4000.0, "p99_us": 9000.0, "max_us": 12000.0, "n": 7}
    text = format_latency({"stages": {"im_overlap": p}, "end_to_end": p})
    head, row, e2e = text.splitlines()
    assert "p50 ms" in head and "µs" not in text
    assert row.split() == ["im_overlap", "2.50", "4.00", "9.00", "12.0", "7"]
    assert e2e.split()[0] == "end_to_end"


def test_no_list_is_cut_silently() -> None:
    assert listed(["0", "1", "2"]) == "0, 1, 2"
    assert listed([str(j) for j in range(20)]) == "0, 1, 2, 3, 4, 5, 6, 7, 8, 9 and 10 more"


def test_drops_say_what_each_count_means() -> None:
    quiet = {"total": 0, "trees_with_missing_cameras": 0, "missing_cameras": [],
             "row_disagreements": 0}
    assert format_drops(quiet) == "drops: no payload dropped"  # no "0 trees with missing cameras []"
    # 4284 drops: 4000 + 200 + 80 that came too late or twice, 3 + 1 invalid.
    by = {"coordinator/0": {"rows/late": 4000, "frame/duplicate": 80, "rows/cost": 3},
          "camnode/1": {"tables/late": 200, "input/future": 1}}
    busy = {"total": 4284, "by_process": by, "trees_with_missing_cameras": 113,
            "missing_cameras": list(range(20)), "row_disagreements": 8985}
    line = format_drops(busy)
    assert "[" not in line and "{" not in line
    assert "drops: 4280 payload(s) that came too late or twice for their frame" in line
    assert "; 4 payload(s) refused as invalid (" in line
    assert "by process and reason in results.json drops" in line
    late_only = format_drops({**busy, "total": 4000, "by_process": {"c": {"rows/late": 4000}}})
    assert "4000 payload(s) that came too late" in late_only and "invalid" not in late_only
    assert "113 tree(s) built without some cameras' rows (cameras 0, 1, 2, 3, 4, 5, 6, 7, 8, 9 and " \
           "10 more" in line
    assert "8985 camera pair(s) whose two cost rows differed" in line


def _named_rig(n: int):
    from dataclasses import replace

    from sim.rig import generate_rig

    names = tuple(f"cam{800 + 7 * j}" for j in range(n))
    return replace(generate_rig(n, np.random.default_rng(0)), names=names)


def test_drops_and_faults_name_each_camera_beside_its_id() -> None:
    from camsel_cli.commands.launch import format_faults

    rig = _named_rig(12)
    drops = {"total": 0, "trees_with_missing_cameras": 3, "missing_cameras": [2, 11],
             "row_disagreements": 0}
    assert "(cameras 2 (cam814), 11 (cam877); see faults)" in format_drops(drops, rig)
    assert "(cameras 2, 11; see faults)" in format_drops(drops)  # no rig at hand: ids alone
    faults = {"exits": [{"node": "camnode-4", "cameras": [4, 5], "exit": 1, "t_s": 2.5,
                         "restarted": True},
                        {"node": "coordinator", "exit": -9, "t_s": 3.0, "restarted": False}],
              "cameras_missing": [{"camera": 11, "frames": 3, "first": 7, "last": 9, "absent": 0}]}
    assert format_faults(faults, rig).splitlines() == [
        "fault: camnode-4 (camera 4 (cam828), 5 (cam835)) exit 1 at 2.5 s, restarted",
        "fault: coordinator killed by SIGKILL at 3 s, not restarted",
        "fault: camera 11 (cam877) missing from 3 tree(s) of frames 7..9 (late rows)"]


def test_profile_says_what_the_take_lost_with_camera_names() -> None:
    from test_profile import synthetic_result

    from camsel_cli.commands import profile

    real = synthetic_result(2.0)
    real["drops"] = {"total": 0, "trees_with_missing_cameras": 2, "missing_cameras": [3],
                     "row_disagreements": 0}
    real["faults"] = {"exits": [], "cameras_missing": [
        {"camera": 3, "frames": 2, "first": 4, "last": 5, "absent": 2}]}
    lines = profile.format_profile(real, None, 1, _named_rig(6)).splitlines()
    assert "drops: no payload dropped; 2 tree(s) built without some cameras' rows (cameras " \
           "3 (cam821); see faults)" in lines
    assert "fault: camera 3 (cam821) missing from 2 tree(s) of frames 4..5 (absent)" in lines


def test_nodes_not_ready_are_named_with_their_cameras(tmp_path) -> None:  # noqa: ANN001
    from camsel import wire
    from camsel_cli.commands.launch import Processes, _not_ready

    rig = _named_rig(3)
    procs = Processes(tmp_path, {"camnode-0": ([0, 1], rig.camera_labels([0, 1])),
                                 "camnode-2": ([2], rig.camera_labels([2]))})
    missing = {wire.ready_key("r1", "camnode", 2), wire.ready_key("r1", "coordinator", 0)}
    assert _not_ready(missing, "r1", procs) == "camnode-2 (camera 2 (cam814)), coordinator"
    assert _not_ready({wire.ready_key("r1", "camnode", 1)}, "r1", procs) == \
        "camnode-0 (camera 0 (cam800), 1 (cam807))"


def _no_raw_text(text: str) -> None:
    """No Python repr, dict or list, and latency not in µs."""
    for raw in ("{", "}", "['", "[0", "None", "True", "False", "µs", "_us"):
        assert raw not in text, (raw, text)


def test_simulate_says_what_the_level_columns_mean(capsys) -> None:  # noqa: ANN001
    from camsel_cli.cli import main

    assert main(["simulate", "--cameras", "4", "--markers", "10", "--frames", "2", "--rays", "3",
                 "--match", "off", "--no-progress"]) == 0
    out = capsys.readouterr().out
    _no_raw_text(out)
    legend = " ".join(out.split())
    assert "means per frame over 2 frame(s). groups: the level's camera groups" in legend
    assert "new: markers first reconstructable at the level (seen by >= 3 cameras of one group)" in legend
    assert "ray comp.: ray-pair comparisons its merges make (SPEC §9)" in legend


def test_a_capacity_probe_says_its_count_is_of_frames_kept() -> None:
    from camsel_cli.commands.capacity import format_probe

    probe = {"rate_hz": 45.0, "ok": False, "error": None, "kept": 0.96, "frames": 240,
             "kind": "search"}
    assert format_probe(probe) == "45 Hz ✗ 96.0 % of 240 frames kept"
    assert format_probe({**probe, "ok": True, "kept": 1.0, "kind": "confirm"}) == \
        "45 Hz ✓ 100.0 % of 240 frames kept (confirm)"


def test_experiment_says_what_a_run_is(tmp_path, capsys) -> None:  # noqa: ANN001
    from camsel_cli.cli import main

    assert main(["experiment", "--grid", "variants", "--small", "--repeats", "1", "--frames", "2",
                 "--latency-frames", "0", "--variants", "report,max", "--jobs", "1",
                 "--out", str(tmp_path / "v"), "--no-progress"]) == 0
    last = capsys.readouterr().out.splitlines()[-1]
    # the small grid's 2 worlds, each under 2 variants with 2 and with 3 rays: 8 runs
    assert last.startswith("2 worlds (a rig and its markers each), 8 runs (each world under every "
                           "variant, with 2 and 3 rays) in "), last
    assert main(["experiment", "--grid", "small", "--repeats", "1", "--frames", "1", "--jobs", "1",
                 "--out", str(tmp_path / "s"), "--no-progress"]) == 0
    out = capsys.readouterr().out
    _no_raw_text(out)
    # markers {40, 80} × cameras {6, 10} worlds, each under 3 costs × 2 first levels × 2 rays
    assert out.splitlines()[-1].startswith("4 worlds (a rig and its markers each), 48 runs (each "
                                           "world under every cost, first level and rays) in ")


def test_simulate_out_names_every_file_it_wrote(tmp_path, capsys) -> None:  # noqa: ANN001
    from camsel_cli.cli import main

    out = tmp_path / "run"
    run = ["simulate", "--cameras", "4", "--markers", "10", "--frames", "2", "--out", str(out),
           "--no-progress"]
    assert main(run) == 0
    last = capsys.readouterr().out.splitlines()[-1]
    names = ["results.json", "rig.json", "truth.c3d", "markers.c3d", "report.html"]
    assert last == "written: " + ", ".join(str(out / n) for n in names)
    assert sorted(p.name for p in out.iterdir()) == sorted(names)  # each file named, no other
    assert main([*run, "--match", "off"]) == 0  # no markers.c3d now; the earlier run moved aside
    last = capsys.readouterr().out.splitlines()[-1]
    assert last == ("written: " + ", ".join(str(out / n) for n in names if n != "markers.c3d")
                    + f"; an earlier run's outputs moved to {out / 'previous'}")
    assert sorted(p.name for p in (out / "previous").iterdir()) == sorted(names)


def test_launch_names_every_file_and_folder_it_wrote(tmp_path) -> None:  # noqa: ANN001
    """launch's last line lists what is in its --out folder, folders marked, and where an
    earlier take's outputs went (the folder's own listing, made by hand here)."""
    from camsel_cli.commands.launch import written_line

    for name in ("results.json", "rig.json", "run.json", "frames.jsonl"):
        (tmp_path / name).write_text("{}")
    (tmp_path / "logs").mkdir()
    assert written_line(tmp_path) == (f"results: {tmp_path}: frames.jsonl, logs/, results.json, "
                                      "rig.json, run.json")
    (tmp_path / "previous").mkdir()
    assert written_line(tmp_path).endswith(f"; an earlier take's outputs are in {tmp_path / 'previous'}")


def test_a_start_up_that_did_not_finish_says_how_often_the_links_went(tmp_path) -> None:  # noqa: ANN001
    from types import SimpleNamespace

    from camsel.runtime import LINK_LOST
    from camsel_cli.commands.launch import _links_lost

    logs = tmp_path / "logs"
    logs.mkdir()
    (logs / "camnode-0.log").write_text(f"x WARNING {LINK_LOST}\ny INFO link back\nz WARNING {LINK_LOST}\n")
    (logs / "coordinator.log").write_text(f"w WARNING {LINK_LOST}\n")
    (logs / "sim.log").write_text("nothing of the kind\n")
    procs = SimpleNamespace(log_dir=logs, hosted={f"camnode-{j}": ([j], str(j)) for j in range(4)})
    text = _links_lost(procs)
    assert text.startswith("; the nodes' links to the router went 3 time(s) meanwhile (6 processes on ")
    assert "--per-process K" in text
    (logs / "camnode-0.log").write_text("quiet\n")
    (logs / "coordinator.log").write_text("quiet\n")
    assert _links_lost(procs) == ""
