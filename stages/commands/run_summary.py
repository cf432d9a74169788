"""What ``normals run`` shows when it is done: for each dataset whose tables the run built, Table 1 (unoriented
RMSE in degrees) of the rows that exist, and the report's files for the run's parameters (Tables 1-3, per-shape
errors, the PGP figure) written where ``normals report`` writes them. Named experiments and error maps stay
``normals report``'s."""
from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import pandas as pd

from pipeline.stage import RunSummary
from stages.commands.report import write_report
from stages.commands.report_tables import oriented_methods, paper_table, per_shape_frame
from stages.datasets import table_columns


def summarise_run(ws: Any, plan: list, params: Mapping[str, Mapping[str, Any]]) -> RunSummary:
    """The run's result: ``plan``'s datasets that have a ``tables`` unit, each with its Table 1 on the screen."""
    datasets = sorted({item.unit.dataset for item in plan if item.unit.stage == "tables"})
    texts, files, data = [], [], {}
    for name in datasets:
        written = write_report(ws, name, None, dict(params), maps=0, experiments=False)
        tables = ws.open_many("tables", name, params=dict(params))[None]
        per_shape = per_shape_frame(tables)
        view = ws.view(name)
        table = paper_table(per_shape[~per_shape["method"].isin(oriented_methods(tables))], "rmse",
                            table_columns(view))
        texts.append(f"{name}: unoriented normal RMSE (degrees; lower is better), "
                     f"{len(tables.attrs['shapes'])} test clouds\n" + screen_table(table))
        if not any(item.unit.stage == "predict" and item.unit.dataset == name for item in plan):
            texts.append(f"{name} has no training shapes, so no network row: -p predict.model=DATASET predicts it "
                         f"with DATASET's network")
        files += [f for f in written if f.suffix in (".md", ".png")]
        data[name] = {method: {column: (None if pd.isna(v) else round(float(v), 4)) for column, v in row.items()}
                      for method, row in table.iterrows()}
    if files:
        texts.append("tables and figures (`normals report` adds the named experiments and error maps):")
    return RunSummary("\n\n".join(texts), tuple(Path(f) for f in files), data)


def screen_table(table: pd.DataFrame) -> str:
    """A table (methods x columns) as aligned text, two decimals, "–" where a column has no value."""
    return table.to_string(float_format=lambda v: f"{v:.2f}", na_rep="–")
