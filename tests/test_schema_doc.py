"""docs/protocol.md's field tables and the message schema (camsel.schema) agree.

Two ways: the page's generated blocks are exactly what the schema renders now (so a schema change
without `python -m camsel.schema docs/protocol.md` fails here), and — independently of the
renderer — what the page says is what the validator does: every field the page lists as required
is refused when missing, every optional one may be left out, and the timed kinds are the ones that
need `due_ns` and `budget_ns`.
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest
from test_fuzz import CASES, RUN

from camsel import schema, wire
from camsel.wire import WireError

DOC = Path(__file__).resolve().parents[1] / "docs" / "protocol.md"


def doc_block(name: str) -> list[list[str]]:
    """The rows (cells, header and rule dropped) of the page's generated block ``name``."""
    text = DOC.read_text(encoding="utf-8")
    m = re.search(rf"<!-- schema:{name} [^>]*-->\n(.*?)\n<!-- /schema:{name} -->", text, re.S)
    assert m, f"docs/protocol.md has no {name} block"
    lines = m[1].splitlines()[2:]
    return [[c.strip() for c in re.split(r"(?<!\\)\|", line)[1:-1]] for line in lines]


def test_the_page_holds_the_tables_the_schema_renders() -> None:
    text = DOC.read_text(encoding="utf-8")
    assert schema.sync_doc(text) == text, (
        "docs/protocol.md's field tables differ from camsel.schema: run "
        "`python -m camsel.schema docs/protocol.md` and review the diff")


def test_a_changed_table_is_caught(tmp_path: Path) -> None:
    text = DOC.read_text(encoding="utf-8")
    edited = text.replace("| `n_markers` | int 1..M, = M |", "| `n_markers` | int ≥ 0 |", 1)
    assert edited != text
    assert schema.sync_doc(edited) == text  # regenerating restores the schema's table
    page = tmp_path / "protocol.md"
    page.write_text(edited, encoding="utf-8")
    check = [sys.executable, "-m", "camsel.schema", str(page), "--check"]
    assert subprocess.run(check, capture_output=True, timeout=60).returncode == 1
    assert subprocess.run(check[:-1], capture_output=True, timeout=60).returncode == 0
    assert page.read_text(encoding="utf-8") == text
    assert subprocess.run(check, capture_output=True, timeout=60).returncode == 0


def documented_fields() -> dict[str, dict[str, str]]:
    """Kind → field → its type cell, read from the page's bodies table; nested ``levels[].x`` rows
    are left out. A labelled part "report (a stats message with `role`)" belongs to the stats
    kind, and its field `role` is marked "optional": without it the message is a plain stats."""
    out: dict[str, dict[str, str]] = {}
    kind = ""
    for cells in doc_block("bodies"):
        label, name, kind_text = cells[0], cells[1].strip("`"), cells[2]
        if label:
            part = re.fullmatch(r"\w+ \(an? (\w+) message with `(\w+)`\)", label)
            kind = part[1] if part else label
            marker = part[2] if part else None
        if "[]" not in name:
            out.setdefault(kind, {})[name] = kind_text + (", optional" if name == marker else "")
    return out


def valid(kind: str) -> tuple[dict, dict]:
    msg, key, limits = CASES[kind]
    return wire.decode(wire.encode(msg)), {**limits, "run": RUN, **(
        {"cam": wire.parse_id(key, kind)} if key else {})}


def test_the_page_documents_every_kind_and_only_those() -> None:
    assert set(documented_fields()) == set(wire.KINDS)
    assert [row[0] for row in doc_block("kinds")] == list(wire.KINDS)


@pytest.mark.parametrize("kind", sorted(CASES))
def test_required_fields_are_refused_when_missing_and_optional_ones_are_not(kind: str) -> None:
    msg, limits = valid(kind)
    wire.validate(dict(msg), kind, **limits)
    for name, kind_text in documented_fields()[kind].items():
        if name not in msg:  # an optional field the case does not carry
            assert "optional" in kind_text, (kind, name)
            continue
        without = {k: v for k, v in msg.items() if k != name}
        if "optional" in kind_text:
            wire.validate(without, kind, **limits)
        else:
            with pytest.raises(WireError):
                wire.validate(without, kind, **limits)


@pytest.mark.parametrize("kind", sorted(CASES))
def test_timed_kinds_on_the_page_are_those_that_need_due_and_budget(kind: str) -> None:
    timed = {row[0]: row[3] == "yes" for row in doc_block("kinds")}[kind]
    msg, limits = valid(kind)
    for name in ("due_ns", "budget_ns"):
        without = {k: v for k, v in msg.items() if k != name}
        if timed:
            with pytest.raises(WireError):
                wire.validate(without, kind, **limits)
        else:
            wire.validate(without, kind, **limits)


def test_envelope_rows_name_the_envelope() -> None:
    names = [row[0].strip("`") for row in doc_block("envelope")]
    assert names == ["v", "kind", "run", "frame", "cam", "stamps", "due_ns", "budget_ns"]
    msg, limits = valid("tree")
    for name in names:
        with pytest.raises(WireError):
            wire.validate({k: v for k, v in msg.items() if k != name}, "tree", **limits)


def test_the_pages_size_limits_are_max_payload() -> None:
    text = DOC.read_text(encoding="utf-8")
    table = text[text.index("| kind | limit (bytes) | N = 6 | N = 20 | N = 500 |"):]
    rows = table.split("\n\n")[0].splitlines()[2:]
    seen = set()
    for line in rows:
        cells = [c.strip() for c in line.strip("|").split("|")]
        for kind in (k.strip() for k in cells[0].split(",")):
            seen.add(kind)
            for n, cell in zip((6, 20, 500), cells[2:], strict=True):
                want = wire.max_payload(kind, n)
                assert cell == ("64 MiB" if want == 64 * 2**20 else f"{want:,}"), (kind, n, cell)
    assert seen == set(wire.KINDS)
