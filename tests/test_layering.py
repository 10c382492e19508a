"""The package layout: the library never imports the applications, and its parts form no cycle.

Imports are read from the source (``ast``), lazy imports inside functions included, so the test
sees what a reader of the code sees.
"""

from __future__ import annotations

import ast
from pathlib import Path

import patchalign

ROOT = Path(patchalign.__file__).parent
APPLICATIONS = {"apps", "cli", "__main__"}


def _part(module: str) -> str:
    """``patchalign.policy.modeling`` -> ``policy``; ``patchalign`` -> ``patchalign``."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "patchalign"


def _imports() -> dict[str, set[str]]:
    """``{source part: {imported parts}}`` over every module of the package."""
    graph: dict[str, set[str]] = {}
    for path in ROOT.rglob("*.py"):
        rel = path.relative_to(ROOT).with_suffix("")
        source = rel.parts[0]
        targets = graph.setdefault(source, set())
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            names: list[str] = []
            if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
                if node.module == "patchalign":
                    names = [f"patchalign.{alias.name}" for alias in node.names]
            elif isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            targets.update(_part(n) for n in names if n.split(".")[0] == "patchalign" and _part(n) != source)
    return graph


def test_the_library_never_imports_the_applications():
    offenders = {src: sorted(dst & APPLICATIONS) for src, dst in _imports().items()
                 if src not in APPLICATIONS and dst & APPLICATIONS}
    assert not offenders, f"library modules importing applications: {offenders}"


def test_the_library_parts_form_no_cycle():
    graph = {src: {d for d in dst if d not in APPLICATIONS and d != "patchalign"}
             for src, dst in _imports().items() if src not in APPLICATIONS}
    state: dict[str, str] = {}

    def visit(node: str, path: list[str]) -> None:
        state[node] = "open"
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == "open":
                raise AssertionError(f"import cycle between parts: {' -> '.join(path + [node, nxt])}")
            if nxt not in state:
                visit(nxt, path + [node])
        state[node] = "done"

    for part in sorted(graph):
        if part not in state:
            visit(part, [])
    # the layering the README describes, bottom up
    assert "policy" not in graph["fusion"] and "fusion" in graph["policy"]
    # errors.py (the exception types of bad input) is the floor: every part may raise them.
    assert not graph["errors"], "errors.py imports nothing of the package"
    assert graph["configuration"] <= {"errors"}, "configuration.py imports nothing but the error types"
