"""``normals report``: the paper's tables from the ``tables`` store of a dataset, under ``reports/<dataset>/``
(``--test``: one column block per test dataset, stages/commands/block_report.py).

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
import hashlib
import struct
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from pipeline.cli import Command
from pipeline.errors import SetupError
from pipeline.keys import canonical_json
from stages.commands.experiments import (
    EXPERIMENTS,
    TABLE_TITLES,
    Experiment,
    experiment_settings,
    in_table,
    resolved_params,
    trained_experiments,
)
from stages.datasets import COLUMNS, table_columns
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
# the PNG text chunk a figure's input digest is kept in
DIGEST_KEY = "normals-inputs"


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


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def png_text(path: Path, keyword: str) -> str | None:
    """The value of the ``tEXt`` chunk ``keyword`` of the PNG file at ``path`` (None: no file, no such chunk)."""
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        return None
    offset = 8  # the PNG signature
    while offset + 8 <= len(data):
        length, kind = struct.unpack(">I4s", data[offset:offset + 8])
        body = data[offset + 8:offset + 8 + length]
        if kind == b"tEXt" and body.split(b"\0", 1)[0] == keyword.encode("latin-1"):
            return body.split(b"\0", 1)[1].decode("latin-1")
        if kind == b"IDAT":  # text chunks that matter come before the image data
            return None
        offset += 12 + length
    return None


def figure_digest(*inputs: Any) -> str:
    """sha256 of the canonical JSON of what a figure is drawn from (store keys, titles, choices)."""
    return hashlib.sha256(canonical_json(list(inputs)).encode()).hexdigest()


def plot_pgp(blocks: Sequence[tuple[str | None, list[Any], Sequence[str]]], path: Path, title: str,
             digest: str | None = None) -> None:
    """One row of subplots per block (its name, None for a single dataset's report; its ``tables`` stores; its
    columns): the mean PGP curve per column and method, a (shape, method) met in several of a block's stores drawn
    once. ``digest`` is kept in the file's text chunk ``DIGEST_KEY``."""
    plt = _pyplot()
    width = max(len(columns) for _, _, columns in blocks)
    fig, grid = plt.subplots(len(blocks), width, figsize=(3.2 * width, 3.2 * len(blocks)), sharey=True,
                             squeeze=False)
    for axes, (name, tables_sets, columns) in zip(grid, blocks):
        thresholds = tables_sets[0].attrs["thresholds"]
        pairs = [(t.attrs, t["method"], t["shape"], t["pgp"]) for t in tables_sets]
        for axis, column in zip(axes, columns):
            curves: dict[str, list[np.ndarray]] = {}
            seen: set[tuple[str, str]] = set()
            for attrs, method_ids, shape_ids, pgp in pairs:
                for m, s, curve in zip(method_ids, shape_ids, pgp):
                    shape, method = attrs["shapes"][s], attrs["methods"][m]
                    if column in attrs["columns"][shape] and (shape, method) not in seen:
                        seen.add((shape, method))
                        curves.setdefault(method, []).append(curve)
            for method, values in curves.items():
                axis.plot(thresholds, np.mean(values, axis=0), label=method)
            axis.set_title(column)
            axis.set_xlabel("angle threshold (degrees)")
            axis.grid(alpha=0.3)
        for axis in axes[len(columns):]:  # a block with fewer columns than the widest leaves its row's rest empty
            axis.set_visible(False)
        ylabel = "PGP (fraction of good points)"
        axes[0].set_ylabel(ylabel if name is None else f"{name}\n{ylabel}")
        axes[len(columns) - 1].legend(fontsize=7)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110, metadata={DIGEST_KEY: digest} if digest else None)
    plt.close(fig)


