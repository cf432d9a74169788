"""Benchmark: what the per-chunk crc32c costs on the kNN and global-sampling stores, written and read back.

One process, a generated 100k-point torus as the stages cache it (benchmarks/_clouds.py): its kNN store (idx (Q, K)
int32, kth (Q,)) and global-sampling store (idx (D, Q, R) int32, dmax (Q,)) are published ``--repeats`` times each
way, interleaved (the side written first alternating, so neither always follows the other's fsync): with the store's
chunk codecs (blosc lz4, then crc32c) and with blosc alone (the store before the checksum). Each write is
``pipeline.store.publish`` (write; read back: a checksummed store's chunk files against their crc32c with one chunk
in eight decoded, a plain store decoded whole; fsync; seal); each read is a ``StoreReader`` loading every array as a
stage does: a checksummed store's chunks are checked as they are decoded (with its files' sizes and its seal), a
plain store's arrays by their sha256. ``decode`` times zarr's read of every array alone (the codec's own cost, no
check of ours).

A whole write is fsync-bound and its time varies between repeats by more than the crc costs, so each side is
summarised by its minimum over the repeats (the run least disturbed by the rest of the machine, as ``timeit``
advises) beside its median, and the crc's cost is also measured directly: the seconds spent inside zarr's
``Crc32cCodec`` (appending and checking the checksum) during each write and read, over the plain store's minimum
write or read time (``codec_share``; 0.05 would be 5% dearer). Prints the ratios (crc32c over plain).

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


class _CodecClock:
    """Seconds spent inside ``Crc32cCodec``'s encode and decode while active (zarr calls them from one thread at a
    time per array, so the sum is wall time the crc adds)."""

    def __init__(self) -> None:
        self.seconds = 0.0

    def wrap(self, method):
        def timed(codec, *args):
            started = time.perf_counter()
            try:
                return method(codec, *args)
            finally:
                self.seconds += time.perf_counter() - started
        return timed

    def __enter__(self):
        from zarr.codecs import Crc32cCodec

        self._patches = [mock.patch.object(Crc32cCodec, name, self.wrap(getattr(Crc32cCodec, name)))
                         for name in ("_encode_sync", "_decode_sync")]
        for patch in self._patches:
            patch.start()
        return self

    def __exit__(self, *exc) -> None:
        for patch in self._patches:
            patch.stop()


def _once(folder: Path, outputs, arrays: dict, codecs) -> tuple[float, float, float, float, float]:
    """(write, read, decode seconds; seconds inside the crc codec during the write, during the read) of one store
    written with ``codecs``."""
    import zarr

    key = f"{time.perf_counter_ns():x}"
    path = folder / f"{key}.zarr"
    with mock.patch.object(store, "chunk_codecs", codecs), _CodecClock() as write_clock:
        started = time.perf_counter()
        store.publish(path, key, "bench", outputs, arrays, {})
        write = time.perf_counter() - started
    with _CodecClock() as read_clock:
        started = time.perf_counter()
        reader = store.StoreReader(path, key)
        for name in arrays:
            reader[name]
        read = time.perf_counter() - started
    started = time.perf_counter()
    group = zarr.open_group(store=str(path), mode="r")
    for name in arrays:
        group[name][...]
    return write, read, time.perf_counter() - started, write_clock.seconds, read_clock.seconds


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
            sides = [("crc32c", store.chunk_codecs), ("plain", _plain_codecs)]
            for repeat in range(args.repeats):
                for side, codecs in sides if repeat % 2 == 0 else sides[::-1]:
                    times[side].append(_once(Path(tmp), outputs, arrays, codecs))
            best = {side: [min(t[i] for t in runs) for i in range(5)] for side, runs in times.items()}
            med = {side: [statistics.median(t[i] for t in runs) for i in range(5)] for side, runs in times.items()}
            mb = sum(a.nbytes for a in arrays.values()) / 1e6
            row = {"raw_mb": round(mb, 1)}
            for i, step in enumerate(("write", "read", "decode")):
                row[f"{step}_s"] = {"min": {s: round(m[i], 4) for s, m in best.items()},
                                    "median": {s: round(m[i], 4) for s, m in med.items()}}
                row[f"{step}_ratio"] = round(best["crc32c"][i] / best["plain"][i], 3)
                row[f"{step}_ratio_median"] = round(med["crc32c"][i] / med["plain"][i], 3)
            for i, step in ((3, "write"), (4, "read")):
                row[f"{step}_codec_s"] = round(med["crc32c"][i], 4)
                row[f"{step}_codec_share"] = round(med["crc32c"][i] / best["plain"][i - 3], 3)
            result["cases"][name] = row
            print(f"{name} ({mb:.1f} MB raw) with crc32c: write {row['write_ratio']}x (median "
                  f"{row['write_ratio_median']}x, codec {row['write_codec_share']:.1%}), read {row['read_ratio']}x "
                  f"(codec {row['read_codec_share']:.1%}), decode {row['decode_ratio']}x", file=sys.stderr)
    write_result("chunk_checksum", result)


if __name__ == "__main__":
    main()
