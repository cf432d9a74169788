"""What ``normals inspect denoise_tables`` shows: the denoising of the chosen columns' test clouds by each normal row
(docs/method.md §11), computed where missing, as a table per normal row and figures, under
``reports/<dataset>/denoise/`` by default:

- the table (``denoise_table`` .md and .csv): per normal row and column, the means over the column's clouds of
  the distance to the clean twin before and after (mean and RMS), the normal RMSE before and after, and the
  sharp-feature precision and recall (means over the clouds where each is defined);
- denoise_<shape>.png for the first ``FIGURE_SHAPES`` clouds of each column: the noisy evaluation points and each
  row's denoised ones side by side, coloured by their distance to the clean surface on one scale.
"""
from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from pipeline.errors import SetupError
from stages.dag.denoise_tables import METRICS

FIGURE_SHAPES = 3
SHOWN = {"mean_before": "mean d before", "mean_after": "mean d after", "rms_before": "RMS d before",
         "rms_after": "RMS d after", "rmse_before": "normal RMSE before", "rmse_after": "normal RMSE after",
         "precision": "feature precision", "recall": "feature recall"}


def denoise_frame(tables: Any) -> pd.DataFrame:
    """One row per (cloud, normal row) of a ``denoise_tables`` store: shape, method, column and the METRICS; a cloud
    in several chosen columns has a row per column."""
    attrs = tables.attrs
    rows = []
    for m, s, values in zip(tables["method"], tables["shape"], tables["metrics"]):
        shape = attrs["shapes"][s]
        for column in attrs["columns"][shape]:
            rows.append({"shape": shape, "method": attrs["methods"][m], "column": column,
                         **dict(zip(METRICS, values))})
    return pd.DataFrame(rows)


def summary_table(frame: pd.DataFrame, columns: list[str]) -> pd.DataFrame:
    """Rows (method, column) in first-seen method order and ``columns`` order; the means over clouds of METRICS."""
    methods = list(dict.fromkeys(frame["method"]))
    table = frame.groupby(["method", "column"])[list(METRICS)].mean()
    order = [(m, c) for m in methods for c in columns if (m, c) in table.index]
    return table.loc[order].rename(columns=SHOWN)


def _markdown(table: pd.DataFrame, title: str, note: str) -> str:
    header = "| normal row | column | " + " | ".join(table.columns) + " |"
    lines = [f"# {title}", "", note, "", header, "|" + "---|" * (len(table.columns) + 2)]
    for (method, column), row in table.iterrows():
        cells = ["" if np.isnan(v) else f"{v:.3g}" if "d " in name else f"{v:.2f}" for name, v in row.items()]
        lines.append(f"| {method} | {column} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def plot_denoised(noisy: np.ndarray, pidx: np.ndarray, store: Any, path: Path, title: str) -> None:
    """The evaluation points noisy[pidx] (noisy (N,3), pidx (P,) ids into it) and as each row of ``store`` (a
    ``denoise`` store) moved them, coloured by their distance to the clean surface on one scale (0 to the noisy
    points' 95th percentile), seen from one side."""
    from stages.commands.report_figures import pyplot

    plt = pyplot()
    before = store["before"]
    panels = [("noisy", noisy[pidx], before)] + [
        (method, store["points"][m][pidx], store["after"][m]) for m, method in enumerate(store.attrs["methods"])]
    top = float(np.percentile(before, 95)) or 1.0
    fig = plt.figure(figsize=(4.4 * len(panels), 4.6))
    for i, (name, points, distance) in enumerate(panels):
        axis = fig.add_subplot(1, len(panels), i + 1, projection="3d")
        art = axis.scatter(*points.T, c=np.clip(distance, 0, top), cmap="viridis", vmin=0, vmax=top, s=3)
        axis.view_init(elev=25, azim=35)
        axis.set_axis_off()
        axis.set_box_aspect(np.ptp(points, axis=0) + 1e-9, zoom=1.5)
        axis.set_title(f"{name}\nmean d {distance.mean():.2e}", fontsize=8)
    fig.subplots_adjust(left=0.0, right=0.9, bottom=0.0, top=0.85, wspace=0.0)
    fig.colorbar(art, ax=fig.axes, shrink=0.6, label="distance to the clean surface")
    fig.suptitle(title)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def inspect_denoise(ws: Any, *, dataset: str | None, member: str | None, params: Mapping[str, Mapping[str, Any]],
                    out: Path | None, scheduler: str = "threads", workers: int | None = None) -> str:
    """Compute (or reuse) the denoising of ``denoise_tables.columns``' clouds, then tabulate and draw it."""
    name = ws.dataset_names([dataset] if dataset else None)[0]
    columns = list((params.get("denoise_tables") or {}).get("columns") or [])
    if not columns:
        raise SetupError("inspect denoise_tables: name the columns to denoise, e.g. "
                         "-p 'denoise_tables.columns=[0.6%,1.2%]'")
    report = ws.run([name], only=["denoise_tables"], params=params, scheduler=scheduler, workers=workers,
                    keep_going=True)
    if report.failures:
        first = report.failures[0]
        raise SetupError(f"cannot inspect denoising: {len(report.failures)} units failed, e.g. {first.unit}: "
                         f"{first.error}")
    plan = ws.plan([name], only=["denoise_tables"], params=params)
    tables = ws.open_many("denoise_tables", name, params=params, plan=plan)[None]
    frame = denoise_frame(tables)
    table = summary_table(frame, columns)
    folder = out or Path("reports") / name / "denoise"
    folder.mkdir(parents=True, exist_ok=True)
    frame.to_csv(folder / "denoise_per_cloud.csv", index=False, float_format="%.6g")
    table.to_csv(folder / "denoise_table.csv", float_format="%.6g")
    note = (f"Dataset `{name}`, the evaluation points of {frame['shape'].nunique()} test clouds denoised by each "
            f"normal row (docs/method.md §11); d: distance to the clean surface (the tangent plane of the nearest "
            f"clean-twin point, the cloud's units), means over each column's clouds.")
    (folder / "denoise_table.md").write_text(_markdown(table, "Denoising by normal row", note))
    shapes = [s for c in columns for s in [s for s in tables.attrs["shapes"] if c in tables.attrs["columns"][s]]
              [:FIGURE_SHAPES]]
    figures = []
    if shapes:
        sources = ws.open_many("source", name, shapes, plan=ws.plan([name], only=["source"], params=params))
        stores = ws.open_many("denoise", name, shapes, plan=plan)
        for shape in shapes:
            path = folder / f"denoise_{shape}.png"
            plot_denoised(sources[shape]["points"], sources[shape]["pidx"], stores[shape], path, f"{name}: {shape}")
            figures.append(path)
    with pd.option_context("display.width", 220, "display.max_columns", 20, "display.precision", 4):
        text = table.to_string()
    return f"{text}\n\nwrote {folder / 'denoise_table.md'}, .csv, denoise_per_cloud.csv and {len(figures)} figures"
