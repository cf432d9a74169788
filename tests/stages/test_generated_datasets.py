"""Generated datasets end to end: PCPNet's list structure, deterministic stores, export and add-meshes."""
import json

import numpy as np
import pytest

from pipeline.api import Workspace
from stages.app import PIPELINE, SHIPPED_MANIFEST, main
from tests.pipeline.helpers import complete_store_dirs, file_bytes


def _tiny(tmp_path, seed=0, name="tiny"):
    path = tmp_path / f"{name}-{seed}.yaml"
    path.write_text(f"datasets:\n  {name}:\n    kind: generated\n    points: 600\n    pidx: 50\n    seed: {seed}\n"
                    "    train: [torus]\n    test: [d20]\n    analytic: [sphere_analytic]\n"
                    "    train_noise: [0.0, 0.05]\n")
    return path


def test_synth_has_pcpnet_list_structure():
    ws = Workspace(PIPELINE, [SHIPPED_MANIFEST])
    view = ws.view("synth")
    sizes = {g: len(m) for g, m in view.groups.items()}
    assert sizes == {"train": 36, "test/None": 19, "test/0.12%": 19, "test/0.6%": 19, "test/1.2%": 19,
                     "test/Striped": 16, "test/Gradient": 16}
    assert "sphere_analytic100k_noise_white_1.00e-02" in view.groups["test/0.12%"]
    assert "ball100k_ddist_minmax_layers" in view.groups["test/Striped"]
    assert not any("analytic" in s for s in view.groups["test/Gradient"])
    assert all(view.meta[s]["points"] == 100_000 for s in view.members)
    mini = ws.view("synth-mini")
    assert set(mini.groups) == set(view.groups) and len(mini.members) < len(view.members)


def test_same_seed_gives_byte_identical_stores_and_another_seed_differs(tmp_path):
    caches = {}
    for label, seed in (("a", 0), ("b", 0), ("c", 1)):
        ws = Workspace(PIPELINE, [SHIPPED_MANIFEST, _tiny(tmp_path, seed)], tmp_path / label)
        assert ws.run(datasets=["tiny"], only=["source"], scheduler="sync").ok
        caches[label] = {p.name: file_bytes(p) for p in complete_store_dirs(ws.cache.root, "source")}
    assert caches["a"] == caches["b"] and len(caches["a"]) == 2 * 1 + 4 * 2 + 2 * 1
    assert not set(caches["a"]) & set(caches["c"])  # other keys ...
    a = sorted(caches["a"].values(), key=lambda files: sorted(files))
    c = sorted(caches["c"].values(), key=lambda files: sorted(files))
    assert all(x != y for x, y in zip(a, c))  # ... and other bytes


def test_generated_store_matches_its_name(tmp_path):
    ws = Workspace(PIPELINE, [SHIPPED_MANIFEST, _tiny(tmp_path)], tmp_path / "c")
    ws.run(datasets=["tiny"], only=["source"], scheduler="sync")
    clean = ws.open("source", "tiny", "sphere_analytic600")
    assert np.allclose(np.linalg.norm(clean["points"], axis=1), 1, atol=1e-6)
    assert np.allclose(clean["normals"], clean["points"], atol=1e-6)  # exactly radial on the analytic sphere
    noisy = ws.open("source", "tiny", "torus600_noise_white_5.00e-02")
    assert noisy.attrs["noise"] == 0.05 and noisy.attrs["clean_twin"] == "torus600"
    assert noisy["pidx"].shape == (50,) and len(set(noisy["pidx"].tolist())) == 50


def test_export_then_ingest_as_pcpnet_dir_round_trips(tmp_path, capsys):
    manifest = _tiny(tmp_path)
    cache = tmp_path / "c"
    out = tmp_path / "out"
    assert main(["export", "--manifest", str(manifest), "--cache", str(cache), "--dataset", "tiny", "--out",
                 str(out)]) == 0
    assert (out / "trainingset.txt").read_text().split() == ["torus600", "torus600_noise_white_5.00e-02"]
    assert len((out / "testset_vardensity_striped.txt").read_text().split()) == 1
    back = tmp_path / "back.yaml"
    back.write_text(f"datasets:\n  back:\n    kind: pcpnet_dir\n    root: {out}\n    train: [trainingset.txt]\n")
    ws = Workspace(PIPELINE, [SHIPPED_MANIFEST, manifest, back], cache)
    assert ws.run(datasets=["back"], only=["source"], scheduler="sync").ok
    for shape in ws.view("back").members:
        ours, theirs = ws.open("source", "back", shape), ws.open("source", "tiny", shape)
        assert np.abs(ours["points"] - theirs["points"]).max() <= 5e-7 + 1e-6 * np.abs(theirs["points"]).max()
        assert np.array_equal(ours["pidx"], theirs["pidx"])
        assert np.abs(ours["normals"] - theirs["normals"]).max() < 2e-6


def test_add_meshes_builds_a_benchmark_from_mesh_files(tmp_path, shared_data, capsys):
    import shutil

    meshes = tmp_path / "meshes"
    meshes.mkdir()
    shutil.copy(shared_data / "meshes" / "libigl-tutorial-data" / "fandisk.off", meshes)
    shutil.copy(shared_data / "meshes" / "common-3d-test-models" / "stanford-bunny.obj", meshes)
    target = tmp_path / "mine.yaml"
    code = main(["add-meshes", str(meshes), "--name", "mine", "--points", "2000", "--to", str(target),
                 "--cache", str(tmp_path / "c"), "--train", "stanford-bunny"])
    assert code == 0, capsys.readouterr()
    assert main(["plan", "--json", "--manifest", str(target), "--dataset", "mine", "--cache", str(tmp_path / "c"),
                 "--only", "source"]) == 0
    plan = json.loads(capsys.readouterr().out.split("\n", 1)[1])
    shapes = sorted(p["member"] for p in plan)
    assert {p["action"] for p in plan} == {"reuse"} and len(shapes) == 4 + 6
    assert "fandisk2k_ddist_minmax" in shapes and "stanford-bunny2k_noise_white_1.00e-01" in shapes


def test_unreadable_mesh_fails_its_units_with_the_file_name(tmp_path, capsys):
    meshes = tmp_path / "meshes"
    meshes.mkdir()
    (meshes / "broken.obj").write_text("v 0 0 0\nv 1 0 0\nf 1 2 9\n")
    target = tmp_path / "mine.yaml"
    target.write_text(f"datasets:\n  mine:\n    kind: mesh_dir\n    root: {meshes}\n    points: 500\n")
    code = main(["run", "--manifest", str(target), "--dataset", "mine", "--cache", str(tmp_path / "c"),
                 "--keep-going", "--scheduler", "sync", "--only", "source"])
    err = capsys.readouterr().err
    assert code == 1 and "broken.obj" in err
    assert not complete_store_dirs(tmp_path / "c", "source")


@pytest.mark.parametrize("text,message", [
    ("    train: [nonesuch]\n", r"no library shape 'nonesuch'"),
    ("    analytic: [cube_analytic]\n", r"no analytic shape 'cube_analytic'"),
])
def test_unknown_generated_shapes_are_setup_errors(tmp_path, capsys, text, message):
    path = tmp_path / "m.yaml"
    path.write_text("datasets:\n  g:\n    kind: generated\n" + text)
    assert main(["plan", "--manifest", str(path), "--dataset", "g", "--cache", str(tmp_path / "c")]) == 2
    import re

    assert re.search(r"m\.yaml:2: dataset 'g': " + message, capsys.readouterr().err)
