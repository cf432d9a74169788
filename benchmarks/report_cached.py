"""Benchmark: a ``normals report`` process with everything cached, and what opening stores costs.

First makes (or reuses) the report of ``--dataset`` in ``--cache`` (a fresh synth-mini cache takes about 3 minutes on
2 cores), then times, each ``--repeats`` times in a fresh process: ``normals report`` of this tree and, with
``--old-tree DIR`` (a checkout of an earlier commit, e.g. ``git archive HEAD | tar -x -C DIR``; it reuses its own
stores in the same cache, which it builds first if missing), the same command of that tree. In this process it then
times opening every test shape's ``evaluate`` store one ``Workspace.open`` at a time (a plan each) against one
``Workspace.open_many`` (one plan), and lists which of torch, dask and matplotlib the cached report process imports
(``python -X importtime``). Writes reports/benchmarks/report_cached.json.

    python benchmarks/report_cached.py [--dataset synth-mini] [--cache /tmp/normals-report-bench] [--old-tree DIR]
"""
from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks._report import write_result  # noqa: E402

HEAVY = ("torch", "dask", "matplotlib")


def report_process(tree: Path, dataset: str, cache: Path, out: Path, importtime: bool = False
                   ) -> subprocess.CompletedProcess:
    """``normals report`` of the checkout ``tree`` as its own process (``python -m stages.command``)."""
    env = {**os.environ, "PYTHONPATH": str(tree), "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1")}
    flags = ["-X", "importtime"] if importtime else []
    return subprocess.run([sys.executable, *flags, "-m", "stages.command", "report", "--dataset", dataset, "--cache",
                           str(cache), "--out", str(out)], cwd=tree, env=env, capture_output=True, text=True,
                          check=True)


def timed_processes(tree: Path, dataset: str, cache: Path, out: Path, repeats: int) -> list[float]:
    seconds = []
    for _ in range(repeats):
        start = time.perf_counter()
        report_process(tree, dataset, cache, out)
        seconds.append(time.perf_counter() - start)
    return seconds


def heavy_imports(stderr: str) -> list[str]:
    """The modules of HEAVY a ``-X importtime`` log shows imported."""
    names = {line.rsplit("|", 1)[-1].strip() for line in stderr.splitlines() if line.startswith("import time:")}
    return [m for m in HEAVY if m in names]


def open_costs(dataset: str, cache: Path) -> dict:
    """Seconds to open every evaluate store one plan at a time and all from one plan, in this process."""
    from stages.app import workspace

    ws = workspace(cache=cache)
    shapes = [u.member for u in ws.units("evaluate", dataset)]
    start = time.perf_counter()
    for shape in shapes:
        ws.open("evaluate", dataset, shape)
    one_each = time.perf_counter() - start
    start = time.perf_counter()
    stores = ws.open_many("evaluate", dataset, shapes)
    one_plan = time.perf_counter() - start
    assert len(stores) == len(shapes)
    return {"stores": len(shapes), "open_each_s": round(one_each, 3), "open_many_s": round(one_plan, 3),
            "ratio": round(one_each / one_plan, 1)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", default="synth-mini")
    parser.add_argument("--cache", type=Path, default=Path(tempfile.gettempdir()) / "normals-report-bench")
    parser.add_argument("--old-tree", type=Path, default=None)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    out = Path(tempfile.mkdtemp(prefix="report-bench-"))
    start = time.perf_counter()
    report_process(REPO, args.dataset, args.cache, out / "new")
    first = time.perf_counter() - start
    result = {"dataset": args.dataset, "cores": os.cpu_count(), "first_report_s": round(first, 1)}
    new = timed_processes(REPO, args.dataset, args.cache, out / "new", args.repeats)
    result["cached_report_s"] = [round(s, 2) for s in new]
    if args.old_tree is not None:
        report_process(args.old_tree, args.dataset, args.cache, out / "old")
        old = timed_processes(args.old_tree, args.dataset, args.cache, out / "old", args.repeats)
        result["old_cached_report_s"] = [round(s, 2) for s in old]
        result["ratio_median"] = round(statistics.median(old) / statistics.median(new), 1)
        result["same_tables"] = all((out / "new" / f.name).read_bytes() == f.read_bytes()
                                    for f in (out / "old").iterdir() if f.suffix in (".csv", ".md"))
    result["cached_report_imports"] = heavy_imports(report_process(REPO, args.dataset, args.cache, out / "new",
                                                                   importtime=True).stderr)
    result["open"] = open_costs(args.dataset, args.cache)
    write_result("report_cached", result)


if __name__ == "__main__":
    main()
