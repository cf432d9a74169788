"""The layout of ``stages/`` is a set of rooms with one-way doors: each package may import only the packages below
it (and the engine), so no stage imports a command and the pure ops import nothing of the domain. The walk covers
every import statement, those inside functions included."""
import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1] / "stages"

# room -> the rooms (and engine modules) it may import; a room always may import itself.
ALLOWED = {
    "ops": {"pipeline.interrupts", "pipeline.validation"},
    "model": {"ops", "pipeline.validation"},
    "formats": {"pipeline.errors", "pipeline.files"},
    "naming": set(),
    "synth": {"naming", "ops", "pipeline.errors", "pipeline.files", "pipeline.validation"},
    "training": {"ops", "model", "formats", "pipeline.interrupts", "pipeline.errors", "pipeline.validation",
                 "pipeline.store"},  # pipeline.store: its atomic JSON write, for the torch-build memo
    "selectors": {"naming", "pipeline"},
    "normal_rows": {"pipeline"},
    "pretrained": {"pipeline.errors"},
    "datasets": {"formats", "naming", "synth", "pipeline"},
    "dag": {"ops", "model", "training", "formats", "synth", "naming", "selectors", "datasets", "normal_rows",
            "pretrained", "pipeline"},
    "commands": {"ops", "model", "training", "formats", "synth", "naming", "selectors", "datasets", "normal_rows",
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


def imports_of(path: Path) -> list[tuple[int, str]]:
    found = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            # ``from stages import dag`` names the room in the alias
            names = [f"{node.module}.{a.name}" for a in node.names] if node.module == "stages" else [node.module]
            found += [(node.lineno, name) for name in names]
    return found


def allowed(room: str, module: str) -> bool:
    target = target_of(module)
    if target is None or target == room:
        return True
    permitted = ALLOWED[room]
    return target in permitted or any(target.startswith(p + ".") or target == p for p in permitted)


def offenders() -> list[str]:
    bad = []
    for path in sorted(ROOT.rglob("*.py")):
        if path.name == "__init__.py" and path.parent == ROOT:
            continue
        room = room_of(path)
        if room not in ALLOWED:
            bad.append(f"{path.relative_to(ROOT.parent)}: room {room!r} has no declared import rule")
            continue
        bad += [f"{path.relative_to(ROOT.parent)}:{line}: {room} may not import {module}"
                for line, module in imports_of(path) if not allowed(room, module)]
    return bad


def test_every_import_goes_the_allowed_way():
    assert offenders() == []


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
