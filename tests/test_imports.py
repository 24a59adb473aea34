"""The package's imports point one way: no module imports, directly or through others, one that imports it.

Every import counts, also one inside a function and `importlib.import_module("<literal>")`.
"""

import ast
import pathlib

import pytest

import director

PACKAGE = pathlib.Path(director.__file__).parent


def module_name(path: pathlib.Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {module_name(path): path for path in PACKAGE.rglob("*.py")}


def imported(name: str, path: pathlib.Path) -> set[str]:
    """The package modules that module `name` imports anywhere in its body."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        targets = []
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative: from the package, one level up per extra dot
                anchor = package.split(".")[:len(package.split(".")) - node.level + 1]
                base = ".".join(anchor + ([base] if base else []))
            # `from a import b` imports the module a.b when there is one, else a name of a.
            targets = [f"{base}.{alias.name}" if f"{base}.{alias.name}" in MODULES else base for alias in node.names]
        elif (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
              and node.func.attr == "import_module" and node.args and isinstance(node.args[0], ast.Constant)):
            targets = [node.args[0].value]
        found.update(t for t in targets if t in MODULES and t != name)
    return found


GRAPH = {name: imported(name, path) for name, path in MODULES.items()}


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle of the directed graph as [a, b, ..., a], or None."""
    state: dict[str, str] = {}  # 'open' while on the current path, 'done' after

    def visit(node: str, path: list[str]) -> list[str] | None:
        state[node] = "open"
        for nxt in sorted(graph[node]):
            if state.get(nxt) == "open":
                return path[path.index(nxt):] + [nxt]
            if nxt not in state and (cycle := visit(nxt, path + [nxt])):
                return cycle
        state[node] = "done"
        return None

    for start in sorted(graph):
        if start not in state and (cycle := visit(start, [start])):
            return cycle
    return None


def test_the_package_has_no_import_cycle():
    cycle = find_cycle(GRAPH)
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_the_walker_sees_function_level_relative_and_dynamic_imports():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set(), "c": {"a", "b"}}) is None
    assert "director.hierarchy" in GRAPH["director.run.build"]        # a top-level `from ... import`
    assert "director.envs" in GRAPH["director.config"]                # an import inside a function
    assert "director.envs.dmc" in GRAPH["director.envs"]              # importlib.import_module("...")
    assert "director.envs.errors" in GRAPH["director.envs.pinpad"]


@pytest.mark.parametrize("lower, upper", [("director.agent", "director.run"), ("director.world_model", "director.run"),
                                          ("director.hierarchy", "director.run"), ("director.config", "director.run")])
def test_nothing_below_the_run_layer_imports_it(lower, upper):
    reachable, todo = set(), [lower]
    while todo:
        for nxt in GRAPH[todo.pop()] - reachable:
            reachable.add(nxt)
            todo.append(nxt)
    assert not any(m == upper or m.startswith(upper + ".") for m in reachable), sorted(reachable)
