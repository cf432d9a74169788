"""Benchmark: what the per-chunk crc32c costs on the kNN and global-sampling stores, written and read back.

One process, a generated 100k-point torus as the stages cache it (benchmarks/_clouds.py): its kNN store (idx
(Q, K) int32, kth (Q,)) and global-sampling store (idx (D, Q, R) int32, dmax (Q,)) are published ``--repeats``
times each way, interleaved: with the store's chunk codecs (blosc lz4, then crc32c) and with blosc alone (the
store before the checksum). Each write is ``pipeline.store.publish`` (write, read back, fsync, seal); each read is
a ``StoreReader`` loading every array as a stage does: a checksummed store's chunks are checked as they are
decoded (with its files' sizes and its seal), a plain store's arrays by their sha256. ``decode`` times zarr's read
of every array alone (the codec's own cost, no check of ours). Prints the medians and the ratios (crc32c over
plain; 1.05 would be 5% dearer).

    python benchmarks/chunk_checksum.py [--queries 20000] [--k 256] [--repeats 7]
"""
from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path
from unittest import mock

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks._clouds import cached_arrays  # noqa: E402
from benchmarks._report import write_result  # noqa: E402
from pipeline import store  # noqa: E402
from stages.dag import global_sampling, knn  # noqa: E402


def _plain_codecs() -> list:
    from zarr.codecs import BloscCodec

    return [BloscCodec(**store.COMPRESSOR)]


def _once(folder: Path, outputs, arrays: dict, codecs) -> tuple[float, float, float]:
    """(write seconds, read seconds, decode seconds) of one store written with ``codecs``."""
    import zarr

    key = f"{time.perf_counter_ns():x}"
    path = folder / f"{key}.zarr"
    with mock.patch.object(store, "chunk_codecs", codecs):
        started = time.perf_counter()
        store.publish(path, key, "bench", outputs, arrays, {})
        write = time.perf_counter() - started
    started = time.perf_counter()
    reader = store.StoreReader(path, key)
    for name in arrays:
        reader[name]
    read = time.perf_counter() - started
    started = time.perf_counter()
    group = zarr.open_group(store=str(path), mode="r")
    for name in arrays:
        group[name][...]
    return write, read, time.perf_counter() - started


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--queries", type=int, default=20000)
    parser.add_argument("--k", type=int, default=256)
    parser.add_argument("--r-prime", type=int, default=1200)
    parser.add_argument("--keep", type=int, default=192)
    parser.add_argument("--repeats", type=int, default=7)
    args = parser.parse_args()
    shape, _ = cached_arrays("torus100k_noise_white_5.00e-02", queries=args.queries, k=args.k,
                             r_prime=args.r_prime, r=args.keep)
    cases = {"knn": (knn.OUTPUTS, {"idx": shape.knn, "kth": shape.kth}),
             "global_sampling": (global_sampling.OUTPUTS, {"idx": shape.global_idx, "dmax": shape.dmax})}
    result = {"command": "python benchmarks/chunk_checksum.py " + " ".join(sys.argv[1:]), "cases": {}}
    with tempfile.TemporaryDirectory() as tmp:
        for name, (outputs, arrays) in cases.items():
            times = {"crc32c": [], "plain": []}
            for _ in range(args.repeats):
                for side, codecs in (("crc32c", store.chunk_codecs), ("plain", _plain_codecs)):
                    times[side].append(_once(Path(tmp), outputs, arrays, codecs))
            med = {side: [statistics.median(t[i] for t in runs) for i in (0, 1, 2)] for side, runs in times.items()}
            mb = sum(a.nbytes for a in arrays.values()) / 1e6
            result["cases"][name] = {
                "raw_mb": round(mb, 1), "write_s": {s: round(m[0], 4) for s, m in med.items()},
                "read_s": {s: round(m[1], 4) for s, m in med.items()},
                "decode_s": {s: round(m[2], 4) for s, m in med.items()},
                "write_ratio": round(med["crc32c"][0] / med["plain"][0], 3),
                "read_ratio": round(med["crc32c"][1] / med["plain"][1], 3),
                "decode_ratio": round(med["crc32c"][2] / med["plain"][2], 3)}
            row = result["cases"][name]
            print(f"{name} ({mb:.1f} MB raw): write {row['write_ratio']}x, read {row['read_ratio']}x, decode "
                  f"{row['decode_ratio']}x with crc32c",
                  file=sys.stderr)
    write_result("chunk_checksum", result)


if __name__ == "__main__":
    main()
