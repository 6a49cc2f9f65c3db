"""The packages are layered: camsel_cli → sim → camnode / coordinator → camsel, no import back up."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parent.parent / "src"
# What each package may import of the project's own (itself included).
ALLOWED = {
    "camsel": {"camsel"},
    "camnode": {"camsel", "camnode"},
    "coordinator": {"camsel", "coordinator"},
    "sim": {"camsel", "camnode", "coordinator", "sim"},  # the offline run composes the roles' pure functions
    "camsel_cli": {"camsel", "camnode", "coordinator", "sim", "camsel_cli"},
}


def imported_packages(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), str(path))
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module.split(".")[0])
    return names & set(ALLOWED)


@pytest.mark.parametrize("package", sorted(ALLOWED))
def test_no_import_goes_back_up(package: str) -> None:
    files = sorted((SRC / package).rglob("*.py"))
    assert files, package
    bad = {str(f.relative_to(SRC)): sorted(imported_packages(f) - ALLOWED[package]) for f in files}
    assert {f: b for f, b in bad.items() if b} == {}


def test_only_the_design_s_packages_are_installed() -> None:
    tops = {p.name for p in SRC.iterdir() if (p / "__init__.py").is_file()}
    assert tops == set(ALLOWED)  # no generic top-level name such as "app"
