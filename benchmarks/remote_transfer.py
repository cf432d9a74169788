"""Benchmark: push and pull of a run's stores through a folder remote, against a plain copy of the same files.

For each group of stages (default: the results, ``train`` and ``tables``, then ``knn`` for large stores), in one
process: the complete stores of that group in ``--cache`` for ``--dataset`` under ``-p`` (one plan, timed apart:
``plan_s``, what a push or pull command adds) are pushed to a fresh folder remote, pulled into a fresh cache (each
store checked: archive sha256, completion record, every array's checksum, then an atomic publish with fsync), and
copied with ``shutil.copytree`` into a fresh folder (no checks, no fsync). It prints and writes the bytes, seconds
and MB/s of each, and pull's throughput over the plain copy's (a ratio, one run). Remotes and copies live under
``--scratch`` (default: a temporary folder beside the cache).

    python benchmarks/remote_transfer.py --cache /tmp/synthcache --dataset synth -p train.profile=cpu \
        -p train.epochs=12 [--group train,tables --group knn]
"""
from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks._report import write_result  # noqa: E402
from pipeline.cli import parse_overrides  # noqa: E402
from pipeline.remote import Remote  # noqa: E402
from stages.app import workspace  # noqa: E402


def _bytes(folder: Path) -> int:
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file())


def measure(cache: Path, dataset: str, params: dict, stages: list[str], scratch: Path) -> dict:
    """Push, pull and plain-copy the complete stores of ``stages``; their bytes, seconds and throughputs."""
    ws = workspace(cache=cache)
    started = time.perf_counter()
    plan = ws.plan([dataset], params=params, lazy=False)
    plan_s = time.perf_counter() - started
    items = [i for i in plan if i.unit.stage in stages and ws.cache.is_complete(i.unit.stage, i.key)]
    if not items:
        raise SystemExit(f"no complete {'/'.join(stages)} store of {dataset} in {cache}: run it first")
    paths = [ws.cache.store_path(i.unit.stage, i.key) for i in items]
    size = sum(_bytes(p) for p in paths)
    # what Workspace.transfer does per unit, without its plan (timed above)
    remote = Remote(scratch / "remote")
    started = time.perf_counter()
    for item, path in zip(items, paths):
        with ws.cache.lock(item.key):
            assert remote.push(item.unit.stage, path, item.key)
    push_s = time.perf_counter() - started
    into = workspace(cache=scratch / "pulled", manifests=[]).cache
    remote = Remote(scratch / "remote")
    started = time.perf_counter()
    for item in items:
        with into.lock(item.key):
            assert remote.has(item.unit.stage, item.key)
            assert remote.pull(item.unit.stage, into.store_path(item.unit.stage, item.key), item.key)
    pull_s = time.perf_counter() - started
    started = time.perf_counter()
    for path in paths:
        shutil.copytree(path, scratch / "copy" / path.parent.name / path.name)
    copy_s = time.perf_counter() - started
    archive = _bytes(scratch / "remote")
    mb = size / 1e6
    return {"stages": stages, "stores": len(items), "store_mb": round(mb, 2), "remote_mb": round(archive / 1e6, 2),
            "plan_s": round(plan_s, 3), "push_s": round(push_s, 3), "pull_s": round(pull_s, 3),
            "copy_s": round(copy_s, 3),
            "push_mb_s": round(mb / push_s, 1), "pull_mb_s": round(mb / pull_s, 1), "copy_mb_s": round(mb / copy_s, 1),
            "pull_over_copy_throughput": round(copy_s / pull_s, 3)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cache", type=Path, required=True)
    parser.add_argument("--dataset", default="synth")
    parser.add_argument("-p", dest="params", action="append", default=[])
    parser.add_argument("--group", action="append", help="comma-separated stages pushed and pulled together")
    parser.add_argument("--scratch", type=Path, default=None)
    args = parser.parse_args()
    params = parse_overrides(args.params)
    groups = [g.split(",") for g in args.group or ["train,tables", "knn"]]
    rows = []
    for stages in groups:
        scratch = Path(tempfile.mkdtemp(prefix="remote-bench-", dir=args.scratch or args.cache.parent))
        try:
            rows.append(measure(args.cache, args.dataset, params, stages, scratch))
        finally:
            shutil.rmtree(scratch, ignore_errors=True)
        row = rows[-1]
        print(f"{'+'.join(stages)}: {row['stores']} stores, {row['store_mb']} MB: push {row['push_s']} s, pull "
              f"{row['pull_s']} s, copy {row['copy_s']} s; pull's throughput {row['pull_over_copy_throughput']}x "
              f"the plain copy's", file=sys.stderr)
    write_result("remote_transfer", {"command": "python benchmarks/remote_transfer.py " + " ".join(sys.argv[1:]),
                                     "dataset": args.dataset, "params": params, "groups": rows})


if __name__ == "__main__":
    main()
