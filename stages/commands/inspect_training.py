"""What ``normals inspect train`` shows: a trained unit's per-step log (loss terms, patches/s, data-wait share), as
a summary, a CSV copy and a training-curve figure under ``reports/<dataset>/``."""
from __future__ import annotations

import shutil
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import pandas as pd

from pipeline.errors import StoreError


def summarise_log(log: pd.DataFrame) -> dict[str, float]:
    """Steps, epochs, the last epoch's mean loss, throughput and the share of step time spent waiting for data."""
    last = log[log["epoch"] == log["epoch"].max()]
    busy = log["data_wait_s"].sum() + log["step_s"].sum()
    return {"steps": int(len(log)), "epochs": int(log["epoch"].max()) + 1, "final_loss": float(last["loss"].mean()),
            "patches_per_s": float(log["patches_per_s"].median()),
            "data_wait_share": float(log["data_wait_s"].sum() / busy) if busy > 0 else 0.0}


def plot_training_curve(log: pd.DataFrame, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    x = log.index.to_numpy()
    smooth = max(1, len(log) // 50)
    for column in ("loss", "transform", "z", "center", "weight", "consistency"):
        axes[0].plot(x, log[column].rolling(smooth, min_periods=1).mean(), label=column)
    axes[0].set_yscale("log")
    axes[0].set_xlabel("step")
    axes[0].set_title("loss and its terms (before lambdas)")
    axes[0].legend(fontsize=8)
    axes[1].plot(x, log["lr"])
    axes[1].set_yscale("log")
    axes[1].set_xlabel("step")
    axes[1].set_title("learning rate")
    for axis in axes:
        axis.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def inspect_training(ws: Any, *, dataset: str | None, member: str | None, params: Mapping[str, Mapping[str, Any]],
                     out: Path | None, scheduler: str = "threads", workers: int | None = None) -> str:
    """Train (or reuse) the dataset's model, then summarise and plot its log."""
    name = ws.dataset_names([dataset] if dataset else None)[0]
    report = ws.run(datasets=[name], only=["train"], params=params, scheduler=scheduler, workers=workers)
    if report.failures:
        raise StoreError(f"cannot inspect training: {report.failures[0].unit} failed: {report.failures[0].error}")
    store = ws.open("train", name, params=params)
    csv = ws.cache.logdir("train", store.key) / "log.csv"
    if not csv.is_file():
        raise StoreError(f"{csv}: the timing log of this training run is gone (gc or a copied cache); the store's "
                         f"reproducible log has {store.arrays['log']['shape'][0]} steps")
    log = pd.read_csv(csv)
    folder = out or Path("reports") / name
    folder.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(csv, folder / "training_log.csv")
    plot_training_curve(log, folder / "training_curve.png", f"{name}: {store.attrs['label']}")
    summary = summarise_log(log)
    lines = [f"{store.attrs['label']}: {summary['epochs']} epochs, {summary['steps']} steps, final epoch loss "
             f"{summary['final_loss']:.4f}, {summary['patches_per_s']:.0f} patches/s (median), data wait "
             f"{100 * summary['data_wait_share']:.1f}% of step time",
             f"wrote {folder / 'training_log.csv'} and {folder / 'training_curve.png'}"]
    return "\n".join(lines)
