"""The package layering, checked statically (``ast``, nothing imported): no import cycle among the
modules of ``tagavlm_plugin/`` and ``harness_adapters/`` (lazy imports inside functions count too),
``tagavlm_plugin`` never imports ``harness_adapters``, and no harness's observation key is read
inside the plugin (the adapters translate them into ``agent_api.Observation``)."""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("tagavlm_plugin", "harness_adapters")

DUET_IDENTIFIERS = ("viewpointId", "pointId", "navigableLocations", "viewIndex", "scanId", "instr_encoding",
                    "make_equiv_action", "makeAction", "newEpisode")
"""DUET / MatterSim names that may not appear anywhere in the plugin, comments and docstrings included."""
DUET_KEYS = frozenset({"candidate", "viewpointId", "pointId", "navigableLocations", "viewIndex", "scanId",
                       "instr_encoding", "gt_path", "path_id", "feature", "idx"})
"""DUET observation keys the plugin may not read (``ob[key]``, ``ob.get(key)``, ``key in ob``)."""


def _modules() -> dict[str, Path]:
    out = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join(parts)] = path
    return out


def _imports(name: str, path: Path, modules: dict[str, Path]) -> set[str]:
    """Modules of our packages that ``name`` imports anywhere in its source."""
    is_package = path.name == "__init__.py"
    package = name if is_package else name.rpartition(".")[0]
    found: set[str] = set()

    def add(target: str) -> None:
        while target and target not in modules:
            target = target.rpartition(".")[0]
        if target and target != name:
            found.add(target)

    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            for alias in node.names:
                add(alias.name)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[:len(base) - (node.level - 1)]
                module = ".".join(base + ([node.module] if node.module else []))
            else:
                module = node.module or ""
            for alias in node.names:
                full = f"{module}.{alias.name}"
                add(full if full in modules else module)
    return found


def _graph() -> dict[str, set[str]]:
    modules = _modules()
    return {name: _imports(name, path, modules) for name, path in modules.items()}


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle of ``graph`` (as a list of modules, first = last), or None."""
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return stack[stack.index(nxt):] + [nxt]
            if nxt not in state:
                found = visit(nxt)
                if found:
                    return found
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state:
            found = visit(node)
            if found:
                return found
    return None


def test_the_import_graph_has_no_cycle():
    cycle = _cycle(_graph())
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_the_cycle_finder_finds_a_cycle():
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": set()}) is None


def test_the_plugin_never_imports_the_adapters():
    graph = _graph()
    offenders = {m: sorted(t for t in targets if t.startswith("harness_adapters"))
                 for m, targets in graph.items() if m.startswith("tagavlm_plugin")}
    assert not {m: t for m, t in offenders.items() if t}


def _plugin_sources() -> list[Path]:
    return sorted((ROOT / "tagavlm_plugin").rglob("*.py"))


@pytest.mark.parametrize("identifier", DUET_IDENTIFIERS)
def test_no_duet_name_appears_in_the_plugin(identifier):
    hits = [f"{p.relative_to(ROOT)}:{n}" for p in _plugin_sources()
            for n, line in enumerate(p.read_text(encoding="utf-8").splitlines(), 1) if identifier in line]
    assert not hits, f"{identifier} in the plugin (its mapping belongs in harness_adapters/observations.py): {hits}"


def _key_reads(tree: ast.AST) -> list[tuple[int, str]]:
    reads = []
    for node in ast.walk(tree):
        key = None
        if isinstance(node, ast.Subscript) and isinstance(node.slice, ast.Constant):
            key = node.slice.value
        elif (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr in ("get", "pop")
              and node.args and isinstance(node.args[0], ast.Constant)):
            key = node.args[0].value
        elif (isinstance(node, ast.Compare) and isinstance(node.left, ast.Constant)
              and any(isinstance(op, (ast.In, ast.NotIn)) for op in node.ops)):
            key = node.left.value
        if isinstance(key, str) and key in DUET_KEYS:
            reads.append((node.lineno, key))
    return reads


def test_no_duet_observation_key_is_read_in_the_plugin():
    reads = [f"{p.relative_to(ROOT)}:{line} reads {key!r}" for p in _plugin_sources()
             for line, key in _key_reads(ast.parse(p.read_text(encoding="utf-8")))]
    assert not reads


def test_the_key_read_check_sees_reads():
    tree = ast.parse('ob["candidate"]\nob.get("pointId")\n"gt_path" in ob\nob["viewpoint"]')
    assert _key_reads(tree) == [(1, "candidate"), (2, "pointId"), (3, "gt_path")]
