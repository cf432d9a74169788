"""The engine knows nothing about the domain: no module of pipeline/ imports stages/."""
import ast
from pathlib import Path

import pipeline


def test_no_pipeline_module_imports_stages():
    offenders = []
    for path in Path(pipeline.__file__).parent.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            offenders += [f"{path.name}: {n}" for n in names if n == "stages" or n.startswith("stages.")]
    assert offenders == []


def test_a_cycle_of_stages_is_refused():
    import pytest

    from pipeline.errors import SetupError
    from pipeline.graph import topological_stages
    from pipeline.stage import Dep, Pipeline, Stage

    def noop(ctx, params):
        raise AssertionError("never computed")

    stages = (Stage("a", 1, noop, (), deps=(Dep("b"),)), Stage("b", 1, noop, (), deps=(Dep("a"),)))
    with pytest.raises(SetupError, match="stage cycle: a -> b -> a"):
        topological_stages(Pipeline(stages, resolve_dataset=None, dataset_kinds={}))
    with pytest.raises(SetupError, match="depends on unknown stage 'c'"):
        topological_stages(Pipeline((Stage("a", 1, noop, (), deps=(Dep("c"),)),), None, {}))
