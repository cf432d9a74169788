"""The layout of ``stages/`` is a set of rooms with one-way doors: each package may import only the packages below
it (and the engine), so no stage imports a command and the pure ops import nothing of the domain. The map below
declares each room's doors, and each door is used by some import (a door no code uses is refused: the map says what
the code needs, no more). Across the whole project (pipeline/, stages/, benchmarks/, tests/) no module imports
itself through others: no circle of modules, inside a room or across rooms. The walks cover every import statement,
those inside functions included; the circle check leaves out the imports under ``if TYPE_CHECKING:``, which never
run. Benchmarks depend on the product and not on the tests, and nothing outside the engine imports one of its
private names."""
import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
ROOT = REPO / "stages"
PACKAGES = ("pipeline", "stages", "benchmarks", "tests")

# room -> the rooms (and engine modules) it may import; a room always may import itself.
ALLOWED = {
    "ops": {"pipeline.interrupts", "pipeline.validation"},
    "model": {"pipeline.validation"},
    "formats": {"pipeline.errors", "pipeline.files"},
    "naming": set(),
    "synth": {"naming", "pipeline.validation"},
    "training": {"ops", "model", "formats", "pipeline.interrupts", "pipeline.validation",
                 "pipeline.store"},  # pipeline.store: its atomic JSON write, for the torch-build memo
    "selectors": {"naming", "pipeline"},
    "normal_rows": {"pipeline"},
    "pretrained": {"pipeline.errors"},
    "kinds": {"formats", "synth", "pipeline"},
    "datasets": {"kinds", "pipeline"},
    "dag": {"ops", "training", "formats", "naming", "selectors", "datasets", "normal_rows",
            "pretrained", "pipeline"},
    "commands": {"ops", "training", "formats", "naming", "datasets", "normal_rows",
                 "pretrained", "dag", "pipeline"},
    "app": {"commands", "dag", "datasets", "pipeline"},
    "command": {"app", "pipeline.interrupts"},
}


def room_of(path: Path) -> str:
    """The room of a module file: its package under stages/, or its own name for a top-level module."""
    relative = path.relative_to(ROOT)
    return relative.parts[0] if len(relative.parts) > 1 else relative.stem


def target_of(module: str) -> str | None:
    """The room an imported module name belongs to (None for anything outside this project)."""
    parts = module.split(".")
    if parts[0] == "stages":
        return parts[1] if len(parts) > 1 else "stages"
    if parts[0] == "pipeline":
        return module
    return None


def _type_checking_only(tree: ast.AST) -> set[int]:
    """The ids of the nodes under an ``if TYPE_CHECKING:`` (or ``typing.TYPE_CHECKING``) block of ``tree``."""
    skipped = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and (getattr(node.test, "id", None) == "TYPE_CHECKING"
                                         or getattr(node.test, "attr", None) == "TYPE_CHECKING"):
            skipped.update(id(inner) for statement in node.body for inner in ast.walk(statement))
    return skipped


