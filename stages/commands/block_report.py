"""``normals report --test B --test C [--train A]``: Tables 1-3, per_shape.csv and the PGP figure with one column
block per test dataset, the layout of the paper's Tables 1 and 2 (PCPNet, FamousShape and SceneNN side by side).

- Every test dataset is evaluated under the command's ``-p``, and with ``--train A`` under ``-p predict.model=A``
  as well: its network rows are then A's network's, with the labels they have on A, so a row lines up across
  blocks. Without ``--train`` each dataset uses its own parameters (its manifest's ``predict.model``, else its own
  network). One plan covers every block's ``tables`` closure and what is missing runs once.
- table1_unoriented / table2_oriented / table3_cnd (.md, .csv): one row per method; per test dataset its own
  columns (``stages.datasets.table_columns``) then Average, the mean of that block's columns. The csv has a
  two-level header (dataset, column), the markdown one header row of ``dataset/column`` cells. A row absent from a
  block (a method not evaluated there) is empty there. The paper's rows, marked ``(quoted)``, are filled in only in
  the block of a dataset whose manifest entry names its ``paper_block``.
- per_shape.csv: the column ``dataset``, then a single report's columns; a dataset's rows are its own report's.
- pgp.png: one row of subplots per test dataset, its columns across; errors_<dataset>_<shape>.png: error maps.
"""
from __future__ import annotations

import json
import shlex
from pathlib import Path
from typing import Any

import pandas as pd

from pipeline.errors import SetupError
from stages.commands.report_figures import DIGEST_KEY, error_maps, figure_digest, plot_pgp, png_text
from stages.commands.report_tables import (
    TABLES,
    TITLES,
    Evaluated,
    combined_per_shape,
    markdown_table,
    paper_block,
    paper_table,
    quoted_rows,
    run_missing,
    table_rows,
)
from stages.datasets import table_columns


def evaluate_blocks(ws: Any, tests: list[str], params: dict, scheduler: str = "threads",
                    workers: int | None = None) -> dict[str, Evaluated]:
    """dataset -> its ``tables`` store under ``params`` (and the part of the plan that is its own), from one plan
    of every test dataset's ``tables`` closure, computing what is missing in one run."""
    plan = ws.plan(tests, only=["tables"], params=params)
    run_missing(ws, plan, scheduler, workers)
    return {name: Evaluated([i for i in plan if i.unit.dataset == name],
                            ws.open_many("tables", name, params=params, plan=plan)[None], params) for name in tests}


def block_table(frames: dict[str, tuple[pd.DataFrame, set[str]]], metric: str, table_name: str,
                columns: dict[str, tuple[str, ...]], blocks: dict[str, str | None]) -> pd.DataFrame:
    """Methods x (dataset, column): per dataset (its per-shape frame and oriented labels, ``frames``) its
    ``columns`` and Average; the measured rows (unoriented before oriented, each in first-seen order over the
    blocks), then the paper's rows of each dataset's benchmark (``blocks``), empty in the other blocks."""
    measured = {name: paper_table(table_rows(rows, metric, oriented), metric, columns[name])
                for name, (rows, oriented) in frames.items()}
    quoted = {name: quoted_rows(table_name, blocks[name], columns[name], "{method} (quoted)") for name in frames}
    oriented = set().union(*(o for _, o in frames.values()))
    seen = list(dict.fromkeys(label for table in measured.values() for label in table.index))
    order = ([label for label in seen if label not in oriented] + [label for label in seen if label in oriented]
             + list(dict.fromkeys(label for table in quoted.values() for label in table.index)))
    return pd.concat({name: pd.concat([measured[name], quoted[name]]).reindex(order) for name in frames}, axis=1,
                     names=["dataset", "column"])


