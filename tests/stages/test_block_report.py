"""`normals report --test A --test B`: one column block per test dataset, each block's cells its own dataset's
single report's, per_shape.csv carrying the dataset, the paper's quoted rows only in a block that names its paper
benchmark; on a tiny generated dataset and a Clean/Noise folder dataset made from its exported clouds."""
import numpy as np
import pandas as pd
import pytest

from pipeline.api import Workspace
from stages.app import PIPELINE, SHIPPED_MANIFEST, main
from stages.commands import block_report
from stages.commands.report_tables import PAPER_COLUMNS, QUOTED

PARAMS = {"knn": {"k": 128}, "global_sampling": {"r": 128}, "queries": {"pool": 100},
          "baseline": {"pca_k": [18, 112]}, "pca_frames": {"k": 128}, "train": {"epochs": 1}}
P = ["-p", "knn.k=128", "-p", "global_sampling.r=128", "-p", "queries.pool=100", "-p", "baseline.pca_k=[18,112]",
     "-p", "pca_frames.k=128", "-p", "train.epochs=1"]
TINY = ("  tiny:\n    kind: generated\n    points: 2000\n    pidx: 80\n    train: [torus]\n    test: [d20]\n"
        "    analytic: [sphere_analytic]\n    train_noise: [0.0]\n")
CLEAN = ["d202k", "sphere_analytic2k"]
NOISE = ["d202k_noise_white_1.00e-01", "sphere_analytic2k_noise_white_5.00e-02"]


@pytest.fixture(scope="module")
def blocks(tmp_path_factory):
    """Datasets ``tiny`` (the six PCPNet columns, no paper block) and ``scenes`` (a pcpnet_dir of tiny's exported
    clouds with the columns Clean and Noise, the paper's SceneNN block), evaluated; the block report over both and
    each one's single report, all with the CLI."""
    root = tmp_path_factory.mktemp("blocks")
    manifest, cache = root / "datasets.yaml", root / "cache"
    manifest.write_text("datasets:\n" + TINY)
    common = ["--manifest", str(manifest), "--cache", str(cache)]
    assert main(["export", *common, "--dataset", "tiny", "--out", str(root / "clouds"), "--scheduler", "sync"]) == 0
    (root / "clouds" / "clean.txt").write_text("\n".join(CLEAN) + "\n")
    (root / "clouds" / "noise.txt").write_text("\n".join(NOISE) + "\n")
    manifest.write_text("datasets:\n" + TINY + "  scenes:\n    kind: pcpnet_dir\n    root: clouds\n"
                        "    paper_block: SceneNN\n    train: [trainingset.txt]\n"
                        "    test: {Clean: clean.txt, Noise: noise.txt}\n")
    ws = Workspace(PIPELINE, [SHIPPED_MANIFEST, manifest], cache)
    assert ws.run(datasets=["tiny", "scenes"], params=PARAMS, only=["evaluate"], scheduler="sync").ok
    out = {name: root / name for name in ("blocks", "tiny", "scenes")}
    assert main(["report", *common, "--test", "tiny", "--test", "scenes", *P, "--out", str(out["blocks"]),
                 "--maps", "1", "--scheduler", "sync"]) == 0
    for name in ("tiny", "scenes"):
        assert main(["report", *common, "--dataset", name, *P, "--out", str(out[name]), "--maps", "0",
                     "--scheduler", "sync"]) == 0
    return ws, common, out


def _table(folder, name):
    return pd.read_csv(folder / f"{name}.csv", header=[0, 1], index_col=0)


def test_each_block_has_its_datasets_columns_then_average_and_its_single_reports_cells(blocks):
    _, _, out = blocks
    for name in ("table1_unoriented", "table2_oriented", "table3_cnd"):
        table = _table(out["blocks"], name)
        assert list(table.columns) == ([("tiny", c) for c in ("None", "0.12%", "0.6%", "1.2%", "Striped", "Gradient",
                                                             "Average")]
                                       + [("scenes", c) for c in ("Clean", "Noise", "Average")])
        for dataset in ("tiny", "scenes"):
            single = pd.read_csv(out[dataset] / f"{name}.csv", index_col=0)
            measured = [m for m in single.index if not m.endswith(", quoted)")]
            assert measured and set(measured) <= set(table.index)
            for method in measured:
                for column in single.columns:
                    assert table.loc[method, (dataset, column)] == pytest.approx(single.loc[method, column],
                                                                                 abs=1e-4)


