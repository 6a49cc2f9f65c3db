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


# Each role's node file holds its logic only (start-up, reports, argument plumbing live in the
# shared runtime and their own modules), and no function of src runs longer than a screen.
NODE_FILES = ("camnode/node.py", "coordinator/node.py", "sim/node.py")
NODE_FILE_MAX_LINES = 350
FUNCTION_MAX_LINES = 80


@pytest.mark.parametrize("name", NODE_FILES)
def test_each_node_file_holds_its_role_s_logic_only(name: str) -> None:
    lines = (SRC / name).read_text().count("\n")
    assert lines <= NODE_FILE_MAX_LINES, f"{name}: {lines} lines"


def test_no_function_in_src_is_over_80_lines() -> None:
    long = {}
    for path in sorted(SRC.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = node.end_lineno - node.lineno + 1
                if n > FUNCTION_MAX_LINES:
                    long[f"{path.relative_to(SRC)}:{node.lineno} {node.name}"] = n
    assert long == {}
