"""What ``run`` prints: by default one line of counts and the domain's result (``Pipeline.summarise``), the units
only with ``--units``, nothing but failures with ``--quiet``, one JSON object with ``--json``."""
import dataclasses
import json

from pipeline.cli import main as engine_main
from pipeline.stage import RunSummary
from tests.pipeline.helpers import toy_workspace
from tests.pipeline.toy import MANIFEST, PIPELINE


def _summarise(ws, plan, params):
    dataset = next(item.unit.dataset for item in plan if item.unit.stage == "total")
    store = ws.open("total", dataset, params=params)
    return RunSummary(f"total of {dataset}: {store['sums'][:].sum():g}", (ws.cache.root / "made.txt",),
                      {"total": float(store["sums"][:].sum())})


def _main(tmp_path, *extra):
    ws = toy_workspace(tmp_path, shapes={"a": 2, "b": 3})
    pipeline = dataclasses.replace(PIPELINE, summarise=_summarise)
    argv = ["run", "--manifest", str(ws.manifest_paths[-1]), "--cache", str(ws.cache.root), "--scheduler", "sync",
            *extra]
    return engine_main(argv, pipeline=pipeline, shipped_manifest=MANIFEST, prog="toy")


def _expected_total() -> float:
    # gen: arange(3n) for n = 2 and 3; double doubles; total sums every member's values
    return float(2 * (sum(range(6)) + sum(range(9))))


def test_the_default_screen_is_one_line_of_counts_then_the_result(tmp_path, capsys):
    assert _main(tmp_path) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("5 units: 5 computed in ") and lines[0].endswith("(--units lists them)")
    assert lines[1] == f"total of t: {_expected_total():g}"
    assert lines[2].strip().endswith("made.txt") and len(lines) == 3
    assert _main(tmp_path) == 0
    assert capsys.readouterr().out.splitlines()[0].startswith("5 units: 5 reused in ")


def test_units_lists_every_computed_unit_and_each_stage(tmp_path, capsys):
    assert _main(tmp_path, "--units") == 0
    out = capsys.readouterr().out
    assert sum(line.startswith("computed ") for line in out.splitlines()) == 5
    assert "gen: 2 computed" in out and "total: 1 computed" in out


def test_quiet_prints_nothing_and_json_is_one_object(tmp_path, capsys):
    assert _main(tmp_path, "--quiet") == 0
    assert capsys.readouterr().out == ""
    assert _main(tmp_path, "--json") == 0
    data = json.loads(capsys.readouterr().out)
    assert data["counts"] == {"reused": 5} and data["failed"] == []
    assert data["result"] == {"total": _expected_total()} and data["files"][0].endswith("made.txt")
    assert data["by_stage"]["gen"] == {"reused": 2}


def test_a_failed_run_shows_no_result(tmp_path, capsys):
    ws = toy_workspace(tmp_path, shapes={"a": 2, "b": 3}, fail=["b"])
    pipeline = dataclasses.replace(PIPELINE, summarise=_summarise)
    argv = ["run", "--manifest", str(ws.manifest_paths[-1]), "--cache", str(ws.cache.root), "--scheduler", "sync",
            "--keep-going"]
    assert engine_main(argv, pipeline=pipeline, shipped_manifest=MANIFEST, prog="toy") == 1
    captured = capsys.readouterr()
    assert "total of" not in captured.out and "failed gen:t/b" in captured.err
