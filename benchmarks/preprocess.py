"""Benchmark: the preprocessing stages on 100k-point clouds at k = 700.

One test cloud (torus100k: its 5000 .pidx queries) and one training cloud (its noisy twin at s = 0.05: a pool of
20000 queries) are written as PCPNet files. Each stage runs in a fresh process (upstream stores cached), which
reports each unit's time and the process's peak RSS above its baseline after loading. Then, in this process, the
knn stage is computed again (its store removed first, untimed) beside a bare
``scipy.spatial.cKDTree(points).query(queries, k=700, workers=-1)`` of the same queries, and the time ratio
printed; stored bytes per stage are summed from the cache folder.

    python benchmarks/preprocess.py [--synth]

With ``--synth`` it also times the whole ``synth`` preprocessing (every preprocessing stage of all 144 clouds,
generation included) in a fresh cache through ``normals run --scheduler processes`` with one worker per core.
Writes reports/benchmarks/preprocess.json and reports/benchmarks/preprocess.md; with ``--keep L`` the synth run
stores the first L ids of every global draw instead of what its readers take (``-p global_sampling.keep=L``; 1200:
all of them, as before version 4) and the files are preprocess_keepL.json and .md.

    python benchmarks/preprocess.py [--synth [--keep L]]
"""
from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks._report import write_result  # noqa: E402
from stages.app import PIPELINE, workspace  # noqa: E402
from stages.commands.export import write_pcpnet_files  # noqa: E402
from stages.synth.generate import generate_cloud  # noqa: E402

TEST, TRAIN = "torus100k", "torus100k_noise_white_5.00e-02"
REPEATS = 5  # best of, for each of the three timings
STAGES = ["source", "queries", "knn", "global_sampling", "pca_frames", "twin_match", "confidence"]

CHILD = """
import json, resource, sys, time
from stages.app import workspace
ws = workspace(cache=sys.argv[1], manifests=[sys.argv[2]])
plan = ws.plan(["bench"], only=[sys.argv[3]])
base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
report = ws.run(plan=plan, scheduler="sync")
assert report.ok, [r.error for r in report.results]
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
print(json.dumps({"units": {r.unit.member: r.seconds for r in report.results if r.status == "computed"},
                  "peak_rss_mb": (peak - base) / 1024}))
"""


def write_dataset(root: Path) -> Path:
    for name in (TEST, TRAIN):
        cloud = generate_cloud("torus", name, n=100_000, seed=0)
        write_pcpnet_files(root, name, cloud["points"], cloud["normals"], cloud["pidx"])
    (root / "train.txt").write_text(TRAIN + "\n")
    (root / "test.txt").write_text(TEST + "\n")
    manifest = root / "bench.yaml"
    manifest.write_text(f"datasets:\n  bench:\n    kind: pcpnet_dir\n    root: {root}\n    train: [train.txt]\n"
                        "    test: {None: test.txt}\n")
    return manifest


def stored_mb(cache: Path, stage: str) -> float:
    folder = cache / "stores" / stage
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file()) / 1e6


def knn_plan(ws, shape: str) -> list:
    """The plan of the knn unit of one bench shape alone (its upstream units are complete)."""
    return [i for i in ws.plan(["bench"], only=["knn"]) if i.unit.stage == "knn" and i.unit.member == shape]


def knn_ratio(cache: Path, manifest: Path) -> dict:
    from scipy.spatial import cKDTree

    from stages.ops.knn import KnnIndex

    ws = workspace(cache=cache, manifests=[manifest])
    out = {}
    for shape in (TEST, TRAIN):
        points = ws.open("source", "bench", shape)["points"]
        ids = ws.open("queries", "bench", shape)["ids"]
        best_stage = best_bare = best_op = np.inf
        for _ in range(REPEATS):
            # A first computation, as a user's run makes it: the store is removed (untimed) rather than replaced
            # by --force, whose removal of the old store would count in the unit's time.
            shutil.rmtree(ws.cache.store_path("knn", knn_plan(ws, shape)[0].key), ignore_errors=True)
            plan = knn_plan(ws, shape)
            assert plan[0].action == "run"
            with contextlib.redirect_stdout(io.StringIO()):
                report = ws.run(plan=plan, scheduler="sync")
            best_stage = min(best_stage, report.results[0].seconds)
            start = time.perf_counter()
            cKDTree(points).query(points[ids], k=700, workers=-1)
            best_bare = min(best_bare, time.perf_counter() - start)
            start = time.perf_counter()
            KnnIndex(points).query(ids, 700)
            best_op = min(best_op, time.perf_counter() - start)
        out[shape] = {"queries": int(len(ids)), "stage_s": round(best_stage, 3), "op_s": round(best_op, 3),
                      "bare_ckdtree_s": round(best_bare, 3), "ratio": round(best_stage / best_bare, 3),
                      "op_ratio": round(best_op / best_bare, 3)}
    return out


