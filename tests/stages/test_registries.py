"""A new cloud format and a new dataset kind are each one module plus one registration: a toy ``.toyxyz`` format
registered here is read and written by ``normals estimate`` and listed in its errors and in ``denoise --help``; a toy
``toy_clouds`` kind registered here is accepted by the manifest, planned and run by the ``source`` stage. Neither
changes anything once removed (the shipped lists and messages are as before)."""
import json
import re

import numpy as np
import pytest

from pipeline.api import Workspace
from stages import datasets
from stages.app import PIPELINE, SHIPPED_MANIFEST, main
from stages.formats import cloud_io
from tests.stages import toy_format, toy_kind


@pytest.fixture
def toy_format_registered():
    cloud_io.register(toy_format.FORMAT)
    yield
    cloud_io.FORMATS.pop(toy_format.FORMAT.suffix)


@pytest.fixture
def toy_kind_registered():
    datasets.register(toy_kind.KIND)
    yield
    datasets.KINDS.pop(toy_kind.KIND.name)


def _plane(n=300, seed=0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.c_[rng.uniform(-1, 1, (n, 2)), rng.normal(0, 1e-3, n)]


def test_the_shipped_formats_are_listed_as_before():
    assert list(cloud_io.OUTPUT_SUFFIXES) == [".ply", ".xyz", ".normals"]
    assert cloud_io.input_help() == ".xyz, .ply, .pcd or any file trimesh reads"
    assert cloud_io.output_help() == ".ply (points + normals), .xyz (+ .normals) or .normals"
    assert cloud_io.mesh_suffixes() == [".obj", ".off", ".ply", ".stl"]


def test_a_toy_format_is_read_and_written_by_estimate(tmp_path, capsys, toy_format_registered):
    points = _plane()
    cloud = tmp_path / "plane.toyxyz"
    cloud.write_text("".join(",".join(repr(float(v)) for v in row) + "\n" for row in points))
    assert np.array_equal(cloud_io.read_cloud(cloud), points)

    out = tmp_path / "plane_out.toyxyz"
    assert main(["estimate", str(cloud), "--k", "16", "--out", str(out)]) == 0
    assert capsys.readouterr().out.strip().endswith(f"-> {out}")
    table = np.array([[float(v) for v in line.split(",")] for line in out.read_text().splitlines()])
    assert table.shape == (300, 6) and np.array_equal(table[:, :3], points)
    assert np.abs(table[:, 5]).min() > 0.99  # a plane z ~ 0: normals along z

    # a toy cloud in, a shipped format out
    assert main(["estimate", str(cloud), "--k", "16", "--out", str(tmp_path / "plane.ply")]) == 0
    assert np.allclose(cloud_io.read_cloud(tmp_path / "plane.ply"), points)


def test_a_toy_format_is_listed_in_errors_and_help(tmp_path, capsys, toy_format_registered):
    cloud = tmp_path / "c.xyz"
    np.savetxt(cloud, _plane(50))
    assert main(["estimate", str(cloud), "--out", str(tmp_path / "c.bad")]) == 2
    assert capsys.readouterr().err == (f"normals: error: --out {tmp_path / 'c.bad'}: unknown output format '.bad' "
                                       "(use .ply, .xyz, .normals, .toyxyz)\n")
    with pytest.raises(Exception, match=re.escape("(use .ply, .xyz, .normals or .toyxyz)")):
        cloud_io.write_normals(tmp_path / "c.bad", np.zeros((1, 3)), np.zeros((1, 3), np.float32))
    with pytest.raises(SystemExit):
        main(["denoise", "--help"])
    help_text = " ".join(capsys.readouterr().out.split())
    assert ".xyz, .ply, .pcd, .toyxyz or any file trimesh reads" in help_text
    assert "output .ply (points + normals), .xyz (+ .normals) or .toyxyz (toy: x,y,z,nx,ny,nz)" in help_text


def test_without_the_toy_format_the_messages_are_the_shipped_ones(tmp_path, capsys):
    cloud = tmp_path / "c.xyz"
    np.savetxt(cloud, _plane(50))
    assert main(["estimate", str(cloud), "--out", str(tmp_path / "c.toyxyz")]) == 2
    assert capsys.readouterr().err.endswith("unknown output format '.toyxyz' (use .ply, .xyz, .normals)\n")


def _toy_dataset(tmp_path, shapes=("a", "b")):
    root = tmp_path / "clouds"
    root.mkdir()
    rng = np.random.default_rng(3)
    for i, shape in enumerate(shapes):
        points = rng.normal(size=(40, 3)) + i
        normals = rng.normal(size=(40, 3))
        np.savetxt(root / f"{shape}.cloud", np.c_[points, normals / np.linalg.norm(normals, axis=1, keepdims=True)])
    manifest = tmp_path / "m.yaml"
    manifest.write_text(f"datasets:\n  toy:\n    kind: toy_clouds\n    root: {root}\n    pidx: 12\n")
    return root, manifest


def _plan(flags, capsys) -> dict[str, tuple[str, str]]:
    assert main(["plan", *flags, "--only", "source", "--json"]) == 0
    return {item["unit"]: (item["action"], item["reason"]) for item in json.loads(capsys.readouterr().out)}


def test_a_toy_dataset_kind_plans_and_runs_its_source_stage(tmp_path, capsys, toy_kind_registered):
    root, manifest = _toy_dataset(tmp_path)
    flags = ["--manifest", str(manifest), "--dataset", "toy", "--cache", str(tmp_path / "cache")]
    assert _plan(flags, capsys) == {"source:toy/a": ("run", "missing"), "source:toy/b": ("run", "missing")}
    assert main(["run", *flags, "--only", "source", "--scheduler", "sync"]) == 0
    assert capsys.readouterr().out.startswith("2 units: 2 computed")

    ws = Workspace(PIPELINE, [SHIPPED_MANIFEST, manifest], tmp_path / "cache")
    store = ws.open("source", "toy", "a")
    table = np.loadtxt(root / "a.cloud")
    assert np.array_equal(store["points"], table[:, :3].astype(np.float32))
    assert store["normals"].shape == (40, 3) and np.array_equal(store["pidx"], np.arange(12))
    assert store.attrs["n_points"] == 40

    # the kind's input files decide the key: a changed cloud is recomputed, the other one reused
    with open(root / "b.cloud", "a") as fh:
        fh.write("0 0 0 0 0 1\n")
    assert _plan(flags, capsys) == {"source:toy/a": ("reuse", "cached"), "source:toy/b": ("run", "input")}


def test_the_manifest_lists_a_registered_kind(tmp_path, capsys, toy_kind_registered):
    manifest = tmp_path / "m.yaml"
    manifest.write_text("datasets:\n  x:\n    kind: nothing\n")
    assert main(["plan", "--manifest", str(manifest), "--dataset", "x", "--cache", str(tmp_path / "c")]) == 2
    assert ("unknown kind 'nothing' (known: generated, mesh_dir, pcpnet_dir, toy_clouds)"
            in capsys.readouterr().err)