def test_a_blocks_cells_are_column_means_of_its_per_shape_rows_and_average_their_mean(blocks):
    _, _, out = blocks
    per_shape = pd.read_csv(out["blocks"] / "per_shape.csv", keep_default_na=False)  # the column None is a name
    table = _table(out["blocks"], "table2_oriented")  # every measured row, oriented ones included
    for dataset, rows in per_shape.groupby("dataset"):
        expected = rows.groupby(["method", "column"])["oriented_rmse"].mean().unstack()
        columns = [c for c, _ in table[dataset].items() if c != "Average"]
        assert set(expected.columns) == set(columns)
        for method in expected.index:
            for column in columns:
                assert table.loc[method, (dataset, column)] == pytest.approx(expected.loc[method, column], abs=1e-3)
            assert table.loc[method, (dataset, "Average")] == pytest.approx(expected.loc[method, columns].mean(),
                                                                            abs=1e-3)


def test_per_shape_carries_the_dataset_and_each_datasets_rows_are_its_single_reports(blocks):
    _, _, out = blocks
    per_shape = pd.read_csv(out["blocks"] / "per_shape.csv", keep_default_na=False, dtype=str)
    assert list(per_shape.columns) == ["dataset", "method", "shape", "column", "rmse", "oriented_rmse", "cnd_rmse"]
    assert list(dict.fromkeys(per_shape["dataset"])) == ["tiny", "scenes"]
    for dataset in ("tiny", "scenes"):
        single = pd.read_csv(out[dataset] / "per_shape.csv", keep_default_na=False, dtype=str)
        mine = per_shape[per_shape["dataset"] == dataset].drop(columns="dataset").reset_index(drop=True)
        pd.testing.assert_frame_equal(mine, single)
    scenes = per_shape[per_shape["dataset"] == "scenes"]
    assert set(scenes["column"]) == {"Clean", "Noise"}
    assert set(scenes.loc[scenes["column"] == "Clean", "shape"]) == set(CLEAN)


def test_quoted_rows_fill_only_the_block_that_names_its_paper_benchmark(blocks):
    _, _, out = blocks
    table1 = _table(out["blocks"], "table1_unoriented")
    quoted = [m for m in table1.index if m.endswith(" (quoted)")]
    assert quoted == [f"{m} (quoted)" for m in QUOTED["SceneNN"]["table1_unoriented"]]
    for method, values in QUOTED["SceneNN"]["table1_unoriented"].items():
        assert table1.loc[f"{method} (quoted)", "scenes"].tolist() == values
        assert table1.loc[f"{method} (quoted)", "tiny"].isna().all()  # tiny names no paper block
    assert not table1.loc[[m for m in table1.index if m not in quoted], "tiny"].isna().all(axis=1).any()
    # the paper gives SceneNN no oriented or CND numbers, and tiny is no paper benchmark
    for name in ("table2_oriented", "table3_cnd"):
        assert not any("quoted" in m for m in _table(out["blocks"], name).index)


def test_the_markdown_names_datasets_models_and_the_command(blocks):
    _, _, out = blocks
    md = (out["blocks"] / "table1_unoriented.md").read_text()
    header = next(line for line in md.splitlines() if line.startswith("| method |"))
    assert header.split(" | ")[1:3] == ["tiny/None", "tiny/0.12%"] and "| scenes/Clean | scenes/Noise |" in header
    assert "`tiny` (" in md and "`scenes` (" in md and "its own trained network" in md
    assert "the paper's SceneNN block" in md
    assert "`normals report --test tiny --test scenes -p knn.k=128 " in md and "'baseline.pca_k=[18, 112]'" in md
    assert "| PCA (quoted) | – | – | – | – | – | – | – | 15.93 | 16.32 | 16.12 |" in md
    assert sorted(p.name for p in out["blocks"].glob("errors_*.png")) == ["errors_scenes_d202k.png",
                                                                          "errors_tiny_d202k.png"]


def test_a_second_block_report_computes_and_draws_nothing(blocks, monkeypatch, tmp_path):
    ws, _, out = blocks
    files = sorted(out["blocks"].iterdir())
    before = {f: f.read_bytes() for f in files}

    def refuse(*args, **kwargs):
        raise AssertionError("a cached block report computed or drew something")

    monkeypatch.setattr(ws, "run", refuse)
    monkeypatch.setattr(block_report, "plot_pgp", refuse)
    monkeypatch.setattr("stages.commands.report_figures.plot_error_map", refuse)
    written = block_report.write_block_report(ws, ["tiny", "scenes"], None, out["blocks"], PARAMS, maps=1)
    assert sorted(written) == files and {f: f.read_bytes() for f in files} == before


