"""Benchmark: ``normals estimate --method model`` (the shipped network, no checkpoint) against ``--method pca --k
112`` on one cloud with ground-truth normals, as a user runs them: each command's wall time (start-up and writing
included) and the unoriented RMSE at the cloud's evaluation points.

The cloud is a PCPNet-style triple: ``X.xyz``, ``X.normals`` (one unit normal per point) and ``X.pidx`` (the rows
evaluated; every row when there is none). The default is ../shared/data/pcpnet/armadillo100k.xyz; any other such
cloud (a real noisy scan, say) is measured the same way by naming it, and a candidate network by its model file
(``--checkpoint``, ``normals export-model``'s). The two commands take turns in each of ``--repeats`` rounds; each time
is the best round. Prints the RMSE ratio (model over PCA) and the time ratio. ``--noise S`` measures a noisy copy of
the cloud instead, made as the PCPNet protocol makes its noisy clouds (``stages.synth.variants.add_white_noise``:
per-axis uniform noise of width S x the longest bounding-box side, S = 0.05 the 0.6% column; a fixed seed) and
evaluated against the clean cloud's normals at the same rows: a scan with a real shape's detail and known noise.

    python benchmarks/estimate_model.py [CLOUD.xyz] [--repeats 1] [--noise S] [--checkpoint MODEL.pt --name NAME]

Writes reports/benchmarks/estimate_model.json (``--name`` for another file).
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks._report import write_result  # noqa: E402
from stages import pretrained  # noqa: E402
from stages.ops.metrics import rmse, unoriented_angles  # noqa: E402
from stages.synth.variants import add_white_noise  # noqa: E402

SHARED = REPO.parent / "shared" / "data" / "pcpnet" / "armadillo100k.xyz"
# the PCPNet protocol's seed (../shared/data/PROTOCOL_NOTES.md), so that a noisy copy is the same on every run
NOISE_SEED = 590239578
WAYS = {"model": ["--method", "model"], "pca_k112": ["--method", "pca", "--k", "112"]}


def _estimate(cloud: Path, way: list[str], out: Path) -> tuple[float, np.ndarray]:
    """(wall seconds, (N, 3) normals) of one ``normals estimate`` of ``cloud``."""
    command = [sys.executable, "-m", "stages.command", "estimate", str(cloud), *way, "--out", str(out)]
    started = time.perf_counter()
    subprocess.run(command, check=True, cwd=REPO, stdout=subprocess.DEVNULL)
    return time.perf_counter() - started, np.loadtxt(out, dtype=np.float64, ndmin=2)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("cloud", nargs="?", type=Path, default=SHARED)
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--name", default="estimate_model")
    parser.add_argument("--checkpoint", type=Path, default=None)
    parser.add_argument("--noise", type=float, default=0.0)
    args = parser.parse_args()
    ways = WAYS if args.checkpoint is None else {**WAYS, "model": [*WAYS["model"], "--checkpoint",
                                                                   str(args.checkpoint.resolve())]}
    if not args.cloud.is_file():
        raise SystemExit(f"{args.cloud}: no such cloud (the default needs ../shared/data)")
    truth = np.loadtxt(args.cloud.with_suffix(".normals"), dtype=np.float64, ndmin=2)
    pidx = args.cloud.with_suffix(".pidx")
    rows = np.loadtxt(pidx, dtype=np.int64, ndmin=1) if pidx.is_file() else np.arange(len(truth))
    seconds = {name: float("inf") for name in ways}
    errors = {}
    with tempfile.TemporaryDirectory() as tmp:
        cloud = args.cloud
        if args.noise > 0:
            cloud = Path(tmp) / args.cloud.name
            clean = np.loadtxt(args.cloud, dtype=np.float64, ndmin=2)
            np.savetxt(cloud, add_white_noise(clean, args.noise, np.random.default_rng(NOISE_SEED)), fmt="%.6f")
        for _ in range(args.repeats):
            for name, way in ways.items():
                wall, normals = _estimate(cloud, way, Path(tmp) / f"{name}.normals")
                seconds[name] = min(seconds[name], wall)
                errors[name] = rmse(unoriented_angles(normals[rows], truth[rows]))
    result = {"command": "python benchmarks/estimate_model.py " + " ".join(sys.argv[1:]), "cloud": args.cloud.name,
              "noise": args.noise,
              "points": len(truth), "evaluated": len(rows), "cores": os.cpu_count(),
              "model": pretrained.DEFAULT if args.checkpoint is None else args.checkpoint.name,
              "rmse_deg": {n: round(float(e), 2) for n, e in errors.items()},
              "wall_s": {n: round(s, 1) for n, s in seconds.items()},
              "rmse_ratio": round(float(errors["model"] / errors["pca_k112"]), 3),
              "time_ratio": round(seconds["model"] / seconds["pca_k112"], 1)}
    print(f"{args.cloud.name}: model RMSE {errors['model']:.2f} against PCA (k=112) {errors['pca_k112']:.2f} "
          f"({result['rmse_ratio']}x), {result['time_ratio']}x the time", file=sys.stderr)
    write_result(args.name, result)


if __name__ == "__main__":
    main()
