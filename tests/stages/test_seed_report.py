"""`normals experiments --seeds N`: two experiments trained under two seeds on a tiny generated dataset, and the seed
tables checked against each seed's ``tables`` store read independently and against ``paired_bootstrap`` called
directly; the pairing of common seeds on constructed values; the command's one-line refusals."""
import numpy as np
import pandas as pd
import pytest

from stages.app import main
from stages.commands.seed_report import SeedRun, pair_intervals, seed_values
from stages.datasets import COLUMNS
from stages.ops.intervals import paired_bootstrap

PARAMS = {"knn": {"k": 128}, "global_sampling": {"r": 128}, "queries": {"pool": 100},
          "baseline": {"pca_k": [18, 112]}, "pca_frames": {"k": 128}, "train": {"epochs": 1}}
P = ["-p", "knn.k=128", "-p", "global_sampling.r=128", "-p", "queries.pool=100", "-p", "baseline.pca_k=[18,112]",
     "-p", "pca_frames.k=128", "-p", "train.epochs=1"]
SEEDS = (2022, 2023)
WEIGHTING = {"ours_n": "c_n", "unweighted": "none"}


@pytest.fixture(scope="module")
def seeded(tmp_path_factory):
    """ours_n and unweighted trained under seeds 2022 and 2023 (one epoch each); the seed tables in ``out``."""
    from pipeline.api import Workspace
    from stages.app import PIPELINE, SHIPPED_MANIFEST

    root = tmp_path_factory.mktemp("seeds")
    manifest = root / "tiny.yaml"
    # one test mesh in all six columns, no analytic shape: the fewest clouds that fill every column; a noisy training
    # cloud beside its clean twin, since on clean clouds c_n = c_s = 1 and Ours(N) would be the unweighted model
    manifest.write_text("datasets:\n  tiny:\n    kind: generated\n    points: 2000\n    pidx: 80\n    train: [torus]\n"
                        "    test: [d20]\n    analytic: []\n    train_noise: [0.0, 0.05]\n")
    ws = Workspace(PIPELINE, [SHIPPED_MANIFEST, manifest], root / "cache")
    common = ["--manifest", str(manifest), "--dataset", "tiny", "--cache", str(ws.cache.root), "--scheduler", "sync",
              *P]
    out = root / "out"
    assert main(["experiments", *common, "--run", "ours_n", "unweighted", "--seeds", "2", "--out", str(out)]) == 0
    return ws, common, out


def _store_values(ws, experiment):
    """seed -> (its Table 1 row {column: mean per-shape RMSE, "Average": their mean}, {shape: RMSE}), read from that
    seed's ``tables`` store without the report's code."""
    found = {}
    for seed in SEEDS:
        params = {**PARAMS, "train": {**PARAMS["train"], "seed": seed, "weighting": WEIGHTING[experiment]}}
        label = ws.open("train", "tiny", params=params).attrs["label"]
        tables = ws.open("tables", "tiny", params=params)
        attrs = tables.attrs
        per_shape = {attrs["shapes"][s]: float(values[0]) for m, s, values in
                     zip(tables["method"][:], tables["shape"][:], tables["metrics"][:]) if attrs["methods"][m] == label}
        row = {c: np.mean([v for shape, v in per_shape.items() if c in attrs["columns"][shape]]) for c in COLUMNS}
        row["Average"] = np.mean([row[c] for c in COLUMNS])
        found[seed] = (row, per_shape)
    return found


def test_seed_table_is_the_mean_and_std_of_each_seeds_table1_row(seeded):
    ws, _, out = seeded
    table = pd.read_csv(out / "seeds_table1.csv", index_col="experiment")
    # unweighted is Table 4's "+ neighbour-sin" and Figure 1 (B)'s A, ours_n its D: the same models, a row of each
    assert list(table.index) == ["ours_n", "unweighted", "t4_sin", "fig1_a", "fig1_d"]
    assert table.loc["fig1_a", "Average mean"] == table.loc["unweighted", "Average mean"]
    assert table.loc["fig1_d", "Average mean"] == table.loc["ours_n", "Average mean"]
    for name in WEIGHTING:
        values = _store_values(ws, name)
        assert table.loc[name, "seeds"] == 2 and table.loc[name, "seed_values"] == "2022 2023"
        assert values[SEEDS[0]][0]["Average"] != values[SEEDS[1]][0]["Average"]  # the seed changed the model
        for column in (*COLUMNS, "Average"):
            per_seed = [values[seed][0][column] for seed in SEEDS]
            assert table.loc[name, f"{column} mean"] == pytest.approx(np.mean(per_seed), abs=1e-3)
            assert table.loc[name, f"{column} std"] == pytest.approx(np.std(per_seed, ddof=1), abs=1e-3)
    assert (table.loc["t4_sin", "Average mean"], table.loc["t4_sin", "table"]) == (
        table.loc["unweighted", "Average mean"], "table4")
    md = (out / "seeds_table1.md").read_text()
    mean, std = table.loc["ours_n", "Average mean"], table.loc["ours_n", "Average std"]
    assert "| Ours(N) | table1 | 2 | " in md and f" {mean:.2f} ± {std:.2f} |" in md
    assert "Not trained under any of these seeds: ours_s." in md


