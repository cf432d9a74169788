"""Diagnostic: where a trained model's error lies, per test block, shape kind and column, against the PCA rows of
the same report and against the best of them per cloud (the k a plane fit would need, chosen by an oracle).

It reads committed ``per_shape.csv`` files (``normals report`` writes them), nothing else: the PCA rows (k = 18,
112, 450) come from the first model's file. A shape's kind is its registry category for synth (``smooth``,
``sharp``, ``thin``; stages/synth/shapes.py, stages/synth/analytic.py) and, for the public meshes block,
``MESH_KINDS``. For each block it also gives the model's Average and the Average it would have if no cloud were worse
than its oracle PCA, and which (kind, column) cells hold that excess; given two models or more, the first's
difference from the second per block with its paired bootstrap interval over the clouds.

    python benchmarks/gap_by_kind.py [--model CSV METHOD ...] [--block B] [--same B=AS ...] [--name N]
                                                                    # reports/benchmarks/N.json
"""
from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

import pandas as pd

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks._report import write_result  # noqa: E402
from stages.naming import parse_shape_name  # noqa: E402
from stages.ops.intervals import paired_bootstrap  # noqa: E402
from stages.synth.analytic import ANALYTIC_SHAPES  # noqa: E402
from stages.synth.shapes import SHAPES  # noqa: E402

PCA_ROWS = ("PCA (k=18)", "PCA (k=112)", "PCA (k=450)")
# The public meshes (../shared/data/meshes): CAD primitives, a CAD part with creases, and scans or models with
# detail finer than a 128-point patch at 100k points (the teapot's spout, handle and lid knob among them).
MESH_KINDS = {"sphere": "primitive", "cylinder": "primitive", "fandisk": "sharp", "armadillo": "detailed",
              "stanford-bunny": "detailed", "horse": "detailed", "teapot": "detailed"}
SYNTH_KINDS = {name: spec.category for name, spec in {**SHAPES, **ANALYTIC_SHAPES}.items()}
# No library shape is named as a public mesh, so one table serves every block (ridged-val's library shapes too).
KINDS = SYNTH_KINDS | MESH_KINDS
DEFAULT_MODELS = [("reports/synth-model-f512/per_shape.csv", "Ours(N) [cpu, frame of 512]"),
                  ("reports/synth-model/per_shape.csv", "Ours(N) [cpu]")]


def load_table(path: Path, block: str | None, same: dict[str, str] | None = None) -> pd.DataFrame:
    """A per_shape.csv; a one-dataset report's table, which has no ``dataset`` column, gets ``block`` as it (a
    ValueError without one). ``same`` renames blocks whose test clouds are another's ({"synth-ridged": "synth"}:
    a dataset that trains on other shapes but tests on synth's clouds), so that the two pair cloud by cloud."""
    table = pd.read_csv(path, keep_default_na=False)
    if "dataset" not in table:
        if block is None:
            raise ValueError(f"{path}: no dataset column; name its block with --block")
        table.insert(0, "dataset", block)
    if same:
        table["dataset"] = table["dataset"].replace(same)
    return table


def shape_base(shape: str) -> str:
    """The shape a test cloud is of: ``armadillo`` for ``armadillo100k_noise_white_1.00e-02`` (the PCPNet protocol's
    100k points, which both blocks use)."""
    return parse_shape_name(shape).base.removesuffix("100k")


def kind_of(block: str, shape: str) -> str:
    """The kind of test cloud ``shape`` (``armadillo100k_noise_white_1.00e-02``, say) of block ``block``; a
    ValueError names a shape no table knows."""
    base = shape_base(shape)
    if base not in KINDS:
        raise ValueError(f"{block}/{shape}: no kind for shape {base!r}")
    return KINDS[base]


def per_cloud(models: list[tuple[str, pd.DataFrame, str]]) -> pd.DataFrame:
    """One row per (block, shape, column): each model's RMSE under its label, the PCA rows of the first model's
    file, ``oracle`` (the least of them) and ``kind``. models: (label, per_shape table, method row)."""
    first = models[0][1]
    pca = first[first.method.isin(PCA_ROWS)].pivot_table(index=["dataset", "shape", "column"], columns="method",
                                                         values="rmse")
    frame = pca.assign(oracle=pca[list(PCA_ROWS)].min(axis=1))
    for label, table, method in models:
        rows = table[table.method == method].set_index(["dataset", "shape", "column"]).rmse
        if rows.empty:
            raise ValueError(f"no row {method!r} in the table of {label}")
        frame[label] = rows
    frame = frame.dropna(subset=[label for label, _, _ in models]).reset_index()
    frame["kind"] = [kind_of(block, shape) for block, shape in zip(frame.dataset, frame["shape"])]
    return frame


