"""``normals report``: the paper's tables from the ``tables`` store of a dataset, under ``reports/<dataset>/``.

The ``tables`` stage (stages/dag/tables.py) keeps every test shape's per-method RMSE and PGP; a report plans the
``tables`` closure of the base setting together with the ``train`` closure of every distinct experiment setting (one
``Workspace.plan_many``: is it trained?), then the ``tables`` closure of each trained setting other than the base, runs
only what is missing and renders from those stores, so a second report with nothing changed computes nothing.
Figures carry a digest of what they were drawn from (a PNG text chunk) and are drawn again only when it changed.

- table1_unoriented / table2_oriented / table3_cnd (.md and .csv): one row per method, the columns None, 0.12%,
  0.6%, 1.2%, Striped, Gradient (the mean over a column's shapes of the per-shape RMSE) and Average (the mean of
  the six), docs/method.md §1.3. Oriented rows (their identity says so, stages/normal_rows.py) are in Table 2 only,
  after the unoriented ones. The paper's quoted rows follow ours, marked ``(PCPNet, quoted)``.
- per_shape.csv: method, shape, column, rmse, oriented_rmse, cnd_rmse (read it with pandas'
  ``keep_default_na=False``: the column named ``None`` is a name, not a missing value).
- pgp.png: the PGP curve per column (mean over the column's shapes), one line per method, like the paper's Fig. 4.
- errors_<shape>.png: the points coloured by angle error for a few shapes.
"""
from __future__ import annotations

import argparse
import hashlib
import struct
from dataclasses import dataclass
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
from stages.datasets import COLUMNS
from stages.normal_rows import Row
from stages.ops.metrics import category_mean, table_average

