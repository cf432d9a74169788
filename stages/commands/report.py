"""``normals report``: the paper's tables from the ``tables`` store of a dataset, under ``reports/<dataset>/``
(``--test``: one column block per test dataset, stages/commands/block_report.py). The tables and figures are made
by stages/commands/report_tables.py and report_figures.py, which the other reports share.

The ``tables`` stage (stages/dag/tables.py) keeps every test shape's per-method RMSE and PGP; a report plans the
``tables`` closure of the base setting together with the ``train`` closure of every distinct experiment setting (one
``Workspace.plan_many``: is it trained?), then the ``tables`` closure of each trained setting other than the base, runs
only what is missing and renders from those stores, so a second report with nothing changed computes nothing.
Figures carry a digest of what they were drawn from (a PNG text chunk) and are drawn again only when it changed.

- table1_unoriented / table2_oriented / table3_cnd (.md and .csv): one row per method, the dataset's columns
  (``stages.datasets.table_columns``: None, 0.12%, 0.6%, 1.2%, Striped, Gradient for the PCPNet protocol; the mean
  over a column's shapes of the per-shape RMSE) and Average (the mean of those columns), docs/method.md §1.3.
  Oriented rows (their identity says so, stages/normal_rows.py) are in Table 2 only, after the unoriented ones. The
  paper's quoted rows follow ours, marked ``(BLOCK, quoted)``: those of the dataset's ``paper_block``, else
  PCPNet's for a dataset with the six PCPNet columns.
- per_shape.csv: method, shape, column, rmse, oriented_rmse, cnd_rmse (read it with pandas'
  ``keep_default_na=False``: the column named ``None`` is a name, not a missing value).
- pgp.png: the PGP curve per column (mean over the column's shapes), one line per method, like the paper's Fig. 4.
- errors_<shape>.png: the points coloured by angle error for a few shapes.
"""
from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import pandas as pd

from pipeline.cli import Command, one_dataset, parse_overrides
from pipeline.errors import SetupError
from stages.commands.block_report import write_block_report
from stages.commands.named_experiments import (
    EXPERIMENTS,
    TABLE_TITLES,
    Experiment,
    experiment_settings,
    in_table,
    resolved_params,
    trained_experiments,
)
from stages.commands.report_figures import DIGEST_KEY, error_maps, figure_digest, plot_pgp, png_text
from stages.commands.report_tables import (
    TABLES,
    TITLES,
    combined_per_shape,
    evaluate_tables,
    markdown_table,
    paper_block,
    paper_table,
    per_shape_frame,
    table_rows,
    with_quoted,
)
from stages.datasets import COLUMNS, table_columns


def experiment_table(results: list[tuple[Experiment, str, pd.DataFrame]], columns: Sequence[str]) -> pd.DataFrame:
    """One row per (experiment, its model's label, its per-shape frame): that model's ``columns`` and Average, and
    the paper's quoted Average."""
    rows = []
    for experiment, label, per_shape in results:
        row = paper_table(per_shape[per_shape["method"] == label], "rmse", columns).iloc[0]
        rows.append(pd.Series({**row, "Average (PCPNet, quoted)": experiment.quoted}, name=experiment.title))
    return pd.DataFrame(rows)


