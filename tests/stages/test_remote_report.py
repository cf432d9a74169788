"""A report regenerated from result stores alone, on a tiny generated dataset: after gc keeps the results (trained
model, tables) only, and in a second cache that pulled just those from a remote, ``normals report`` computes
nothing and writes the same bytes; deleted kNN stores under complete results are never rebuilt."""
from pathlib import Path

import pytest

from stages.app import main
from tests.pipeline.helpers import complete_store_dirs
from tests.tiny import tiny_workspace

PARAMS = {"knn": {"k": 128}, "global_sampling": {"r": 128}, "queries": {"pool": 100},
          "baseline": {"pca_k": [18, 112]}, "pca_frames": {"k": 128}, "train": {"epochs": 1}}
P = ["-p", "knn.k=128", "-p", "global_sampling.r=128", "-p", "queries.pool=100", "-p", "baseline.pca_k=[18,112]",
     "-p", "pca_frames.k=128", "-p", "train.epochs=1"]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("remote_report")
    ws, manifest = tiny_workspace(root, "points: 2000\npidx: 80\ntrain: [torus]\ntest: [d20]\n"
                                  "train_noise: [0.0]", PARAMS, only=("tables",))
    return ws, manifest, root


def _stores(cache: Path) -> dict[str, int]:
    folder = cache / "stores"
    if not folder.is_dir():
        return {}
    return {d.name: len(complete_store_dirs(cache, d.name)) for d in sorted(folder.iterdir())}


def _report(manifest: Path, cache: Path, out: Path) -> dict[str, bytes]:
    assert main(["report", "--manifest", str(manifest), "--dataset", "tiny", "--cache", str(cache), *P,
                 "--out", str(out), "--maps", "0", "--no-remote"]) == 0
    return {p.name: p.read_bytes() for p in sorted(out.iterdir())}


def test_results_pulled_into_a_fresh_cache_regenerate_the_report(tiny, tmp_path, capsys):
    ws, manifest, root = tiny
    common = ["--manifest", str(manifest), "--dataset", "tiny", *P]
    expected = _report(manifest, ws.cache.root, tmp_path / "a")
    remote = tmp_path / "remote"
    assert main(["push", str(remote), *common, "--cache", str(ws.cache.root), "--stage", "train",
                 "--stage", "tables"]) == 0
    fresh = tmp_path / "fresh"
    assert main(["pull", str(remote), *common, "--cache", str(fresh)]) == 0
    assert capsys.readouterr().out.splitlines()[-1].startswith("2 stores pulled")
    assert _stores(fresh) == {"tables": 1, "train": 1}
    assert main(["plan", *common, "--cache", str(fresh), "--only", "tables", "--no-remote"]) == 0
    assert capsys.readouterr().out.splitlines()[-1].startswith("0 to run, 2 to reuse, ")  # train and tables
    assert _report(manifest, fresh, tmp_path / "b") == expected
    assert _stores(fresh) == {"tables": 1, "train": 1}  # the report computed nothing


def test_gc_of_everything_but_the_results_leaves_the_report_as_it_was(tiny, tmp_path, capsys):
    ws, manifest, root = tiny
    common = ["--manifest", str(manifest), "--dataset", "tiny", *P, "--cache", str(ws.cache.root)]
    expected = _report(manifest, ws.cache.root, tmp_path / "a")
    for path in complete_store_dirs(ws.cache.root, "knn"):
        import shutil

        shutil.rmtree(path)
    assert main(["plan", *common, "--only", "tables"]) == 0
    assert capsys.readouterr().out.splitlines()[-1].startswith("0 to run, ")
    assert main(["gc", "--manifest", str(manifest), *P, "--cache", str(ws.cache.root), "--results"]) == 0
    kept = _stores(ws.cache.root)
    assert {stage for stage, n in kept.items() if n} == {"train", "tables"}
    assert _report(manifest, ws.cache.root, tmp_path / "b") == expected
    assert _stores(ws.cache.root) == kept
