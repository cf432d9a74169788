"""Benchmark: generating PCPNet-protocol clouds. Time per 100k cloud for each variant of one shape (mesh build
included once), and the whole ``synth`` source build through ``normals run`` on this machine's cores.

    python benchmarks/synth_build.py [--scheduler processes] [--workers 2]

Writes reports/benchmarks/synth_build.json.
"""
from __future__ import annotations

import argparse
import contextlib
import io
import os
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks._report import write_result  # noqa: E402
from stages.app import main  # noqa: E402
from stages.synth.generate import generate_cloud  # noqa: E402
from stages.synth.shapes import build_mesh  # noqa: E402

VARIANTS = ["", "_noise_white_1.00e-02", "_noise_white_5.00e-02", "_noise_white_1.00e-01", "_ddist_minmax",
            "_ddist_minmax_layers"]


def main_bench() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--scheduler", default="processes")
    parser.add_argument("--workers", type=int, default=os.cpu_count())
    parser.add_argument("--shape", default="column_capital")
    args = parser.parse_args()
    start = time.perf_counter()
    mesh = build_mesh(args.shape)
    build_s = time.perf_counter() - start
    per_variant = {}
    for suffix in VARIANTS:
        start = time.perf_counter()
        generate_cloud(mesh, f"{args.shape}100k{suffix}", n=100_000, seed=0)
        per_variant[suffix or "clean"] = round(time.perf_counter() - start, 3)
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        with contextlib.redirect_stdout(io.StringIO()):
            code = main(["run", "--dataset", "synth", "--only", "source", "--cache", tmp, "--no-progress",
                         "--scheduler", args.scheduler, "--workers", str(args.workers)])
        total = time.perf_counter() - start
        assert code == 0
        clouds = len(list((Path(tmp) / "stores" / "source").glob("*.zarr")))
        size = sum(p.stat().st_size for p in (Path(tmp) / "stores").rglob("*") if p.is_file())
    result = {"command": "python benchmarks/synth_build.py " + " ".join(sys.argv[1:]), "cores": os.cpu_count(),
              "mesh_build_s": round(build_s, 3), "shape": args.shape, "per_100k_cloud_s": per_variant,
              "synth_clouds": clouds, "synth_build_s": round(total, 1), "synth_store_MB": round(size / 1e6, 1),
              "target": "whole synth build under 120 s on 2 cores"}
    write_result("synth_build", result)


if __name__ == "__main__":
    main_bench()
