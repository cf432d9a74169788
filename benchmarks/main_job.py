"""Benchmark: the README's two set-up commands as a new user runs them: the main job (``normals run``, no flags, an
empty cache) and, with ``--suite``, the test suite (``pytest -q -n auto --dist loadfile``), each as its own process.

Reports each command's wall time, its CPU time (user + system of the process and its children), its peak resident
memory, the machine's load average before it started (a figure from a busy machine says so) and the main job's final
screen, into reports/benchmarks/main_job.json.

    python benchmarks/main_job.py [--suite] [--cache DIR]
"""
from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks._report import write_result  # noqa: E402


def timed(command: list[str], env: dict[str, str], cwd: Path) -> dict:
    """Run ``command`` to its end; its wall and CPU seconds, peak RSS (MiB), exit code and output."""
    load = os.getloadavg()[0]
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    started = time.perf_counter()
    proc = subprocess.run(command, cwd=cwd, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - started
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return {"command": " ".join(command), "rc": proc.returncode, "wall_s": round(wall, 1),
            "cpu_s": round(after.ru_utime - before.ru_utime + after.ru_stime - before.ru_stime, 1),
            # ru_maxrss is the largest child's peak so far, in KiB on Linux
            "peak_rss_mib": round(after.ru_maxrss / 1024), "load_before": round(load, 2),
            "stdout_tail": proc.stdout.splitlines()[-20:], "stderr_tail": proc.stderr.splitlines()[-5:]}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--suite", action="store_true",
                        help="also time the test suite (pytest -q -n auto --dist loadfile)")
    parser.add_argument("--cache", type=Path, default=None,
                        help="an empty cache folder (default: a fresh temporary one)")
    args = parser.parse_args()
    bin_dir = Path(sys.executable).parent
    with tempfile.TemporaryDirectory() as tmp:
        cache = args.cache or Path(tmp) / "cache"
        env = {**os.environ, "NORMALS_CACHE": str(cache), "NORMALS_DATASETS": str(Path(tmp) / "none.yaml")}
        # a folder of its own, so the job's reports/ and datasets file are not the checkout's
        work = Path(tmp) / "work"
        work.mkdir()
        result = {"main_job": timed([str(bin_dir / "normals"), "run"], env, work)}
        if args.suite:
            # the README's test command, on every core
            suite = [sys.executable, "-m", "pytest", "-q", "-n", "auto", "--dist", "loadfile", "-p", "no:cacheprovider"]
            result["suite"] = timed(suite, os.environ.copy(), REPO)
    result["cores"] = os.cpu_count()
    write_result("main_job", result)
    return 0 if all(r["rc"] == 0 for r in result.values() if isinstance(r, dict)) else 1


if __name__ == "__main__":
    sys.exit(main())
