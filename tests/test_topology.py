"""The topology table (camsel.topology): consistent with the wire's key builders, enforced by the
node runtime, printed by `camsel topology`."""

from __future__ import annotations

import contextlib
import io
import json

import pytest

from camsel import topology, wire
from camsel.runtime import Node
from camsel_cli.cli import main

# The key each template names, built by the wire module's own builders for run "r", id 3.
BUILT = {
    "frame": wire.frame_key("r"), "input/<host>": wire.input_key("r", 3),
    "tables/<host>": wire.tables_key("r", 3), "bundle/<host>": wire.bundle_key("r", 3),
    "bundle/all": wire.bundle_all_key("r"),
    "rows/<host>": wire.rows_key("r", 3), "host/<host>": wire.host_key("r", 3),
    "voxels/<cam>": wire.voxels_key("r", 3), "tree": wire.tree_key("r"),
    "scene": wire.scene_key("r"), "scene/rig": wire.scene_key("r", rig=True),
    "control": wire.control_key("r"), "stats/<role>/<id>": wire.stats_key("r", "camnode", 3),
    "alive/<role>/<id>": wire.alive_key("r", "camnode", 3),
    "ready/<role>/<id>": wire.ready_key("r", "camnode", 3),
    "points": wire.route_key("r", "points"),
}


def test_every_route_key_is_one_the_wire_builds() -> None:
    for r in topology.ROUTES:
        key = "camsel/r/" + r.key.replace("<host>", "3").replace("<cam>", "3") \
            .replace("<role>", "camnode").replace("<id>", "3")
        assert BUILT[r.key] == key, r


def test_each_exchange_has_its_own_table_route() -> None:
    # forward: tables go to the coordinator (relay) and bundles back; mesh: camnode to camnode.
    fwd = {(r.kind, r.sender, r.receivers) for r in topology.routes("forward")}
    mesh = {(r.kind, r.sender, r.receivers) for r in topology.routes("mesh")}
    assert ("tables", "camnode", ("coordinator",)) in fwd  # in mesh too, for --memory only
    assert ("bundle", "coordinator", ("camnode",)) in fwd - mesh
    assert ("tables", "camnode", ("camnode",)) in mesh - fwd
    assert not any(k == "bundle" for k, _, _ in mesh)
    with pytest.raises(ValueError):
        topology.routes("carrier-pigeon")


class _Cam(Node):
    role = "camnode"


def test_the_runtime_refuses_a_route_not_in_the_table() -> None:
    # The check runs before any Zenoh call, so a node without a session shows it.
    node = _Cam("camnode-test", "r", "forward")
    with pytest.raises(ValueError, match="not in camsel.topology"):
        node.subscribe("frame", wire.frame_key("r"), lambda *a: None)  # the coordinator's
    with pytest.raises(ValueError, match="not in camsel.topology"):
        node.publisher("tree", wire.tree_key("r"))  # only the coordinator sends trees
    with pytest.raises(ValueError, match="not in camsel.topology"):
        node.subscribe("tables", wire.tables_key("r", 1), lambda *a: None)  # mesh only
    mesh = _Cam("camnode-test", "r", "mesh")
    with pytest.raises(ValueError, match="not in camsel.topology"):
        mesh.subscribe("bundle", wire.bundle_key("r", 1), lambda *a: None)  # forward only
    assert topology.allows("camnode", "receive", "tables", "put", "mesh")
    assert not topology.allows("camnode", "send", "control", "put")  # only the sim stops a run


def test_topology_command_prints_the_table() -> None:
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert main(["topology", "--exchange", "mesh", "--run", "take7", "--json"]) == 0
    rows = json.loads(buf.getvalue())
    assert len(rows) == len(topology.routes("mesh"))
    assert {"key": "camsel/take7/input/<host>", "sender": "sim"}.items() <= rows[1].items()
    assert all(r["key"].startswith("camsel/take7/") for r in rows)


def test_the_protocol_doc_lists_every_key_of_the_topology() -> None:
    from pathlib import Path
    doc = (Path(__file__).resolve().parents[1] / "docs" / "protocol.md").read_text()
    assert f"schema version {wire.SCHEMA_VERSION}" in doc.lower()
    for r in topology.ROUTES:
        assert f"camsel/<run>/{r.key}" in doc or f"`{r.key}`" in doc, r.key


def test_run_host_prints_the_routes_of_the_roles_it_starts(tmp_path) -> None:
    import subprocess
    from pathlib import Path

    from _procs import write_spec

    script = Path(__file__).resolve().parents[1] / "deploy" / "run-host.sh"

    def keys(*extra: str, exchange: str = "forward") -> set[str]:
        # The run id and the exchange come from the run's spec, as for the nodes themselves.
        spec = write_spec(tmp_path / f"run-{exchange}.json", "rig.json", "r1", exchange=exchange)
        out = subprocess.run(["bash", str(script), "--router", "tcp/127.0.0.1:7447", "--spec",
                              str(spec), "--topology", *extra],
                             capture_output=True, text=True, timeout=60, check=True).stdout
        return {line.split()[0] for line in out.splitlines()[1:]}

    cams_fwd = keys("--cameras", "0-3")
    assert "camsel/r1/bundle/<host>" in cams_fwd and "camsel/r1/frame" not in cams_fwd
    cams_mesh = keys("--cameras", "0-3", exchange="mesh")
    assert "camsel/r1/bundle/<host>" not in cams_mesh and "camsel/r1/tables/<host>" in cams_mesh
    assert "camsel/r1/frame" in keys("--coordinator")  # the coordinator's, not a camera's