def imports_of(path: Path, run_only: bool = False) -> list[tuple[int, str]]:
    """(line, imported name) of every absolute import in ``path``; ``from M import N`` gives ``M.N`` where M is
    ``stages`` (the room is in the alias) and M otherwise. run_only: leave out the imports under TYPE_CHECKING."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    skipped = _type_checking_only(tree) if run_only else set()
    found = []
    for node in ast.walk(tree):
        if id(node) in skipped:
            continue
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            # ``from stages import dag`` names the room in the alias
            names = [f"{node.module}.{a.name}" for a in node.names] if node.module == "stages" else [node.module]
            found += [(node.lineno, name) for name in names]
    return found


def _imported_names(path: Path) -> list[tuple[int, str, str]]:
    """(line, module, name) of every ``from module import name`` in ``path``."""
    return [(node.lineno, node.module, alias.name) for node in ast.walk(ast.parse(path.read_text(encoding="utf-8")))
            if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module for alias in node.names]


def allowed(room: str, module: str) -> bool:
    target = target_of(module)
    if target is None or target == room:
        return True
    permitted = ALLOWED[room]
    return target in permitted or any(target.startswith(p + ".") or target == p for p in permitted)


def _stage_files() -> list[Path]:
    return [p for p in sorted(ROOT.rglob("*.py")) if not (p.name == "__init__.py" and p.parent == ROOT)]


def offenders() -> list[str]:
    bad = []
    for path in _stage_files():
        room = room_of(path)
        if room not in ALLOWED:
            bad.append(f"{path.relative_to(ROOT.parent)}: room {room!r} has no declared import rule")
            continue
        bad += [f"{path.relative_to(ROOT.parent)}:{line}: {room} may not import {module}"
                for line, module in imports_of(path) if not allowed(room, module)]
    return bad


def unused_doors(rules: dict[str, set[str]], imports: dict[str, list[str]]) -> list[str]:
    """``ROOM -> DOOR`` for each declared door of ``rules`` that none of the room's ``imports`` (room -> imported
    names) goes through."""
    unused = []
    for room, doors in rules.items():
        targets = {target_of(m) for m in imports.get(room, ())} - {None, room}
        unused += [f"{room} -> {door}" for door in sorted(doors)
                   if not any(t == door or t.startswith(door + ".") for t in targets)]
    return unused


def module_graph(repo: Path, packages: tuple[str, ...]) -> dict[str, dict[str, tuple[Path, int]]]:
    """module -> {a module of ``packages`` it imports: (file, line) of the first such import}, the imports under
    TYPE_CHECKING left out. A package is the module of its ``__init__.py``; ``from M import N`` imports M.N where
    that is a module, else M; an imported name resolves to the nearest enclosing module of the project."""
    files = {}
    for package in packages:
        for path in sorted((repo / package).rglob("*.py")):
            parts = path.relative_to(repo).with_suffix("").parts
            files[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path

    def resolve(name: str) -> str | None:
        while name and name not in files:
            name = name.rpartition(".")[0]
        return name or None

    graph: dict[str, dict[str, tuple[Path, int]]] = {}
    for module, path in files.items():
        edges = graph.setdefault(module, {})
        tree = ast.parse(path.read_text(encoding="utf-8"))
        skipped = _type_checking_only(tree)
        for node in ast.walk(tree):
            if id(node) in skipped:
                continue
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [f"{node.module}.{alias.name}" for alias in node.names]
            else:
                continue
            for name in names:
                target = resolve(name)
                if target is not None and target != module:
                    line = edges.get(target, (path, node.lineno))[1]
                    edges[target] = (path, min(line, node.lineno))
    return graph


def import_circles(graph: dict[str, dict[str, tuple[Path, int]]]) -> list[list[str]]:
    """One circle ``[a, b, ..., a]`` per strongly connected set of modules of ``graph`` (Tarjan), each starting at
    its first module by name."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    components: list[set[str]] = []

    def visit(module: str) -> None:
        index[module] = low[module] = len(index)
        stack.append(module)
        on_stack.add(module)
        for target in sorted(graph.get(module, {})):
            if target not in index:
                visit(target)
                low[module] = min(low[module], low[target])
            elif target in on_stack:
                low[module] = min(low[module], index[target])
        if low[module] == index[module]:
            component = set()
            while True:
                member = stack.pop()
                on_stack.discard(member)
                component.add(member)
                if member == module:
                    break
            if len(component) > 1:
                components.append(component)

    for module in sorted(graph):
        if module not in index:
            visit(module)
    return [_circle_through(sorted(c)[0], c, graph) for c in sorted(components, key=sorted)]


def _circle_through(start: str, component: set[str], graph: dict[str, dict[str, tuple[Path, int]]]) -> list[str]:
    """A shortest path of imports from ``start`` back to itself inside ``component`` (breadth first)."""
    came_from: dict[str, str] = {}
    frontier = [start]
    while frontier:
        following = []
        for module in frontier:
            for target in sorted(graph[module]):
                if target not in component or target in came_from:
                    continue
                came_from[target] = module
                if target == start:
                    path = [start]
                    while path[-1] != start or len(path) == 1:
                        path.append(came_from[path[-1]])
                    return path[::-1]
                following.append(target)
        frontier = following
    raise AssertionError(f"{start} is in no circle of {sorted(component)}")


def describe_circle(circle: list[str], graph: dict[str, dict[str, tuple[Path, int]]], repo: Path) -> str:
    """``a -> b (a.py:3) -> a (b.py:7)``: each arrow with the file and line of its import."""
    steps = [circle[0]]
    for module, target in zip(circle, circle[1:]):
        path, line = graph[module][target]
        steps.append(f"{target} ({path.relative_to(repo)}:{line})")
    return " -> ".join(steps)


