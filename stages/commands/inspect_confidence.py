"""What ``normals inspect confidence`` shows: how the training samples of a dataset are weighted.

A pandas table of c_S and c_N per noise level (count, mean, std, min, 5/25/50/75/95 % quantiles), printed and written
as CSV, and a histogram figure (PNG) of both confidences by noise level, under ``reports/<dataset>/`` by default.
"""
from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from pipeline.errors import SetupError
from stages.datasets import NOISE_COLUMNS

QUANTILES = (0.05, 0.25, 0.5, 0.75, 0.95)
_COLUMN_OF_NOISE = {noise: column for column, noise in NOISE_COLUMNS.items()}


def noise_label(noise: float) -> str:
    """``s=0.05 (0.6%)``: the name's noise level and, for PCPNet's levels, its table column."""
    column = _COLUMN_OF_NOISE.get(noise)
    return f"s={noise:g}" + (f" ({column})" if column else "")


def summarise_confidences(samples: pd.DataFrame) -> pd.DataFrame:
    """samples: one row per training point with columns noise (float), c_s, c_n. Returns one row per noise level
    (ascending) and columns (confidence, statistic): count, mean, std, min and the QUANTILES."""
    parts = {}
    for name in ("c_s", "c_n"):
        grouped = samples.groupby("noise")[name]
        stats = pd.DataFrame({"count": grouped.count(), "mean": grouped.mean(), "std": grouped.std(ddof=0),
                              "min": grouped.min()})
        for q in QUANTILES:
            stats[f"q{round(q * 100):02d}"] = grouped.quantile(q)
        parts[name] = stats
    table = pd.concat(parts, axis=1).sort_index()
    table.index = [noise_label(n) for n in table.index]
    table.index.name = "noise"
    return table


def plot_confidence_histograms(samples: pd.DataFrame, path: Path, title: str) -> None:
    """Two panels (c_S, c_N); per noise level a step histogram of the fraction of points per bin, log scale."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    bins = np.linspace(0.0, 1.0, 51)
    fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
    for axis, (name, label) in zip(axes, (("c_s", "surface confidence $c^S$"), ("c_n", "normal confidence $c^N$"))):
        for noise, group in samples.groupby("noise"):
            counts, _ = np.histogram(group[name], bins=bins)
            axis.stairs(counts / max(len(group), 1), bins, label=noise_label(noise), linewidth=1.5)
        axis.set_yscale("log")
        axis.set_xlabel(label)
        axis.grid(alpha=0.3)
    axes[0].set_ylabel("fraction of training points")
    axes[1].legend(title="noise level")
    fig.suptitle(title)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def inspect_confidence(ws: Any, *, dataset: str | None, member: str | None,
                       params: Mapping[str, Mapping[str, Any]], out: Path | None, scheduler: str = "threads",
                       workers: int | None = None) -> str:
    """Compute (or reuse) the confidences of ``dataset`` (one ``shape`` if given), then tabulate and plot them."""
    name, shape = ws.dataset_names([dataset] if dataset else None)[0], member
    units = [u for u in ws.units("confidence", name) if shape is None or u.member == shape]
    if not units:
        raise SetupError(f"dataset {name!r} has no training shape {shape!r}" if shape
                         else f"dataset {name!r} has no training shapes, so no confidences")
    report = ws.run(datasets=[name], only=["confidence"], params=params, scheduler=scheduler, workers=workers)
    if report.failures:
        first = report.failures[0]
        raise SetupError(f"cannot inspect confidences: {first.unit} failed: {first.error}")
    frames = []
    for unit in units:
        store = ws.open("confidence", name, unit.member, params=params)
        frames.append(pd.DataFrame({"shape": unit.member, "noise": store.attrs["noise"],
                                    "c_s": store["c_s"], "c_n": store["c_n"]}))
    samples = pd.concat(frames, ignore_index=True)
    table = summarise_confidences(samples)
    folder = out or Path("reports") / name
    stem = "confidence" + (f"_{shape}" if shape else "")
    folder.mkdir(parents=True, exist_ok=True)
    table.to_csv(folder / f"{stem}_summary.csv", float_format="%.6g")
    plot_confidence_histograms(samples, folder / f"{stem}_hist.png",
                               f"{name}: confidences of {len(units)} training clouds by noise level")
    with pd.option_context("display.width", 200, "display.max_columns", 40, "display.precision", 4):
        text = table.to_string()
    return (f"{text}\n\nwrote {folder / f'{stem}_summary.csv'} and {folder / f'{stem}_hist.png'}"
            f" ({len(samples)} points of {len(units)} training clouds)")