def test_a_single_datasets_report_is_its_block_alone(blocks, tmp_path):
    """The single report's tables are the one-block report's (flattened), its quoted rows its paper block's."""
    ws, _, out = blocks
    block_report.write_block_report(ws, ["scenes"], None, tmp_path, PARAMS, maps=0)
    one = _table(tmp_path, "table1_unoriented")["scenes"]
    single = pd.read_csv(out["scenes"] / "table1_unoriented.csv", index_col=0)
    assert list(single.columns) == ["Clean", "Noise", "Average"]
    assert [m.replace(" (SceneNN, quoted)", " (quoted)") for m in single.index] == list(one.index)
    assert np.allclose(single.to_numpy(float), one.to_numpy(float), atol=1e-4, equal_nan=True)


def test_train_predicts_every_block_with_that_datasets_network(blocks, tmp_path, monkeypatch):
    _, common, _ = blocks
    monkeypatch.chdir(tmp_path)  # the default folder: reports/<train>-model
    assert main(["report", *common, "--train", "tiny", "--test", "tiny", "--test", "scenes", *P, "--maps", "0",
                 "--scheduler", "sync"]) == 0
    folder = tmp_path / "reports" / "tiny-model"
    table = _table(folder, "table1_unoriented")
    assert main(["report", *common, "--dataset", "scenes", *P, "-p", "predict.model=tiny", "--out",
                 str(tmp_path / "single"), "--maps", "0", "--scheduler", "sync"]) == 0
    single = pd.read_csv(tmp_path / "single" / "table1_unoriented.csv", index_col=0)
    for column in single.columns:
        assert table.loc["Ours(N) [quick]", ("scenes", column)] == pytest.approx(
            single.loc["Ours(N) [quick]", column], abs=1e-4)
    # scenes' clouds are tiny's, exported (%.6f): tiny's network gives them tiny's per-shape errors (scenes' own
    # network is about 0.5 degrees off)
    per_shape = pd.read_csv(folder / "per_shape.csv", keep_default_na=False)
    ours = per_shape[per_shape["method"] == "Ours(N) [quick]"].drop_duplicates(["dataset", "shape"]).pivot(
        index="shape", columns="dataset", values="rmse")
    assert np.allclose(ours.loc[CLEAN + NOISE, "scenes"], ours.loc[CLEAN + NOISE, "tiny"], atol=0.01)
    md = (folder / "table1_unoriented.md").read_text()
    assert "`scenes` (4 test clouds, the network trained on `tiny`, the paper's SceneNN block)" in md
    assert "`tiny` (10 test clouds, its own trained network)" in md
    assert "`normals report --train tiny --test tiny --test scenes -p knn.k=128 " in md


@pytest.mark.parametrize("block", sorted(QUOTED))
def test_every_quoted_average_is_the_mean_of_its_columns(block):
    """A typo in a quoted number shows: each Average the paper prints is its columns' mean to rounding."""
    for table in QUOTED[block].values():
        for method, values in table.items():
            assert len(values) == len(PAPER_COLUMNS[block]) + 1, (block, method)
            if None not in values:
                assert np.mean(values[:-1]) == pytest.approx(values[-1], abs=0.01), (block, method)


@pytest.mark.parametrize("argv,message", [
    (["--dataset", "tiny", "--test", "tiny"], "report: --dataset and --test exclude each other"),
    (["--train", "tiny"], "report: --train names the model of a block report: give its datasets with --test"),
    (["--train", "nosuch", "--test", "tiny"], "unknown dataset 'nosuch'"),
    (["--train", "tiny", "--test", "tiny", "-p", "predict.model=scenes"],
     "report: --train tiny and -p predict.model=scenes name two models; give one"),
    (["--dataset", "tiny", "--dataset", "scenes"], "report works on one dataset; got 2 (tiny, scenes)"),
])
def test_block_report_errors_are_one_line_before_anything_runs(tmp_path, capsys, argv, message):
    manifest = tmp_path / "datasets.yaml"
    manifest.write_text("datasets:\n" + TINY + "  scenes:\n    kind: generated\n    points: 2000\n")
    code = main(["report", "--manifest", str(manifest), "--cache", str(tmp_path / "cache"), *argv,
                 "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and err.startswith(f"normals: error: {message}"), err
    assert not (tmp_path / "out").exists() and not (tmp_path / "cache").exists()