def test_every_import_goes_the_allowed_way():
    assert offenders() == []


def test_every_declared_door_is_used():
    imports: dict[str, list[str]] = {}
    for path in _stage_files():
        imports.setdefault(room_of(path), []).extend(module for _, module in imports_of(path))
    assert unused_doors(ALLOWED, imports) == []


def test_no_module_imports_itself_through_others():
    graph = module_graph(REPO, PACKAGES)
    assert [describe_circle(c, graph, REPO) for c in import_circles(graph)] == []


def test_benchmarks_import_no_tests_and_nothing_imports_engine_privates():
    bad = []
    for package in ("stages", "benchmarks"):
        for path in sorted((REPO / package).rglob("*.py")):
            where = path.relative_to(REPO)
            bad += [f"{where}:{line}: imports {module}" for line, module in imports_of(path)
                    if package == "benchmarks" and module.split(".")[0] == "tests"]
            bad += [f"{where}:{line}: imports {module}.{name}" for line, module, name in _imported_names(path)
                    if module.split(".")[0] == "pipeline" and name.startswith("_")]
    assert bad == []


def test_no_stage_imports_a_command_or_another_stage_for_a_helper():
    dag = ROOT / "dag"
    for path in dag.glob("*.py"):
        for line, module in imports_of(path):
            assert not module.startswith("stages.commands"), f"{path.name}:{line} imports {module}"
            assert not module.startswith("stages.dag."), f"{path.name}:{line} imports {module}"


@pytest.mark.parametrize("room, module, ok", [
    ("dag", "stages.commands.report", False), ("ops", "stages.dag.knn", False), ("ops", "pipeline.store", False),
    ("ops", "pipeline.interrupts", True), ("commands", "stages.dag.train", True), ("ops", "numpy", True),
    ("formats", "stages.training.inference", False), ("app", "stages.commands", True),
])
def test_the_rule_itself_catches_a_wrong_direction(room, module, ok):
    assert allowed(room, module) is ok


def test_the_door_check_itself_names_a_door_no_import_uses():
    rules = {"dag": {"ops", "model", "pipeline"}, "ops": {"pipeline.validation"}}
    imports = {"dag": ["stages.ops.knn", "pipeline.stage", "numpy", "stages.dag.train"],
               "ops": ["pipeline.validation", "stages.ops.pca"]}
    assert unused_doors(rules, imports) == ["dag -> model"]


def test_the_circle_check_itself_finds_a_constructed_circle(tmp_path):
    """A package whose a imports b at the top, b imports c inside a function and c imports a by ``from pkg import
    a``: one circle of three, found through the function-local import; d imports a under TYPE_CHECKING and a
    imports d, which is no circle; e and f import each other in the sub-package: a second circle, inside it."""
    package = tmp_path / "pkg"
    (package / "sub").mkdir(parents=True)
    files = {
        "__init__.py": "",
        "a.py": "import os\nimport pkg.b\nfrom pkg import d\n",
        "b.py": "def late():\n    from pkg.c import thing\n    return thing\n",
        "c.py": "from pkg import a\nthing = 1\n",
        "d.py": "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from pkg.a import late\n",
        "sub/__init__.py": "",
        "sub/e.py": "from pkg.sub.f import g\n",
        "sub/f.py": "import pkg.sub.e\ng = 1\n",
    }
    for name, text in files.items():
        (package / name).write_text(text)
    graph = module_graph(tmp_path, ("pkg",))
    circles = import_circles(graph)
    assert circles == [["pkg.a", "pkg.b", "pkg.c", "pkg.a"], ["pkg.sub.e", "pkg.sub.f", "pkg.sub.e"]]
    assert describe_circle(circles[0], graph, tmp_path) == ("pkg.a -> pkg.b (pkg/a.py:2) -> pkg.c (pkg/b.py:2) "
                                                            "-> pkg.a (pkg/c.py:1)")
    (package / "b.py").write_text("import os\n")
    assert import_circles(module_graph(tmp_path, ("pkg",))) == [["pkg.sub.e", "pkg.sub.f", "pkg.sub.e"]]
