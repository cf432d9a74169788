"""The source stage: the real armadillo100k round-trips exactly; a corpus of malformed files each gives its precise
one-line error, a failing exit code, nothing committed for that unit, while the other shapes complete."""
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from pipeline.api import Workspace
from stages.app import PIPELINE, SHIPPED_MANIFEST, main


def _manifest(tmp_path: Path, root: Path, shapes: list[str], extra: str = "") -> Path:
    (root / "train.txt").write_text("\n".join(shapes) + "\n")
    (root / "test.txt").write_text(shapes[0] + "\n")
    path = tmp_path / "m.yaml"
    path.write_text(f"default: d\ndatasets:\n  d:\n    kind: pcpnet_dir\n    root: {root}\n    train: [train.txt]\n"
                    f"    test: {{None: test.txt}}\n{extra}")
    return path


def _cloud(root: Path, name: str, n: int = 20, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    points = rng.normal(size=(n, 3))
    normals = rng.normal(size=(n, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    pidx = rng.permutation(n)[: n // 2]
    np.savetxt(root / f"{name}.xyz", points, fmt="%.6f")
    np.savetxt(root / f"{name}.normals", normals, fmt="%.6f")
    np.savetxt(root / f"{name}.pidx", pidx, fmt="%d")
    return points, normals, pidx


def test_real_armadillo_round_trips_exactly(tmp_path, pcpnet_dir):
    root = tmp_path / "data"
    root.mkdir()
    for suffix in (".xyz", ".normals", ".pidx"):
        shutil.copy(pcpnet_dir / f"armadillo100k{suffix}", root)
    ws = Workspace(PIPELINE, [SHIPPED_MANIFEST, _manifest(tmp_path, root, ["armadillo100k"])], tmp_path / "cache")
    assert ws.run(scheduler="sync", only=["source"]).ok
    store = ws.open("source", "d", "armadillo100k")
    # independent parse of the text: float() per token, as exact as text-to-double gets
    text_points = np.array([[float(t) for t in line.split()] for line in (root / "armadillo100k.xyz").open()])
    text_normals = np.array([[float(t) for t in line.split()] for line in (root / "armadillo100k.normals").open()])
    text_pidx = np.array([int(line) for line in (root / "armadillo100k.pidx").open()])
    assert store["points"].dtype == np.float32 and np.array_equal(store["points"], text_points.astype(np.float32))
    lengths = np.linalg.norm(text_normals, axis=1)
    assert np.abs(lengths - 1).max() < 1e-5  # the file's normals are unit to print precision, renormalised on ingest
    assert np.array_equal(store["normals"], (text_normals / lengths[:, None]).astype(np.float32))
    assert np.array_equal(store["pidx"], text_pidx) and store["pidx"].shape == (5000,)
    attrs = store.attrs
    assert attrs["n_points"] == 100000 and attrs["base"] == "armadillo100k" and attrs["noise"] == 0.0
    lo, hi = text_points.min(0), text_points.max(0)
    assert np.allclose(attrs["bbox_min"], lo, atol=1e-5) and np.allclose(attrs["bbox_max"], hi, atol=1e-5)
    assert attrs["diag"] == pytest.approx(np.linalg.norm(hi - lo), rel=1e-6)


def test_shipped_checksums_match_the_real_files(tmp_path, pcpnet_dir, monkeypatch):
    monkeypatch.setenv("PCPNET_ROOT", str(pcpnet_dir))
    ws = Workspace(PIPELINE, [SHIPPED_MANIFEST], tmp_path / "cache")
    view = ws.view("pcpnet")
    assert len(view.groups["test/None"]) == 19 and len(view.groups["train"]) == 32
    assert view.meta["armadillo100k"]["checksums"]


def test_pcpnet_dataset_needs_its_root(tmp_path, monkeypatch, capsys):
    monkeypatch.delenv("PCPNET_ROOT", raising=False)
    assert main(["plan", "--dataset", "pcpnet", "--cache", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("normals: error: data_manifest.yaml:") and "$PCPNET_ROOT is not set" in err
    monkeypatch.setenv("PCPNET_ROOT", str(tmp_path))
    assert main(["plan", "--dataset", "pcpnet", "--cache", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert "is incomplete" in err and "testset_no_noise.txt" in err and "\n" not in err


def _corrupt(root: Path, name: str, suffix: str, edit) -> None:
    path = root / f"{name}{suffix}"
    lines = path.read_text().splitlines()
    path.write_text("".join(f"{line}\n" for line in edit(lines)))


def _set(i, value):
    return lambda lines: lines[:i] + [value] + lines[i + 1:]


# shape -> (file suffix, edit of its lines, regex of the one-line error)
CORPUS = {
    "nan100k": (".xyz", _set(4, "0.1 nan 0.3"), r"nan100k\.xyz:5: column 2 is not finite: 'nan'"),
    "inf100k": (".xyz", _set(2, "0.1 0.2 -inf"), r"inf100k\.xyz:3: column 3 is not finite: '-inf'"),
    "twocols100k": (".xyz", lambda ls: [" ".join(line.split()[:2]) for line in ls],
                    r"twocols100k\.xyz:1: expected 3 columns, found 2"),
    "ragged_long100k": (".xyz", _set(7, "1 2 3 4"), r"ragged_long100k\.xyz:8: expected 3 columns, found 4"),
    "ragged_short100k": (".normals", _set(9, "0 1"), r"ragged_short100k\.normals:10: expected 3 columns, found 2"),
    "text100k": (".xyz", _set(3, "0.1 abc 0.2"), r"text100k\.xyz:4: column 2 is not a number: 'abc'"),
    "empty100k": (".xyz", lambda ls: [], r"empty100k\.xyz: empty file"),
    "count100k": (".normals", lambda ls: ls[:-2], r"count100k\.normals: 18 normals for 20 points in count100k\.xyz"),
    "zero100k": (".normals", _set(5, "0 0 0"), r"zero100k\.normals:6: zero-length normal \(1 such rows\)"),
    "nonunit100k": (".normals", _set(6, "0 0 1.5"), r"nonunit100k\.normals:7: normal length 1\.5 is not unit"),
    "range100k": (".pidx", _set(1, "20"), r"range100k\.pidx:2: index 20 is out of range \[0, 20\)"),
    "negative100k": (".pidx", _set(0, "-1"), r"negative100k\.pidx:1: index -1 is out of range"),
    "dup100k": (".pidx", lambda ls: ls[:3] + [ls[0]] + ls[4:], r"dup100k\.pidx:4: index \d+ repeats line 1"),
    "float_pidx100k": (".pidx", _set(2, "3.5"), r"float_pidx100k\.pidx:3: not an integer index: '3\.5'"),
    "empty_pidx100k": (".pidx", lambda ls: [], r"empty_pidx100k\.pidx: empty file"),
}


def test_bad_input_corpus_gives_precise_errors_and_commits_nothing(tmp_path, capsys):
    root = tmp_path / "data"
    root.mkdir()
    shapes = ["good100k", *CORPUS, "missing100k", "renorm100k", "checksum100k"]
    for i, name in enumerate(shapes):
        if name != "missing100k":
            _cloud(root, name, seed=i)
    for name, (suffix, edit, _) in CORPUS.items():
        _corrupt(root, name, suffix, edit)
    _corrupt(root, "renorm100k", ".normals", _set(0, "0 0 1.0004"))
    manifest = _manifest(tmp_path, root, shapes, "    checksums: {checksum100k.xyz: '" + "0" * 64 + "'}\n")
    cache = tmp_path / "cache"
    code = main(["run", "--units", "--manifest", str(manifest), "--cache", str(cache), "--keep-going",
                 "--scheduler", "sync", "--only", "source"])
    out, err = capsys.readouterr()
    assert code == 1
    lines = {line.split(": ", 1)[0].split("/")[-1]: line for line in err.splitlines() if line.startswith("failed ")}
    expected = {name: regex for name, (_, _, regex) in CORPUS.items()}
    expected["missing100k"] = r"train\.txt:\d+: names shape 'missing100k' but .*missing100k\.xyz is missing"
    expected["checksum100k"] = r"checksum100k\.xyz: checksum mismatch \(manifest 000000000000…, file [0-9a-f]{12}…\)"
    assert sorted(lines) == sorted(expected)
    import re

    for name, regex in expected.items():
        assert re.search(regex, lines[name]), (name, lines[name])
    ws = Workspace(PIPELINE, [SHIPPED_MANIFEST, manifest], cache)
    status = {str(i.unit).split("/")[-1]: i.action for i in ws.plan(only=["source"])}
    assert status["good100k"] == "reuse" and status["renorm100k"] == "reuse"
    assert all(status[name] == "run" for name in expected)
    complete = [p for p in (cache / "stores" / "source").iterdir() if (p / "_complete.json").is_file()]
    assert len(complete) == 2
    renorm = ws.open("source", "d", "renorm100k")["normals"]
    assert np.abs(np.linalg.norm(renorm, axis=1) - 1).max() < 1e-6
    assert f"source: 2 computed, {len(expected)} failed" in out and len(expected) == 17


def test_every_error_is_one_line(tmp_path, capsys):
    root = tmp_path / "data"
    root.mkdir()
    _cloud(root, "a100k")
    _corrupt(root, "a100k", ".xyz", _set(2, "1 2 3 4 5"))
    manifest = _manifest(tmp_path, root, ["a100k"])
    assert main(["run", "--units", "--manifest", str(manifest), "--cache", str(tmp_path / "c"), "--scheduler", "sync",
                 "--only", "source"]) == 1
    err = capsys.readouterr().err
    failed = [line for line in err.splitlines() if "a100k.xyz" in line]
    assert len(failed) == 1 and failed[0].endswith("a100k.xyz:3: expected 3 columns, found 5")
    assert "Traceback" not in err


def test_cli_plan_json_status_inspect_verify_gc(tmp_path, capsys):
    root = tmp_path / "data"
    root.mkdir()
    shapes = ["a100k", "b100k", "b100k_noise_white_1.00e-02"]
    for i, name in enumerate(shapes):
        _cloud(root, name, seed=i)
    m = ["--manifest", str(_manifest(tmp_path, root, shapes)), "--cache", str(tmp_path / "c")]
    src = ["--only", "source"]
    assert main(["plan", "--json", *src, *m]) == 0
    plan = json.loads(capsys.readouterr().out)
    assert [(p["stage"], p["action"], p["reason"]) for p in plan] == [("source", "run", "missing")] * 3
    assert {"stage", "unit", "action", "reason"} <= set(plan[0])
    assert main(["run", "--units", "--scheduler", "sync", *src, *m]) == 0
    assert "source: 3 computed" in capsys.readouterr().out
    assert main(["plan", "--json", *src, *m]) == 0
    assert {p["action"] for p in json.loads(capsys.readouterr().out)} == {"reuse"}
    assert main(["status", "--json", *m]) == 0
    status = json.loads(capsys.readouterr().out)
    assert status["source"] == {"complete": 3, "missing": 0, "stale": 0}
    assert status["knn"] == {"complete": 0, "missing": 3, "stale": 0}
    assert main(["status", "--json", "-p", "source.normal_tolerance=0.01", *m]) == 0
    assert json.loads(capsys.readouterr().out)["source"] == {"complete": 0, "missing": 0, "stale": 3}
    assert main(["inspect", "source", "--shape", "b100k_noise_white_1.00e-02", "--json", *m]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["arrays"]["points"]["shape"] == [20, 3] and info["arrays"]["pidx"]["dtype"] == "<i4"
    assert info["attrs"]["noise"] == 0.01 and info["attrs"]["clean_twin"] == "b100k"
    assert main(["verify", *m[2:]]) == 0  # verify takes --cache only: it reads every store, whatever the manifests
    assert "verified 3 stores: 3 ok, 0 corrupt" in capsys.readouterr().out
    assert main(["run", "--units", "--scheduler", "sync", "-p", "source.normal_tolerance=0.01", *src, *m]) == 0
    capsys.readouterr()
    assert main(["gc", *m]) == 0
    assert "3 stores removed" in capsys.readouterr().out
    assert main(["plan", "--json", *src, *m]) == 0
    assert {p["reason"] for p in json.loads(capsys.readouterr().out)} == {"cached"}
    assert main(["inspect", "source", "--shape", "nope", *m]) == 2
    assert "has no unit for member 'nope'" in capsys.readouterr().err
    assert main(["plan", "--bogus", *m]) == 2
    assert "unrecognized arguments: --bogus" in capsys.readouterr().err


def test_a_noisy_training_shape_without_its_clean_twin_cannot_be_planned(tmp_path, capsys):
    root = tmp_path / "data"
    root.mkdir()
    _cloud(root, "b100k_noise_white_1.00e-02")
    m = ["--manifest", str(_manifest(tmp_path, root, ["b100k_noise_white_1.00e-02"])), "--cache", str(tmp_path / "c")]
    assert main(["plan", *m]) == 2
    assert "needs source:d/b100k, which dataset 'd' does not have" in capsys.readouterr().err
