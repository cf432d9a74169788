"""The command line's options as properties of the real parser: every subcommand is walked, and a standard option
(``-p``, ``--dataset``, ``--scheduler``/``--workers``, ``--cache``/``--manifest``) means and reads the same wherever
it appears; a command takes no option it ignores; a dataset that ``add-meshes`` records is found by the next command
without flags."""
import argparse
import re

import pytest

from pipeline.cli import STANDARD_HELP, Command, build_parser
from stages.app import COMMANDS, main

PARSER = build_parser("normals", COMMANDS)
SUBPARSERS = next(a for a in PARSER._actions if isinstance(a, argparse._SubParsersAction)).choices

# Every command that may compute units: it runs a plan (run), evaluates or trains what it reports (report,
# experiments --run, export-model, reconstruct, the confidence and train reports of inspect) or makes the source
# stores it writes or records (export, add-meshes, import-normals).
COMPUTING = {"run", "report", "experiments", "export-model", "reconstruct", "inspect", "export", "add-meshes",
             "import-normals"}


def _options(name: str) -> dict[str, argparse.Action]:
    return {flag: action for action in SUBPARSERS[name]._actions for flag in action.option_strings}


def _declared(name: str) -> Command:
    return SUBPARSERS[name].get_default("declared")


def test_every_command_is_declared_once_and_walked():
    assert len(SUBPARSERS) == len({*SUBPARSERS}) >= 14
    assert {name: _declared(name).name for name in SUBPARSERS} == {name: name for name in SUBPARSERS}


@pytest.mark.parametrize("flag", ["-p", "--dataset", "--scheduler", "--workers", "--cache", "--manifest",
                                  "--no-remote"])
def test_a_standard_option_has_one_action_default_and_help_everywhere(flag):
    found = [(name, _options(name)[flag]) for name in SUBPARSERS if flag in _options(name)]
    assert found, flag
    shapes = {(type(a).__name__, a.dest, repr(a.default), a.help, a.metavar) for _, a in found}
    assert len(shapes) == 1, {name: (type(a).__name__, a.help) for name, a in found}
    assert found[0][1].help == STANDARD_HELP[flag]


def test_every_command_with_p_documents_it():
    with_p = [name for name in SUBPARSERS if "-p" in _options(name)]
    assert {"plan", "run", "status", "gc", "inspect", "report", "experiments", "export-model",
            "reconstruct"} <= set(with_p)
    for name in with_p:
        action = _options(name)["-p"]
        assert action.metavar == "STAGE.PARAM=VALUE" and "YAML" in action.help, name
        assert "STAGE.PARAM=VALUE" in SUBPARSERS[name].format_help(), name


def test_dataset_is_repeatable_everywhere_and_one_dataset_commands_say_so():
    for name in SUBPARSERS:
        if "--dataset" in _options(name):
            assert isinstance(_options(name)["--dataset"], argparse._AppendAction), name
            assert _declared(name).datasets in ("one", "many"), name
        else:
            assert _declared(name).datasets is None, name


def test_every_command_that_can_compute_takes_scheduler_and_workers_and_no_other_does():
    computing = {name for name in SUBPARSERS if {"--scheduler", "--workers"} <= set(_options(name))}
    assert computing == COMPUTING
    assert not any({"--scheduler", "--workers"} & set(_options(name)) for name in set(SUBPARSERS) - COMPUTING)


def test_plan_and_every_command_that_can_compute_take_no_remote_and_no_other_does():
    assert {name for name in SUBPARSERS if "--no-remote" in _options(name)} == COMPUTING | {"plan"}


def test_estimate_takes_no_cache_manifest_or_dataset():
    assert not {"--cache", "--manifest", "--dataset", "-p", "--scheduler"} & set(_options("estimate"))
    assert "--manifest" not in _options("verify")  # verify reads every store, whatever the manifests say
    assert "--cache" in _options("verify")


def test_a_one_dataset_command_refuses_several_in_one_line(tmp_path, capsys):
    code = main(["export", "--dataset", "synth", "--dataset", "synth-mini", "--out", str(tmp_path / "o"),
                 "--cache", str(tmp_path / "c")])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1
    assert err == "normals: error: export works on one dataset; got 2 (synth, synth-mini): give one --dataset\n"
    assert main(["report", "--dataset", "all", "--cache", str(tmp_path / "c")]) == 2
    assert re.match(r"normals: error: report works on one dataset; got \d+ \(", capsys.readouterr().err)
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("argv,message", [
    (["inspect", "source", "--out", "x"], "inspect source: --out applies to a stage's own report (confidence, "
                                          "train, denoise_tables), not to a store listing"),
    (["inspect", "train", "--store", "--workers", "2"], "inspect train: --workers applies to a stage's own report"),
    (["inspect", "confidence", "--json"], "inspect confidence: --json applies to the store listing only"),
])
def test_inspect_refuses_options_its_chosen_output_ignores(tmp_path, capsys, argv, message):
    assert main([*argv, "--cache", str(tmp_path / "c")]) == 2
    assert capsys.readouterr().err.startswith(f"normals: error: {message}")


def test_add_meshes_then_export_needs_no_manifest_flag(tmp_path, monkeypatch, capsys):
    import trimesh

    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("NORMALS_DATASETS")  # the default: ./normals_datasets.yaml
    (tmp_path / "meshes").mkdir()
    trimesh.creation.icosphere(subdivisions=2).export(tmp_path / "meshes" / "ball.obj")
    compute = ["--cache", "c", "--scheduler", "sync"]
    assert main(["add-meshes", "meshes", "--name", "mine", "--points", "600", *compute]) == 0
    out = capsys.readouterr().out
    assert "added to normals_datasets.yaml; use: normals run --dataset mine" in out
    assert (tmp_path / "normals_datasets.yaml").is_file()

    assert main(["export", "--dataset", "mine", "--out", "clouds", *compute]) == 0
    assert "wrote 6 shapes of 'mine'" in capsys.readouterr().out
    assert (tmp_path / "clouds" / "ball600.xyz").is_file() and (tmp_path / "clouds" / "testset_no_noise.txt").is_file()

    assert main(["plan", "--dataset", "mine", "--only", "source", "--cache", "c"]) == 0
    header = capsys.readouterr().out.splitlines()[0]
    assert header.startswith("manifests: ") and header.endswith("data_manifest.yaml, normals_datasets.yaml")


def test_the_datasets_file_can_be_named_by_the_environment(tmp_path, monkeypatch, capsys):
    import json

    import trimesh

    trimesh.creation.box().export(tmp_path / "cube.off")
    (tmp_path / "elsewhere.yaml").write_text(f"datasets:\n  far:\n    kind: mesh_dir\n    root: {tmp_path}\n")
    monkeypatch.setenv("NORMALS_DATASETS", str(tmp_path / "elsewhere.yaml"))
    assert main(["status", "--dataset", "far", "--json", "--cache", str(tmp_path / "c")]) == 0
    assert json.loads(capsys.readouterr().out)["source"]["missing"] == 6


def test_the_notebook_workspace_merges_the_datasets_file_as_commands_do(tmp_path, monkeypatch):
    from stages.app import workspace

    (tmp_path / "elsewhere.yaml").write_text(f"datasets:\n  far:\n    kind: mesh_dir\n    root: {tmp_path}\n")
    assert "far" not in workspace(cache=tmp_path / "c").manifest.datasets
    monkeypatch.setenv("NORMALS_DATASETS", str(tmp_path / "elsewhere.yaml"))
    assert "far" in workspace(cache=tmp_path / "c").manifest.datasets
