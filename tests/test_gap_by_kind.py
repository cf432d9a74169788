"""benchmarks/gap_by_kind.py: its committed result comes back from the committed per-shape tables, its oracle and
excess follow their definitions on a hand-sized table, and a shape without a kind or a malformed --same pair is
refused."""
import argparse
import json
from pathlib import Path

import pandas as pd
import pytest

from benchmarks.gap_by_kind import (
    DEFAULT_MODELS,
    PCA_ROWS,
    block_pair,
    excess,
    gap_table,
    kind_of,
    load_table,
    model_labels,
    paired,
    per_cloud,
    table_cells,
)

REPO = Path(__file__).resolve().parents[1]


def _models(chosen):
    return [(method, load_table(REPO / path, None), method) for path, method in chosen]


def test_the_committed_result_regenerates_from_the_committed_tables():
    committed = json.loads((REPO / "reports/benchmarks/gap_by_kind.json").read_text())
    chosen = [(path, method) for method, path in committed["files"].items()]
    assert chosen == DEFAULT_MODELS
    frame = per_cloud(_models(chosen))
    assert table_cells(gap_table(frame, [method for _, method in chosen])) == committed["rmse_degrees"]
    assert excess(frame, chosen[0][1]) == committed["excess_over_oracle_pca"]
    assert paired(frame, chosen[0][1], chosen[1][1]) == committed["paired_first_minus_second"]
    # every block's clouds are counted once per column: synth 108, meshes 42
    assert frame.groupby("dataset").size().to_dict() == {"meshes": 42, "synth": 108}


def _table(model: list[float]) -> pd.DataFrame:
    """Two sphere clouds in two columns: PCA k=18 / 112 / 450 rows 1, 2, 3 apart from one cloud's k=450 of 0.5."""
    rows = []
    for i, (shape, column) in enumerate([("sphere100k", "None"), ("cylinder100k", "None"),
                                         ("sphere100k_ddist_minmax", "Gradient"),
                                         ("cylinder100k_ddist_minmax", "Gradient")]):
        for k, method in enumerate(PCA_ROWS):
            rows.append(("meshes", method, shape, column, 0.5 if (i, k) == (0, 2) else float(k + 1)))
        rows.append(("meshes", "net", shape, column, model[i]))
    return pd.DataFrame(rows, columns=["dataset", "method", "shape", "column", "rmse"])


def test_oracle_and_excess_follow_their_definitions():
    table = _table([0.25, 3.0, 1.0, 5.0])
    frame = per_cloud([("net", table, "net")])
    assert frame.set_index("shape").oracle.to_dict() == {"sphere100k": 0.5, "cylinder100k": 1.0,
                                                         "sphere100k_ddist_minmax": 1.0,
                                                         "cylinder100k_ddist_minmax": 1.0}
    assert set(frame.kind) == {"primitive"}
    # Average (0.25 + 3) / 2 and (1 + 5) / 2 -> 2.31; at most the oracle: (0.25 + 1) / 2 and (1 + 1) / 2 -> 0.81;
    # the excess 2 of None's cylinder and 4 of Gradient's, each over 2 clouds and 2 columns: 0.5 and 1.0
    assert excess(frame, "net") == {"meshes": {"average": 2.31, "average_at_most_oracle": 0.81,
                                               "share_by_kind_and_column": {"primitive/Gradient": 1.0,
                                                                            "primitive/None": 0.5},
                                               "by_shape": {"cylinder": {"model": 4.0, "oracle": 1.0},
                                                            "sphere": {"model": 0.62, "oracle": 0.75}}}}
    gaps = gap_table(frame, ["net"])
    assert gaps.loc[("meshes", "primitive", "None"), "gap"] == pytest.approx(1.625 - 0.75, abs=0.01)


def test_a_shape_without_a_kind_is_refused():
    assert kind_of("synth", "d20100k_noise_white_1.00e-02") == "sharp"
    assert kind_of("ridged-val", "scalloped_prism100k") == "sharp"  # a library shape in a block not named synth*
    assert kind_of("meshes", "teapot100k") == "detailed"
    with pytest.raises(ValueError, match=r"meshes/dragon100k: no kind for shape 'dragon'"):
        kind_of("meshes", "dragon100k")


def test_a_one_dataset_table_needs_its_block_named(tmp_path):
    path = tmp_path / "per_shape.csv"
    _table([1.0] * 4).drop(columns="dataset").to_csv(path, index=False)
    with pytest.raises(ValueError, match=r"per_shape.csv: no dataset column; name its block with --block"):
        load_table(path, None)
    assert set(load_table(path, "meshes").dataset) == {"meshes"}


def test_a_block_that_tests_anothers_clouds_pairs_with_it(tmp_path):
    path = tmp_path / "per_shape.csv"
    _table([1.0, 3.0, 2.0, 4.0]).assign(dataset="synth-ridged").to_csv(path, index=False)
    assert set(load_table(path, None, {"synth-ridged": "synth"}).dataset) == {"synth"}
    assert set(load_table(path, None, {"other": "synth"}).dataset) == {"synth-ridged"}


def test_two_runs_of_one_setting_are_told_apart_by_their_files():
    chosen = [("a/per_shape.csv", "net"), ("b/per_shape.csv", "net"), ("a/per_shape.csv", "other")]
    labels = model_labels(chosen)
    assert labels == ["net (a/per_shape.csv)", "net (b/per_shape.csv)", "other"]
    first, second = _table([1.0, 3.0, 2.0, 4.0]), _table([2.0, 2.0, 2.0, 2.0])
    frame = per_cloud([(labels[0], first, "net"), (labels[1], second, "net")])
    # the first minus the second per cloud: -1, +1, 0, +2 -> mean 0.5
    assert paired(frame, labels[0], labels[1])["meshes"]["difference"] == 0.5
    with pytest.raises(ValueError, match="given twice"):
        model_labels([("a/per_shape.csv", "net"), ("a/per_shape.csv", "net")])


def test_a_block_pair_is_read_and_a_malformed_one_refused_in_one_line():
    assert block_pair("synth-ridged=synth") == ("synth-ridged", "synth")
    for text in ("synth-ridged", "=synth", "synth-ridged="):
        with pytest.raises(argparse.ArgumentTypeError, match="is not BLOCK=AS"):
            block_pair(text)
