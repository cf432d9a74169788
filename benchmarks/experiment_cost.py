"""Benchmark: what one experiment costs on this machine: a dataset's preprocessing, then one table row (train at a
stated number of epochs, predict, orient, evaluate), each phase's wall time and share, for this checkout and,
with ``--ref REV``, for another revision of the project measured the same way in the same run.

Each revision runs in a child process of its own (``--ref`` checks the revision out with ``git worktree`` in a
temporary folder and imports the project from there), on a fresh cache, phase by phase through the workspace API:

    preprocessing   source, queries, knn, global_sampling, pca_frames, twin_match, confidence, baseline
    train           train (the cpu profile, ``--epochs`` epochs, ``--threads`` torch threads)
    predict         predict
    orient          orient (its default rows: PCA (k=112) and the network, by MST)
    evaluate        evaluate, tables

Preprocessing, predict, orient and evaluate run under the processes scheduler with one worker per core; train is
one unit. A phase's share is of the revision's total.

    python benchmarks/experiment_cost.py [--dataset synth] [--epochs 2] [--ref REV] [--keep DIR]

Writes reports/benchmarks/experiment_cost.json and .md for synth, experiment_cost_<dataset>.json and .md for
another dataset. ``--keep DIR`` keeps this checkout's cache there (an empty folder) for later runs.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks._report import write_result  # noqa: E402

PHASES = {
    "preprocessing": ["source", "queries", "knn", "global_sampling", "pca_frames", "twin_match", "confidence",
                      "baseline"],
    "train": ["train"],
    "predict": ["predict"],
    "orient": ["orient"],
    "evaluate": ["evaluate", "tables"],
}

# Run in a child whose sys.path starts at the revision's checkout; prints one JSON line per phase.
CHILD = """
import contextlib, io, json, os, sys, time
sys.path.insert(0, sys.argv[1])
from stages.app import workspace
cache, dataset, phases, params = sys.argv[2], sys.argv[3], json.loads(sys.argv[4]), json.loads(sys.argv[5])
ws = workspace(cache=cache)
workers = os.cpu_count() or 1
for phase, stages in phases.items():
    plan = ws.plan([dataset], only=stages, params=params)
    start = time.perf_counter()
    with contextlib.redirect_stdout(io.StringIO()):
        report = ws.run(plan=plan, scheduler="sync" if phase == "train" else "processes", workers=workers)
    wall = time.perf_counter() - start
    assert report.ok, [(r.unit, r.error) for r in report.failures]
    unit_s = {}
    for r in report.results:
        if r.status == "computed":
            unit_s[r.unit.stage] = unit_s.get(r.unit.stage, 0.0) + r.seconds
    print(json.dumps({"phase": phase, "wall_s": round(wall, 1), "units": len(report.results),
                      "computed": sum(r.status == "computed" for r in report.results),
                      "unit_s": {k: round(v, 1) for k, v in unit_s.items()}}), flush=True)
