"""Plan reasons and reuse on the toy pipeline: nothing changed -> nothing computed; a parameter or code-version
change recomputes exactly that stage's units and their dependents."""
import pytest

from pipeline.errors import SetupError
from tests.pipeline.helpers import plan_actions, toy_log, toy_workspace


@pytest.fixture
def ws(tmp_path, monkeypatch):
    monkeypatch.setenv("TOY_LOG", str(tmp_path / "log"))
    return toy_workspace(tmp_path)


def test_first_plan_runs_everything_as_missing(ws):
    plan = ws.plan()
    assert [str(i.unit) for i in plan] == ["gen:t/a", "gen:t/b", "gen:t/c", "double:t/a", "double:t/b",
                                           "double:t/c", "total:t"]
    assert {(i.action, i.reasons[0].kind) for i in plan} == {("run", "missing")}


def test_second_run_computes_nothing(ws, tmp_path):
    assert ws.run(scheduler="sync").ok
    assert len(toy_log(tmp_path / "log")) == 7
    plan = ws.plan()
    assert set(plan_actions(plan).values()) == {"reuse"}
    report = ws.run(scheduler="sync")
    assert {r.status for r in report.results} == {"reused"}
    assert len(toy_log(tmp_path / "log")) == 7


def test_param_change_recomputes_stage_and_dependents_only(tmp_path, monkeypatch):
    monkeypatch.setenv("TOY_LOG", str(tmp_path / "log"))
    ws = toy_workspace(tmp_path)
    ws.run(scheduler="sync")
    plan = ws.plan(params={"double": {}, "gen": {"scale": 2.0}})
    actions = plan_actions(plan)
    assert all(a == "run" for a in actions.values())
    reasons = {str(i.unit): i.reasons[0] for i in plan}
    assert reasons["gen:t/a"].kind == "params" and "gen.scale 1.0→2.0" in reasons["gen:t/a"].detail
    assert reasons["double:t/a"].kind == "upstream" and "gen:t/a" in reasons["double:t/a"].detail
    assert "gen.scale" in reasons["double:t/a"].detail  # the root cause, not just "upstream changed"
    before = len(toy_log(tmp_path / "log"))
    ws.run(scheduler="sync", params={"gen": {"scale": 2.0}})
    assert len(toy_log(tmp_path / "log")) - before == 7


def test_param_change_of_a_downstream_stage_leaves_upstream_alone(tmp_path):
    ws = toy_workspace(tmp_path, shapes={"a": 5, "b": 6})
    ws.run(scheduler="sync")
    ws2 = toy_workspace(tmp_path, shapes={"a": 5, "b": 6, "c": 7})
    actions = plan_actions(ws2.plan())
    assert actions == {"gen:t/a": "reuse", "gen:t/b": "reuse", "gen:t/c": "run", "double:t/a": "reuse",
                       "double:t/b": "reuse", "double:t/c": "run", "total:t": "run"}


def test_version_bump_recomputes_stage_and_dependents(tmp_path):
    toy_workspace(tmp_path).run(scheduler="sync")
    plan = toy_workspace(tmp_path, gen_version=2).plan()
    assert set(plan_actions(plan).values()) == {"run"}
    gen_a = next(i for i in plan if str(i.unit) == "gen:t/a")
    assert gen_a.reasons[0].kind == "version" and "1→2" in gen_a.reasons[0].detail


def test_reverting_a_param_reuses_the_earlier_store(tmp_path, monkeypatch):
    monkeypatch.setenv("TOY_LOG", str(tmp_path / "log"))
    ws = toy_workspace(tmp_path)
    ws.run(scheduler="sync")
    ws.run(scheduler="sync", params={"gen": {"scale": 3.0}})
    n = len(toy_log(tmp_path / "log"))
    assert set(plan_actions(ws.plan()).values()) == {"reuse"}
    ws.run(scheduler="sync")
    assert len(toy_log(tmp_path / "log")) == n


def test_force_recomputes_only_that_stage(tmp_path, monkeypatch):
    monkeypatch.setenv("TOY_LOG", str(tmp_path / "log"))
    ws = toy_workspace(tmp_path)
    ws.run(scheduler="sync")
    plan = ws.plan(force=["double"])
    assert {str(i.unit) for i in plan if i.action == "run"} == {"double:t/a", "double:t/b", "double:t/c"}
    assert all(i.reasons[0].kind == "forced" for i in plan if i.action == "run")
    before = len(toy_log(tmp_path / "log"))
    assert ws.run(scheduler="sync", force=["double"]).ok
    assert toy_log(tmp_path / "log")[before:] == ["double a", "double b", "double c"]


def test_only_selects_targets_and_what_they_need(ws):
    plan = ws.plan(only=["double"])
    assert {i.unit.stage for i in plan} == {"gen", "double"}


