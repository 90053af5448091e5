"""The import graph of the toolkit and the plugin, read from the source (`ast`, nothing imported): no circle.

Two graphs over the modules of `src/retovla` and `src/lerobot_policy_retovla`: the imports a module runs when it
is loaded (module level), and those plus the ones inside functions and under `TYPE_CHECKING`. The first must have
no cycle, or importing one module of it fails depending on which is imported first; the second must have none
either, so that no circle is hidden by moving one of its imports into a function. Importing `a.b.c` loads `a`
and `a.b` first, so an import of a module also counts as one of the packages above it (other than its own).
Imports by name (`importlib`: the suite registry's `suite_class`, `lerobot_envs.register_env_types`) are not seen.
"""

from __future__ import annotations

import ast
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src"
PACKAGES = ("retovla", "lerobot_policy_retovla")


def module_files(src: Path = SRC, packages: tuple[str, ...] = PACKAGES) -> dict[str, Path]:
    """{dotted module name: file} of every module of `packages` under `src` (a package under its own name)."""
    modules = {}
    for package in packages:
        for path in sorted((src / package).rglob("*.py")):
            parts = path.relative_to(src).with_suffix("").parts
            modules[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return modules


def _is_type_checking(node: ast.If) -> bool:
    return "TYPE_CHECKING" in ast.unparse(node.test)


def _imported(node: ast.Import | ast.ImportFrom, module: str, is_package: bool, modules: dict) -> set[str]:
    """The modules of `modules` an import statement needs: `import a.b` and `from a import b` (b a module) need
    `a.b`, `from a import name` needs `a`; each named as the longest module its dotted name starts with."""
    if isinstance(node, ast.Import):
        names = [alias.name for alias in node.names]
    else:
        base = node.module or ""
        if node.level:
            parts = module.split(".") if is_package else module.split(".")[:-1]
            parts = parts[: len(parts) - node.level + 1]
            base = ".".join([*parts, *([node.module] if node.module else [])])
        names = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names]
    needed = set()
    for name in names:
        while name and name not in modules:
            name = name.rpartition(".")[0]
        if name:
            needed.add(name)
    return needed


def import_graph(modules: dict[str, Path], module_level_only: bool) -> dict[str, set[str]]:
    """{module: the modules of `modules` it imports}; `module_level_only`: leave out the imports inside functions
    (and lambdas) and under `if TYPE_CHECKING:`, which do not run when the module is loaded. A module needed
    brings the packages above it that are not above the importing module (those are loaded already)."""
    graph = {}
    for module, path in modules.items():
        needed: set[str] = set()

        def visit(node: ast.AST, deferred: bool, module=module, path=path, needed=needed) -> None:
            for child in ast.iter_child_nodes(node):
                if isinstance(child, ast.Import | ast.ImportFrom):
                    if not (deferred and module_level_only):
                        needed.update(_imported(child, module, path.name == "__init__.py", modules))
                    continue
                inner = isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef | ast.Lambda)
                inner = inner or (isinstance(child, ast.If) and _is_type_checking(child))
                visit(child, deferred or inner)

        visit(ast.parse(path.read_text()), deferred=False)
        graph[module] = set()
        for name in needed - {module}:
            graph[module].add(name)
            parts = name.split(".")
            for i in range(1, len(parts)):
                above = ".".join(parts[:i])
                if above in modules and above != module and not module.startswith(f"{above}."):
                    graph[module].add(above)
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The import circles of `graph`: its strongly connected components of more than one module (Tarjan),
    each as a path through it that returns to its first module."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    found = []

    def connect(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in sorted(graph[v]):
            if w not in index:
                connect(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                component.append(w)
                if w == v:
                    break
            if len(component) > 1 or v in graph[v]:
                found.append(_circle(graph, set(component)))

    for v in sorted(graph):
        if v not in index:
            connect(v)
    return found


def _circle(graph: dict[str, set[str]], component: set[str]) -> list[str]:
    """A path a -> ... -> a through `component` (breadth first from its first module, for a short message)."""
    start = min(component)
    paths = {start: [start]}
    queue = [start]
    while queue:
        v = queue.pop(0)
        for w in sorted(graph[v] & component):
            if w == start:
                return [*paths[v], start]
            if w not in paths:
                paths[w] = [*paths[v], w]
                queue.append(w)
    return [start, start]


def _message(found: list[list[str]]) -> str:
    return "import circles: " + "; ".join(" -> ".join(c) for c in found)


def test_the_graph_sees_the_packages_and_their_imports():
    modules = module_files()
    graph = import_graph(modules, module_level_only=False)
    assert {"retovla.evaluation", "retovla.suites.base", "lerobot_policy_retovla.modeling_retovla"} <= set(modules)
    assert "retovla.suites.rollout" in graph["retovla.suites.base"]  # relative, module level
    assert "retovla.parallel" in graph["retovla.evaluation"]
    assert "retovla.suites" in graph["retovla.parallel"]


def test_no_import_circle_among_the_imports_a_module_runs_when_loaded():
    found = cycles(import_graph(module_files(), module_level_only=True))
    assert not found, _message(found)


def test_no_import_circle_hidden_inside_functions():
    found = cycles(import_graph(module_files(), module_level_only=False))
    assert not found, _message(found)


def test_a_circle_is_found(tmp_path):
    """Three modules of a throwaway package, a -> b at module level, b -> c in a function, c -> a under
    TYPE_CHECKING: a circle of all three only when the deferred imports count."""
    package = tmp_path / "pkg"
    package.mkdir()
    (package / "__init__.py").write_text("")
    (package / "a.py").write_text("from . import b\nfrom .sub.d import x\n")
    (package / "b.py").write_text("def f():\n    from .c import g\n")
    (package / "c.py").write_text("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from pkg.a import x\n")
    (package / "sub").mkdir()
    (package / "sub" / "__init__.py").write_text("")
    (package / "sub" / "d.py").write_text("")
    modules = module_files(tmp_path, ("pkg",))
    assert import_graph(modules, module_level_only=True)["pkg.a"] == {"pkg.b", "pkg.sub", "pkg.sub.d"}
    assert cycles(import_graph(modules, module_level_only=True)) == []
    assert cycles(import_graph(modules, module_level_only=False)) == [["pkg.a", "pkg.b", "pkg.c", "pkg.a"]]
