"""Evaluation (SPEC §9), the offline run, `camsel simulate` and `camsel experiment`."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sim.evaluate import all_pairs_ray_comparisons, evaluate_tree


def _g(children, cameras):
    return {"children": list(children), "cameras": list(cameras), "score": 0.0}


def _tree4():
    """(0,1), (2,3) at level 0, then everything."""
    return {"n_cameras": 4, "first_level": "greedy", "cost": "quantity",
            "levels": [[_g([0, 1], [0, 1]), _g([2, 3], [2, 3])],
                       [_g([0, 1], [0, 1, 2, 3])]]}


def _obs(rows, m):
    o = np.zeros((len(rows), m), dtype=bool)
    for j, ms in enumerate(rows):
        o[j, list(ms)] = True
    return o


def _strip(levels, *keys):
    return [tuple(lv[k] for k in keys) for lv in levels]


KEYS = ("level", "groups", "merges", "new", "rate", "unmatched", "cumulative_share",
        "ray_comparisons")


# --- hand-worked examples -------------------------------------------------------------------

def test_two_rays_by_hand():
    # cam0 {0,1,2}, cam1 {0,1}, cam2 {2,3}, cam3 {3}; marker 4 unseen.
    obs = _obs([{0, 1, 2}, {0, 1}, {2, 3}, {3}], 5)
    ev = evaluate_tree(_tree4(), obs, 2)
    # level 0: (0,1) gets m0, m1; (2,3) gets m3 → 3 new of 5; rays 3·2 + 2·1 = 8.
    # level 1: m2 (cams 0, 2) → 1 new of 2; unmatched rays before: cam0 1, cam2 1 → 1·1.
    assert _strip(ev["levels"], *KEYS) == [
        (0, 2, 2, 3, 0.6, 2, 0.75, 8),
        (1, 1, 1, 1, 0.5, 1, 1.0, 1)]
    assert ev["reconstructable"] == 4
    assert ev["all_pairs_ray_comparisons"] == 23  # 3·2+3·2+3·1+2·2+2·1+2·1
    assert ev["group_comparisons"] == 3 and ev["all_pairs_group_comparisons"] == 6


def test_an_absent_marker_counts_nowhere():
    # The same frame, but marker 4 is absent (a gap of a recorded take), not merely unseen.
    obs = _obs([{0, 1, 2}, {0, 1}, {2, 3}, {3}], 5)
    ev = evaluate_tree(_tree4(), obs, 2, n_present=4)
    # level 0: 3 new of 4 present; level 1: m2, 1 new of the 1 left, nothing unmatched.
    assert _strip(ev["levels"], *KEYS) == [
        (0, 2, 2, 3, 0.75, 1, 0.75, 8),
        (1, 1, 1, 1, 1.0, 0, 1.0, 1)]
    assert ev["reconstructable"] == 4
    with pytest.raises(ValueError, match="n_present"):  # a marker observed cannot be absent
        evaluate_tree(_tree4(), obs, 2, n_present=3)


def test_three_rays_by_hand_level0_reconstructs_nothing():
    # cam0 {0,1,3}, cam1 {0,1}, cam2 {0,2}, cam3 {1,2}: m0, m1 seen by 3 cameras.
    obs = _obs([{0, 1, 3}, {0, 1}, {0, 2}, {1, 2}], 4)
    ev = evaluate_tree(_tree4(), obs, 3)
    # level 0: pairs cannot hold 3 cameras; rays 3·2 + 2·2 = 10.
    # level 1: m0, m1 → 2 of 4; every ray still unmatched: (3+2)·(2+2) = 20.
    assert _strip(ev["levels"], *KEYS) == [
        (0, 2, 2, 0, 0.0, 4, 0.0, 10),
        (1, 1, 1, 2, 0.5, 2, 1.0, 20)]
    assert ev["reconstructable"] == 2
    assert ev["all_pairs_ray_comparisons"] == 30


def test_rate_zero_at_a_higher_level():
    # Same world with 2 rays: level 0 takes m0, m1 (0,1) and m2 (2,3); m3 is seen once only,
    # so the merge at level 1 adds nothing although cam0 still has one unmatched ray (m3).
    obs = _obs([{0, 1, 3}, {0, 1}, {0, 2}, {1, 2}], 4)
    ev = evaluate_tree(_tree4(), obs, 2)
    assert _strip(ev["levels"], *KEYS) == [
        (0, 2, 2, 3, 0.75, 1, 1.0, 10),
        (1, 1, 1, 0, 0.0, 1, 1.0, 0)]  # cam0's m3 against nothing in (2,3)


def test_rate_defined_zero_when_nothing_left():
    obs = np.ones((4, 1), dtype=bool)
    ev = evaluate_tree(_tree4(), obs, 2)
    assert [lv["rate"] for lv in ev["levels"]] == [1.0, 0.0]   # 0/0 → 0.0
    assert [lv["unmatched"] for lv in ev["levels"]] == [0, 0]
    assert ev["levels"][1]["ray_comparisons"] == 0


def test_nothing_reconstructable_share_is_one():
    obs = _obs([{0}, {1}, {2}, {3}], 4)
    ev = evaluate_tree(_tree4(), obs, 2)
    assert ev["reconstructable"] == 0
    assert [lv["cumulative_share"] for lv in ev["levels"]] == [1.0, 1.0]
    assert [lv["new"] for lv in ev["levels"]] == [0, 0]


def test_single_child_group_makes_no_comparisons():
    # N = 3: (0,1) and 2 alone at level 0, then all.
    tree = {"n_cameras": 3, "first_level": "greedy", "cost": "quantity",
            "levels": [[_g([0, 1], [0, 1]), _g([2], [2])], [_g([0, 1], [0, 1, 2])]]}
    obs = _obs([{0, 1}, {1}, {0, 2}], 3)
    ev = evaluate_tree(tree, obs, 2)
    # level 0: merge (0,1) only: 2·1 = 2; m1 reconstructed. level 1: m0 (cams 0, 2);
    # rays before: group (0,1) = 1 (cam0's m0), group (2) = 2 → 2.
    assert _strip(ev["levels"], "merges", "new", "ray_comparisons", "unmatched") == [
        (1, 1, 2, 2), (1, 1, 2, 1)]
    assert ev["group_comparisons"] == 2 and ev["all_pairs_group_comparisons"] == 3


def test_single_camera():
    tree = {"n_cameras": 1, "first_level": "greedy", "cost": "quantity",
            "levels": [[_g([0], [0])]]}
    ev = evaluate_tree(tree, np.ones((1, 3), dtype=bool), 2)
    assert _strip(ev["levels"], *KEYS) == [(0, 1, 0, 0, 0.0, 3, 1.0, 0)]
    assert ev["all_pairs_ray_comparisons"] == 0 and ev["group_comparisons"] == 0


def test_output_types_are_plain():
    ev = evaluate_tree(_tree4(), _obs([{0, 1, 2}, {0, 1}, {2, 3}, {3}], 5), 2)
    json.dumps(ev)
    for lv in ev["levels"]:
        for k in ("level", "groups", "merges", "new", "unmatched", "ray_comparisons"):
            assert type(lv[k]) is int
        assert type(lv["rate"]) is float and type(lv["cumulative_share"]) is float


def test_shape_mismatch_rejected():
    with pytest.raises(ValueError):
        evaluate_tree(_tree4(), np.ones((3, 2), dtype=bool), 2)


# --- properties against a loop reference on real trees --------------------------------------

def _reference(tree, obs, rays):
    """Marker-by-marker, group-by-group loops: the definition of SPEC §9 read literally."""
    n, m = obs.shape
    done = set()
    out = []
    prev = None
    unmatched = m
    for groups in tree["levels"]:
        def rays_of(cams, done=done):
            return sum(sum(1 for x in range(m) if obs[c, x] and x not in done) for c in cams)
        comp = 0
        for g in groups:
            if len(g["children"]) == 2:
                a, b = g["children"]
                ca = [a] if prev is None else prev[a]["cameras"]
                cb = [b] if prev is None else prev[b]["cameras"]
                comp += rays_of(ca) * rays_of(cb)
        new = {x for g in groups for x in range(m)
               if x not in done and sum(obs[c, x] for c in g["cameras"]) >= rays}
        out.append((len(new), comp, unmatched - len(new)))
        unmatched -= len(new)
        done |= new
        prev = groups
    return out


@settings(max_examples=40, deadline=None)
@given(n=st.integers(1, 9), m=st.integers(1, 12), rays=st.sampled_from([2, 3]),
       first=st.sampled_from(["greedy", "max"]), seed=st.integers(0, 2**31))
def test_matches_reference_and_completes(n, m, rays, first, seed):
    from coordinator.tree import association_tree

    rng = np.random.default_rng(seed)
    C = rng.random((n, n))
    C = np.triu(C, 1) + np.triu(C, 1).T
    obs = rng.random((n, m)) < 0.4
    tree = association_tree(C, first, "quantity")
    ev = evaluate_tree(tree, obs, rays)
    assert [(lv["new"], lv["ray_comparisons"], lv["unmatched"]) for lv in ev["levels"]] \
        == _reference(tree, obs, rays)
    total = sum(lv["new"] for lv in ev["levels"])
    assert total == ev["reconstructable"] == int((obs.sum(0) >= rays).sum())
    assert ev["levels"][-1]["cumulative_share"] == 1.0
    shares = [lv["cumulative_share"] for lv in ev["levels"]]
    assert shares == sorted(shares)
    s = obs.sum(1)
    assert ev["all_pairs_ray_comparisons"] == sum(int(s[j]) * int(s[k])
                                                  for j in range(n) for k in range(j + 1, n))
    assert all_pairs_ray_comparisons(obs) == ev["all_pairs_ray_comparisons"]


# --- the offline run -------------------------------------------------------------------------

def _params(**kw):
    from sim.simulate import RunParams

    base = {"cameras": 12, "markers": 60, "cost": "quantity", "first_level": "greedy",
            "rays": 2, "frames": 1, "seed": 3}
    base.update(kw)
    return RunParams(**base)


def test_simulate_deterministic_and_seeded():
    from sim.simulate import run_simulation

    a = json.dumps(run_simulation(_params(frames=2)))
    b = json.dumps(run_simulation(_params(frames=2)))
    c = json.dumps(run_simulation(_params(frames=2, seed=4)))
    assert a == b
    assert a != c


def test_simulate_json_shape():
    from sim.simulate import run_simulation

    one = run_simulation(_params())
    assert set(one) == {"params", "reconstructable", "levels", "all_pairs_ray_comparisons",
                        "group_comparisons", "all_pairs_group_comparisons", "identification"}
    assert one["params"]["cameras"] == 12 and one["params"]["rig"] is None
    # 12 cameras: 6, 3, 2, 1 groups.
    assert [lv["groups"] for lv in one["levels"]] == [6, 3, 2, 1]
    assert one["group_comparisons"] == 11 and one["all_pairs_group_comparisons"] == 66
    assert one["levels"][-1]["cumulative_share"] == 1.0
    many = run_simulation(_params(frames=3, rays=3))
    assert len(many["frames"]) == 3 and [f["frame"] for f in many["frames"]] == [0, 1, 2]
    assert many["levels"][0]["new"] == 0.0
    mean_new = np.mean([f["levels"][1]["new"] for f in many["frames"]])
    assert many["levels"][1]["new"] == pytest.approx(mean_new)
    json.dumps(many)


def test_first_frame_of_longer_run_equals_single_frame_run():
    from sim.simulate import run_simulation

    one = run_simulation(_params(cost="quality", first_level="max"))
    many = run_simulation(_params(cost="quality", first_level="max", frames=2))
    assert many["frames"][0]["levels"] == one["levels"]


def test_static_tree_built_once_and_identical():
    from sim.simulate import make_rig, simulate_frames

    p = _params(cost="static", frames=3)
    res = list(simulate_frames(p, make_rig(p)))
    assert all(r.tree == res[0].tree for r in res)
    assert all(r.C is res[0].C for r in res)
    assert res[0].tree["cost"] == "static"
    dyn = list(simulate_frames(_params(frames=2), make_rig(p)))
    assert not np.array_equal(dyn[0].C, dyn[1].C)   # dynamic costs follow the markers


def test_simulate_with_rig_file(tmp_path):
    from camsel.rigio import save_rig
    from sim.simulate import make_rig, run_simulation

    rig = make_rig(_params(cameras=7))
    save_rig(rig, tmp_path / "rig.json")
    r = run_simulation(_params(cameras=99, rig=str(tmp_path / "rig.json")))
    assert r["params"]["cameras"] == 7
    assert r == run_simulation(_params(cameras=7)) | {"params": r["params"]}


# --- CLI -------------------------------------------------------------------------------------

@pytest.fixture(autouse=True)
def _only_our_commands(monkeypatch):
    """Build the CLI with just the subcommands under test (the others are tested elsewhere)."""
    import camsel_cli.cli

    monkeypatch.setattr(camsel_cli.cli, "COMMANDS", ("simulate", "experiment"))


def test_cli_simulate_table_and_json(capsys):
    from camsel_cli.cli import main

    assert main(["simulate", "--cameras", "10", "--markers", "50", "--rays", "3",
                 "--cost", "static", "--first-level", "max"]) == 0
    out = capsys.readouterr().out
    assert "level" in out and "all-pairs" in out and "cost=static" in out
    assert main(["simulate", "--cameras", "10", "--markers", "50", "--json", "--seed", "2",
                 "--frames", "2"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["params"]["seed"] == 2 and len(d["frames"]) == 2


@pytest.mark.parametrize("argv", [
    ["--cameras", "0"], ["--cameras", "501"], ["--markers", "0"], ["--frames", "0"],
    ["--sigma", "0"], ["--sigma", "nan"], ["--dropout", "1.5"], ["--spurious", "-1"],
    ["--cost", "nope"], ["--rays", "4"], ["--rig", "/nonexistent/rig.json"]])
def test_cli_simulate_bad_args_exit_2(argv, capsys):
    from camsel_cli.cli import main

    try:
        code = main(["simulate", "--markers", "10", "--cameras", "4"] + argv)
    except SystemExit as exc:   # argparse rejects choices itself
        code = exc.code
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err and "error" in err[-1]


# --- experiment ------------------------------------------------------------------------------

def test_experiment_small_end_to_end(tmp_path, capsys):
    """The small grid with real reconstruction (--match geometry): its counts, CSV, summary and
    figures, and the same runs.csv whatever --jobs."""
    from camsel_cli.cli import main
    from sim.experiment import GRIDS, RECON_FIELDS

    out = tmp_path / "exp"
    assert main(["experiment", "--grid", "small", "--repeats", "2", "--out", str(out),
                 "--jobs", "1", "--match", "geometry", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["match"] == "geometry"
    g = GRIDS["small"]
    worlds = len(g["markers"]) * len(g["cameras"]) * 2
    assert summary["worlds"] == worlds and summary["runs"] == worlds * 12
    with open(out / "runs.csv") as fh:
        rows = list(csv.DictReader(fh))
    # levels per run: N=6 → 3, 2, 1 groups; N=10 → 5, 3, 2, 1.
    levels = {6: 3, 10: 4}
    assert len(rows) == summary["csv_rows"] == sum(
        levels[n] * 12 * 2 * len(g["markers"]) for n in g["cameras"])
    assert {r["cost"] for r in rows} == {"quantity", "quality", "static"}
    assert {r["seed"] for r in rows} == {"0", "1"}
    # Each run's reconstruction columns, the same on each of its level rows (no times in them).
    assert set(RECON_FIELDS) <= set(rows[0])
    per_run: dict[tuple, set] = {}
    for r in rows:
        key = (r["markers"], r["cameras"], r["rays"], r["cost"], r["first_level"], r["seed"])
        per_run.setdefault(key, set()).add(tuple(r[k] for k in RECON_FIELDS))
    assert len(per_run) == worlds * 12 and all(len(v) == 1 for v in per_run.values())
    for (vals,) in per_run.values():
        row = dict(zip(RECON_FIELDS, vals, strict=True))
        assert 0 < float(row["tree_true_positives"]) <= float(row["oracle_true_positives"]) + 1e-9
        assert float(row["tree_ray_tests"]) < float(row["all_pairs_ray_tests"])
    summary = (out / "summary.md").read_text()
    assert "## Real reconstruction (SPEC §9b)" in summary and "real reconstruction (geometry" in summary
    assert "mean ± sd" in summary
    # The grid in words, not a Python dict
    assert "markers 40, 80 × cameras 6, 10 × rays 2, 3" in summary and "{'" not in summary
    for png in ("fig8_cameras.png", "fig9_markers.png"):
        data = (out / png).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000

    out2 = tmp_path / "exp2"
    assert main(["experiment", "--grid", "small", "--repeats", "2", "--out", str(out2),
                 "--jobs", "2", "--match", "geometry"]) == 0
    assert (out2 / "runs.csv").read_bytes() == (out / "runs.csv").read_bytes()
    capsys.readouterr()
    assert main(["experiment", "--grid", "variants", "--small", "--match", "geometry",
                 "--out", str(tmp_path / "v")]) == 2
    assert "--match is an option of the grids paper and small" in capsys.readouterr().err


def test_experiment_bad_args(capsys):
    from camsel_cli.cli import main

    assert main(["experiment", "--grid", "small", "--repeats", "0"]) == 2
    assert "repeats" in capsys.readouterr().err


def test_progress_bar_tty_and_not():
    import io

    from sim.experiment import Progress

    class Tty(io.StringIO):
        def isatty(self):
            return True

    s = Tty()
    p = Progress(3, "x", s)
    for _ in range(3):
        p.step()
    p.close()
    assert "\r" in s.getvalue() and "3/3" in s.getvalue()
    s2 = io.StringIO()
    p = Progress(2, "x", s2)
    p.step()
    p.step()
    p.close()
    assert s2.getvalue().count("\n") == 1 and "2/2 worlds" in s2.getvalue()