"""


def measure(code: Path, dataset: str, params: dict, cache: Path) -> dict:
    """Every phase of one revision (its checkout at ``code``) on a fresh ``cache``."""
    proc = subprocess.run([sys.executable, "-c", CHILD, str(code), str(cache), dataset, json.dumps(PHASES),
                           json.dumps(params)], capture_output=True, text=True, env={**os.environ, "PYTHONPATH": ""})
    if proc.returncode != 0:
        raise SystemExit(f"{code}: the experiment failed:\n{proc.stderr[-3000:]}")
    phases = {row.pop("phase"): row for row in map(json.loads, proc.stdout.strip().splitlines())}
    total = sum(row["wall_s"] for row in phases.values())
    for row in phases.values():
        row["share"] = round(row["wall_s"] / total, 3)
    return {"phases": phases, "total_s": round(total, 1)}


def revision(code: Path) -> str:
    out = subprocess.run(["git", "-C", str(code), "rev-parse", "--short", "HEAD"], capture_output=True, text=True)
    dirty = subprocess.run(["git", "-C", str(code), "status", "--porcelain", "--untracked-files=no"],
                           capture_output=True, text=True).stdout.strip()
    return out.stdout.strip() + (" (uncommitted changes)" if dirty else "")


def markdown(result: dict) -> str:
    sides = list(result["revisions"])
    head = " | ".join(f"{side} s | share" for side in sides)
    lines = [f"# What one experiment costs: `{result['dataset']}` on {result['cores']} cores", "",
             f"Command: `{result['command']}`. A row: {result['row']}. Fresh cache per revision; the processes "
             "scheduler with one worker per core (train: one unit).", "",
             f"| phase | {head} |" + (" ratio |" if len(sides) == 2 else ""),
             "|---|" + "---|---|" * len(sides) + ("---|" if len(sides) == 2 else "")]
    for phase in PHASES:
        cells = [result["revisions"][side]["phases"][phase] for side in sides]
        line = f"| {phase} | " + " | ".join(f"{c['wall_s']} | {c['share']:.0%}" for c in cells) + " |"
        if len(sides) == 2:
            line += f" {cells[0]['wall_s'] / cells[1]['wall_s']:.2f}x |" if cells[1]["wall_s"] else " – |"
        lines.append(line)
    totals = [result["revisions"][side]["total_s"] for side in sides]
    line = "| **total** | " + " | ".join(f"**{t}** | 100%" for t in totals) + " |"
    if len(sides) == 2:
        line += f" {totals[0] / totals[1]:.2f}x |"
    lines += [line, "", "Ratio: the reference's wall time over this checkout's (above 1: this checkout is faster).",
              "", "Summed unit seconds per stage:", ""]
    for side in sides:
        units = {k: v for row in result["revisions"][side]["phases"].values() for k, v in row["unit_s"].items()}
        lines.append(f"- {side}: " + ", ".join(f"{k} {v}" for k, v in units.items()))
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", default="synth")
    parser.add_argument("--epochs", type=int, default=2, help="training epochs of the row (cpu profile)")
    parser.add_argument("--threads", type=int, default=2, help="torch threads of the training unit")
    parser.add_argument("--ref", default=None, help="a git revision to measure beside this checkout (e.g. the "
                                                     "commit before a change)")
    parser.add_argument("--keep", type=Path, default=None, help="keep this checkout's cache in this empty folder")
    args = parser.parse_args()
    params = {"train": {"profile": "cpu", "epochs": args.epochs, "threads": args.threads}}
    command = (f"python benchmarks/experiment_cost.py --dataset {args.dataset} --epochs {args.epochs} "
               f"--threads {args.threads}" + (f" --ref {args.ref}" if args.ref else ""))
    revisions = {}
    with tempfile.TemporaryDirectory() as tmp:
        if args.ref:
            ref = Path(tmp) / "ref"
            subprocess.run(["git", "-C", str(REPO), "worktree", "add", "--detach", str(ref), args.ref], check=True,
                           capture_output=True)
            try:
                label = f"reference {revision(ref)}"
                revisions[label] = measure(ref, args.dataset, params, Path(tmp) / "ref-cache")
            finally:
                subprocess.run(["git", "-C", str(REPO), "worktree", "remove", "--force", str(ref)], check=True)
        label = f"this checkout {revision(REPO)}"  # before the run: a commit made meanwhile is not what ran
        revisions[label] = measure(REPO, args.dataset, params, args.keep or Path(tmp) / "cache")
    result = {"command": command, "dataset": args.dataset, "cores": os.cpu_count(),
              "row": f"train.profile=cpu, train.epochs={args.epochs}, train.threads={args.threads}",
              "revisions": revisions}
    name = "experiment_cost" if args.dataset == "synth" else f"experiment_cost_{args.dataset}"
    write_result(name, result)
    (REPO / "reports" / "benchmarks" / f"{name}.md").write_text(markdown(result))


if __name__ == "__main__":
    main()
