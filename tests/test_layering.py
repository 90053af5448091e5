"""The layering of docs/architecture.md, read from the source (`ast`, nothing imported): who may import whom,
no import circle, and a reason beside every import made inside a function.

Two graphs over the modules of `src/retovla`, `src/lerobot_policy_retovla` and the env plugin
`packages/lerobot_env_retovla`: the imports a module runs when it is loaded (module level), and those plus the
ones inside functions and under `TYPE_CHECKING`. The first must have no cycle, or importing one module of it
fails depending on which is imported first; the second must have none either, so that no circle is hidden by
moving one of its imports into a function. Importing `a.b.c` loads `a` and `a.b` first, so an import of a module
also counts as one of the packages above it (other than its own). Imports by name (`importlib`: the suite
registry's `suite_class`, `lerobot_envs.register_env_types`) are not seen. The second graph, every import
counted, must also keep the layers' contract (`LAYERS`, `MAY_IMPORT`).
"""

from __future__ import annotations

import ast
import functools
import io
import os
import subprocess
import sys
import tokenize
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SRC = ROOT / "src"
PACKAGES = ("retovla", "lerobot_policy_retovla")
ENV_SRC, ENV_PACKAGES = ROOT / "packages" / "lerobot_env_retovla" / "src", ("lerobot_env_retovla",)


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


def all_modules() -> dict[str, Path]:
    """The toolkit's, the policy plugin's and the env plugin's modules."""
    return module_files() | module_files(ENV_SRC, ENV_PACKAGES)


@functools.cache
def project_graph(module_level_only: bool) -> dict[str, set[str]]:
    """`import_graph` of `all_modules()` (read once per test session)."""
    return import_graph(all_modules(), module_level_only)


# ---------------------------------------------------------------------------------------------- the layers
#: Each module's layer: the first entry whose name is the module or a package above it (docs/architecture.md).
LAYERS: dict[str, str] = {
    "lerobot_policy_retovla": "plugin",  # the policy: LeRobot, torch, transformers; never the toolkit
    "lerobot_env_retovla": "env plugin",  # LeRobot's env types: registration only
    "retovla.cli": "cli",
    "retovla.suite_args": "cli",
    "retovla.experiment": "job",
    "retovla.report": "report",
    "retovla.pairs": "report",
    "retovla.analysis": "analysis",
    "retovla.serving": "serving",
    "retovla.export": "export",
    "retovla.suites": "suites",
    "retovla.stats": "base",
    "retovla.compare": "base",
    "retovla.machine": "base",
    "retovla.page": "base",
    "retovla.register_noise": "base",
    "retovla": "runtime",  # checkpoint_evaluation, parallel, presets, arms, checkpoints, records, recipe, training, ...
}
#: The layers each layer may import besides its own (modules of this project only; LeRobot and the rest are free).
MAY_IMPORT: dict[str, set[str]] = {
    "plugin": set(),
    "base": set(),
    "suites": {"base", "plugin"},
    "env plugin": {"suites"},
    "runtime": {"suites", "base", "plugin"},
    "analysis": {"runtime", "suites", "base", "plugin"},
    "serving": {"runtime", "base", "plugin"},
    "export": {"runtime", "base", "plugin"},
    "report": {"runtime", "suites", "base", "plugin"},
    "job": {"report", "runtime", "suites", "base", "plugin"},
    "cli": {"job", "report", "analysis", "serving", "export", "runtime", "suites", "base", "plugin"},
}
#: The toolkit's root package: empty, loaded with any of its modules (so it is no layer's import).
ROOT_PACKAGE = "retovla"
#: The suites' shared modules (the contract, the registry, what every suite uses): they never name a suite.
SUITES_CORE = ("retovla.suites", "retovla.suites.base", "retovla.suites.rollout", "retovla.suites.demos")
SUITES_CORE += ("retovla.suites.expert_policy", "retovla.suites.lerobot_envs")


def layer(module: str) -> str:
    name = module
    while name not in LAYERS:
        name = name.rpartition(".")[0]
        assert name, f"{module} is in no layer: add it to LAYERS (and to docs/architecture.md)"
    return LAYERS[name]


