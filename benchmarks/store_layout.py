"""Benchmark: chunk rows and compressor for the largest cached array, the kNN index (20000 x 700 int32 of a 100k
cloud), measured as write time, whole read, one training batch of rows (145) and bytes on disk.

    python benchmarks/store_layout.py

Best of 3 per layout. Writes reports/benchmarks/store_layout.json; the engine's default compressor
(pipeline/store.py) and the knn stage's chunk rows cite it.
"""
from __future__ import annotations

import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks._report import write_result  # noqa: E402
from stages.ops.knn import KnnIndex  # noqa: E402
from stages.synth.generate import generate_cloud  # noqa: E402


def compressors() -> dict:
    from zarr.codecs import BloscCodec, ZstdCodec

    return {"none": None, "zstd-1": [ZstdCodec(level=1)], "zstd-3": [ZstdCodec(level=3)],
            "blosc-lz4-shuffle": [BloscCodec(cname="lz4", clevel=5, shuffle="shuffle")],
            "blosc-zstd1-shuffle": [BloscCodec(cname="zstd", clevel=1, shuffle="shuffle")]}


def measure(idx: np.ndarray, path: Path, rows: int, codecs) -> dict:
    import zarr

    best = {"write_s": np.inf, "read_s": np.inf, "batch_ms": np.inf}
    for _ in range(3):
        shutil.rmtree(path, ignore_errors=True)
        start = time.perf_counter()
        group = zarr.open_group(str(path), mode="w")
        group.create_array("idx", shape=idx.shape, dtype="int32", chunks=(rows, idx.shape[1]), compressors=codecs,
                           fill_value=-1)[...] = idx
        best["write_s"] = min(best["write_s"], time.perf_counter() - start)
        start = time.perf_counter()
        back = zarr.open_group(str(path), mode="r")["idx"][...]
        best["read_s"] = min(best["read_s"], time.perf_counter() - start)
        start = time.perf_counter()
        zarr.open_group(str(path), mode="r")["idx"][5000:5145]
        best["batch_ms"] = min(best["batch_ms"], 1000 * (time.perf_counter() - start))
        assert np.array_equal(back, idx)
    size = sum(os.path.getsize(os.path.join(d, f)) for d, _, files in os.walk(path) for f in files)
    return {k: round(v, 4) for k, v in best.items()} | {"MB": round(size / 1e6, 1)}


def main() -> None:
    cloud = generate_cloud("torus", "torus100k", n=100_000, seed=0)
    ids = np.sort(np.random.default_rng(0).choice(100_000, 20_000, replace=False)).astype(np.int32)
    idx = KnnIndex(cloud["points"]).query(ids, 700).idx
    rows_out = []
    with tempfile.TemporaryDirectory() as tmp:
        for rows in (256, 1024, 4096):
            for name, codecs in compressors().items():
                row = {"chunk_rows": rows, "compressor": name} | measure(idx, Path(tmp) / "s.zarr", rows, codecs)
                rows_out.append(row)
                print(row)
    write_result("store_layout", {"command": "python benchmarks/store_layout.py", "array": "knn idx (20000, 700) int32",
                                  "raw_MB": round(idx.nbytes / 1e6, 1), "rows": rows_out})


if __name__ == "__main__":
    main()