def gap_table(frame: pd.DataFrame, labels: list[str]) -> pd.DataFrame:
    """Means per (block, kind, column) of each model, the PCA rows and the oracle; ``gap`` the first model's mean
    minus the oracle's, ``n`` the clouds."""
    values = list(labels) + list(PCA_ROWS) + ["oracle"]
    means = frame.groupby(["dataset", "kind", "column"])[values].mean()
    means["gap"] = means[labels[0]] - means["oracle"]
    means["n"] = frame.groupby(["dataset", "kind", "column"]).size()
    return means.round(2)


def table_cells(table: pd.DataFrame) -> dict:
    """``gap_table``'s rows as the result's JSON: "block/kind/column" -> {value name: number}."""
    return {"/".join(index): {name: (int(v) if name == "n" else float(v)) for name, v in row.items()}
            for index, row in table.iterrows()}


def excess(frame: pd.DataFrame, label: str) -> dict:
    """Per block: ``label``'s Average (mean over columns of the per-column means), the Average with every cloud at
    most its oracle PCA, each (kind, column)'s share of the difference in degrees of Average (those of 0.05 or
    more) and ``by_shape``."""
    out = {}
    for block, rows in frame.groupby("dataset"):
        columns = rows.column.nunique()
        over = (rows[label] - rows.oracle).clip(lower=0)
        per_cloud_share = over / rows.groupby("column")[label].transform("size") / columns
        cells = per_cloud_share.groupby([rows.kind, rows.column]).sum().round(2)
        out[block] = {"average": round(float(rows.groupby("column")[label].mean().mean()), 2),
                      "average_at_most_oracle": round(float((rows[label] - over).groupby(rows.column).mean().mean()),
                                                      2),
                      "share_by_kind_and_column": {f"{k}/{c}": float(v) for (k, c), v in cells.items() if v >= 0.05},
                      "by_shape": by_shape(rows, label)}
    return out


def by_shape(rows: pd.DataFrame, label: str) -> dict:
    """Per base shape (its clouds of every column): the mean of ``label``'s RMSE and of the oracle PCA's."""
    means = rows.groupby(rows["shape"].map(shape_base))[[label, "oracle"]].mean().round(2)
    return {shape: {"model": float(row[label]), "oracle": float(row["oracle"])} for shape, row in means.iterrows()}


def paired(frame: pd.DataFrame, first: str, second: str) -> dict:
    """Per block: the mean over its clouds of ``first`` minus ``second`` with its 95% paired bootstrap interval
    (stages/ops/intervals.py, one seed)."""
    out = {}
    for block, rows in frame.groupby("dataset"):
        result = paired_bootstrap(rows[first].to_numpy()[None], rows[second].to_numpy()[None])
        out[block] = {"difference": round(result.difference, 2), "interval": [round(result.low, 2),
                                                                              round(result.high, 2)],
                      "shown": bool(result.shown), "clouds": len(rows)}
    return out


def model_labels(chosen: list[tuple[str, str]]) -> list[str]:
    """Each chosen (CSV, METHOD)'s label: its method row, followed by its file where two models share a method (two
    runs of one setting); a ValueError for a pair given twice."""
    if len(set(chosen)) < len(chosen):
        raise ValueError("the same --model CSV METHOD is given twice")
    methods = [method for _, method in chosen]
    return [f"{method} ({path})" if methods.count(method) > 1 else method for path, method in chosen]


def block_pair(text: str) -> tuple[str, str]:
    """``BLOCK=AS`` as (BLOCK, AS); argparse's one-line error for anything else."""
    block, sep, alias = text.partition("=")
    if not (sep and block and alias):
        raise argparse.ArgumentTypeError(f"{text!r} is not BLOCK=AS (e.g. synth-ridged=synth)")
    return block, alias


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", nargs=2, action="append", metavar=("CSV", "METHOD"),
                        help="a per_shape.csv and the method row of it to compare (first: also the PCA rows)")
    parser.add_argument("--block", help="the block of tables without a dataset column (one-dataset reports)")
    parser.add_argument("--name", default="gap_by_kind", help="the result's name: reports/benchmarks/NAME.json")
    parser.add_argument("--same", action="append", default=[], metavar="BLOCK=AS", type=block_pair,
                        help="block BLOCK tests AS's clouds: compare them as one block, named AS (repeatable)")
    args = parser.parse_args()
    same = dict(args.same)
    chosen = [tuple(pair) for pair in args.model] if args.model else DEFAULT_MODELS
    labels = model_labels(chosen)
    models = [(label, load_table(REPO / path, args.block, same), method)
              for label, (path, method) in zip(labels, chosen)]
    frame = per_cloud(models)
    table = gap_table(frame, labels)
    print(table.to_string(), file=sys.stderr)
    result = {"command": "python benchmarks/gap_by_kind.py " + shlex.join(sys.argv[1:]),
              "files": {label: path for label, (path, _) in zip(labels, chosen)}, "rmse_degrees": table_cells(table),
              "excess_over_oracle_pca": excess(frame, labels[0])}
    if len(labels) > 1:
        result["paired_first_minus_second"] = paired(frame, *labels[:2])
    write_result(args.name, result)


if __name__ == "__main__":
    main()