def suite_folder(module: str) -> str | None:
    """The suite a module of `retovla.suites` belongs to (`retovla.suites.libero` for its modules), or None."""
    parts = module.split(".")
    if module in SUITES_CORE or parts[:2] != ["retovla", "suites"]:
        return None
    return ".".join(parts[:3])


def test_every_layer_imports_only_the_layers_below_it():
    graph = project_graph(module_level_only=False)
    assert set(MAY_IMPORT) == set(LAYERS.values())
    assert not graph[ROOT_PACKAGE], "src/retovla/__init__.py imports nothing: every command loads it"
    wrong = sorted(
        f"{a} ({layer(a)}) imports {b} ({layer(b)})"
        for a, needed in graph.items()
        for b in needed - {ROOT_PACKAGE}
        if layer(b) != layer(a) and layer(b) not in MAY_IMPORT[layer(a)]
    )
    assert not wrong, "imports against docs/architecture.md's layers:\n" + "\n".join(wrong)


def test_the_plugin_never_imports_the_toolkit_and_the_env_plugin_only_its_registration():
    graph = project_graph(module_level_only=False)
    plugin = {b for a, needed in graph.items() if layer(a) == "plugin" for b in needed}
    assert all(b.startswith("lerobot_policy_retovla") for b in plugin), plugin
    env = {b for a, needed in graph.items() if layer(a) == "env plugin" for b in needed}
    assert env <= {ROOT_PACKAGE, "retovla.suites", "retovla.suites.lerobot_envs"}, env


def test_a_suite_is_its_own_folder():
    """The suites' shared modules name no suite (the registry imports them by name), and no suite imports
    another: a suite is added or removed with its folder and its line in `SUITES`."""
    graph = project_graph(module_level_only=False)
    wrong = sorted(
        f"{a} imports {b}"
        for a, needed in graph.items()
        if a.startswith("retovla.suites")
        for b in needed
        if suite_folder(b) is not None and suite_folder(b) != suite_folder(a)
    )
    assert not wrong, "\n".join(wrong)


def test_the_contract_catches_a_wrong_import(tmp_path):
    """A suite that imports the job, the plugin importing the toolkit: both are found."""
    for package, text in {"retovla": "", "lerobot_policy_retovla": "from retovla.suites import x\n"}.items():
        (tmp_path / package).mkdir()
        (tmp_path / package / "__init__.py").write_text(text)
    (tmp_path / "retovla" / "experiment.py").write_text("")
    (tmp_path / "retovla" / "suites").mkdir()
    (tmp_path / "retovla" / "suites" / "__init__.py").write_text("def f():\n    from .. import experiment\n")
    graph = import_graph(module_files(tmp_path, PACKAGES), module_level_only=False)
    found = {
        (a, b)
        for a, needed in graph.items()
        for b in needed - {ROOT_PACKAGE}
        if layer(b) not in MAY_IMPORT[layer(a)] | {layer(a)}
    }
    assert found == {("retovla.suites", "retovla.experiment"), ("lerobot_policy_retovla", "retovla.suites")}


# ----------------------------------------------------------------------------- imports inside functions
def deferred_imports(path: Path) -> list[dict]:
    """Every import inside a function of `path`: its line, the modules it names, and whether it says why it is
    there, in a comment on its lines, on the line above, or on another line of the run of imports it is part
    of; a later import of a package that one of its function's imports above it explained counts as explained."""
    text = path.read_text()
    comments = {t.start[0] for t in tokenize.generate_tokens(io.StringIO(text).readline) if t.type == tokenize.COMMENT}
    lines = text.splitlines()
    found = []

    def names(node) -> list[str]:
        if isinstance(node, ast.Import):
            return [a.name for a in node.names]
        return ["." * node.level + (node.module or "")]

    def visit_function(function) -> None:
        explained: set[str] = set()
        imports = [n for n in ast.walk(function) if isinstance(n, ast.Import | ast.ImportFrom)]
        runs: list[list] = []  # consecutive imports (blank lines between them allowed)
        for node in sorted(imports, key=lambda n: n.lineno):
            previous = runs[-1][-1] if runs else None
            between = lines[previous.end_lineno : node.lineno - 1] if previous else ["x"]
            if previous is not None and all(not s.strip() or s.strip().startswith("#") for s in between):
                runs[-1].append(node)
            else:
                runs.append([node])
        for run in runs:
            span = range(run[0].lineno - 1, run[-1].end_lineno + 1)
            said = any(i in comments for i in span)
            for node in run:
                tops = {n.lstrip(".").split(".")[0] or "." for n in names(node)}
                ok = said or tops <= explained
                found.append({"line": node.lineno, "names": names(node), "explained": ok})
                if ok:
                    explained |= tops

    def visit(node, inside: bool) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef) and not inside:
                visit_function(child)
                visit(child, True)  # nested functions are part of the outer one's walk
            else:
                visit(child, inside)

    visit(ast.parse(text), False)
    return found


