"""Benchmark: .xyz ingest throughput of our reader vs numpy.loadtxt and pandas.read_csv on the same file.

Our reader is ``stages.formats.pcpnet_io.parse_float_table`` (pandas' C parser plus strict checks). The file is the real
../shared/data/pcpnet/armadillo100k.xyz when present, else a generated 100k-point file. Best of 5 for each, one
process. Writes reports/benchmarks/ingest.json.

    python benchmarks/ingest.py
"""
from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks._report import write_result  # noqa: E402
from stages.formats.pcpnet_io import parse_float_table  # noqa: E402

SHARED = REPO.parent / "shared" / "data" / "pcpnet" / "armadillo100k.xyz"


def best_of(fn, repeats: int = 5) -> tuple[float, np.ndarray]:
    times, result = [], None
    for _ in range(repeats):
        start = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - start)
    return min(times), result


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        path = SHARED
        if not path.is_file():
            path = Path(tmp) / "cloud100k.xyz"
            np.savetxt(path, np.random.default_rng(0).normal(scale=30, size=(100000, 3)), fmt="%.6f")
        size = path.stat().st_size
        ours_t, ours = best_of(lambda: parse_float_table(path, path.read_bytes()))
        loadtxt_t, ref = best_of(lambda: np.loadtxt(path, dtype=np.float64))
        pandas_t, pd_ref = best_of(lambda: pd.read_csv(path, sep=" ", header=None, dtype=np.float64).to_numpy())
        fromstring_t, fs = best_of(lambda: np.fromstring(path.read_bytes(), dtype=np.float64, sep=" ").reshape(-1, 3))
    assert np.array_equal(ours, ref) and np.array_equal(ours, pd_ref) and np.array_equal(ours, fs)
    mb = size / 1e6
    result = {"command": "python benchmarks/ingest.py", "file": path.name, "rows": int(ours.shape[0]),
              "megabytes": round(mb, 2),
              "seconds": {"ours": round(ours_t, 4), "numpy.loadtxt": round(loadtxt_t, 4),
                          "pandas.read_csv(sep=' ')": round(pandas_t, 4), "numpy.fromstring": round(fromstring_t, 4)},
              "MB_per_s": {"ours": round(mb / ours_t, 1), "numpy.loadtxt": round(mb / loadtxt_t, 1),
                           "pandas.read_csv(sep=' ')": round(mb / pandas_t, 1)},
              "speedup_vs_loadtxt": round(loadtxt_t / ours_t, 2), "ratio_vs_bare_pandas": round(ours_t / pandas_t, 2),
              "identical_values": True}
    write_result("ingest", result)


if __name__ == "__main__":
    main()