def synth_preprocessing(root: Path, dataset: str = "synth", keep: int | None = None) -> dict:
    """Wall time of a whole dataset's preprocessing in a fresh cache, and each stage's summed unit seconds; ``keep``:
    a given global_sampling.keep (None: the plan's)."""
    ws = workspace(cache=root / "synth-cache")
    given = {} if keep is None else {"global_sampling": {"keep": keep}}
    plan = ws.plan([dataset], only=STAGES, params=given)
    sampling = next(item for item in plan if item.unit.stage == "global_sampling")
    workers = os.cpu_count() or 1
    start = time.perf_counter()
    with contextlib.redirect_stdout(io.StringIO()):
        report = ws.run(plan=plan, scheduler="processes", workers=workers)
    wall = time.perf_counter() - start
    assert report.ok, [r.error for r in report.failures]
    unit_s: dict[str, float] = {}
    for r in report.results:
        unit_s[r.unit.stage] = unit_s.get(r.unit.stage, 0.0) + r.seconds
    return {"command": f"normals run --dataset {dataset} --only {' --only '.join(STAGES)} --scheduler processes "
                       f"--workers {workers}" + ("" if keep is None else f" -p global_sampling.keep={keep}"),
            "units": len(report.results), "wall_s": round(wall, 1),
            "unit_s_by_stage": {k: round(v, 1) for k, v in unit_s.items()},
            "global_sampling": {"r": sampling.params.r, "keep": sampling.params.keep,
                                "keep_from": "given" if keep is not None else sampling.derived.get("keep")},
            "stored_mb": round(sum(stored_mb(root / "synth-cache", stage) for stage in STAGES), 1)}


def markdown(result: dict) -> str:
    lines = ["# Preprocessing on 100k-point clouds (k = 700)", "", f"Command: `{result['command']}` "
             f"({result['cores']} cores). Test cloud: {TEST} (5000 .pidx queries); training cloud: {TRAIN} "
             "(pool of 20000). Peak RSS is the stage process's growth above its baseline.", "",
             "| stage | test cloud s | training cloud s | peak RSS MB | stored MB |", "|---|---|---|---|---|"]
    for stage, row in result["stages"].items():
        lines.append(f"| {stage} | {row['units'].get(TEST, '–')} | {row['units'].get(TRAIN, '–')} | "
                     f"{row['peak_rss_mb']:.0f} | {row['stored_mb']:.1f} |")
    lines += ["", "kNN stage vs a bare `cKDTree(points).query(queries, k=700, workers=-1)` in one process "
              f"(best of {REPEATS}, each a first computation of the unit). The stage includes reading its inputs "
              "and publishing its store (write, read-back check, fsync); the op is "
              "`stages.ops.knn.KnnIndex(points).query(ids, 700)` alone:", "",
              "| cloud | queries | stage s | op s | bare cKDTree s | stage / bare | op / bare |",
              "|---|---|---|---|---|---|---|"]
    for shape, row in result["knn_vs_ckdtree"].items():
        lines.append(f"| {shape} | {row['queries']} | {row['stage_s']} | {row['op_s']} | {row['bare_ckdtree_s']} | "
                     f"{row['ratio']} | {row['op_ratio']} |")
    synth = result.get("synth_preprocessing")
    if synth is None:
        lines += ["", "Whole `synth` preprocessing: not measured in this run (`--synth`)."]
    else:
        lines += ["", f"Whole `synth` preprocessing (144 clouds of 100k points, every stage above, fresh cache): "
                  f"**{synth['wall_s'] / 60:.1f} min** wall for {synth['units']} units (`{synth['command']}`); "
                  f"{synth['stored_mb']} MB stored. Summed unit seconds by stage: "
                  + ", ".join(f"{k} {v}" for k, v in synth["unit_s_by_stage"].items()) + "."]
        if "global_sampling" in synth:
            sampling = synth["global_sampling"]
            source = {"given": "given with -p", None: "its default: nothing in this plan reads the draws"}.get(
                sampling["keep_from"], f"from {sampling['keep_from']}: the most any reader of this plan takes")
            lines += ["", f"The draws are r' = {sampling['r']} points, of which the first {sampling['keep']} are "
                      f"drawn and stored (`global_sampling.keep`, {source}; docs/method.md §2.4)."]
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--synth", action="store_true", help="also time the whole synth preprocessing")
    parser.add_argument("--keep", type=int, default=None, help="with --synth: global_sampling.keep for its run")
    args = parser.parse_args()
    if args.keep is not None and not args.synth:
        parser.error("--keep needs --synth")
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        manifest = write_dataset(root)
        cache = root / "cache"
        stages = {}
        for stage in STAGES:
            proc = subprocess.run([sys.executable, "-c", CHILD, str(cache), str(manifest), stage], env=env,
                                  capture_output=True, text=True, check=True)
            row = json.loads(proc.stdout.strip().splitlines()[-1])
            row["units"] = {k: round(v, 3) for k, v in row["units"].items()}
            row["stored_mb"] = round(stored_mb(cache, stage), 1)
            stages[stage] = row
            print(stage, row)
        ratio = knn_ratio(cache, manifest)
        print("knn_vs_ckdtree", ratio, flush=True)
        synth = synth_preprocessing(root, keep=args.keep) if args.synth else None
    suffix = "" if args.keep is None else f"_keep{args.keep}"
    result = {"command": "python benchmarks/preprocess.py" + (" --synth" if args.synth else "")
              + ("" if args.keep is None else f" --keep {args.keep}"),
              "cores": os.cpu_count(), "k": 700, "stages": stages, "knn_vs_ckdtree": ratio,
              "target": "knn stage / bare cKDTree <= 1.2"}
    if synth is not None:
        result["synth_preprocessing"] = synth
    write_result(f"preprocess{suffix}", result)
    (REPO / "reports" / "benchmarks" / f"preprocess{suffix}.md").write_text(markdown(result))


if __name__ == "__main__":
    assert [s.name for s in PIPELINE.stages][:len(STAGES)] == STAGES  # the preprocessing stages lead the DAG
    main()