def module_level_imports(path: Path) -> set[str]:
    names = set()
    for node in ast.parse(path.read_text()).body:
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            names.add("." * node.level + (node.module or ""))
    return names


def test_imports_inside_functions_are_heavy_and_say_why():
    """An import is made inside a function only for a heavy package (torch, LeRobot, a simulator, scipy,
    matplotlib, ...) or one that must wait (hf-libero after its config, MuJoCo after MUJOCO_GL), and a comment
    says which: never for the standard library, never for what the module imports at module level anyway."""
    problems = []
    for path in sorted(all_modules().values()):
        top = module_level_imports(path)
        for found in deferred_imports(path):
            where = f"{path.relative_to(ROOT)}:{found['line']} {', '.join(found['names'])}"
            if not found["explained"]:
                problems.append(f"{where}: no comment says why it is imported inside the function")
            stdlib = [n for n in found["names"] if n.split(".")[0] in sys.stdlib_module_names]
            if stdlib:
                problems.append(f"{where}: the standard library is never heavy; import it at module level")
            if set(found["names"]) & top:
                problems.append(f"{where}: the module imports it at module level already")
    assert not problems, "\n".join(problems)


def test_the_parser_loads_no_heavy_package():
    """What the deferred imports are for: `retovla --help` (every command builds the whole parser) loads none of
    torch, LeRobot, transformers, scipy or matplotlib (tests/test_env_types.py: the env plugin, no simulator)."""
    code = (
        "import sys\nfrom retovla.cli import build_parser\nbuild_parser()\n"
        "print(sorted(m for m in ('torch', 'lerobot', 'transformers', 'scipy', 'matplotlib') if m in sys.modules))\n"
    )
    path = os.pathsep.join(p for p in (str(SRC), os.environ.get("PYTHONPATH")) if p)  # this checkout's code
    env = os.environ | {"PYTHONPATH": path}
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env)
    assert done.stdout.strip() == "[]"


def test_a_deferred_import_without_a_reason_is_found(tmp_path):
    path = tmp_path / "m.py"
    path.write_text(
        "import json\n\n\ndef f():\n    import torch  # heavy\n\n    import torch.nn\n    x = 1\n"
        "    import numpy\n\n\ndef g():\n    # scipy: loaded on use\n    from scipy import stats\n"
        "    from scipy import optimize\n    import json\n"
    )
    found = {f["line"]: f["explained"] for f in deferred_imports(path)}
    assert found == {5: True, 7: True, 9: False, 14: True, 15: True, 16: True}
    assert module_level_imports(path) == {"json"}


def test_the_graph_sees_the_packages_and_their_imports():
    modules = module_files()
    graph = import_graph(modules, module_level_only=False)
    assert {"retovla.checkpoint_evaluation", "retovla.suites.base", "lerobot_policy_retovla.modeling_retovla"} <= set(
        modules
    )
    assert "retovla.suites.rollout" in graph["retovla.suites.base"]  # relative, module level
    assert "retovla.parallel" in graph["retovla.checkpoint_evaluation"]
    assert "retovla.suites" in graph["retovla.parallel"]


def test_no_import_circle_among_the_imports_a_module_runs_when_loaded():
    found = cycles(project_graph(module_level_only=True))
    assert not found, _message(found)


def test_no_import_circle_hidden_inside_functions():
    found = cycles(project_graph(module_level_only=False))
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
