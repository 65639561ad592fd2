"""The package's plan, checked from its import graph: every module sits in a floor of the
documentation's layout table (docs/reference.md), imports only from its own floor or below (imports inside functions
included), and no two modules import each other, directly or around a circle."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "casadical"

FLOORS: list[tuple[str, ...]] = [
    ("errors", "threads", "memo", "version"),
    ("kinematics",),
    ("data",),
    ("unknowns", "problem", "result"),
    ("coordinates",),
    ("methods",),
    ("analysis",),
    ("calibration",),
    ("design", "compensation"),
    ("io",),
    ("study",),
    ("cli",),
]
"""Wings and top-level modules, bottom to top; a name is the first part below ``casadical``."""


def _modules() -> dict[str, Path]:
    out = {}
    for p in PACKAGE.rglob("*.py"):
        parts = p.relative_to(ROOT).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        out[name] = p
    return out


def _imports(path: Path, known: set[str]) -> set[str]:
    """The casadical modules a file imports anywhere in it (``from casadical import x``
    counts as the module ``casadical.x`` where that is one)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] == "casadical":
            for alias in node.names:
                sub = f"{node.module}.{alias.name}"
                found.add(sub if sub in known else node.module)
        elif isinstance(node, ast.Import):
            found |= {a.name for a in node.names if a.name.split(".")[0] == "casadical"}
    return found


def _floor(module: str) -> int:
    if module == "casadical":  # the package's own __init__: the public API, above everything
        return len(FLOORS)
    wing = module.split(".")[1]
    for k, names in enumerate(FLOORS):
        if wing in names:
            return k
    raise AssertionError(f"{module} is in no floor of the layout")


GRAPH = {name: _imports(path, set(_modules())) for name, path in _modules().items()}


@pytest.mark.parametrize("module", sorted(GRAPH))
def test_a_module_imports_only_from_its_floor_or_below(module: str) -> None:
    mine = _floor(module)
    above = sorted(m for m in GRAPH[module] if m != "casadical" and _floor(m) > mine)
    assert not above, f"{module} (floor {mine}) imports from above: {above}"
    # below the package's __init__, nobody imports the public API (it imports everything)
    assert module == "casadical" or "casadical" not in GRAPH[module]


def test_no_circle_of_imports() -> None:
    """Depth-first search for a cycle; a package's ``__init__`` may import its own modules."""
    state: dict[str, int] = {}
    path: list[str] = []

    def visit(m: str) -> None:
        state[m] = 1
        path.append(m)
        for n in sorted(GRAPH.get(m, ())):
            if (
                n == m
                or n == "casadical"
                or (m.startswith(n + ".") and (PACKAGE.parent / n.replace(".", "/")).is_dir())
            ):
                continue  # a module importing its own package's __init__ (a sibling through it)
            if state.get(n) == 1:
                raise AssertionError(" -> ".join(path[path.index(n) :] + [n]))
            if n not in state:
                visit(n)
        path.pop()
        state[m] = 2

    for m in sorted(GRAPH):
        if m not in state:
            visit(m)


def test_every_wing_says_its_job_in_one_line() -> None:
    for init in PACKAGE.glob("*/__init__.py"):
        doc = ast.get_docstring(ast.parse(init.read_text(encoding="utf-8")))
        assert doc, f"{init} has no docstring"
        assert len(doc.split("\n\n")[0].splitlines()) <= 2, f"{init}: the first paragraph is not a line or two"


def test_the_layout_table_matches_the_floors() -> None:
    """The documentation's layout table lists the same wings, in the same order."""
    text = (ROOT / "docs" / "reference.md").read_text(encoding="utf-8")
    section = text.split("## Layout", 1)[1].split("\n## ", 1)[0]
    rows = [r for r in section.splitlines() if re.match(r"\| \d+ \|", r)]
    listed = [tuple(re.findall(r"`([a-z_]+)[/.]?(?:py)?`", r.split("|")[2])) for r in rows]
    assert [tuple(sorted(x)) for x in listed] == [tuple(sorted(f)) for f in FLOORS]
