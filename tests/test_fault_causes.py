"""True fault records (SPEC §10, docs/reliability.md): a presence change says whether the node
left, this process's own session timed out, or this session lost its router; launch says so in
words. The router restart itself, on a real take: test_reconnect.test_take_survives_router_restart."""

from __future__ import annotations

import time
from types import SimpleNamespace

import zenoh

from camsel.process import RouterLink
from camsel.runtime import Node
from camsel_cli.fault_events import event_lines


class Bare(Node):
    role = "sim"


def transport(kind: zenoh.SampleKind, whatami: zenoh.WhatAmI = zenoh.WhatAmI.ROUTER):
    """A Zenoh transport event as the session's listener is handed one."""
    return SimpleNamespace(kind=kind, transport=SimpleNamespace(whatami=whatami))


def test_router_link_is_recent_while_down_and_just_after() -> None:
    link = RouterLink(after_s=60.0, before_s=0.5)
    assert not link.recent() and not link.covers(time.monotonic())
    link.lost()
    now = time.monotonic()
    assert link.recent() and link.covers(now) and not link.covers(now - 1.0)
    link.back()
    assert link.recent()  # back less than after_s ago: the tokens coming again are the link's
    assert not link.covers(time.monotonic())  # up: nothing more is the loss's
    quick = RouterLink(after_s=0.0)
    quick.lost()
    quick.back()
    assert not quick.recent() and quick.losses == 1


def test_changes_just_before_the_links_loss_are_relabelled_router() -> None:
    node = Bare("sim", "r")
    left = node.presence_event({"node": "camnode/0", "ready": False})
    node.presence_cause = "own_session"
    stalled = node.presence_event({"node": "camnode/1", "ready": False})
    node.presence_cause = "node"
    earlier = node.presence_event({"node": "camnode/2", "ready": False})
    node._changes[-1] = (time.monotonic() - 5.0, earlier)  # a node that left 5 s before
    node._on_transport(transport(zenoh.SampleKind.DELETE, zenoh.WhatAmI.PEER))  # not the router
    assert left["cause"] == "node" and not node.link.recent()
    node._on_transport(transport(zenoh.SampleKind.DELETE))
    assert (left["cause"], stalled["cause"], earlier["cause"]) == ("router", "own_session", "node")
    assert node.link.recent()
    node._on_transport(transport(zenoh.SampleKind.PUT))
    assert node.link.recent()  # just back: the tokens that come again now are the link's too


def test_fault_events_in_words() -> None:
    ev = [{"frame": 30, "t_s": 3.0, "node": "coordinator/0", "ready": False, "cause": "node"},
          {"frame": 41, "t_s": 4.1, "node": "coordinator/0", "ready": True, "cause": "node"},
          *({"frame": 50, "t_s": 5.0, "node": n, "ready": False, "cause": "router"}
            for n in ("camnode/0", "camnode/1", "coordinator/0")),
          *({"frame": 50, "t_s": 7.5, "node": n, "ready": True, "cause": "router"}
            for n in ("camnode/0", "coordinator/0")),
          {"frame": 60, "t_s": 9.0, "node": "camnode/1", "ready": True, "cause": "node"},
          {"frame": 70, "t_s": 10.0, "node": "camnode/1", "ready": False, "cause": "own_session"},
          {"frame": 80, "t_s": 12.0, "node": "camnode/3", "ready": False, "cause": "node"}]
    assert event_lines(ev, lambda ids: f"{ids[0]} (c{ids[0]})") == [
        "fault: coordinator/0 left at 3 s (frame 30), back at 4.1 s (frame 41)",
        "fault: the link to the router went (the router restarted, or the link was cut) at 5 s "
        "(frame 50): 3 node(s) seemed to leave, 2 came back by 7.5 s (frame 50)",
        "fault: camera 1 (c1) came back at 9 s (frame 60)",
        "fault: the sim's own session timed out (the sim stalled past its lease) at 10 s "
        "(frame 70): 1 node(s) seemed to leave, 0 came back by 10 s (frame 70)",
        "fault: camera 3 (c3) left at 12 s (frame 80)"]
    assert event_lines([]) == []
