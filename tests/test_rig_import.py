"""`camsel rig --import`: calibration readers (camsel.calib) and the import command.

Each format is written by the test from synthetic cameras with known world → camera poses, imported
through the CLI, and checked against the source convention's own projection x = K (R X + t).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from camnode.partition import space_partition
from camsel.calib import build_rig, read_calibration
from camsel.geometry import Rig, look_at, project, world_to_camera
from camsel.rigio import load_rig, rig_to_dict
from camsel_cli import cli

ANIPOSE = Path(__file__).resolve().parent / "data" / "anipose-12cam-calibration.toml"
SCALE = {"mm": 1e-3, "cm": 1e-2, "m": 1.0}
# Source world (Panoptic) with y down: X_src = M X for a z-up world X.
Z_UP_TO_Y_DOWN = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])


@pytest.fixture
def rig_cli(monkeypatch):
    monkeypatch.setattr(cli, "COMMANDS", ("rig",))
    return cli.main


def _cameras(n: int = 4) -> list[dict]:
    """n cameras ~2 m around a target, world → camera (R, t) in a z-up metre world; K with fx ≠ fy
    and an off-centre principal point so that axis or K mix-ups show in the pixels."""
    target = np.array([0.3, -0.2, 1.0])
    out = []
    for j in range(n):
        a = 2 * math.pi * j / n + 0.3
        centre = target + np.array([2.0 * math.cos(a), 2.0 * math.sin(a), 0.8 + 0.2 * j])
        R_wc = look_at(centre, target + 0.05 * j)
        roll = 0.2 * (j - 1)  # turn the image about the optical axis
        c, s = math.cos(roll), math.sin(roll)
        R_wc = R_wc @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
        R = R_wc.T
        K = np.array([[1000.0 + 10 * j, 0.0, 640.3], [0.0, 1012.5 + 10 * j, 470.9], [0.0, 0.0, 1.0]])
        out.append({"name": f"cam{j}x", "K": K, "R": R, "t": -R @ centre, "size": [1280, 960],
                    "dist": [0.0, 0.0, 0.0, 0.0, 0.0] if j else [-0.1, 0.01, 0.0, 0.0, 0.0]})
    return out


def _rvec(R: np.ndarray) -> np.ndarray:
    """Axis × angle of a rotation (log map; angles well inside (0, π) here)."""
    angle = math.acos(max(-1.0, min(1.0, (np.trace(R) - 1) / 2)))
    axis = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / (2 * math.sin(angle))
    return axis * angle


def _in_units(cams: list[dict], units: str, M: np.ndarray | None = None) -> list[dict]:
    """The same cameras with the world in ``units`` (and turned by M: X_src = M X)."""
    M = np.eye(3) if M is None else M
    k = 1.0 / SCALE[units]
    return [dict(c, R=c["R"] @ M.T, t=c["t"] * k) for c in cams]


def _toml_list(a) -> str:
    a = np.asarray(a, float)
    if a.ndim == 1:
        return "[" + ", ".join(repr(float(x)) for x in a) + "]"
    return "[" + ", ".join(_toml_list(r) for r in a) + "]"


def write_anipose(path: Path, cams: list[dict]) -> None:
    lines = []
    for j, c in enumerate(cams):
        lines += [f"[cam_{j}]", f'name = "{c["name"]}"', f"size = {c['size']}",
                  f"matrix = {_toml_list(c['K'])}", f"distortions = {_toml_list(c['dist'])}",
                  f"rotation = {_toml_list(_rvec(c['R']))}",
                  f"translation = {_toml_list(c['t'])}", ""]
    lines += ["[metadata]", "adjusted = false", "error = 0.3"]
    path.write_text("\n".join(lines) + "\n")


def write_opencv_json(path: Path, cams: list[dict]) -> None:
    out = []
    for j, c in enumerate(cams):
        cam = {"name": c["name"], "K": c["K"].tolist(), "t": c["t"].reshape(3, 1).tolist(),
               "dist": c["dist"]}
        if j % 2:  # both accepted spellings of rotation and size
            cam.update(rvec=_rvec(c["R"]).tolist(), width=c["size"][0], height=c["size"][1])
        else:
            cam.update(R=c["R"].tolist(), size=c["size"])
        out.append(cam)
    path.write_text(json.dumps({"cameras": out}))


def _fs_matrix(a, indent: str) -> str:
    a = np.atleast_2d(np.asarray(a, float))
    if a.shape[0] == 1 and a.size == 3:
        a = a.reshape(3, 1)
    data = ", ".join(repr(float(x)) for x in a.ravel())
    return (f"!!opencv-matrix\n{indent}   rows: {a.shape[0]}\n{indent}   cols: {a.shape[1]}\n"
            f"{indent}   dt: d\n{indent}   data: [ {data} ]")


def write_opencv_yaml(path: Path, cams: list[dict]) -> None:
    """OpenCV FileStorage YAML keyed by camera name."""
    lines = ["%YAML:1.0", "---"]
    for c in cams:
        lines += [f"{c['name']}:", f"   camera_matrix: {_fs_matrix(c['K'], '   ')}",
                  f"   R: {_fs_matrix(c['R'], '   ')}", f"   T: {_fs_matrix(c['t'], '   ')}",
                  f"   dist: {_fs_matrix(np.asarray(c['dist']).reshape(1, -1), '   ')}",
                  f"   image_size: [ {c['size'][0]}, {c['size'][1]} ]"]
    path.write_text("\n".join(lines) + "\n")


def write_panoptic(path: Path, cams: list[dict]) -> None:
    out = [{"name": c["name"], "type": "hd", "resolution": c["size"], "K": c["K"].tolist(),
            "distCoef": c["dist"], "R": c["R"].tolist(), "t": c["t"].reshape(3, 1).tolist()}
           for c in cams]
    path.write_text(json.dumps({"calibDataSource": "synthetic", "cameras": out}))


def write_camsel(path: Path, cams: list[dict]) -> None:
    n = len(cams)
    rig = Rig(volume=np.array([1.0, 1, 1]), voxel=0.1, K=np.array([c["K"] for c in cams]),
              R_wc=np.array([c["R"].T for c in cams]),
              T_wc=np.array([-c["R"].T @ c["t"] for c in cams]),
              width=np.full(n, 1280), height=np.full(n, 960), near=np.full(n, 0.1),
              far=np.full(n, 5.0))
    path.write_text(json.dumps(rig_to_dict(rig)))


# format id → (writer, --format, file suffix, units the file is written in, source up axis)
CASES = {
    "anipose": (write_anipose, "anipose", ".toml", "mm", None),
    "opencv-json": (write_opencv_json, "opencv", ".json", "m", None),
    "opencv-yaml": (write_opencv_yaml, "opencv", ".yaml", "m", None),
    "panoptic": (write_panoptic, "panoptic", ".json", "cm", "-y"),
    "camsel": (write_camsel, "camsel", ".json", "m", None),
}


def _points(n: int = 50) -> np.ndarray:
    """World points (z-up, metres) near the synthetic target, in front of every camera."""
    rng = np.random.default_rng(5)
    return np.array([0.3, -0.2, 1.0]) + rng.uniform(-0.3, 0.3, (n, 3))


@pytest.mark.parametrize("case", list(CASES))
def test_import_projects_like_the_source(rig_cli, tmp_path, capsys, case):
    writer, fmt, suffix, units, up = CASES[case]
    M = Z_UP_TO_Y_DOWN if up == "-y" else None
    src = _in_units(_cameras(), units, M)
    path, out = tmp_path / f"calib{suffix}", tmp_path / "rig.json"
    writer(path, src)
    argv = ["rig", "--import", str(path), "--format", fmt, "--out", str(out), "--json"]
    if up:
        argv += ["--up", up]  # the space-separated spelling of a negative axis
    assert rig_cli(argv) == 0, capsys.readouterr().err
    summary = json.loads(capsys.readouterr().out)
    rig = load_rig(out)
    assert rig.n_cameras == 4 and summary["units"] == units
    if fmt != "camsel":
        assert summary["names"] == [c["name"] for c in src]
        assert any("distortion" in w and "ignored" in w for w in summary["warnings"])
        assert summary["cameras"][0]["dist_ignored"][0] == -0.1
    X_src = _points() @ (np.eye(3) if M is None else M).T / SCALE[units]
    # The imported world is the source's turned by one proper rotation Q (identity unless --up),
    # with lengths in metres; Q is read off the rig and must map the source's up axis to +z.
    Q = rig.R_wc[0] @ src[0]["R"]
    assert np.allclose(Q, np.rint(Q), atol=1e-9) and np.isclose(np.linalg.det(Q), 1.0)
    up_src = {"-y": np.array([0, -1.0, 0]), None: np.array([0, 0, 1.0])}[up]
    assert np.allclose(Q @ up_src, [0, 0, 1])
    X_cam = (X_src @ Q.T) * SCALE[units]
    for j, c in enumerate(src):
        x = (c["K"] @ (c["R"] @ X_src.T + c["t"][:, None])).T  # the source's own convention
        pix_src = x[:, :2] / x[:, 2:]
        pix = project(world_to_camera(X_cam, rig.R_wc[j], rig.T_wc[j]), rig.K[j])
        assert np.max(np.abs(pix - pix_src)) < 1e-6, (case, j)
        assert (rig.width[j], rig.height[j]) == (1280, 960)
    # Round trip: the in-process import equals the saved and re-loaded file bit for bit.
    again = build_rig(read_calibration(path, fmt), str(path), units=units, up=up or "z")
    assert again.rig.same_as(rig)
    # The auto volume holds the region the cameras look at.
    lo, hi = rig.bounds
    target = Q @ (np.array([0.3, -0.2, 1.0]) @ (np.eye(3) if M is None else M).T)
    assert np.all(lo < target) and np.all(target < hi)


def test_reimport_camsel_is_exact(rig_cli, tmp_path):
    """A camsel rig re-imported with its own volume keeps every pose bit for bit."""
    src = tmp_path / "src.json"
    write_camsel(src, _cameras())
    first, second = tmp_path / "a.json", tmp_path / "b.json"
    assert rig_cli(["rig", "--import", str(src), "--format", "camsel", "--out", str(first)]) == 0
    assert rig_cli(["rig", "--import", str(first), "--format", "camsel", "--out", str(second)]) == 0
    a, b, orig = load_rig(first), load_rig(second), load_rig(src)
    assert np.array_equal(a.R_wc, orig.R_wc) and np.array_equal(a.T_wc, orig.T_wc)
    assert a.same_as(b)  # the auto volume and derived ranges depend only on the cameras


def test_shared_anipose_file(rig_cli, tmp_path, capsys):
    out = tmp_path / "mouse.json"
    assert rig_cli(["rig", "--import", str(ANIPOSE), "--format", "anipose", "--out", str(out),
                    "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    rig = load_rig(out)
    assert s["n_cameras"] == 12 and s["names"][0] == "cam088" and s["units"] == "mm"
    assert all(c["width"] == 1440 and c["height"] == 1080 for c in s["cameras"])
    # 1440 px at f ≈ 1800 px: 2·atan(720/1800) ≈ 43.6°.
    assert all(40 < c["fov_deg"][0] < 47 and 30 < c["fov_deg"][1] < 36 for c in s["cameras"])
    # Cameras 0.5–0.9 m from the volume they share (the mouse rig), not a room.
    d = [c["distance_to_centre"] for c in s["cameras"]]
    assert 0.4 < min(d) and max(d) < 1.0 and np.all(rig.volume < 1.2) and np.all(rig.volume > 0.3)
    # The volume holds the point nearest to every optical axis (where the rig looks).
    A, b = np.zeros((3, 3)), np.zeros(3)
    for R, T in zip(rig.R_wc, rig.T_wc, strict=True):
        P = np.eye(3) - np.outer(R[:, 2], R[:, 2])
        A, b = A + P, b + P @ T
    focus = np.linalg.solve(A, b)
    lo, hi = rig.bounds
    assert np.all(lo < focus) and np.all(focus < hi)
    part = space_partition(rig)
    assert np.all(part.mean(axis=1) > 0.2)  # every camera sees a good share of the voxels
    per_voxel = part.sum(axis=0)
    assert np.mean(per_voxel >= 2) > 0.8 and s["voxels_seen_by_2"] == np.mean(per_voxel >= 2)
    assert s["cameras_per_voxel"]["max"] == 12 and s["overlap_degree"]["min"] >= 6
    # Derived ranges: near below, far beyond the volume for each camera; voxel = smallest side / 20.
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                        for z in (lo[2], hi[2])])
    dist = np.linalg.norm(rig.T_wc[:, None, :] - corners[None], axis=-1)
    assert np.all(rig.far >= dist.max(axis=1)) and np.all(rig.near < dist.min(axis=1))
    assert rig.voxel == pytest.approx(rig.volume.min() / 20, rel=0.05)
    assert any("distortion" in w for w in s["warnings"])


def test_room_rig_auto_volume(tmp_path):
    """A generated ceiling+walls rig of a 5 m room: the auto volume is about the room."""
    from sim.frames import rig_rng
    from sim.rig import generate_rig

    path = tmp_path / "room.json"
    path.write_text(json.dumps(rig_to_dict(generate_rig(20, rig_rng(1)))))
    rig = build_rig(read_calibration(path, "camsel"), str(path)).rig
    lo, hi = rig.bounds
    assert np.all(lo < 1.5) and np.all(hi > 3.5)     # the room's central 2 m cube is inside
    assert np.all(lo > -1.0) and np.all(hi < 6.0)    # and the box is not much larger than the room
    assert np.mean(space_partition(rig).sum(axis=0) >= 2) > 0.8


def test_select_units_volume(rig_cli, tmp_path, capsys):
    path = tmp_path / "c.json"
    write_opencv_json(path, _in_units(_cameras(), "mm"))
    out = tmp_path / "r.json"
    assert rig_cli(["rig", "--import", str(path), "--format", "opencv", "--units", "mm",
                    "--select", "cam[13]", "--out", str(out), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["names"] == ["cam1x", "cam3x"] and [c["id"] for c in s["cameras"]] == [0, 1]
    rig = load_rig(out)
    cams = _cameras()
    for j, k in enumerate((1, 3)):
        assert np.allclose(rig.T_wc[j], -cams[k]["R"].T @ cams[k]["t"], atol=1e-12)
    # --volume X,Y,Z: those sides, centred where auto centres the box; --near/--far/--voxel as given.
    auto = build_rig(read_calibration(path, "opencv"), "c", units="mm").rig
    assert rig_cli(["rig", "--import", str(path), "--format", "opencv", "--units", "mm",
                    "--volume", "0.4,0.5,0.6", "--near", "0.2", "--far", "4", "--voxel", "0.05",
                    "--out", str(out)]) == 0
    capsys.readouterr()
    fixed = load_rig(out)
    assert np.allclose(fixed.volume, [0.4, 0.5, 0.6])
    assert np.allclose(fixed.origin + fixed.volume / 2, auto.origin + auto.volume / 2)
    assert fixed.voxel == 0.05 and np.all(fixed.near == 0.2) and np.all(fixed.far == 4.0)


@pytest.mark.parametrize("axis,up_vec", [("x", [1, 0, 0]), ("-x", [-1, 0, 0]), ("y", [0, 1, 0]),
                                         ("-y", [0, -1, 0]), ("-z", [0, 0, -1])])
def test_up_axis_is_a_proper_rotation(tmp_path, axis, up_vec):
    path = tmp_path / "c.json"
    write_opencv_json(path, _cameras())
    base = build_rig(read_calibration(path, "opencv"), "c").rig
    turned = build_rig(read_calibration(path, "opencv"), "c", up=axis).rig
    Q = turned.R_wc[0] @ base.R_wc[0].T
    assert np.allclose(Q @ Q.T, np.eye(3)) and np.isclose(np.linalg.det(Q), 1.0)
    assert np.allclose(Q @ np.array(up_vec, float), [0, 0, 1])
    assert np.allclose(turned.R_wc, Q @ base.R_wc) and np.allclose(turned.T_wc, base.T_wc @ Q.T)


def test_rounded_rotation_is_fixed_with_one_warning(rig_cli, tmp_path, capsys):
    cams = _cameras(3)
    for c in cams:
        c["R"], c["dist"] = np.round(c["R"], 6), [0.0] * 5
    path, out = tmp_path / "c.json", tmp_path / "r.json"
    write_opencv_json(path, cams)
    assert rig_cli(["rig", "--import", str(path), "--format", "opencv", "--out", str(out)]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "re-orthonormalised" in err[0] and "cam0x" in err[0]
    rig = load_rig(out)
    for j, c in enumerate(_cameras(3)):
        assert np.max(np.abs(rig.R_wc[j].T @ rig.R_wc[j] - np.eye(3))) < 1e-12
        if j % 2 == 0:  # written as R (odd cameras as rvec, which is exact anyway)
            assert np.max(np.abs(rig.R_wc[j] - c["R"].T)) < 2e-6


def _bad(case: str, path: Path) -> tuple[str, str]:
    """Write a broken calibration; return (--format, words the error must name)."""
    cams = _cameras(3)
    if case == "bad-rotation":
        cams[1]["R"] = cams[1]["R"] * 1.01
        write_panoptic(path, cams)
        return "panoptic", "cam1x rotation"
    if case == "reflection":
        cams[2]["R"] = -cams[2]["R"]
        write_panoptic(path, cams)
        return "panoptic", "cam2x reflection"
    if case == "missing-K":
        write_opencv_json(path, cams)
        data = json.loads(path.read_text())
        del data["cameras"][1]["K"]
        path.write_text(json.dumps(data))
        return "opencv", "cam1x 'K'"
    if case == "t-shape":
        write_opencv_json(path, cams)
        data = json.loads(path.read_text())
        data["cameras"][2]["t"] = [1.0, 2.0]
        path.write_text(json.dumps(data))
        return "opencv", "cam2x t shape"
    if case == "K-shape":
        write_opencv_json(path, cams)
        data = json.loads(path.read_text())
        data["cameras"][0]["K"][2] = [0.5, 0.0, 1.0]
        path.write_text(json.dumps(data))
        return "opencv", "cam0x K"
    if case == "missing-translation":
        write_anipose(path, cams)
        path.write_text(path.read_text().replace("translation = ", "translat = ", 1))
        return "anipose", "cam0x 'translation'"
    if case == "bad-size":
        write_panoptic(path, cams)
        data = json.loads(path.read_text())
        data["cameras"][1]["resolution"] = [1280]
        path.write_text(json.dumps(data))
        return "panoptic", "cam1x resolution"
    if case == "infinite-width":
        write_opencv_json(path, cams)
        data = json.loads(path.read_text())
        data["cameras"][1].update(width=float("inf"), height=960)
        path.write_text(json.dumps(data))
        return "opencv", "cam1x width"
    raise AssertionError(case)


@pytest.mark.parametrize("case", ["bad-rotation", "reflection", "missing-K", "t-shape", "K-shape",
                                  "missing-translation", "bad-size", "infinite-width"])
def test_bad_calibration_exit_2_one_line(rig_cli, tmp_path, capsys, case):
    path, out = tmp_path / ("c.toml" if case == "missing-translation" else "c.json"), tmp_path / "r.json"
    fmt, words = _bad(case, path)
    assert rig_cli(["rig", "--import", str(path), "--format", fmt, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and err.startswith("camsel rig: error:"), err
    for w in words.split():
        assert w in err, (w, err)
    assert not out.exists()


@pytest.mark.parametrize("extra", [["--select", "nomatch"], ["--select", "("], ["--volume", "1,2"],
                                   ["--volume", "1,-2,3"], ["--far", "0.01"], ["--voxel", "5"]])
def test_bad_options_exit_2(rig_cli, tmp_path, capsys, extra):
    path, out = tmp_path / "c.json", tmp_path / "r.json"
    write_opencv_json(path, _cameras())
    assert rig_cli(["rig", "--import", str(path), "--format", "opencv", "--out", str(out), *extra]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and err.startswith("camsel rig: error:"), err
    assert not out.exists()


def test_wrong_units_refused_unless_forced(rig_cli, tmp_path, capsys):
    """The mouse rig read as metres instead of millimetres: a ~900 m volume, refused with the
    units it would have in mm (0.892 m: the 0.892 m side the mm import gives), nothing written."""
    out = tmp_path / "r.json"
    argv = ["rig", "--import", str(ANIPOSE), "--format", "anipose", "--units", "m", "--out", str(out)]
    assert rig_cli(argv) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "892 m read as --units m" in err, err
    assert "mm (--units mm: 0.892 m)" in err and "--force" in err
    assert not out.exists()
    assert rig_cli([*argv, "--force"]) == 0
    assert "warning:" in capsys.readouterr().err and out.exists()


def test_likely_units_lists_the_plausible_ones_most_usual_first():
    from camsel.calib import likely_units

    assert likely_units(892.0, "m") == ["cm", "mm"]  # 8.92 m is nearer a usual 5 m than 0.892 m
    assert likely_units(40000.0, "m") == ["mm"]       # 400 m in cm is no volume either
    assert likely_units(0.005, "mm") == ["m", "cm"]   # 5 m read as mm; 5 cm is a volume too


def test_no_camera_pair_overlaps_is_refused_unless_forced(rig_cli, tmp_path, capsys):
    """A near plane beyond the volume (cameras ~2 m away, near 10 m): no voxel is seen at all."""
    path, out = tmp_path / "c.json", tmp_path / "r.json"
    write_opencv_json(path, _cameras())
    argv = ["rig", "--import", str(path), "--format", "opencv", "--near", "10", "--far", "20",
            "--out", str(out)]
    assert rig_cli(argv) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "no voxel of the volume is seen by two cameras" in err, err
    assert not out.exists()
    assert rig_cli([*argv, "--force"]) == 0 and out.exists()


def test_camera_names_are_kept_in_the_rig_file(rig_cli, tmp_path):
    out = tmp_path / "r.json"
    assert rig_cli(["rig", "--import", str(ANIPOSE), "--format", "anipose", "--out", str(out)]) == 0
    data = json.loads(out.read_text())
    assert data["cameras"][0]["name"] == "cam088" and data["cameras"][11]["name"] == "cam899"
    rig = load_rig(out)
    assert rig.camera_name(0) == "cam088" and rig.camera_label(2) == "2 (cam574)"
    assert rig.subset([11, 0]).names == ("cam899", "cam088")


def test_unknown_choice_is_an_argparse_error(rig_cli, tmp_path, capsys):
    for extra in (["--units", "km"], ["--format", "x"], ["--up", "w"]):
        with pytest.raises(SystemExit) as exc:
            rig_cli(["rig", "--import", str(ANIPOSE), "--format", "anipose", *extra])
        assert exc.value.code == 2 and "invalid choice" in capsys.readouterr().err


def test_import_needs_format_and_missing_file(rig_cli, tmp_path, capsys):
    assert rig_cli(["rig", "--import", str(tmp_path / "none.toml"), "--format", "anipose"]) == 2
    assert "no such file" in capsys.readouterr().err
    assert rig_cli(["rig", "--import", str(ANIPOSE)]) == 2
    assert "--format" in capsys.readouterr().err
    assert rig_cli(["rig", "--out", str(tmp_path / "r.json")]) == 2  # neither --cameras nor --import


@pytest.mark.parametrize(("names", "expect"), [
    (["a", None], "camera 1: no name, while other cameras have one"),
    (["a", "a"], "camera 1: name 'a' is camera 0's too"),
    (["a", ""], "camera 1: name must be a non-empty string"),
    (["a", 7], "camera 1: name must be a non-empty string"),
    (["a", "x" * 65], "at most 64 characters"),
])
def test_bad_camera_names_are_one_line_errors(names, expect):
    from camsel.rigio import RigError, rig_from_dict

    data = rig_to_dict(load_rig_from_anipose().subset([0, 1]))
    for cam, name in zip(data["cameras"], names, strict=True):
        cam.pop("name")
        if name is not None:
            cam["name"] = name
    with pytest.raises(RigError, match=expect):
        rig_from_dict(data, "r.json")


def load_rig_from_anipose() -> Rig:
    return build_rig(read_calibration(ANIPOSE, "anipose"), str(ANIPOSE), units="mm").rig
