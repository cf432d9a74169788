"""Benchmark: a no-op ``normals run`` over a 100-shape dataset with everything cached, against the first full run.

Both runs go through the real CLI entry (``stages.app.main``) in this process, on 100 small PCPNet-format clouds
written to a temporary folder. Writes reports/benchmarks/noop_run.json.

    python benchmarks/noop_run.py [--shapes 100] [--points 2000]
"""
from __future__ import annotations

import argparse
import contextlib
import io
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks._report import write_result  # noqa: E402
from stages.app import main  # noqa: E402


def write_dataset(root: Path, shapes: int, points: int) -> Path:
    rng = np.random.default_rng(0)
    names = [f"shape{i:03d}100k" for i in range(shapes)]
    for name in names:
        xyz = rng.normal(size=(points, 3))
        normals = xyz / np.linalg.norm(xyz, axis=1, keepdims=True)
        np.savetxt(root / f"{name}.xyz", xyz, fmt="%.6f")
        np.savetxt(root / f"{name}.normals", normals, fmt="%.6f")
        np.savetxt(root / f"{name}.pidx", rng.permutation(points)[: points // 10], fmt="%d")
    (root / "train.txt").write_text("\n".join(names) + "\n")
    (root / "test.txt").write_text(names[0] + "\n")
    manifest = root / "bench.yaml"
    manifest.write_text(f"default: bench\ndatasets:\n  bench:\n    kind: pcpnet_dir\n    root: {root}\n"
                        "    train: [train.txt]\n    test: {None: test.txt}\n")
    return manifest


def timed_run(args: list[str]) -> float:
    start = time.perf_counter()
    with contextlib.redirect_stdout(io.StringIO()):
        code = main(args)
    assert code == 0, code
    return time.perf_counter() - start


def main_bench() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--shapes", type=int, default=100)
    parser.add_argument("--points", type=int, default=2000)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        manifest = write_dataset(root, args.shapes, args.points)
        common = ["run", "--manifest", str(manifest), "--cache", str(root / "cache"), "--no-progress"]
        first = timed_run(common)
        noop = min(timed_run(common) for _ in range(3))
        # the same no-op as a user types it: a fresh interpreter, imports included
        start = time.perf_counter()
        subprocess.run([sys.executable, "-m", "stages.command", *common], cwd=REPO, check=True, capture_output=True)
        noop_cli = time.perf_counter() - start
    result = {"command": "python benchmarks/noop_run.py " + " ".join(sys.argv[1:]), "shapes": args.shapes,
              "points_per_shape": args.points, "first_run_s": round(first, 3), "noop_run_s": round(noop, 3),
              "noop_cli_process_s": round(noop_cli, 3), "noop_over_first": round(noop / first, 4),
              "target": "no-op under 2 s"}
    write_result("noop_run", result)


if __name__ == "__main__":
    main_bench()