def test_keep_going_finishes_others_and_skips_dependents(tmp_path):
    ws = toy_workspace(tmp_path, fail=["b"])
    report = ws.run(scheduler="sync", keep_going=True)
    status = {str(r.unit): r.status for r in report.results}
    assert status == {"gen:t/a": "computed", "gen:t/b": "failed", "gen:t/c": "computed", "double:t/a": "computed",
                      "double:t/b": "skipped", "double:t/c": "computed", "total:t": "skipped"}
    failed = report.failures[0]
    assert failed.error == "b.txt:3: toy failure" and failed.traceback is None
    assert not ws.cache.is_complete("gen", failed.key)


def test_without_keep_going_the_first_failure_stops_the_run(tmp_path):
    ws = toy_workspace(tmp_path, fail=["a"])
    report = ws.run(scheduler="sync")
    status = {str(r.unit): r.status for r in report.results}
    assert status["gen:t/a"] == "failed"
    assert status["total:t"] == "not run" and not report.ok


def test_unknown_stage_and_param_are_setup_errors_with_suggestions(ws):
    with pytest.raises(SetupError, match=r"unknown stage 'dubble' \(did you mean 'double'\?\)"):
        ws.plan(force=["dubble"])
    with pytest.raises(SetupError, match=r"-p gen.scal: unknown parameter of stage 'gen' \(did you mean 'scale'\?\)"):
        ws.plan(params={"gen": {"scal": 1}})
    with pytest.raises(SetupError, match=r"-p gen.scale=-1: gen.scale must be > 0; got -1$"):
        ws.plan(params={"gen": {"scale": -1}})


@pytest.mark.parametrize("scheduler", ["sync", "threads", "processes"])
def test_local_schedulers_give_the_same_keys_and_bytes(tmp_path, scheduler):
    from tests.pipeline.helpers import complete_store_dirs, file_bytes

    ref = toy_workspace(tmp_path / "ref")
    ref.run(scheduler="sync")
    ws = toy_workspace(tmp_path / scheduler)
    report = ws.run(scheduler=scheduler, workers=2)
    assert report.ok
    for stage in ("gen", "double", "total"):
        a = {p.name: file_bytes(p) for p in complete_store_dirs(ref.cache.root, stage)}
        b = {p.name: file_bytes(p) for p in complete_store_dirs(ws.cache.root, stage)}
        assert a == b and a


def test_input_files_keyed_by_label_change_the_key_and_name_the_file(tmp_path):
    from pipeline.datasets import DatasetView
    from pipeline.graph import Selection, build_plan
    from pipeline.stage import Output, Pipeline, Stage

    (tmp_path / "a").mkdir(), (tmp_path / "b").mkdir()
    for folder in ("a", "b"):
        (tmp_path / folder / "x.txt").write_text("one")
    files = {"first/x.txt": tmp_path / "a" / "x.txt", "second/x.txt": tmp_path / "b" / "x.txt"}
    stage = Stage("read", 1, lambda ctx, p: None, (Output("v", ("N",), "int32"),), input_files=lambda v, s, p: files)
    pipeline = Pipeline((stage,), resolve_dataset=None, dataset_kinds={})
    view = DatasetView("d", ("s",))
    cache = toy_workspace(tmp_path).cache
    first = build_plan(pipeline, [view], cache, Selection())[0]
    assert sorted(first.provenance["inputs"]) == ["first/x.txt", "second/x.txt"]
    cache.write_unit_record("d", "read", "s", {"key": first.key, "provenance": first.provenance})
    (tmp_path / "b" / "x.txt").write_text("two")
    second = build_plan(pipeline, [view], cache, Selection())[0]
    assert second.key != first.key
    assert second.reasons[0].kind == "input" and second.reasons[0].detail == "input changed: second/x.txt"


def test_a_units_workdir_survives_a_failure_and_is_removed_once_published(tmp_path):
    import numpy as np

    from pipeline.errors import InputError
    from pipeline.stage import Output, Pipeline, Stage
    from tests.pipeline import toy

    def resumable(ctx, params):
        marker = ctx.workdir() / "progress"
        if not marker.exists():
            marker.write_text("half done")
            raise InputError("interrupted")
        return toy.Result({"v": np.array([len(marker.read_text())], np.int32)})

    pipeline = Pipeline((Stage("slow", 1, resumable, (Output("v", ("N",), "int32"),)),), toy.resolve,
                        {"toy": toy.ToyKind})
    ws = toy_workspace(tmp_path, shapes={"a": 1})
    ws.pipeline = pipeline
    first = ws.run(scheduler="sync", keep_going=True)
    assert first.failures and (ws.cache.root / "work" / "slow").is_dir()
    second = ws.run(scheduler="sync")
    assert second.ok and ws.open("slow", "t", "a")["v"].tolist() == [9]
    assert list((ws.cache.root / "work" / "slow").iterdir()) == []
