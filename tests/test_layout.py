"""Package layout: no import cycles in ``ultrahit/`` and ``server/``, lower layers never import
higher ones.

The import graph is read from the source with :mod:`ast` (nothing is imported), and counts
*every* import statement: module level, inside functions (lazy imports) and under
``if TYPE_CHECKING:``. A lazy import still ties two modules together; deferring it only hides a
cycle until the day someone hoists it.

An edge goes to the module an import names (``from .x import y`` -> ``x``, or ``x.y`` when
``y`` is a submodule). Importing a submodule is not counted as importing its package's
``__init__``: every package would otherwise be "a cycle" with its own ``__init__``.
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("ultrahit", "server")

# Layers from the bottom, one folder (package) each: a module may import its own layer and the
# ones below, never above. A module's layer is its folder's: no module is placed by name.
# - core: the action vocabulary, the decision and policy types, atomic writes, saved settings --
#   what every layer speaks;
# - datasets and anatomy, then the model families, the ultrasound renderer, the robot;
# - the environment, with the robot backend that wraps it;
# - the policies (which read the environment's scoring), then rollout (one scan, the expert's
#   demonstrations), which runs them;
# - training (datasets as tensors, the loop, recipes, cards), then evaluation (trials, Table I,
#   offline scores of trained models);
# - closed_loop: the training programs that roll policies out (DAgger, the stop refit);
# - the server, then the command line at the top.
LAYERS: tuple[tuple[str, ...], ...] = (
    ("ultrahit.core",),
    ("ultrahit.data", "ultrahit.anatomy"),
    ("ultrahit.models",),
    ("ultrahit.ultrasound",),
    ("ultrahit.robot",),
    ("ultrahit.env",),
    ("ultrahit.policies",),
    ("ultrahit.rollout",),
    ("ultrahit.training",),
    ("ultrahit.evaluation",),
    ("ultrahit.closed_loop",),
    ("server",),
    ("ultrahit.cli",),
)
# The package's own doors, which belong to no folder: ``ultrahit/__init__.py`` (the version) and
# ``ultrahit/__main__.py`` (``python -m ultrahit``, the command line).
PACKAGE_DOORS = ("ultrahit", "ultrahit.__main__")


def module_files() -> dict[str, Path]:
    """Dotted module name -> source file, for every module of the checked packages."""
    out: dict[str, Path] = {}
    for pkg in PACKAGES:
        for path in sorted((REPO / pkg).rglob("*.py")):
            parts = list(path.relative_to(REPO).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = path
    return out


def _resolve(module: str, is_package: bool, level: int, name: str | None) -> str:
    """Absolute name of a (possibly relative) ``from`` / ``import`` target."""
    if level == 0:
        return name or ""
    base = module.split(".")
    # a package's __init__ resolves "." to itself; a plain module to its parent
    base = base if is_package else base[:-1]
    base = base[: len(base) - (level - 1)]
    return ".".join(base + ([name] if name else []))


def import_graph() -> dict[str, set[str]]:
    """Module -> the checked modules it imports (statically, every import statement)."""
    files = module_files()
    graph: dict[str, set[str]] = {m: set() for m in files}
    for mod, path in files.items():
        is_pkg = path.name == "__init__.py"
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        for node in ast.walk(tree):
            targets: list[str] = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = _resolve(mod, is_pkg, node.level, node.module)
                for a in node.names:
                    sub = f"{base}.{a.name}" if base else a.name
                    targets.append(sub if sub in files else base)
            for t in targets:
                # "import a.b.c" names a.b.c; keep the longest prefix that is one of ours
                while t and t not in files:
                    t = t.rpartition(".")[0]
                if t and t != mod:
                    graph[mod].add(t)
    return graph


def strongly_connected(graph: dict[str, set[str]]) -> list[frozenset[str]]:
    """Tarjan's strongly connected components with more than one module (the cycles)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[frozenset[str]] = []
    counter = [0]

    def visit(v: str) -> None:
        # recursion depth is bounded by the number of modules (~100)
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = set()
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.add(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(frozenset(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def _layer(module: str) -> int | None:
    best: tuple[int, int] | None = None  # (prefix length, layer): the most specific prefix wins
    for i, prefixes in enumerate(LAYERS):
        for p in prefixes:
            if module == p or module.startswith(p + "."):
                if best is None or len(p) > best[0]:
                    best = (len(p), i)
    return None if best is None else best[1]


def test_the_graph_sees_relative_lazy_and_type_checking_imports(tmp_path, monkeypatch):
    """The detector itself: a cycle through a lazy import and one through TYPE_CHECKING count."""
    pkg = tmp_path / "ultrahit"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "sub" / "__init__.py").write_text("from .a import A\n")
    (pkg / "sub" / "a.py").write_text("def f():\n    from . import b\n")
    (pkg / "sub" / "b.py").write_text("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from .a import A\n")
    (pkg / "c.py").write_text("from .sub import a\nimport ultrahit.sub.b\n")
    monkeypatch.setitem(globals(), "REPO", tmp_path)
    monkeypatch.setitem(globals(), "PACKAGES", ("ultrahit",))
    g = import_graph()
    assert g["ultrahit.sub.a"] == {"ultrahit.sub.b"}
    assert g["ultrahit.sub.b"] == {"ultrahit.sub.a"}
    assert g["ultrahit.c"] == {"ultrahit.sub.a", "ultrahit.sub.b"}
    assert g["ultrahit.sub"] == {"ultrahit.sub.a"}
    assert strongly_connected(g) == [frozenset({"ultrahit.sub.a", "ultrahit.sub.b"})]


def test_no_import_cycles():
    cycles = [sorted(c) for c in strongly_connected(import_graph())]
    assert not cycles, f"import cycles (module sets): {cycles}"


def test_lower_layers_never_import_higher_ones():
    graph = import_graph()
    bad = []
    for mod, targets in sorted(graph.items()):
        lm = _layer(mod)
        for t in sorted(targets):
            lt = _layer(t)
            if lm is not None and lt is not None and lt > lm:
                bad.append(f"{mod} -> {t}")
    assert not bad, "imports from a lower layer into a higher one:\n" + "\n".join(bad)


def test_every_module_has_a_layer():
    """A module outside every layer would escape the check above."""
    unplaced = [m for m in module_files() if m not in PACKAGE_DOORS and _layer(m) is None]
    assert not unplaced, f"modules in no layer of LAYERS: {unplaced}"


def test_layers_are_folders_and_every_module_sits_in_its_folders_layer():
    """Each layer names packages (folders), never a single module, so a file's folder alone says
    where it may import from."""
    files = module_files()
    for prefixes in LAYERS:
        for p in prefixes:
            assert files.get(p, Path()).name == "__init__.py", f"{p} in LAYERS is not a package"
    for p in PACKAGE_DOORS:
        assert p in files and p.count(".") <= 1, p
    assert {"ultrahit.cli"} <= {m for m in files if files[m].name == "__init__.py"}


def test_the_doors_import_only_the_command_line():
    graph = import_graph()
    assert graph["ultrahit"] == set()
    assert graph["ultrahit.__main__"] == {"ultrahit.cli.main"}


def test_the_expert_is_a_policy_and_the_action_vocabulary_lives_with_the_actions():
    files = module_files()
    assert "ultrahit.policies.expert" in files and "ultrahit.expert" not in files
    graph = import_graph()
    # the interface imports no policy; the registry imports its members, they never import it
    assert not graph["ultrahit.core.decisions"] & {"ultrahit.policies.rule_based", "ultrahit.policies.expert"}
    for member in ("ultrahit.policies.rule_based", "ultrahit.policies.expert"):
        assert "ultrahit.policies.registry" not in graph[member]
    from ultrahit.core.actions import STOP as ACTION_STOP
    from ultrahit.policies import STOP
    assert STOP is ACTION_STOP == "stop"


def test_the_registry_lists_the_built_in_policies_and_takes_new_ones():
    from ultrahit.policies import Decision, available_policies, make_policy, register_policy, registry
    names = available_policies()
    assert {"rule-based", "rule-based-explore", "expert"} <= set(names)
    assert make_policy("rule-based").name == "rule-based"
    with pytest.raises(ValueError, match="unknown policy 'nope'; available: .*expert"):
        make_policy("nope")
    with pytest.raises(ValueError, match="taken by a built-in policy"):
        register_policy("expert", "shadow")(object)

    class Still:
        name, privileged = "test-still", False

        def reset(self, context=None):
            pass

        def act(self, obs, info=None):
            return Decision("stop")

    try:
        register_policy("test-still", "stops at once")(Still)
        assert available_policies()["test-still"] == "stops at once"
        assert make_policy("test-still").act({}).action == "stop"
    finally:
        registry._EXTRA.pop("test-still", None)


def test_building_the_cli_parser_imports_no_heavy_library():
    """``ultrahit --help`` and every parser are built without torch, MuJoCo, numba or the web stack
    (each sub-command imports what it runs): help stays instant, and a command that never trains
    keeps working whatever state the training code is in."""
    import subprocess
    import sys
    code = ("import sys, ultrahit.cli.main as c; c.build_parser(); "
            "print(' '.join(m for m in ('torch', 'mujoco', 'numba', 'pinocchio', 'timm', 'matplotlib', 'viser', "
            "'fastapi') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=REPO)
    assert out.stdout.strip() == "", f"imported at parser build: {out.stdout.strip()}"


def test_the_tests_mirror_the_package():
    """``tests/<package>/test_<module>.py``: every test folder is one of the library's folders
    (``ultrahit/<package>/``), the server, or the scripts; only repository-wide checks sit at the
    top of ``tests/``."""
    tests = REPO / "tests"
    allowed = {p.name for p in (REPO / "ultrahit").iterdir() if (p / "__init__.py").is_file()} | {"server", "scripts"}
    folders = {p.parent.relative_to(tests).parts[0] for p in tests.rglob("test_*.py") if p.parent != tests}
    assert folders and folders <= allowed, f"test folders that mirror no package: {sorted(folders - allowed)}"
    top = sorted(p.name for p in tests.glob("test_*.py"))
    assert top == ["test_layout.py", "test_repository_paths.py"], top
