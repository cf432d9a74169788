"""Benchmark: a ``normals report`` process with everything cached, what its plans cost, and what opening stores costs.

Two modes, each writing its dataset's section of reports/benchmarks/report_cached.json (other sections are kept):

- ``--cache`` holding (or to hold) a finished run of ``--dataset`` (a fresh synth-mini cache takes about 3 minutes
  on 2 cores; synth about an hour and a half): makes (or reuses) the report, then times ``normals report`` of this
  tree ``--repeats`` times, each in a fresh process and, for each ``--old-tree DIR`` (repeatable: a checkout of an
  earlier commit, e.g. ``git archive HEAD | tar -x -C DIR``; it reuses its own stores in the same cache, which it
  builds first if missing), the same command of that tree, and checks that both wrote the same tables. It times the
  report's planning alone in a fresh process (``report_planning``, below; ``rest_s``: the rest of the report), in
  this process opening every test shape's ``evaluate`` store one ``Workspace.open`` at a time against one
  ``Workspace.open_many``, and lists which of torch, dask and matplotlib the cached report process imports
  (``python -X importtime``).
- ``--plans-only`` (for a dataset too big to build here, e.g. synth): no store is computed. Times, each in a fresh
  process and against an empty cache by default, ``normals plan --dataset D --only tables`` (of this tree and of
  ``--old-tree``), the report's planning alone (``report_planning``: the process that resolves the dataset and makes
  the report's one ``plan_many``, what dominates a cached report) and the start-up of ``normals`` (``report
  --help``), and the same checks made one plan per setting (``old_style_planning``: the base tables plan and
  ``trained_experiments``, run by this tree and each ``--old-tree``). A cached report is about ``report_planning``
  plus ``rest_s`` of a cached dataset's section (which grows with the test shapes); ``report_planning`` on a full
  cache also reads each reused unit's completion record: ``report_planning_fake_complete`` times it on a scratch
  cache where every unit the report plans has a store folder holding only a completion record.

    python benchmarks/report_cached.py [--dataset synth-mini] [--cache /tmp/normals-report-bench] [--old-tree DIR]
    python benchmarks/report_cached.py --dataset synth --plans-only [--old-tree DIR]
"""
from __future__ import annotations

import argparse
import json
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
RESULT = REPO / "reports" / "benchmarks" / "report_cached.json"


def _env(tree: Path) -> dict:
    return {**os.environ, "PYTHONPATH": str(tree), "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1")}


def normals_process(tree: Path, args: list[str], importtime: bool = False) -> subprocess.CompletedProcess:
    """``normals ARGS`` of the checkout ``tree`` as its own process (``python -m stages.command``)."""
    flags = ["-X", "importtime"] if importtime else []
    return subprocess.run([sys.executable, *flags, "-m", "stages.command", *args], cwd=tree, env=_env(tree),
                          capture_output=True, text=True, check=True)


def report_process(tree: Path, dataset: str, cache: Path, out: Path, importtime: bool = False
                   ) -> subprocess.CompletedProcess:
    return normals_process(tree, ["report", "--dataset", dataset, "--cache", str(cache), "--out", str(out)],
                           importtime)


def timed(run, repeats: int) -> list[float]:
    seconds = []
    for _ in range(repeats):
        start = time.perf_counter()
        run()
        seconds.append(round(time.perf_counter() - start, 2))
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


def report_planning(dataset: str, cache: Path) -> dict:
    """In this process: what a report plans before rendering (write_report's experiment settings and its one
    plan_many: the base ``tables`` closure and each distinct setting's ``train`` closure), timed by part."""
    start = time.perf_counter()
    from stages.app import workspace
    from stages.commands.named_experiments import experiment_settings

    imported = time.perf_counter()
    ws = workspace(cache=cache)
    _, settings = experiment_settings(ws, dataset, {})
    resolved = time.perf_counter()
    plans = ws.plan_many([dataset], [(["tables"], {})] + [(["train"], p) for p in settings.values()])
    planned = time.perf_counter()
    return {"import_s": round(imported - start, 2), "resolve_s": round(resolved - imported, 2),
            "plan_many_s": round(planned - resolved, 2), "settings": 1 + len(settings),
            "units": sum(len(p) for p in plans), "distinct_units": len({id(i) for p in plans for i in p}),
            "reused": sum(i.action == "reuse" for i in plans[0])}


def planning_process(dataset: str, cache: Path) -> dict:
    """``report_planning`` in a fresh process, with that process's wall time."""
    start = time.perf_counter()
    done = subprocess.run([sys.executable, __file__, "--probe-planning", "--dataset", dataset, "--cache", str(cache)],
                          cwd=REPO, env=_env(REPO), capture_output=True, text=True, check=True)
    return {"process_s": round(time.perf_counter() - start, 2), **json.loads(done.stdout)}


# a report's checks as any tree since the tables stage makes them: the base tables plan and the experiment checks
OLD_STYLE_PLANNING = """
import json, sys, time
start = time.perf_counter()
from stages.app import workspace
from stages.commands.named_experiments import trained_experiments
ws = workspace(cache=sys.argv[2])
imported = time.perf_counter()
ws.plan([sys.argv[1]], only=["tables"])
trained_experiments(ws, sys.argv[1], {})
print(json.dumps({"import_s": round(imported - start, 2), "plans_s": round(time.perf_counter() - imported, 2)}))
"""


