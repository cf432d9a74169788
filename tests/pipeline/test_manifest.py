"""Manifest parsing: validation errors name the file and line; later files override earlier ones."""
import pytest

from pipeline.errors import SetupError
from pipeline.manifest import load_manifest
from tests.pipeline.toy import ToyKind

KINDS = {"toy": ToyKind}


def _write(tmp_path, text, name="m.yaml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_valid_manifest_and_merge(tmp_path):
    a = _write(tmp_path, "default: x\ndatasets:\n  x:\n    kind: toy\n    shapes: {a: 1}\n", "a.yaml")
    b = _write(tmp_path, "datasets:\n  x:\n    kind: toy\n    shapes: {b: 2}\n  y:\n    kind: toy\n    shapes: {}\n",
               "b.yaml")
    manifest = load_manifest([a, b], KINDS)
    assert manifest.default == "x" and sorted(manifest.datasets) == ["x", "y"]
    assert manifest.datasets["x"].model.shapes == {"b": 2} and manifest.datasets["x"].where == "b.yaml:2"


@pytest.mark.parametrize("text,message", [
    ("datasets:\n  x:\n    kind: toy\n    shapes: {a: one}\n",
     r"m.yaml:4: dataset 'x': shapes.a must be an int; got 'one'$"),
    ("datasets:\n  x:\n    kind: tyo\n", r"m.yaml:3: dataset 'x' has unknown kind 'tyo' \(known: toy\)"),
    ("datasets:\n  x:\n    shapes: {}\n", r"m.yaml:2: dataset 'x' needs a 'kind'"),
    ("datasets:\n  x:\n    kind: toy\n    shapes: {}\n    colour: red\n",
     r"m.yaml:5: dataset 'x': colour must be absent \(no such field\); got 'red'$"),
    ("default: z\ndatasets: {}\n", r"manifest default 'z' is not a dataset"),
    ("datasets:\n  x: [\n", r"m.yaml:\d+: invalid YAML"),
    ("dataset: {}\n", r"m.yaml:1: unknown top-level key 'dataset'"),
])
def test_errors_name_file_and_line(tmp_path, text, message):
    with pytest.raises(SetupError, match=message):
        load_manifest([_write(tmp_path, text)], KINDS)


def test_unknown_dataset_suggests_a_name(tmp_path):
    manifest = load_manifest([_write(tmp_path, "datasets:\n  synth:\n    kind: toy\n    shapes: {}\n")], KINDS)
    with pytest.raises(SetupError, match=r"unknown dataset 'snyth' \(did you mean 'synth'\?\)"):
        manifest.entry("snyth")
