"""What the report commands share about tables: the paper's quoted rows, a setting's ``tables`` store evaluated
(computing what is missing), its per-shape frame, and the paper's tables made from it (docs/method.md §1.3).

``normals report`` (stages/commands/report.py), its block form (block_report.py), the seed tables (seed_report.py),
the run summary and ``ship-model`` read their numbers through these, so each table is computed one way.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd

from pipeline.errors import SetupError
from stages.datasets import COLUMNS
from stages.normal_rows import Row
from stages.ops.metrics import category_mean, table_average

# The paper's numbers per benchmark (a dataset's ``paper_block``) and table, each row that benchmark's columns
# (PAPER_COLUMNS) then Average: docs/method.md §6, the seed's Tables 1 (PCPNet, FamousShape, SceneNN) and 2
# (PCPNet, FamousShape; `tab:1`, `tab:2`); Table 3 quotes only what docs/method.md §9.7 gives.
PAPER_COLUMNS = {"PCPNet": COLUMNS, "FamousShape": COLUMNS, "SceneNN": ("Clean", "Noise")}
QUOTED = {
    "PCPNet": {
        "table1_unoriented": {
            "Jet": [12.35, 12.84, 18.33, 27.68, 13.39, 13.13, 16.29],
            "PCA": [12.29, 12.87, 18.38, 27.52, 13.66, 12.81, 16.25],
            "SHS-Net": [3.95, 8.55, 16.13, 21.53, 4.91, 4.67, 9.96],
            "Ours(S)": [3.43, 8.38, 16.27, 21.59, 4.18, 4.10, 9.66],
            "Ours(N)": [3.42, 8.32, 16.22, 21.71, 4.10, 4.14, 9.65],
        },
        "table2_oriented": {
            "NeuralGF": [10.60, 18.30, 24.76, 33.45, 12.27, 12.85, 18.70],
            "Ours(N)": [6.76, 11.53, 24.64, 33.54, 7.91, 8.57, 15.49],
        },
        "table3_cnd": {
            "Ours(N)": [3.51, None, None, None, 4.32, 4.05, None],
        },
    },
    "FamousShape": {
        "table1_unoriented": {
            "Jet": [20.11, 20.57, 31.34, 45.19, 18.82, 18.69, 25.79],
            "PCA": [19.90, 20.60, 31.33, 45.00, 19.84, 18.54, 25.87],
            "SHS-Net": [7.41, 15.34, 29.33, 38.56, 7.74, 7.28, 17.61],
            "Ours(S)": [6.71, 15.07, 29.37, 39.30, 6.89, 6.65, 17.33],
            "Ours(N)": [6.62, 15.03, 29.25, 38.85, 6.86, 6.63, 17.21],
        },
        "table2_oriented": {
            "NeuralGF": [16.57, 19.28, 36.22, 50.27, 17.23, 17.38, 26.16],
            "Ours(N)": [10.37, 18.41, 36.43, 51.31, 11.13, 10.29, 22.99],
        },
    },
    "SceneNN": {
        "table1_unoriented": {
            "Jet": [15.17, 15.59, 15.38],
            "PCA": [15.93, 16.32, 16.12],
            "SHS-Net": [7.93, 12.40, 10.17],
            "Ours(S)": [7.42, 11.70, 9.56],
            "Ours(N)": [7.42, 11.81, 9.61],
        },
    },
}
TABLES = {"table1_unoriented": "rmse", "table2_oriented": "oriented_rmse", "table3_cnd": "cnd_rmse"}
TITLES = {"table1_unoriented": "Table 1: unoriented normal RMSE (degrees)",
          "table2_oriented": "Table 2: oriented normal RMSE after the global flip (degrees)",
          "table3_cnd": "Table 3: RMSE against the CND-corrected reference (degrees)"}


@dataclass
class Evaluated:
    """One parameter setting's results: its plan (what the report opens stores from), its ``tables`` store and the
    parameters they were planned under."""

    plan: list
    tables: Any
    params: dict = field(default_factory=dict)

    @property
    def key(self) -> str:
        return next(i.key for i in self.plan if i.unit.stage == "tables")

    @property
    def shapes(self) -> list[str]:
        return list(self.tables.attrs["shapes"])


def run_missing(ws: Any, plan: list, scheduler: str = "threads", workers: int | None = None) -> None:
    """Compute what ``plan`` has to run (every unit that does not need a failed one); one line if any failed."""
    if any(item.action == "run" for item in plan):
        report = ws.run(plan=plan, scheduler=scheduler, workers=workers, keep_going=True)
        if report.failures:
            first = report.failures[0]
            raise SetupError(f"cannot report: {len(report.failures)} units failed, e.g. {first.unit}: {first.error}")


def evaluate_tables(ws: Any, name: str, params: dict, scheduler: str = "threads",
                    workers: int | None = None, plan: list | None = None) -> Evaluated:
    """The ``tables`` store of dataset ``name`` under ``params``, computing what is missing; from ``plan`` (the
    ``tables`` closure's for ``params``) or one new plan."""
    plan = plan if plan is not None else ws.plan([name], only=["tables"], params=params)
    run_missing(ws, plan, scheduler, workers)
    return Evaluated(plan, ws.open_many("tables", name, params=params, plan=plan)[None], params)


def per_shape_frame(tables: Any) -> pd.DataFrame:
    """One row per (method, shape, column): rmse, oriented_rmse, cnd_rmse. tables: a ``tables`` store."""
    attrs = tables.attrs
    methods, shapes, columns = attrs["methods"], attrs["shapes"], attrs["columns"]
    rows = []
    for m, s, values in zip(tables["method"], tables["shape"], tables["metrics"]):
        shape = shapes[s]
        for column in columns[shape]:
            rows.append({"method": methods[m], "shape": shape, "column": column,
                         **dict(zip(attrs["metrics"], values.tolist()))})
    return pd.DataFrame(rows, columns=["method", "shape", "column", *TABLES.values()])


def oriented_methods(tables: Any) -> set[str]:
    """The labels of a ``tables`` store's oriented rows."""
    return {label for label, row in zip(tables.attrs["methods"], tables.attrs["rows"]) if Row.from_json(row).oriented}


def combined_per_shape(tables_sets: Sequence[Any]) -> tuple[pd.DataFrame, set[str]]:
    """The per-shape frames of ``tables`` stores as one (a (method, shape, column) met in several once), the
    unoriented rows first; and the labels of its oriented rows."""
    per_shape = pd.concat([per_shape_frame(t) for t in tables_sets], ignore_index=True).drop_duplicates(
        ["method", "shape", "column"])
    oriented = set().union(*(oriented_methods(t) for t in tables_sets))
    is_oriented = per_shape["method"].isin(oriented)
    return pd.concat([per_shape[~is_oriented], per_shape[is_oriented]], ignore_index=True), oriented


def table_rows(per_shape: pd.DataFrame, metric: str, oriented: set[str]) -> pd.DataFrame:
    """The rows of ``per_shape`` a table of ``metric`` shows: orienting changes no unoriented or CND error, so the
    oriented rows (labels ``oriented``) are in Table 2 alone."""
    return per_shape if metric == "oriented_rmse" else per_shape[~per_shape["method"].isin(oriented)]


def paper_table(per_shape: pd.DataFrame, metric: str, columns: Sequence[str] = COLUMNS) -> pd.DataFrame:
    """Methods x (``columns``, Average): the mean per-shape ``metric`` of each column, and their mean (NaN where a
    column has no shape of the method)."""
    columns = list(columns)
    out = {}
    for method, rows in per_shape.groupby("method", sort=False):
        values = {}
        for column in columns:
            chosen = rows[rows["column"] == column]
            if len(chosen):
                values[column] = category_mean(dict(zip(chosen["shape"], chosen[metric])))
        row = {c: values.get(c, np.nan) for c in columns}
        row["Average"] = table_average(values, expected=columns) if len(values) == len(columns) else np.nan
        out[method] = row
    return pd.DataFrame.from_dict(out, orient="index", columns=[*columns, "Average"])


def paper_block(view: Any) -> str | None:
    """Which of the paper's benchmarks (a key of QUOTED) a dataset is: its manifest entry's ``paper_block``."""
    return view.entry.model.paper_block


def quoted_rows(table_name: str, block: str | None, columns: Sequence[str], label: str) -> pd.DataFrame:
    """The paper's rows of ``table_name`` on benchmark ``block`` (none when None) as ``columns`` and Average (NaN
    where the paper gives no number); ``label`` formats a row name from ``method`` and ``block``."""
    rows = QUOTED[block].get(table_name, {}) if block else {}
    quoted = pd.DataFrame.from_dict({label.format(method=m, block=block): v for m, v in rows.items()}, orient="index",
                                    columns=[*PAPER_COLUMNS.get(block, ()), "Average"], dtype=float)
    return quoted.reindex(columns=[*columns, "Average"])


def with_quoted(table: pd.DataFrame, name: str, block: str | None) -> pd.DataFrame:
    """``table`` (methods x its columns, Average) and under it the paper's rows of ``name`` on ``block``, marked
    ``(BLOCK, quoted)``."""
    return pd.concat([table, quoted_rows(name, block, table.columns[:-1], "{method} ({block}, quoted)")])


def markdown_table(table: pd.DataFrame, title: str, note: str) -> str:
    # a block table's two-level header (dataset, column) becomes one header row of "dataset/column" cells
    names = [c if isinstance(c, str) else "/".join(c) for c in table.columns]
    header = "| method | " + " | ".join(names) + " |"
    lines = [f"# {title}", "", note, "", header, "|---" * (len(table.columns) + 1) + "|"]
    for method, row in table.iterrows():
        cells = ["–" if pd.isna(v) else f"{v:.2f}" for v in row]
        lines.append(f"| {method} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
