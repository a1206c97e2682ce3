"""The console's module layout: no import cycles inside ``server/`` (issue 10 named
``console`` <-> ``trial_jobs`` and ``sim_loop`` <-> ``telemetry``), imports under
``TYPE_CHECKING`` included, and the server never imported by the ``ultrahit`` package
(lower layers never import higher ones)."""
from __future__ import annotations

import ast
from pathlib import Path

SERVER = Path(__file__).resolve().parent.parent / "server"


def _imports(path: Path) -> set[str]:
    """Sibling modules of ``server`` that ``path`` imports (anywhere in the file)."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            if node.level == 1:
                if node.module:
                    out.add(node.module.split(".")[0])
                else:
                    out.update(a.name for a in node.names)
            elif node.module and node.module.startswith("server."):
                out.add(node.module.split(".")[1])
        elif isinstance(node, ast.Import):
            out.update(a.name.split(".")[1] for a in node.names if a.name.startswith("server."))
    return out


def test_server_has_no_import_cycles():
    graph = {p.stem: _imports(p) for p in SERVER.glob("*.py")}
    cycles = []

    def visit(node: str, stack: list[str]) -> None:
        for nxt in sorted(graph.get(node, ())):
            if nxt in stack:
                cycles.append(stack[stack.index(nxt):] + [nxt])
            elif nxt in graph and len(stack) < len(graph):
                visit(nxt, stack + [nxt])

    for start in graph:
        visit(start, [start])
    assert not cycles, f"import cycles: {sorted({' -> '.join(c) for c in cycles})[:5]}"


def test_ultrahit_package_does_not_import_the_server_at_module_level():
    pkg = SERVER.parent / "ultrahit"
    for path in pkg.rglob("*.py"):
        tree = ast.parse(path.read_text())
        for node in tree.body:  # module level only: cli.py imports the server lazily, in `serve`
            names = ([a.name for a in node.names] if isinstance(node, ast.Import) else
                     [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            assert not any(n == "server" or n.startswith("server.") for n in names), path
