"""The experiments under several training seeds: spread over seeds and paired intervals of the paper's comparisons,
written by ``normals experiments --seeds N`` (after ``--run``, or with ``--report``) into the report folder.

Seed i of N trains under ``train.seed`` = base + i, the base being ``-p train.seed`` or the stage's default (2022).
Each seed's numbers come from that seed's ``tables`` store, as ``normals report`` reads them (``evaluate_tables``,
``per_shape_frame``); nothing here trains, it evaluates what is trained and not yet evaluated.

- seeds_table1 (.md and .csv): one row per Table 1 experiment and per trained Table 4 and Figure 1 (B) experiment,
  each column of the paper's table (docs/method.md §1.3) and the Average as the mean ± sample std (ddof=1) over the
  seeds it is trained under; the csv has ``<column> mean`` / ``<column> std``, the seed count and the seeds.
- paired_intervals (.md and .csv): per compared pair (``PAIRS``) trained under at least one common seed, the mean over
  those seeds and every test shape of the per-shape RMSE difference (first minus second; negative: the first has
  the lower error) with its two-way paired bootstrap interval (stages/ops/intervals.py); "not shown" where the
  interval contains 0. Only seeds both experiments were trained under are paired. The statistic weights every test
  shape alike, so it is not the difference of the tables' Averages (a mean of column means).
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from pipeline.params import merge_params
from stages.commands.named_experiments import EXPERIMENTS, experiment_settings, trained_experiments
from stages.commands.report_tables import evaluate_tables, paper_table, per_shape_frame
from stages.dag.train import TrainParams
from stages.datasets import table_columns
from stages.ops.intervals import paired_bootstrap, seed_mean_std

# (first, second): the comparisons the paper draws, each a difference first - second. Table 1's weightings against
# the unweighted model, then Table 4's cumulative chain step by step (each step minus the one before it), then
# Figure 1 (B)'s strategies B, C, D against A.
PAIRS = (("ours_n", "unweighted"), ("ours_s", "unweighted"), ("t4_qstn", "t4_baseline"), ("t4_z", "t4_qstn"),
         ("t4_sin", "t4_z"), ("t4_surf", "t4_sin"), ("t4_norm", "t4_sin"),
         ("fig1_b", "fig1_a"), ("fig1_c", "fig1_a"), ("fig1_d", "fig1_a"))
LEVEL = 0.95


@dataclass(frozen=True)
class SeedRun:
    """One experiment under one seed: its Table 1 row (the dataset's table columns and Average, degrees) and its
    per-shape RMSE (test shape -> degrees, in the ``tables`` store's shape order)."""

    row: pd.Series
    per_shape: pd.Series


def seed_values(base: dict[str, dict[str, Any]], seeds: int) -> list[int]:
    """The ``seeds`` training seeds: base + 0 .. base + seeds - 1, base = ``-p train.seed`` or the default."""
    first = base.get("train", {}).get("seed", TrainParams.model_fields["seed"].default)
    return [first + i for i in range(seeds)]


def with_seed(base: dict[str, dict[str, Any]], seed: int) -> dict[str, dict[str, Any]]:
    return merge_params(base, {"train": {"seed": seed}})


def trained_seeds(ws: Any, dataset: str, base: dict[str, dict[str, Any]], seeds: list[int]) -> dict[str, list[int]]:
    """experiment name -> the seeds (of ``seeds``) its ``train`` unit is complete under, for every experiment."""
    found: dict[str, list[int]] = {name: [] for name in EXPERIMENTS}
    for seed in seeds:
        for experiment, _ in trained_experiments(ws, dataset, with_seed(base, seed)):
            found[experiment.name].append(seed)
    return found


def seed_runs(ws: Any, dataset: str, base: dict[str, dict[str, Any]], seeds: list[int], scheduler: str = "threads",
              workers: int | None = None) -> dict[str, dict[int, SeedRun]]:
    """experiment name -> seed -> its SeedRun, for the Table 1 and Table 4 experiments trained under each seed;
    experiments that resolve alike under a seed share one evaluation."""
    columns = table_columns(ws.view(dataset))
    runs: dict[str, dict[int, SeedRun]] = {}
    for seed in seeds:
        params = with_seed(base, seed)
        of, settings = experiment_settings(ws, dataset, params)
        frames: dict[str, pd.DataFrame] = {}
        for experiment, label in trained_experiments(ws, dataset, params):
            if experiment.table not in ("table1", "table4", "fig1"):
                continue
            same = of[experiment.name]
            if same not in frames:
                frames[same] = per_shape_frame(evaluate_tables(ws, dataset, settings[same], scheduler, workers).tables)
            rows = frames[same][frames[same]["method"] == label]
            # a shape listed in several columns has one RMSE: keep it once, so every shape weighs alike
            per_shape = rows.drop_duplicates("shape").set_index("shape")["rmse"]
            runs.setdefault(experiment.name, {})[seed] = SeedRun(paper_table(rows, "rmse", columns).iloc[0], per_shape)
    return runs


def seed_table(runs: dict[str, dict[int, SeedRun]], columns: Sequence[str]) -> pd.DataFrame:
    """One row per experiment of ``runs`` (``EXPERIMENTS`` order): title, table, seed count, the seeds, and the mean
    and std over seeds of each of ``columns`` (labels of the runs' rows: the dataset's table columns, Average)."""
    rows = []
    for name in (n for n in EXPERIMENTS if n in runs):
        by_seed = runs[name]
        summary = seed_mean_std(np.stack([run.row[list(columns)].to_numpy(float) for run in by_seed.values()]))
        row = {"experiment": name, "title": EXPERIMENTS[name].title, "table": EXPERIMENTS[name].table,
               "seeds": len(by_seed), "seed_values": " ".join(map(str, by_seed))}
        for column, mean, std in zip(columns, summary.mean, summary.std):
            row[f"{column} mean"], row[f"{column} std"] = mean, std
        rows.append(row)
    return pd.DataFrame(rows, columns=["experiment", "title", "table", "seeds", "seed_values",
                                       *(f"{c} {s}" for c in columns for s in ("mean", "std"))])


def pair_intervals(runs: dict[str, dict[int, SeedRun]], resamples: int = 10_000, seed: int = 0) -> pd.DataFrame:
    """One row per pair of ``PAIRS`` whose experiments share a trained seed: the seeds and shapes paired, the mean
    difference first - second and its ``LEVEL`` interval, and whether it is shown (the interval excludes 0)."""
    rows = []
    for first, second in PAIRS:
        common = [s for s in runs.get(first, {}) if s in runs.get(second, {})]
        if not common:
            continue
        shapes = [h for h in runs[first][common[0]].per_shape.index if h in runs[second][common[0]].per_shape.index]
        a = np.stack([runs[first][s].per_shape[shapes].to_numpy(float) for s in common])
        b = np.stack([runs[second][s].per_shape[shapes].to_numpy(float) for s in common])
        result = paired_bootstrap(a, b, resamples=resamples, seed=seed, level=LEVEL)
        rows.append({"first": first, "second": second, "first_title": EXPERIMENTS[first].title,
                     "second_title": EXPERIMENTS[second].title, "seeds": len(common),
                     "seed_values": " ".join(map(str, common)), "shapes": len(shapes),
                     "difference": result.difference, "low": result.low, "high": result.high, "level": result.level,
                     "shown": result.shown})
    return pd.DataFrame(rows, columns=["first", "second", "first_title", "second_title", "seeds", "seed_values",
                                       "shapes", "difference", "low", "high", "level", "shown"])


def _cell(mean: float, std: float) -> str:
    if np.isnan(mean):
        return "–"
    return f"{mean:.2f} ± " + ("–" if np.isnan(std) else f"{std:.2f}")


def seed_table_markdown(table: pd.DataFrame, dataset: str, seeds: list[int], untrained: list[str]) -> str:
    columns = [c[:-len(" mean")] for c in table.columns if c.endswith(" mean")]
    lines = ["# Table 1 (and trained Table 4 rows) over training seeds, unoriented RMSE (degrees)", "",
             f"Dataset `{dataset}`, seeds {' '.join(map(str, seeds))} (`train.seed`). Each cell is the mean ± sample "
             "standard deviation over the seeds the row was trained under (– for the std of one seed); each seed's "
             "value is computed as in the report's Table 1 (docs/method.md §1.3).", "",
             "| experiment | table | seeds | " + " | ".join(columns) + " |", "|---" * (len(columns) + 3) + "|"]
    for _, row in table.iterrows():
        cells = [_cell(row[f"{c} mean"], row[f"{c} std"]) for c in columns]
        lines.append(f"| {row['title']} | {row['table']} | {row['seeds']} | " + " | ".join(cells) + " |")
    if untrained:
        lines += ["", f"Not trained under any of these seeds: {', '.join(untrained)}."]
    return "\n".join(lines) + "\n"


def intervals_markdown(table: pd.DataFrame, dataset: str, missing: list[str]) -> str:
    lines = ["# Paired differences over test shapes and seeds, unoriented RMSE (degrees)", "",
             f"Dataset `{dataset}`. Difference: the mean over the common seeds and every test shape of the per-shape "
             "RMSE of the first minus the second (negative: the first is better). Interval: "
             f"{LEVEL:.0%} two-way paired bootstrap, shapes and seeds resampled independently "
             "(stages/ops/intervals.py); not shown when it contains 0.", "",
             "| first | second | seeds | shapes | difference | interval | verdict |", "|---" * 7 + "|"]
    for _, row in table.iterrows():
        lines.append(f"| {row['first_title']} | {row['second_title']} | {row['seeds']} | {row['shapes']} | "
                     f"{row['difference']:+.2f} | [{row['low']:+.2f}, {row['high']:+.2f}] | "
                     f"{'shown' if row['shown'] else 'not shown'} |")
    if missing:
        lines += ["", f"No common trained seed: {', '.join(missing)}."]
    return "\n".join(lines) + "\n"


def write_seed_report(ws: Any, dataset: str, folder: Path, base: dict[str, dict[str, Any]], seeds: int,
                      scheduler: str = "threads", workers: int | None = None) -> list[Path]:
    """Write seeds_table1 and paired_intervals (.md, .csv) for ``seeds`` seeds of ``base`` into ``folder``; returns
    the files."""
    values = seed_values(base, seeds)
    runs = seed_runs(ws, dataset, base, values, scheduler, workers)
    folder.mkdir(parents=True, exist_ok=True)
    table, pairs = seed_table(runs, [*table_columns(ws.view(dataset)), "Average"]), pair_intervals(runs)
    untrained = [e.name for e in EXPERIMENTS.values() if e.table == "table1" and e.name not in runs]
    missing = [f"{a} vs {b}" for a, b in PAIRS if not ((pairs["first"] == a) & (pairs["second"] == b)).any()]
    files = [folder / name for name in ("seeds_table1.md", "seeds_table1.csv", "paired_intervals.md",
                                        "paired_intervals.csv")]
    files[0].write_text(seed_table_markdown(table, dataset, values, untrained))
    table.to_csv(files[1], index=False, float_format="%.4f")
    files[2].write_text(intervals_markdown(pairs, dataset, missing))
    pairs.to_csv(files[3], index=False, float_format="%.4f")
    return files
