"""Under the access rules (SPEC §10, camsel.security), what a camnode needs to learn the
coordinator's session: its credentials may ask the coordinator's report and watch the
coordinator's alive token, and nothing more of the stats keys (no other camera's report)."""

from __future__ import annotations

import pytest
from test_security import RUN, _open, _wait, secured  # noqa: F401 — secured is a fixture

from camsel import security

pytestmark = pytest.mark.integration


def test_camnode_may_ask_only_the_coordinators_report(secured) -> None:  # noqa: F811
    endpoint, files = secured
    p = f"camsel/{RUN}"
    with _open(endpoint, files["camnode-2"]) as cam, _open(endpoint, files["coordinator"]) as coord, \
            _open(endpoint, files["camnode-3"]) as other:
        qs = [coord.declare_queryable(f"{p}/stats/coordinator/0",
                                      lambda q: q.reply(f"{p}/stats/coordinator/0", b"coord")),
              other.declare_queryable(f"{p}/stats/camnode/3",
                                      lambda q: q.reply(f"{p}/stats/camnode/3", b"cam3"))]
        token = coord.liveliness().declare_token(f"{p}/alive/coordinator/0")

        def ask(key: str) -> list[bytes]:
            return [r.ok.payload.to_bytes() for r in cam.get(key, timeout=2.0) if r.ok is not None]

        # Both queryables are up once the coordinator's answers (declared first, same router).
        assert _wait(lambda: ask(f"{p}/stats/coordinator/0") == [b"coord"])
        assert ask(f"{p}/stats/camnode/3") == []  # refused at the router
        assert ask(f"{p}/stats/camnode/*") == []
        seen = [str(r.ok.key_expr) for r in cam.liveliness().get(f"{p}/alive/coordinator/*",
                                                                  timeout=2.0) if r.ok is not None]
        assert seen == [f"{p}/alive/coordinator/0"]
        token.undeclare()
        for q in qs:
            q.undeclare()


def test_the_rules_give_a_camnode_the_coordinators_report_key_only() -> None:
    acl = security.access_control(RUN, [[0, 1], [2]], "forward")
    p = f"camsel/{RUN}"
    cam_rules = {r["id"]: r for r in acl["rules"] if r["id"].startswith("camnode-recv")}
    queried = {k for r in cam_rules.values() if "query" in r["messages"] for k in r["key_exprs"]}
    assert {k for k in queried if "/stats/" in k} == {f"{p}/stats/coordinator/*"}
    sim = {k for r in acl["rules"] if r["id"].startswith("sim-recv") and "query" in r["messages"]
           for k in r["key_exprs"]}
    assert f"{p}/stats/**" in sim  # the sim asks every node's report (one get on stats/**)
