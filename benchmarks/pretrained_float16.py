"""Benchmark: would the shipped network keep its accuracy in float16? Its weights rounded to float16 and back, run
through the project's own ``pretrained``, ``orient``, ``evaluate`` and ``tables`` stages on the main job's dataset
(synth-mini), against the float32 file as shipped.

Both sides run the same plan (``normals run --only tables``), each in a work folder of its own: float32 on the cache
given (computed there first if it is empty), float16 on a copy of it without the pretrained, orient, evaluate and
tables stores (a unit's key names its inputs' keys, not their bytes, so all four must go), so only those are
recomputed. Reports the file's weight bytes in each precision, each side's mean per-shape RMSE and the per-shape
RMSE differences of the pretrained rows, unoriented and oriented.

    python benchmarks/pretrained_float16.py [--cache DIR]

Writes reports/benchmarks/pretrained_float16.json.
"""
from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks._report import write_result  # noqa: E402
from stages import pretrained  # noqa: E402

DATASET = "synth-mini"
RECOMPUTED = ("pretrained", "orient", "evaluate", "tables")
# the child: the pretrained stage reads its file through this name, so rounding here reaches every unit
ROUNDED_RUN = """
import dataclasses, sys
import numpy as np
import stages.dag.pretrained as stage
read = stage.load_model_file


def rounded(path):
    model = read(path)
    return dataclasses.replace(model, weights=model.weights.astype(np.float16).astype(np.float32))


stage.load_model_file = rounded
from stages.command import main
sys.argv = ["normals", *sys.argv[1:]]
sys.exit(main())
"""


def run_tables(cache: Path, work: Path, rounded: bool) -> pd.DataFrame:
    """``normals run --only tables`` on ``cache`` from ``work``; the per-shape table it wrote."""
    work.mkdir(parents=True, exist_ok=True)
    args = ["run", "--cache", str(cache), "--dataset", DATASET, "--only", "tables", "--quiet"]
    command = [sys.executable, "-c", ROUNDED_RUN, *args] if rounded else [sys.executable, "-m", "stages.command", *args]
    env = {**os.environ, "PYTHONPATH": str(REPO), "NORMALS_DATASETS": str(work / "none.yaml")}
    subprocess.run(command, cwd=work, env=env, check=True)
    return pd.read_csv(work / "reports" / DATASET / "per_shape.csv")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cache", type=Path, default=None, help="a cache holding (or to hold) the main job's stores")
    args = parser.parse_args()
    card = pretrained.card("ours_n_cpu_synth")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        cache = args.cache or tmp / "cache"
        full = run_tables(cache, tmp / "float32", rounded=False)
        copy = tmp / "cache16"
        shutil.copytree(cache, copy, symlinks=True)
        for stage in RECOMPUTED:
            shutil.rmtree(copy / "stores" / stage, ignore_errors=True)
        half = run_tables(copy, tmp / "float16", rounded=True)
    both = full.merge(half, on=["method", "shape", "column"], suffixes=("_32", "_16"))
    if len(both) != len(full) or len(both) != len(half):
        raise SystemExit("the two runs' per-shape tables hold different rows")
    shipped = both["method"].str.contains("(pretrained on", regex=False)
    others = both[~shipped]
    if not (others["rmse_32"].equals(others["rmse_16"])):
        raise SystemExit("rows other than the pretrained network's changed: the two runs are not comparable")
    rows = both[shipped]
    differences = {}
    for method, group in rows.groupby("method"):
        for metric in ("rmse", "oriented_rmse"):
            d = (group[f"{metric}_16"] - group[f"{metric}_32"]).dropna()
            if len(d):
                differences[f"{method}: {metric}"] = {"shapes": len(d), "max_abs": round(float(d.abs().max()), 4),
                                                      "mean": round(float(d.mean()), 5)}
    unoriented = rows[~rows["method"].str.endswith("+ MST")]
    from stages.formats.model_file import load_model_file

    weights = load_model_file(card.verified_file()).weights.size
    write_result("pretrained_float16", {
        "command": "python benchmarks/pretrained_float16.py", "dataset": DATASET, "model": "ours_n_cpu_synth",
        "weight_bytes": {"float32": 4 * weights, "float16": 2 * weights},
        "file_bytes_float32": card.verified_file().stat().st_size,
        "mean_per_shape_rmse": {"float32": round(float(np.mean(unoriented["rmse_32"])), 4),
                                "float16": round(float(np.mean(unoriented["rmse_16"])), 4)},
        "per_shape_differences_degrees": differences,
    })


if __name__ == "__main__":
    main()