def test_paired_intervals_are_paired_bootstrap_over_the_stores_shapes_and_seeds(seeded):
    ws, _, out = seeded
    pairs = pd.read_csv(out / "paired_intervals.csv")
    assert [tuple(p) for p in pairs[["first", "second"]].to_numpy()] == [("ours_n", "unweighted"),
                                                                         ("fig1_d", "fig1_a")]
    first, second = _store_values(ws, "ours_n"), _store_values(ws, "unweighted")
    shapes = list(first[SEEDS[0]][1])
    assert len(shapes) == 6
    a = np.array([[first[s][1][h] for h in shapes] for s in SEEDS])
    b = np.array([[second[s][1][h] for h in shapes] for s in SEEDS])
    assert np.abs(a - b).max() > 0.01  # the weighting changed the model: the pair is not trivially zero
    expected = paired_bootstrap(a, b)
    row = pairs.iloc[0]
    assert (row["seeds"], row["shapes"], row["seed_values"]) == (2, 6, "2022 2023")
    assert row["difference"] == pytest.approx((a - b).mean(), abs=1e-4)
    assert (row["low"], row["high"]) == pytest.approx((expected.low, expected.high), abs=1e-4)
    assert row["shown"] == expected.shown
    md = (out / "paired_intervals.md").read_text()
    verdict = "shown" if expected.shown else "not shown"
    assert f"| {expected.difference:+.2f} | [{expected.low:+.2f}, {expected.high:+.2f}] | {verdict} |" in md
    assert "No common trained seed: ours_s vs unweighted, t4_qstn vs t4_baseline, " in md


def test_listing_shows_each_experiment_under_each_seed(seeded, capsys):
    _, common, _ = seeded
    assert main(["experiments", *common, "--seeds", "3"]) == 0
    listing = {line.split()[0]: line for line in capsys.readouterr().out.splitlines()}
    assert "  trained 2022 2023; not trained 2024  " in listing["ours_n"]
    assert "  trained 2022 2023; not trained 2024  " in listing["t4_sin"]
    assert "  not trained 2022 2023 2024  " in listing["ours_s"]


def test_report_alone_is_one_seed_without_a_spread(seeded, tmp_path, capsys):
    ws, common, _ = seeded
    assert main(["experiments", *common, "--report", "--out", str(tmp_path)]) == 0
    assert "| Ours(N) | Ours (unweighted) | 1 | 6 |" in capsys.readouterr().out  # the intervals' table is printed
    table = pd.read_csv(tmp_path / "seeds_table1.csv", index_col="experiment")
    assert str(table.loc["ours_n", "seed_values"]) == "2022" and np.isnan(table.loc["ours_n", "Average std"])
    assert table.loc["ours_n", "Average mean"] == pytest.approx(_store_values(ws, "ours_n")[2022][0]["Average"],
                                                                abs=1e-3)
    assert " ± – |" in (tmp_path / "seeds_table1.md").read_text()


def test_seeds_count_up_from_the_given_train_seed_or_the_default():
    assert seed_values({}, 3) == [2022, 2023, 2024]
    assert seed_values({"train": {"seed": 7, "epochs": 1}}, 2) == [7, 8]


def test_only_the_seeds_both_rows_were_trained_under_are_paired():
    rng = np.random.default_rng(0)
    shapes = ["s0", "s1", "s2", "s3"]

    def run():
        return SeedRun(pd.Series(dtype=float), pd.Series(rng.uniform(5, 15, len(shapes)), index=shapes))

    runs = {"ours_n": {1: run(), 2: run()}, "unweighted": {2: run(), 3: run()}, "t4_qstn": {1: run()}}
    pairs = pair_intervals(runs, resamples=500)
    assert list(pairs["first"]) == ["ours_n"]  # t4_qstn has no t4_baseline, and there is no ours_s
    row = pairs.iloc[0]
    assert (row["seeds"], row["seed_values"], row["shapes"]) == (1, "2", 4)
    expected = paired_bootstrap(runs["ours_n"][2].per_shape.to_numpy()[None],
                                runs["unweighted"][2].per_shape.to_numpy()[None], resamples=500)
    assert (row["difference"], row["low"], row["high"]) == (expected.difference, expected.low, expected.high)


@pytest.mark.parametrize("extra, message", [
    (["--seeds", "0"], "argument --seeds: expected a whole number >= 1; got '0'"),
    (["--out", "elsewhere"], "--out is the folder of the seed tables: give --run with --seeds N, or --report"),
])
def test_bad_seed_options_are_one_line_setup_errors(tmp_path, capsys, extra, message):
    assert main(["experiments", "--dataset", "synth-mini", "--cache", str(tmp_path / "c"), *extra]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1