def write_report(ws: Any, dataset: str | None, out: Path | None, params: dict, maps: int = 3,
                 scheduler: str = "threads", workers: int | None = None, experiments: bool = True) -> list[Path]:
    """Evaluate (or reuse) every test shape of ``dataset`` under ``params`` and, with ``experiments``, under each
    trained experiment, and write the tables and figures; returns the files."""
    name = ws.dataset_names([dataset] if dataset else None)[0]
    # one plan_many: the base setting's tables closure and every distinct experiment setting's train closure
    of, settings = experiment_settings(ws, name, params) if experiments else ({}, {})
    base_plan, *train_plans = ws.plan_many([name], [(["tables"], params)]
                                           + [(["train"], p) for p in settings.values()])
    base = evaluate_tables(ws, name, params, scheduler, workers, plan=base_plan)
    ran = any(item.action == "run" for item in base_plan)  # the checks' plans describe the cache before that run
    trained = (trained_experiments(ws, name, params, None if ran else dict(zip(settings, train_plans)))
               if experiments else [])
    untrained = [e.name for e in EXPERIMENTS.values() if e not in [t[0] for t in trained]] if experiments else []
    # the same parameters share one model: evaluate it once, and the base setting's is the base's
    evaluated = {resolved_params(ws, name, params): base}
    todo = {of[e.name]: settings[of[e.name]] for e, _ in trained if of[e.name] not in evaluated}
    for same, plan in zip(todo, ws.plan_many([name], [(["tables"], p) for p in todo.values()]) if todo else []):
        evaluated[same] = evaluate_tables(ws, name, todo[same], scheduler, workers, plan=plan)
    results = [(experiment, label, evaluated[of[experiment.name]]) for experiment, label in trained]
    folder = out or Path("reports") / name
    folder.mkdir(parents=True, exist_ok=True)
    sets = [base, *(r[2] for r in results if r[0].table == "table1")]
    per_shape, oriented = combined_per_shape([e.tables for e in sets])
    written = [folder / "per_shape.csv"]
    per_shape.to_csv(written[0], index=False, float_format="%.4f")
    view = ws.view(name)
    columns = table_columns(view)
    # a PCPNet-protocol benchmark that is none of the paper's is set beside the paper's PCPNet numbers
    block = paper_block(view) or ("PCPNet" if columns == COLUMNS else None)
    average = "the six columns" if len(columns) == 6 else f"its {len(columns)} columns"
    quoted = f" Rows marked quoted are the paper's numbers on the real {block} benchmark, not measured here." \
        if block else ""
    note = (f"Dataset `{name}` ({len(base.shapes)} test clouds), made by `normals report --dataset {name}`. "
            f"Each column is the mean of the per-shape RMSE over its list; Average is the mean of {average}.{quoted}")
    for table_name, metric in TABLES.items():
        table = with_quoted(paper_table(table_rows(per_shape, metric, oriented), metric, columns), table_name, block)
        table.to_csv(folder / f"{table_name}.csv", float_format="%.4f")
        (folder / f"{table_name}.md").write_text(markdown_table(table, TITLES[table_name], note))
        written += [folder / f"{table_name}.csv", folder / f"{table_name}.md"]
    for table_key, file_name in (("table4", "table4_ablation"), ("table5", "table5_sigma"),
                                 ("fig1", "fig1_strategies")):
        chosen = [(e, label, per_shape_frame(ev.tables)) for e, label, ev in results if e.table == table_key]
        if chosen:
            table = experiment_table(chosen, columns)
            table.to_csv(folder / f"{file_name}.csv", float_format="%.4f")
            missing = [e.name for e in in_table(table_key) if e.name in untrained]
            extra = f" Not trained: {', '.join(missing)}." if missing else ""
            (folder / f"{file_name}.md").write_text(markdown_table(table, TABLE_TITLES[table_key], note + extra))
            written += [folder / f"{file_name}.csv", folder / f"{file_name}.md"]
    title = f"{name}: PGP by column"
    pgp_digest = figure_digest("pgp", [e.key for e in sets], title)
    if png_text(folder / "pgp.png", DIGEST_KEY) != pgp_digest:
        plot_pgp([(None, [e.tables for e in sets], columns)], folder / "pgp.png", title, pgp_digest)
    written.append(folder / "pgp.png")
    written += error_maps(ws, name, base, folder, maps)
    if untrained:
        print(f"experiments not trained for these parameters (`normals experiments --run NAME` trains one): "
              f"{', '.join(untrained)}")
    return written


def _report_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--test", action="append", default=None, metavar="DATASET",
                        help="a block report: one column block per test dataset, in the order given (repeatable, "
                             "'all' for every one); instead of --dataset")
    parser.add_argument("--train", default=None, metavar="DATASET",
                        help="with --test: every block predicted by the network trained on DATASET under the same -p "
                             "(adds -p predict.model=DATASET); default: each test dataset's own")
    parser.add_argument("--out", type=Path, default=None,
                        help="folder (default reports/<dataset>; a block report reports/<train>-model, without "
                             "--train reports/blocks-<test>+<test>...)")
    parser.add_argument("--maps", type=int, default=3, help="error heat maps for this many shapes (of each block)")


def cmd_report(args: argparse.Namespace, ws: Any) -> int:
    compute = getattr(args, "scheduler", "threads"), getattr(args, "workers", None)
    if args.test is not None:
        if args.dataset is not None:
            raise SetupError("report: --dataset and --test exclude each other: a block report's datasets are its "
                             "--test datasets")
        files = write_block_report(ws, ws.dataset_names(args.test), args.train, args.out,
                                   parse_overrides(args.params), args.maps, *compute)
    elif args.train is not None:
        raise SetupError("report: --train names the model of a block report: give its datasets with --test")
    else:
        files = write_report(ws, one_dataset(ws, args.dataset, "report"), args.out, parse_overrides(args.params),
                             args.maps, *compute)
    table = next(f for f in files if f.name == "table1_unoriented.md")
    print(table.read_text())
    print(f"wrote {len(files)} files to {files[0].parent}")
    return 0


# it evaluates (and so may train) whatever the tables need; --dataset is one dataset's report (checked in
# cmd_report, since a block report takes --test instead)
COMMANDS = (Command("report", "the paper's tables, PGP curves and error maps from the evaluate stage", _report_args,
                    cmd_report, params=True, datasets="many", compute=True),)