def plot_error_map(points: np.ndarray, errors: np.ndarray, path: Path, title: str, digest: str | None = None) -> None:
    """points (P,3) coloured by errors (P,) degrees, 0..45 clipped, seen from two sides."""
    plt = _pyplot()
    fig = plt.figure(figsize=(9, 4.2))
    for i, azim in enumerate((30, 210)):
        axis = fig.add_subplot(1, 2, i + 1, projection="3d")
        art = axis.scatter(*points.T, c=np.clip(errors, 0, 45), cmap="inferno", vmin=0, vmax=45, s=2)
        axis.view_init(elev=20, azim=azim)
        axis.set_axis_off()
        axis.set_box_aspect(np.ptp(points, axis=0) + 1e-9)
    fig.colorbar(art, ax=fig.axes, shrink=0.7, label="unoriented error (degrees)")
    fig.suptitle(title)
    fig.savefig(path, dpi=110, metadata={DIGEST_KEY: digest} if digest else None)
    plt.close(fig)


def experiment_table(results: list[tuple[Experiment, str, pd.DataFrame]], columns: Sequence[str]) -> pd.DataFrame:
    """One row per (experiment, its model's label, its per-shape frame): that model's ``columns`` and Average, and
    the paper's quoted Average."""
    rows = []
    for experiment, label, per_shape in results:
        row = paper_table(per_shape[per_shape["method"] == label], "rmse", columns).iloc[0]
        rows.append(pd.Series({**row, "Average (PCPNet, quoted)": experiment.quoted}, name=experiment.title))
    return pd.DataFrame(rows)


def error_maps(ws: Any, name: str, evaluated: Evaluated, folder: Path, maps: int,
               prefix: str = "errors_") -> list[Path]:
    """<prefix><shape>.png for the first ``maps`` test shapes: the second row's unoriented errors (the first when
    there is one row); a figure whose inputs are unchanged is not drawn again."""
    shapes = evaluated.shapes[:maps]
    if not shapes:
        return []
    keys = {(i.unit.stage, i.unit.member): i.key for i in evaluated.plan}
    attrs = evaluated.tables.attrs
    written, todo = [], []
    for shape in shapes:
        labels = [attrs["methods"][m] for m, s in zip(evaluated.tables["method"], evaluated.tables["shape"])
                  if attrs["shapes"][s] == shape]
        method = labels[min(1, len(labels) - 1)]
        path = folder / f"{prefix}{shape}.png"
        digest = figure_digest("errors", keys[("evaluate", shape)], keys[("source", shape)], method)
        written.append(path)
        if png_text(path, DIGEST_KEY) != digest:
            todo.append((shape, method, path, digest))
    if todo:
        # the lazy plan of the tables skips a missing intermediate store: these stores are targets now
        plan = ws.plan([name], only=["evaluate", "source"], params=evaluated.params)
        run_missing(ws, plan)
        stores = ws.open_many("evaluate", name, [t[0] for t in todo], plan=plan)
        sources = ws.open_many("source", name, [t[0] for t in todo], plan=plan)
        for shape, method, path, digest in todo:
            store, source = stores[shape], sources[shape]
            errors = store["unoriented"][store.attrs["methods"].index(method)]
            plot_error_map(source["points"][source["pidx"]], errors, path,
                           f"{shape}: {method}, RMSE {store.attrs['rmse'][method]:.2f}°", digest)
    return written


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
    from pipeline.cli import _one_dataset, parse_overrides

    compute = getattr(args, "scheduler", "threads"), getattr(args, "workers", None)
    if args.test is not None:
        from stages.commands.block_report import write_block_report

        if args.dataset is not None:
            raise SetupError("report: --dataset and --test exclude each other: a block report's datasets are its "
                             "--test datasets")
        files = write_block_report(ws, ws.dataset_names(args.test), args.train, args.out,
                                   parse_overrides(args.params), args.maps, *compute)
    elif args.train is not None:
        raise SetupError("report: --train names the model of a block report: give its datasets with --test")
    else:
        files = write_report(ws, _one_dataset(ws, args.dataset, "report"), args.out, parse_overrides(args.params),
                             args.maps, *compute)
    table = next(f for f in files if f.name == "table1_unoriented.md")
    print(table.read_text())
    print(f"wrote {len(files)} files to {files[0].parent}")
    return 0


# it evaluates (and so may train) whatever the tables need; --dataset is one dataset's report (checked in
# cmd_report, since a block report takes --test instead)
COMMANDS = (Command("report", "the paper's tables, PGP curves and error maps from the evaluate stage", _report_args,
                    cmd_report, params=True, datasets="many", compute=True),)