def _command(tests: list[str], train: str | None, params: dict) -> str:
    """The command line that makes this report (``params`` as given, without what ``--train`` adds); a value is
    written as JSON, which ``-p`` reads as the same YAML value."""
    pairs = [f"{stage}.{name}={value if isinstance(value, str) else json.dumps(value)}"
             for stage, values in params.items() for name, value in values.items()]
    return " ".join(["normals report", *([f"--train {train}"] if train else []), *(f"--test {t}" for t in tests),
                     *(f"-p {shlex.quote(pair)}" for pair in pairs)])


def _model_phrase(ws: Any, name: str, params: dict) -> str:
    """Which network predicts ``name``'s rows under ``params`` (a ``-p`` wins over the dataset's manifest)."""
    model = params.get("predict", {}).get("model") or ws.view(name).entry.params.get("predict", {}).get("model")
    return f"the network trained on `{model}`" if model and model != name else "its own trained network"


def write_block_report(ws: Any, tests: list[str], train: str | None, out: Path | None, params: dict, maps: int = 3,
                       scheduler: str = "threads", workers: int | None = None) -> list[Path]:
    """Evaluate (or reuse) every test shape of each of ``tests`` under ``params`` (with ``train``: under
    ``predict.model = train`` too) and write the block tables and figures; returns the files."""
    tests = list(dict.fromkeys(tests))
    given = params.get("predict", {}).get("model")
    evaluated_params = params
    if train is not None:
        ws.view(train)  # an unknown dataset fails here, in one line, before anything is planned
        if given is not None and given != train:
            raise SetupError(f"report: --train {train} and -p predict.model={given} name two models; give one")
        evaluated_params = {**params, "predict": {**params.get("predict", {}), "model": train}}
    evaluated = evaluate_blocks(ws, tests, evaluated_params, scheduler, workers)
    views = {name: ws.view(name) for name in tests}
    columns = {name: table_columns(view) for name, view in views.items()}
    blocks = {name: paper_block(view) for name, view in views.items()}
    folder = out or Path("reports") / (f"{train}-model" if train else "blocks-" + "+".join(tests))
    folder.mkdir(parents=True, exist_ok=True)
    frames = {name: combined_per_shape([e.tables]) for name, e in evaluated.items()}
    per_shape = pd.concat([rows.assign(dataset=name) for name, (rows, _) in frames.items()], ignore_index=True)
    per_shape = per_shape[["dataset", *(c for c in per_shape.columns if c != "dataset")]]
    written = [folder / "per_shape.csv"]
    per_shape.to_csv(written[0], index=False, float_format="%.4f")
    described = "; ".join(f"`{name}` ({len(e.shapes)} test clouds, {_model_phrase(ws, name, evaluated_params)}"
                          + (f", the paper's {blocks[name]} block)" if blocks[name] else ")")
                          for name, e in evaluated.items())
    note = (f"One column block per test dataset: {described}. Made by `{_command(tests, train, params)}`. "
            "Each column is the mean of the per-shape RMSE over its list; a block's Average is the mean of that "
            "block's columns. Rows marked quoted are the paper's numbers on the real benchmark a block names, not "
            "measured here; a block without one has none.")
    for table_name, metric in TABLES.items():
        table = block_table(frames, metric, table_name, columns, blocks)
        table.to_csv(folder / f"{table_name}.csv", float_format="%.4f")
        (folder / f"{table_name}.md").write_text(markdown_table(table, TITLES[table_name], note))
        written += [folder / f"{table_name}.csv", folder / f"{table_name}.md"]
    title = f"PGP by column: {', '.join(tests)}" + (f" (the network trained on {train})" if train else "")
    digest = figure_digest("pgp-blocks", [[name, e.key, columns[name]] for name, e in evaluated.items()], title)
    if png_text(folder / "pgp.png", DIGEST_KEY) != digest:
        plot_pgp([(name, [e.tables], columns[name]) for name, e in evaluated.items()], folder / "pgp.png", title,
                 digest)
    written.append(folder / "pgp.png")
    for name, e in evaluated.items():
        written += error_maps(ws, name, e, folder, maps, prefix=f"errors_{name}_")
    return written
