"""Test-only datasets: FamousShape and SceneNN in the shipped manifest (their roots come from the environment, and a
missing one is one line naming the variable), pcpnet_dir columns of any name in the order given, and
``add-meshes --test-only``: a FamousShape-style block from mesh files, predicted by another dataset's network."""
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml

from pipeline.api import Workspace
from stages.app import PIPELINE, SHIPPED_MANIFEST, main
from stages.datasets import COLUMNS, table_columns

ROOT_VARIABLES = ("PCPNET_ROOT", "FAMOUS_ROOT", "SCENENN_ROOT")


def _shipped_line(name: str) -> int:
    """1-based line of dataset ``name``'s key in the shipped manifest, read from its text."""
    lines = SHIPPED_MANIFEST.read_text().splitlines()
    return next(i for i, line in enumerate(lines, start=1) if line == f"  {name}:")


def _fake_cloud(root: Path, name: str, n: int = 20, seed: int = 0) -> None:
    rng = np.random.default_rng(seed)
    normals = rng.normal(size=(n, 3))
    np.savetxt(root / f"{name}.xyz", rng.normal(size=(n, 3)), fmt="%.6f")
    np.savetxt(root / f"{name}.normals", normals / np.linalg.norm(normals, axis=1, keepdims=True), fmt="%.6f")
    np.savetxt(root / f"{name}.pidx", rng.permutation(n)[: n // 2], fmt="%d")


@pytest.mark.parametrize("value", [None, ""])
@pytest.mark.parametrize("dataset,variable", [("famous", "FAMOUS_ROOT"), ("scenenn", "SCENENN_ROOT")])
def test_a_test_only_dataset_without_its_root_is_one_line_naming_the_variable(tmp_path, monkeypatch, capsys,
                                                                              dataset, variable, value):
    if value is None:
        monkeypatch.delenv(variable, raising=False)
    else:
        monkeypatch.setenv(variable, value)  # set but empty reads as unset
    assert main(["plan", "--dataset", dataset, "--cache", str(tmp_path / "c")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    assert err.startswith(f"normals: error: data_manifest.yaml:{_shipped_line(dataset)}: dataset {dataset!r}: "
                          f"${variable} is not set; set {variable} to the ")


def test_the_default_dataset_plans_with_no_root_variable_set(tmp_path, monkeypatch, capsys):
    for variable in ROOT_VARIABLES:
        monkeypatch.delenv(variable, raising=False)
    assert main(["plan", "--only", "source", "--cache", str(tmp_path / "c")]) == 0
    assert "source:synth-mini/" in capsys.readouterr().out


def test_shipped_entries_name_their_paper_block_and_the_test_only_ones_their_model():
    manifest = Workspace(PIPELINE, [SHIPPED_MANIFEST]).manifest
    blocks = {"pcpnet": "PCPNet", "synth": "PCPNet", "synth-mini": "PCPNet", "famous": "FamousShape",
              "scenenn": "SceneNN"}
    assert {name: manifest.entry(name).model.paper_block for name in blocks} == blocks
    for name in ("famous", "scenenn"):
        entry = manifest.entry(name)
        assert entry.model.train == [] and dict(entry.params) == {"predict": {"model": "pcpnet"}}
    famous = manifest.entry("famous").model.test
    assert tuple(famous) == COLUMNS  # the PCPNet columns, in table order, under SHS-Net's list names
    assert list(famous.values()) == ["testset_noise_clean.txt", "testset_noise_low.txt", "testset_noise_med.txt",
                                     "testset_noise_high.txt", "testset_density_stripe.txt",
                                     "testset_density_gradient.txt"]
    assert manifest.entry("scenenn").model.test == {"Clean": "testset_SceneNN_clean.txt",
                                                   "Noise": "testset_SceneNN_noise.txt"}


def test_an_unknown_paper_block_is_refused_in_one_line(tmp_path, capsys):
    path = tmp_path / "m.yaml"
    path.write_text("datasets:\n  d:\n    kind: generated\n    paper_block: Famous\n")
    assert main(["plan", "--manifest", str(path), "--dataset", "d", "--cache", str(tmp_path / "c")]) == 2
    assert re.fullmatch(r"normals: error: m\.yaml:4: dataset 'd': paper_block must be one of 'PCPNet', "
                        r"'FamousShape', 'SceneNN'; got 'Famous'\n", capsys.readouterr().err)


@pytest.mark.parametrize("order", [("Clean", "Noise"), ("Noise", "Clean")])
def test_a_scenenn_style_folder_has_its_own_columns_in_order_and_no_training_shapes(tmp_path, order):
    root = tmp_path / "scans"
    root.mkdir()
    lists = {"Clean": ["s1", "s2"], "Noise": ["s1_noise_3e-03", "s2_noise_3e-03"]}
    for seed, name in enumerate(lists["Clean"] + lists["Noise"]):
        _fake_cloud(root, name, seed=seed)
    for column, names in lists.items():
        (root / f"{column}.txt").write_text("".join(f"{n}\n" for n in names))
    test = "".join(f"      {column}: {column}.txt\n" for column in order)
    path = tmp_path / "m.yaml"
    path.write_text(f"datasets:\n  scans:\n    kind: pcpnet_dir\n    root: {root}\n    paper_block: SceneNN\n"
                    f"    train: []\n    test:\n{test}    params:\n      predict: {{model: synth-mini}}\n")
    ws = Workspace(PIPELINE, [SHIPPED_MANIFEST, path], tmp_path / "c")
    view = ws.view("scans")
    assert table_columns(view) == order
    assert view.groups["train"] == () and not [s for s in view.members if view.in_group(s, "train")]
    assert {c: list(view.groups[f"test/{c}"]) for c in order} == lists
    assert view.entry.model.paper_block == "SceneNN" and view.entry.params["predict"] == {"model": "synth-mini"}
    assert ws.run(datasets=["scans"], only=["source"], scheduler="sync").ok
    assert ws.open("source", "scans", "s2_noise_3e-03")["points"].shape == (20, 3)


def test_the_shipped_scenenn_entry_reads_the_real_list_files(tmp_path, monkeypatch, shared_data):
    lists = shared_data / "scenenn" / "list"
    names = ("testset_SceneNN_clean.txt", "testset_SceneNN_noise.txt")
    if not all((lists / name).is_file() for name in names):
        pytest.skip(f"{lists} lacks the SceneNN list files {', '.join(names)}")
    # the real lists (CRLF, as released) beside fake clouds of the names they list: no SceneNN scans are at hand
    listed = {}
    for column, name in zip(("Clean", "Noise"), names):
        shutil.copy(lists / name, tmp_path)
        listed[column] = (lists / name).read_text().split()
        for shape in listed[column]:
            _fake_cloud(tmp_path, shape)
    monkeypatch.setenv("SCENENN_ROOT", str(tmp_path))
    view = Workspace(PIPELINE, [SHIPPED_MANIFEST], tmp_path / "c").view("scenenn")
    assert table_columns(view) == ("Clean", "Noise") and view.groups["train"] == ()
    assert {c: list(view.groups[f"test/{c}"]) for c in listed} == listed and len(listed["Noise"]) == 4
    assert view.meta[listed["Noise"][0]]["listed_in"] == ["testset_SceneNN_noise.txt", 1]


@pytest.fixture
def two_meshes(tmp_path) -> list[Path]:
    """Two tiny meshes in two folders (files are picked in place, wherever they lie)."""
    import trimesh

    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    trimesh.creation.icosphere(subdivisions=2).export(tmp_path / "a" / "ball.obj")
    trimesh.creation.box().export(tmp_path / "b" / "cube.off")
    return [tmp_path / "a" / "ball.obj", tmp_path / "b" / "cube.off"]


@pytest.mark.parametrize("model_flag,model", [([], "synth"), (["--model", "synth-mini"], "synth-mini")])
def test_add_meshes_test_only_puts_every_mesh_in_the_six_columns(tmp_path, capsys, two_meshes, model_flag, model):
    to, cache = tmp_path / "mine.yaml", str(tmp_path / "c")
    code = main(["add-meshes", *map(str, two_meshes), "--name", "block", "--test-only", *model_flag, "--points",
                 "600", "--to", str(to), "--cache", cache, "--scheduler", "sync"])
    out = capsys.readouterr().out
    assert code == 0, out
    assert f"(12 clouds, test only: predicted by the network of {model!r})" in out
    entry = yaml.safe_load(to.read_text())["datasets"]["block"]
    assert entry["meshes"] == [str(p) for p in two_meshes] and "root" not in entry
    assert entry["train"] == [] and entry["params"] == {"predict": {"model": model}}

    ws = Workspace(PIPELINE, [SHIPPED_MANIFEST, to], cache)
    view = ws.view("block")
    assert table_columns(view) == COLUMNS
    assert view.groups["train"] == () and not [s for s in view.members if view.in_group(s, "train")]
    for column in COLUMNS:  # density variants included: every mesh is in every column
        assert sorted(m.split("600")[0] for m in view.groups[f"test/{column}"]) == ["ball", "cube"], column
    assert view.entry.params["predict"] == {"model": model}
    assert ws.open("source", "block", "cube600_ddist_minmax_layers")["points"].shape == (600, 3)  # computed above
    assert main(["plan", "--manifest", str(to), "--dataset", "block", "--only", "baseline", "--cache", cache]) == 0


def test_add_meshes_of_one_folder_records_it_as_before(tmp_path, capsys, two_meshes):
    to = tmp_path / "mine.yaml"
    assert main(["add-meshes", str(two_meshes[0].parent), "--name", "one", "--points", "600", "--to", str(to),
                 "--cache", str(tmp_path / "c"), "--scheduler", "sync"]) == 0
    assert "dataset 'one' (6 clouds) added to " in capsys.readouterr().out
    entry = yaml.safe_load(to.read_text())["datasets"]["one"]
    assert entry == {"kind": "mesh_dir", "root": str(two_meshes[0].parent), "points": 600, "train": []}


@pytest.mark.parametrize("argv,message", [
    (["--test-only", "--train", "ball"], r"add-meshes: --train and --test-only exclude each other"),
    (["--model", "synth"], r"add-meshes: --model applies with --test-only"),
    (["--test-only", "--model", "synht"], r"unknown dataset 'synht' \(did you mean 'synth'\?\)"),
    (["--test-only", "--model", "block"], r"add-meshes: a test-only dataset cannot be predicted by its own network"),
])
def test_add_meshes_refuses_contradictory_options_before_writing(tmp_path, capsys, two_meshes, argv, message):
    to = tmp_path / "mine.yaml"
    code = main(["add-meshes", *map(str, two_meshes), "--name", "block", *argv, "--to", str(to), "--cache",
                 str(tmp_path / "c")])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and re.search(message, err), err
    assert not to.exists()


@pytest.mark.parametrize("extra,message", [
    ("notes.txt", r"notes\.txt is neither a folder nor a mesh file"),
    ("b/ball.ply", r"a/ball\.obj and .*b/ball\.ply would both be shape 'ball'"),
])
def test_add_meshes_of_a_bad_selection_leaves_the_datasets_file_as_it_was(tmp_path, capsys, two_meshes, extra,
                                                                           message):
    import trimesh

    (tmp_path / "notes.txt").write_text("not a mesh\n")
    trimesh.creation.icosphere(subdivisions=1).export(tmp_path / "b" / "ball.ply")
    to = tmp_path / "mine.yaml"
    to.write_text("datasets:\n  other:\n    kind: generated\n")
    before = to.read_text()
    code = main(["add-meshes", *map(str, two_meshes), str(tmp_path / extra), "--name", "block", "--test-only",
                 "--to", str(to), "--cache", str(tmp_path / "c")])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and re.search(message, err), err
    assert to.read_text() == before


def test_import_normals_records_a_mesh_list_with_absolute_paths(tmp_path, capsys, two_meshes):
    manifest = tmp_path / "m.yaml"
    manifest.write_text("datasets:\n  rel:\n    kind: mesh_dir\n    meshes: [a/ball.obj]\n    points: 600\n")
    cache = str(tmp_path / "c")
    ws = Workspace(PIPELINE, [SHIPPED_MANIFEST, manifest], cache)
    assert ws.run(datasets=["rel"], only=["source"], scheduler="sync").ok
    gt = tmp_path / "gt"
    gt.mkdir()
    for shape in ws.view("rel").members:
        np.savetxt(gt / f"{shape}.normals", ws.open("source", "rel", shape)["normals"], fmt="%.6f")
    (tmp_path / "elsewhere").mkdir()
    to = tmp_path / "elsewhere" / "rec.yaml"  # another folder: the relative path would name a missing file there
    assert main(["import-normals", str(gt), "--method", "GT", "--manifest", str(manifest), "--dataset", "rel",
                 "--cache", cache, "--to", str(to), "--scheduler", "sync"]) == 0, capsys.readouterr()
    assert yaml.safe_load(to.read_text())["datasets"]["rel"]["meshes"] == [str(two_meshes[0])]
    assert Workspace(PIPELINE, [SHIPPED_MANIFEST, to], cache).view("rel").meta["ball600"]["source"] == \
        f"file:{two_meshes[0]}"