def old_style_planning(tree: Path, dataset: str, cache: Path) -> dict:
    """In a fresh process of ``tree``: its base ``tables`` plan and its ``trained_experiments`` (a report's plans)."""
    start = time.perf_counter()
    done = subprocess.run([sys.executable, "-c", OLD_STYLE_PLANNING, dataset, str(cache)], cwd=tree, env=_env(tree),
                          capture_output=True, text=True, check=True)
    return {"process_s": round(time.perf_counter() - start, 2), **json.loads(done.stdout)}


def mark_complete(dataset: str, cache: Path) -> int:
    """Give every unit a report of ``dataset`` plans a fake complete store in ``cache``; returns how many."""
    from pipeline.store import RECORD, write_json_atomic
    from stages.app import workspace
    from stages.commands.named_experiments import experiment_settings

    ws = workspace(cache=cache)
    _, settings = experiment_settings(ws, dataset, {})
    plans = ws.plan_many([dataset], [(["tables"], {})] + [(["train"], p) for p in settings.values()])
    items = {(i.unit.stage, i.key) for plan in plans for i in plan}
    for stage, key in items:
        folder = ws.cache.store_path(stage, key)
        folder.mkdir(parents=True, exist_ok=True)
        write_json_atomic(folder / RECORD, {"key": key})
    assert all(i.action == "reuse" for plan in ws.plan_many([dataset], [(["tables"], {})]) for i in plan)
    return len(items)


def cached_section(args: argparse.Namespace, out: Path) -> dict:
    start = time.perf_counter()
    report_process(REPO, args.dataset, args.cache, out / "new")
    result = {"first_report_s": round(time.perf_counter() - start, 1)}
    result["cached_report_s"] = timed(lambda: report_process(REPO, args.dataset, args.cache, out / "new"),
                                      args.repeats)
    for n, tree in enumerate(args.old_tree):
        folder = out / f"old-{n}"
        report_process(tree, args.dataset, args.cache, folder)
        old = timed(lambda: report_process(tree, args.dataset, args.cache, folder), args.repeats)
        result.setdefault("old_trees", {})[str(tree)] = {
            "cached_report_s": old,
            "ratio_median": round(statistics.median(old) / statistics.median(result["cached_report_s"]), 1),
            "same_tables": all((out / "new" / f.name).read_bytes() == f.read_bytes()
                               for f in folder.iterdir() if f.suffix in (".csv", ".md"))}
    result["cached_report_imports"] = heavy_imports(report_process(REPO, args.dataset, args.cache, out / "new",
                                                                   importtime=True).stderr)
    planning = [planning_process(args.dataset, args.cache) for _ in range(args.repeats)]
    result["report_planning"] = planning
    # the rest of the report after its planning: reading the tables stores, writing the tables (and noise)
    result["rest_s"] = round(statistics.median(result["cached_report_s"])
                             - statistics.median(p["process_s"] for p in planning), 2)
    result["open"] = open_costs(args.dataset, args.cache)
    return result


def plans_section(args: argparse.Namespace, out: Path) -> dict:
    cache = args.cache if args.cache_given else out / "empty-cache"
    plan_args = ["plan", "--dataset", args.dataset, "--only", "tables", "--cache", str(cache)]
    result = {"cache": "empty" if not args.cache_given else str(cache),
              "plan_tables_s": timed(lambda: normals_process(REPO, plan_args), args.repeats)}
    for tree in args.old_tree:
        result.setdefault("old_plan_tables_s", {})[str(tree)] = timed(lambda: normals_process(tree, plan_args),
                                                                      args.repeats)
    result["startup_s"] = timed(lambda: normals_process(REPO, ["report", "--help"]), args.repeats)
    result["report_planning"] = [planning_process(args.dataset, cache) for _ in range(args.repeats)]
    if not args.cache_given:
        # as if cached: every unit the report plans gets a store folder holding only a completion record naming its
        # key, which is all a plan reads of a complete store
        fake = out / "fake-complete-cache"
        result["fake_complete_units"] = mark_complete(args.dataset, fake)
        result["report_planning_fake_complete"] = [planning_process(args.dataset, fake) for _ in range(args.repeats)]
    # the same checks made one plan per setting (as before plan_many), by this tree and each old one
    for tree in [REPO, *args.old_tree]:
        result.setdefault("old_style_planning", {})[str(tree)] = [old_style_planning(tree, args.dataset, cache)
                                                                  for _ in range(args.repeats)]
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", default="synth-mini")
    parser.add_argument("--cache", type=Path, default=None)
    parser.add_argument("--old-tree", type=Path, action="append", default=[], help="an earlier checkout (repeatable)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--plans-only", action="store_true", help="time the plans only (no store is computed)")
    parser.add_argument("--probe-planning", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    args.cache_given = args.cache is not None
    args.cache = args.cache or Path(tempfile.gettempdir()) / "normals-report-bench"
    if args.probe_planning:
        print(json.dumps(report_planning(args.dataset, args.cache)))
        return
    out = Path(tempfile.mkdtemp(prefix="report-bench-"))
    section = plans_section(args, out) if args.plans_only else cached_section(args, out)
    try:
        results = json.loads(RESULT.read_text())
    except (OSError, ValueError):
        results = {}
    if "datasets" not in results:  # the layout before sections: one dataset's result
        results = {"datasets": {}}
    results["cores"] = os.cpu_count()
    results["datasets"].setdefault(args.dataset, {})[("plans" if args.plans_only else "cached")] = section
    write_result("report_cached", results)


if __name__ == "__main__":
    main()
