"""Lines in words for results.json ``faults.events`` (the sim's view of every ready token that
went or came during the take, each with its ``cause``; docs/reliability.md): what `camsel launch`
prints beside its other fault lines."""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import Any

#: What a burst of token changes of one cause other than ``node`` means, in words.
BURSTS = {
    "own_session": "the sim's own session timed out (the sim stalled past its lease)",
    "router": "the link to the router went (the router restarted, or the link was cut)",
}


def _node(name: str, cameras: Callable[[list[int]], str] | None) -> str:
    role, _, ident = name.partition("/")
    if role == "camnode" and ident.isdigit():
        return f"camera {cameras([int(ident)]) if cameras is not None else ident}"
    return name


def event_lines(events: Iterable[dict[str, Any]],
                cameras: Callable[[list[int]], str] | None = None) -> list[str]:
    """One ``fault:`` line per burst of changes of one cause (own session, router), and per node
    that left (with its return, if it came back, on the same line), in the order they happened;
    ``cameras`` names camera ids as the rig does."""
    lines: list[str] = []
    burst: dict[str, Any] | None = None
    open_at: dict[str, int] = {}  # a node that left for its own reason: its line
    for e in events:
        cause, when = e.get("cause", "node"), f"{e['t_s']:g} s (frame {e['frame']})"
        if cause in BURSTS:
            if burst is None or burst["cause"] != cause:
                burst = {"cause": cause, "line": len(lines), "when": when, "left": set(),
                         "back": set(), "until": when}
                lines.append("")
            (burst["back"] if e["ready"] else burst["left"]).add(e["node"])
            burst["until"] = when
            lines[burst["line"]] = (f"fault: {BURSTS[cause]} at {burst['when']}: "
                                    f"{len(burst['left'])} node(s) seemed to leave, "
                                    f"{len(burst['back'])} came back by {burst['until']}")
            continue
        burst = None
        name = _node(e["node"], cameras)
        if e["ready"] and e["node"] in open_at:
            lines[open_at.pop(e["node"])] += f", back at {when}"
        elif e["ready"]:
            lines.append(f"fault: {name} came back at {when}")
        else:
            open_at[e["node"]] = len(lines)
            lines.append(f"fault: {name} left at {when}")
    return lines