# docs/method.md §6 (seed Tables 1 and 2, PCPNet); Table 3 quotes only what §9.7 gives.
QUOTED = {
    "table1_unoriented": {
        "Jet (PCPNet, quoted)": [12.35, 12.84, 18.33, 27.68, 13.39, 13.13, 16.29],
        "PCA (PCPNet, quoted)": [12.29, 12.87, 18.38, 27.52, 13.66, 12.81, 16.25],
        "SHS-Net (PCPNet, quoted)": [3.95, 8.55, 16.13, 21.53, 4.91, 4.67, 9.96],
        "Ours(S) (PCPNet, quoted)": [3.43, 8.38, 16.27, 21.59, 4.18, 4.10, 9.66],
        "Ours(N) (PCPNet, quoted)": [3.42, 8.32, 16.22, 21.71, 4.10, 4.14, 9.65],
    },
    "table2_oriented": {
        "NeuralGF (PCPNet, quoted)": [10.60, 18.30, 24.76, 33.45, 12.27, 12.85, 18.70],
        "Ours(N) (PCPNet, quoted)": [6.76, 11.53, 24.64, 33.54, 7.91, 8.57, 15.49],
    },
    "table3_cnd": {
        "Ours(N) (PCPNet, quoted)": [3.51, None, None, None, 4.32, 4.05, None],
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
    """One parameter setting's results: its plan (what the report opens stores from) and its ``tables`` store."""

    plan: list
    tables: Any

    @property
    def key(self) -> str:
        return next(i.key for i in self.plan if i.unit.stage == "tables")

    @property
    def shapes(self) -> list[str]:
        return list(self.tables.attrs["shapes"])


def evaluate_tables(ws: Any, name: str, params: dict, scheduler: str = "threads",
                    workers: int | None = None, plan: list | None = None) -> Evaluated:
    """The ``tables`` store of dataset ``name`` under ``params``, computing what is missing; from ``plan`` (the
    ``tables`` closure's for ``params``) or one new plan."""
    plan = plan if plan is not None else ws.plan([name], only=["tables"], params=params)
    if any(item.action == "run" for item in plan):
        report = ws.run(plan=plan, scheduler=scheduler, workers=workers, keep_going=True)
        if report.failures:
            first = report.failures[0]
            raise SetupError(f"cannot report: {len(report.failures)} units failed, e.g. {first.unit}: {first.error}")
    return Evaluated(plan, ws.open_many("tables", name, params=params, plan=plan)[None])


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


def paper_table(per_shape: pd.DataFrame, metric: str) -> pd.DataFrame:
    """Methods x (the six columns, Average): the mean per-shape ``metric`` of each column, and their mean."""
    out = {}
    for method, rows in per_shape.groupby("method", sort=False):
        values = {}
        for column in COLUMNS:
            chosen = rows[rows["column"] == column]
            if len(chosen):
                values[column] = category_mean(dict(zip(chosen["shape"], chosen[metric])))
        row = {c: values.get(c, np.nan) for c in COLUMNS}
        row["Average"] = table_average(values, expected=COLUMNS) if len(values) == len(COLUMNS) else np.nan
        out[method] = row
    return pd.DataFrame.from_dict(out, orient="index", columns=[*COLUMNS, "Average"])


def with_quoted(table: pd.DataFrame, name: str) -> pd.DataFrame:
    quoted = pd.DataFrame.from_dict(QUOTED[name], orient="index", columns=[*COLUMNS, "Average"], dtype=float)
    return pd.concat([table, quoted])


def _markdown(table: pd.DataFrame, title: str, note: str) -> str:
    header = "| method | " + " | ".join(table.columns) + " |"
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


def plot_pgp(tables_sets: list[Any], path: Path, title: str, digest: str | None = None) -> None:
    """The mean PGP curve per column and method of ``tables`` stores; a (shape, method) met in several sets is drawn
    once. ``digest`` is kept in the file's text chunk ``DIGEST_KEY``."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(COLUMNS), figsize=(3.2 * len(COLUMNS), 3.2), sharey=True)
    thresholds = tables_sets[0].attrs["thresholds"]
    pairs = [(t.attrs, t["method"], t["shape"], t["pgp"]) for t in tables_sets]
    for axis, column in zip(axes, COLUMNS):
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
    axes[0].set_ylabel("PGP (fraction of good points)")
    axes[-1].legend(fontsize=7)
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


def experiment_table(results: list[tuple[Experiment, str, pd.DataFrame]]) -> pd.DataFrame:
    """One row per (experiment, its model's label, its per-shape frame): that model's columns and Average, and the
    paper's quoted Average."""
    rows = []
    for experiment, label, per_shape in results:
        row = paper_table(per_shape[per_shape["method"] == label], "rmse").iloc[0]
        rows.append(pd.Series({**row, "Average (PCPNet, quoted)": experiment.quoted}, name=experiment.title))
    return pd.DataFrame(rows)


def _error_maps(ws: Any, name: str, evaluated: Evaluated, folder: Path, maps: int) -> list[Path]:
    """errors_<shape>.png for the first ``maps`` test shapes: the second row's unoriented errors (the first when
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
        path = folder / f"errors_{shape}.png"
        digest = figure_digest("errors", keys[("evaluate", shape)], keys[("source", shape)], method)
        written.append(path)
        if png_text(path, DIGEST_KEY) != digest:
            todo.append((shape, method, path, digest))
    if todo:
        stores = ws.open_many("evaluate", name, [t[0] for t in todo], plan=evaluated.plan)
        sources = ws.open_many("source", name, [t[0] for t in todo], plan=evaluated.plan)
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
    per_shape = pd.concat([per_shape_frame(e.tables) for e in sets], ignore_index=True).drop_duplicates(
        ["method", "shape", "column"])
    oriented = per_shape["method"].isin(set().union(*(oriented_methods(e.tables) for e in sets)))
    unoriented_rows = per_shape[~oriented]
    per_shape = pd.concat([unoriented_rows, per_shape[oriented]], ignore_index=True)  # unoriented rows first
    written = [folder / "per_shape.csv"]
    per_shape.to_csv(written[0], index=False, float_format="%.4f")
    note = (f"Dataset `{name}` ({len(base.shapes)} test clouds), made by `normals report --dataset {name}`. "
            "Each column is the mean of the per-shape RMSE over its list; Average is the mean of the six columns. "
            "Rows marked quoted are the paper's numbers on the real PCPNet benchmark, not measured here.")
    for table_name, metric in TABLES.items():
        # orienting changes no unoriented or CND error, so the oriented rows appear in Table 2 alone
        rows = per_shape if metric == "oriented_rmse" else unoriented_rows
        table = with_quoted(paper_table(rows, metric), table_name)
        table.to_csv(folder / f"{table_name}.csv", float_format="%.4f")
        (folder / f"{table_name}.md").write_text(_markdown(table, TITLES[table_name], note))
        written += [folder / f"{table_name}.csv", folder / f"{table_name}.md"]
    for table_key, file_name in (("table4", "table4_ablation"), ("table5", "table5_sigma")):
        chosen = [(e, label, per_shape_frame(ev.tables)) for e, label, ev in results if e.table == table_key]
        if chosen:
            table = experiment_table(chosen)
            table.to_csv(folder / f"{file_name}.csv", float_format="%.4f")
            missing = [e.name for e in in_table(table_key) if e.name in untrained]
            extra = f" Not trained: {', '.join(missing)}." if missing else ""
            (folder / f"{file_name}.md").write_text(_markdown(table, TABLE_TITLES[table_key], note + extra))
            written += [folder / f"{file_name}.csv", folder / f"{file_name}.md"]
    title = f"{name}: PGP by column"
    pgp_digest = figure_digest("pgp", [e.key for e in sets], title)
    if png_text(folder / "pgp.png", DIGEST_KEY) != pgp_digest:
        plot_pgp([e.tables for e in sets], folder / "pgp.png", title, pgp_digest)
    written.append(folder / "pgp.png")
    written += _error_maps(ws, name, base, folder, maps)
    if untrained:
        print(f"experiments not trained for these parameters (`normals experiments --run NAME` trains one): "
              f"{', '.join(untrained)}")
    return written


def _report_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, default=None, help="folder (default reports/<dataset>)")
    parser.add_argument("--maps", type=int, default=3, help="error heat maps for this many shapes")


def cmd_report(args: argparse.Namespace, ws: Any) -> int:
    from pipeline.cli import parse_overrides

    files = write_report(ws, args.dataset, args.out, parse_overrides(args.params), args.maps,
                         getattr(args, "scheduler", "threads"), getattr(args, "workers", None))
    table = next(f for f in files if f.name == "table1_unoriented.md")
    print(table.read_text())
    print(f"wrote {len(files)} files to {files[0].parent}")
    return 0


# it evaluates (and so may train) whatever the tables need
COMMANDS = (Command("report", "the paper's tables, PGP curves and error maps from the evaluate stage", _report_args,
                    cmd_report, params=True, datasets="one", compute=True),)
