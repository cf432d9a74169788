"""Kill campaign: SIGKILL ``normals run`` at random moments until it completes, and compare with an uninterrupted run.

Phases, all through the real CLI in child processes (``OMP_NUM_THREADS=1``), each in its own cache folder. The
children run a snapshot of ``pipeline/``, ``stages/`` and the shipped manifest copied at the start (its digest is in
the report), so edits to the working tree during the campaign change no key:

1. reference: one uninterrupted run of ``--dataset D --only O`` (timed).
2. kill rounds (``--signals KILL``): from an empty cache, start the run, SIGKILL its process group after a seeded
   random delay, start it again, ... until a run exits by itself; then one ``--force F`` rerun is killed the same
   way while a thread polls every store of stage F and counts the moments a store path is absent or reads as
   incomplete (an atomic replace never shows either); a last ``--force F`` run completes the replace (its start-up
   cleanup removes what the killed one left). The round's
   complete stores are then compared with the reference's (same keys, same recorded dtype, shape and sha256 per
   array), ``normals verify`` must find none corrupt, and leftover temporaries (``*.zarr.tmp-*``, ``*.zarr.old-*``,
   ``.*.json.tmp-*``) are counted. Rounds continue until ``--kills`` kills in all.
3. SIGINT (``--signals INT``): from a partly computed cache, SIGINT at a random moment; time from the signal to the
   exit and the exit code (a run still alive after ``--int-grace`` seconds is SIGKILLed and counted as hung).
4. damage (``--signals CORRUPT``): ``--corrupt-rounds`` copies of the reference cache, in each ``--damaged`` random
   stores damaged at random chunk files (3 bytes flipped, or the file deleted); then, without ``verify``, one run
   that recomputes the targets (``--force`` of each ``--only`` stage, so every damaged store is an input of some
   unit). Counted: runs that failed, target stores made from damaged data (they differ from the reference) and
   mismatches with the reference, each of which must be 0; the run's ``recomputed after damage`` lines; and the
   damaged stores no unit read (upstream of stores the targets read, which the lazy plan does not need), which
   ``normals verify`` finds afterwards.

Writes reports/benchmarks/kill_campaign.md and .json (``--report NAME``: the same under that name), with the exact
command at the top.

    python benchmarks/kill_campaign.py [--kills 100] [--seed 0] [--signals KILL INT]
    python benchmarks/kill_campaign.py --signals CORRUPT --corrupt-rounds 10 --report kill_campaign_corrupt
"""
from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import random
import shlex
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
RECORD = "_complete.json"
TEMP_MARKS = (".zarr.tmp-", ".zarr.old-", ".json.tmp-")


def snapshot(work: Path) -> tuple[Path, str]:
    """Copy the code the children run into ``work/code``; returns it and a sha256 over its files."""
    code = work / "code"
    shutil.rmtree(code, ignore_errors=True)
    code.mkdir(parents=True)
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc")
    for name in ("pipeline", "stages"):
        shutil.copytree(REPO / name, code / name, ignore=ignore)
    shutil.copy2(REPO / "data_manifest.yaml", code / "data_manifest.yaml")
    digest = hashlib.sha256()
    for path in sorted(p for p in code.rglob("*") if p.is_file()):
        digest.update(str(path.relative_to(code)).encode() + b"\0" + path.read_bytes())
    return code, digest.hexdigest()


class Runner:
    def __init__(self, args: argparse.Namespace, work: Path, code: Path):
        self.args = args
        self.work = work
        self.code = code
        self.env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1", "PYTHONPATH": str(code)}
        self.base = [sys.executable, "-m", "stages.command"]

    def run_args(self, cache: Path, force: str | None = None) -> list[str]:
        cmd = [*self.base, "run", "--cache", str(cache), "--dataset", self.args.dataset, "--no-progress"]
        for stage in self.args.only:
            cmd += ["--only", stage]
        return cmd + (["--force", force] if force else [])

    def start(self, cmd: list[str], log: Path) -> subprocess.Popen:
        fh = open(log, "ab")
        try:
            return subprocess.Popen(cmd, cwd=self.code, env=self.env, stdout=fh, stderr=subprocess.STDOUT,
                                    start_new_session=True)
        finally:
            fh.close()

    def run_to_end(self, cmd: list[str], log: Path) -> tuple[int, float]:
        start = time.perf_counter()
        proc = self.start(cmd, log)
        return proc.wait(), time.perf_counter() - start


def complete_stores(cache: Path) -> dict[str, dict]:
    """``stage/key`` -> recorded arrays of every complete store (a ``<key>.zarr`` whose record names its key)."""
    out = {}
    base = cache / "stores"
    for stage_dir in sorted(base.iterdir()) if base.is_dir() else []:
        for path in sorted(stage_dir.glob("*.zarr")):
            try:
                record = json.loads((path / RECORD).read_text())
            except (OSError, ValueError):
                continue
            if record.get("key") == path.name[:-5]:
                out[f"{stage_dir.name}/{path.name[:-5]}"] = record["arrays"]
    return out


def leftovers(cache: Path) -> list[str]:
    """Temporaries anywhere in the cache (store temps, replaced stores, atomic-JSON temps)."""
    return sorted(str(p.relative_to(cache)) for p in cache.rglob("*") if any(m in p.name for m in TEMP_MARKS)
                  and not any(m in part for part in p.relative_to(cache).parts[:-1] for m in TEMP_MARKS))


class AbsencePoller(threading.Thread):
    """Polls the store paths of one stage; counts polls where a path is absent or has no valid record."""

    def __init__(self, paths: list[Path]):
        super().__init__(daemon=True)
        self.paths = paths
        self.stop = threading.Event()
        self.polls = self.absent = 0

    def run(self) -> None:
        while not self.stop.is_set():
            for path in self.paths:
                self.polls += 1
                try:
                    ok = json.loads((path / RECORD).read_text()).get("key") == path.name[:-5]
                except (OSError, ValueError):
                    ok = False
                self.absent += not ok


def compare(ref: dict[str, dict], ours: dict[str, dict]) -> dict:
    keys = sorted(set(ref) | set(ours))
    mismatched = [k for k in keys if ref.get(k) != ours.get(k)]
    return {"compared": len(keys), "mismatches": len(mismatched), "mismatched": mismatched[:10]}


def verify(runner: Runner, cache: Path, log: Path) -> dict:
    proc = subprocess.run([*runner.base, "verify", "--cache", str(cache)], cwd=runner.code, env=runner.env,
                          capture_output=True, text=True)
    with open(log, "a", encoding="utf-8") as fh:
        fh.write(proc.stdout + proc.stderr)
    return {"rc": proc.returncode, "summary": (proc.stdout.strip().splitlines() or [""])[-1]}


def kill_rounds(runner: Runner, rng: random.Random, ref: dict[str, dict], t_ref: float) -> dict:
    args = runner.args
    rounds, kills_total = [], 0
    while kills_total < args.kills:
        index = len(rounds)
        cache = runner.work / f"kill-{index:02d}"
        log = runner.work / f"kill-{index:02d}.log"
        kills, starts, delays, temps_after_kill = 0, 0, [], []
        while True:
            starts += 1
            delay = rng.uniform(args.min_delay, args.max_delay)
            proc = runner.start(runner.run_args(cache), log)
            try:
                rc = proc.wait(timeout=delay)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
                kills += 1
                delays.append(round(delay, 3))
                temps_after_kill.append(len(leftovers(cache)))
                continue
            if rc != 0:
                raise SystemExit(f"round {index}: an unkilled run exited {rc}; see {log}")
            break
        poller = AbsencePoller([cache / "stores" / f"{k}.zarr" for k in ref if k.split("/")[0] == args.force])
        poller.start()
        force_delay = rng.uniform(args.min_delay, args.max_delay)
        proc = runner.start(runner.run_args(cache, force=args.force), log)
        try:
            force_rc = proc.wait(timeout=force_delay)
            force_killed = False
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
            force_rc, force_killed = -9, True
            kills += 1
            temps_after_kill.append(len(leftovers(cache)))
        finish_rc, _ = runner.run_to_end(runner.run_args(cache, force=args.force), log)
        poller.stop.set()
        poller.join()
        left = leftovers(cache)
        result = {"round": index, "kills": kills, "starts": starts, "delays_s": delays,
                  "temps_seen_after_kills_max": max(temps_after_kill, default=0),
                  "force_killed": force_killed, "force_rc": force_rc, "force_finish_rc": finish_rc,
                  "absent_polls": poller.absent, "polls": poller.polls,
                  "leftovers": len(left), "leftover_names": left[:10],
                  **compare(ref, complete_stores(cache)), "verify": verify(runner, cache, log)}
        rounds.append(result)
        kills_total += kills
        print(json.dumps({k: v for k, v in result.items() if k not in ("delays_s", "leftover_names")}), flush=True)
        if not args.keep_caches:
            shutil.rmtree(cache, ignore_errors=True)
    return {"rounds": rounds, "kills": kills_total, "runs_started": sum(r["starts"] for r in rounds)
            + 2 * len(rounds), "stores_compared": sum(r["compared"] for r in rounds),
            "mismatches": sum(r["mismatches"] for r in rounds), "leftovers": sum(r["leftovers"] for r in rounds),
            "absent_polls": sum(r["absent_polls"] for r in rounds), "polls": sum(r["polls"] for r in rounds),
            "verify_corrupt": sum(r["verify"]["rc"] != 0 for r in rounds), "reference_s": round(t_ref, 2)}


def damage_store(store: Path, rng: random.Random) -> str:
    """Flip 3 bytes of one of the store's chunk files, or delete it; which, as ``flip`` or ``delete``."""
    chunks = sorted(p for p in store.rglob("*") if p.is_file() and p.name not in ("zarr.json", RECORD))
    chunk = rng.choice(chunks)
    if rng.random() < 0.5:
        chunk.unlink()
        return "delete"
    data = bytearray(chunk.read_bytes())
    for at in rng.sample(range(len(data)), min(3, len(data))):
        data[at] ^= 1 << rng.randrange(8)
    chunk.write_bytes(bytes(data))
    return "flip"


def corrupt_rounds(runner: Runner, rng: random.Random, ref: dict[str, dict], ref_cache: Path) -> dict:
    args = runner.args
    rounds = []
    for index in range(args.corrupt_rounds):
        cache = runner.work / f"corrupt-{index:02d}"
        log = runner.work / f"corrupt-{index:02d}.log"
        shutil.rmtree(cache, ignore_errors=True)
        shutil.copytree(ref_cache, cache)
        damaged = {name: damage_store(cache / "stores" / f"{name}.zarr", rng)
                   for name in rng.sample(sorted(ref), min(args.damaged, len(ref)))}
        forced = runner.run_args(cache) + [flag for stage in args.only for flag in ("--force", stage)]
        rc, _ = runner.run_to_end(forced, log)
        after = complete_stores(cache)
        from_damaged = [k for k in ref if k.split("/")[0] in args.only and k in after and after[k] != ref[k]]
        result = {"round": index, "damaged": len(damaged),
                  "flipped": sum(m == "flip" for m in damaged.values()),
                  "deleted": sum(m == "delete" for m in damaged.values()),
                  "rc": rc, "recomputed_after_damage": log.read_text().count("recomputed after damage"),
                  "results_from_damaged": len(from_damaged),
                  **compare(ref, after), "verify": verify(runner, cache, log)}
        rounds.append(result)
        print(json.dumps(result), flush=True)
        if not args.keep_caches:
            shutil.rmtree(cache, ignore_errors=True)
    return {"rounds": rounds, "damaged": sum(r["damaged"] for r in rounds),
            "flipped": sum(r["flipped"] for r in rounds), "deleted": sum(r["deleted"] for r in rounds),
            "results_from_damaged": sum(r["results_from_damaged"] for r in rounds),
            "left_unread": sum(int(r["verify"]["summary"].split(" ok, ")[1].split()[0]) for r in rounds),
            "mismatches": sum(r["mismatches"] for r in rounds),
            "recomputed_after_damage": sum(r["recomputed_after_damage"] for r in rounds),
            "runs_failed": sum(r["rc"] != 0 for r in rounds)}


def sigint_trials(runner: Runner, rng: random.Random) -> dict:
    args = runner.args
    trials = []
    cache = runner.work / "sigint"
    log = runner.work / "sigint.log"
    for index in range(args.int_trials):
        if index % 4 == 0:  # a fresh cache every few trials, so signals land in every stage, not only the last
            shutil.rmtree(cache, ignore_errors=True)
        delay = rng.uniform(args.min_delay, args.max_delay)
        proc = runner.start(runner.run_args(cache), log)
        try:
            rc = proc.wait(timeout=delay)
            trials.append({"delay_s": round(delay, 3), "finished_before_signal": True, "rc": rc})
            continue
        except subprocess.TimeoutExpired:
            pass
        sent = time.perf_counter()
        os.killpg(proc.pid, signal.SIGINT)
        try:
            rc = proc.wait(timeout=args.int_grace)
            hung = False
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            rc, hung = proc.wait(), True
        trials.append({"delay_s": round(delay, 3), "finished_before_signal": False, "rc": rc, "hung": hung,
                       "latency_s": round(time.perf_counter() - sent, 3), "leftovers": len(leftovers(cache))})
    signalled = [t for t in trials if not t["finished_before_signal"]]
    lat = sorted(t["latency_s"] for t in signalled)
    codes: dict[str, int] = {}
    for t in signalled:
        codes[str(t["rc"])] = codes.get(str(t["rc"]), 0) + 1
    return {"trials": trials, "signalled": len(signalled), "exit_codes": codes,
            "hung": sum(t["hung"] for t in signalled),
            "latency_s": {"median": round(statistics.median(lat), 3), "p90": lat[math.ceil(0.9 * len(lat)) - 1],
                          "max": lat[-1]} if lat else None}


def write_report(command: str, result: dict, name: str) -> None:
    out = REPO / "reports" / "benchmarks"
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{name}.json").write_text(json.dumps({"command": command, **result}, indent=1) + "\n")
    lines = ["# Kill campaign", "", "```bash", command, "```", "",
             f"`normals run --dataset {result['dataset']} {' '.join('--only ' + o for o in result['only'])}`, "
             f"`OMP_NUM_THREADS=1`, seed {result['seed']}, random delays "
             f"U({result['min_delay_s']}, {result['max_delay_s']}) s after each start; wall time "
             f"{result['wall_s']:.0f} s. Code: the working tree over git {result['git_head'][:10]} as copied at the "
             f"start (sha256 of the copy {result['code_sha256'][:16]}).", ""]
    kill = result.get("kill")
    if kill:
        lines += ["## SIGKILL", "",
                  f"Uninterrupted reference run: {kill['reference_s']} s, {result['reference_stores']} stores.", "",
                  "| rounds | kills | runs started | stores compared | mismatches | verify corrupt | leftover temps "
                  "| store absent / polls during a killed `--force` |",
                  "|---|---|---|---|---|---|---|---|",
                  f"| {len(kill['rounds'])} | {kill['kills']} | {kill['runs_started']} | {kill['stores_compared']} "
                  f"| {kill['mismatches']} | {kill['verify_corrupt']} | {kill['leftovers']} "
                  f"| {kill['absent_polls']} / {kill['polls']} |", "",
                  "A round: kills until a run completes, one killed and one finished `--force "
                  f"{result['force']}` rerun, then the comparison with the reference (keys and "
                  "recorded per-array dtype, shape, sha256), `normals verify` and a count of temporaries "
                  "(`*.zarr.tmp-*`, `*.zarr.old-*`, `.*.json.tmp-*`). Temporaries seen right after a kill (max "
                  "per round): " + ", ".join(str(r["temps_seen_after_kills_max"]) for r in kill["rounds"]) +
                  " (removed by the next run's start-up cleanup).", ""]
    sigint = result.get("sigint")
    if sigint:
        lat = sigint["latency_s"] or {}
        lines += ["## SIGINT", "",
                  f"{sigint['signalled']} runs signalled (of {len(sigint['trials'])} started); exit codes "
                  f"{sigint['exit_codes']}; hung past {result['int_grace_s']} s: {sigint['hung']}.", "",
                  f"Time from SIGINT to exit: median {lat.get('median')} s, p90 {lat.get('p90')} s, "
                  f"max {lat.get('max')} s.", ""]
    damage = result.get("corrupt")
    if damage:
        lines += ["## Damage without verify", "",
                  f"{len(damage['rounds'])} rounds, {damage['damaged']} damaged stores ({damage['flipped']} with 3 "
                  f"bytes flipped in a chunk, {damage['deleted']} with a chunk deleted).", "",
                  "| runs that failed | target stores made from damaged data | mismatches with the reference "
                  "| `recomputed after damage` lines | damaged stores no unit read (found by verify afterwards) |",
                  "|---|---|---|---|---|",
                  f"| {damage['runs_failed']} | {damage['results_from_damaged']} | {damage['mismatches']} "
                  f"| {damage['recomputed_after_damage']} | {damage['left_unread']} |", "",
                  "A round: a copy of the reference cache, damaged stores, then one `normals run` with `--force` of "
                  "the targets, as a user would run it (no `--keep-going`): a deleted chunk is planned as "
                  "`corrupt` and recomputed; a unit that reads a flipped byte sets its store aside, and a further "
                  "pass of the same run recomputes it and its readers. A damaged store that no unit reads (an "
                  "input of inputs whose stores are complete) is left alone by the lazy plan: it is used by "
                  "nothing, and the first read of it would find it.", ""]
    (out / f"{name}.md").write_text("\n".join(lines))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", default="synth-mini")
    parser.add_argument("--only", action="append", default=None, help="target stages (default confidence, baseline)")
    parser.add_argument("--force", default="confidence", help="stage whose forced rerun is killed in each round")
    parser.add_argument("--kills", type=int, default=100, help="SIGKILLs in all (rounds continue until reached)")
    parser.add_argument("--int-trials", type=int, default=16)
    parser.add_argument("--int-grace", type=float, default=60.0)
    parser.add_argument("--min-delay", type=float, default=0.3)
    parser.add_argument("--max-delay", type=float, default=10.0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--signals", nargs="+", default=["KILL", "INT"], choices=["KILL", "INT", "CORRUPT"])
    parser.add_argument("--corrupt-rounds", type=int, default=10)
    parser.add_argument("--damaged", type=int, default=8, help="stores damaged per corrupt round")
    parser.add_argument("--report", default="kill_campaign", help="reports/benchmarks/REPORT.md and .json")
    parser.add_argument("--work", type=Path, default=None, help="folder for the caches and logs (default: a temp)")
    parser.add_argument("--keep-caches", action="store_true")
    args = parser.parse_args(argv)
    args.only = args.only or ["confidence", "baseline"]
    command = "python benchmarks/kill_campaign.py " + " ".join(shlex.quote(a) for a in (sys.argv[1:] if argv is None
                                                                                        else argv))
    work = args.work or Path(tempfile.mkdtemp(prefix="kill-campaign-"))
    work.mkdir(parents=True, exist_ok=True)
    code, code_digest = snapshot(work)
    runner = Runner(args, work, code)
    rng = random.Random(args.seed)
    start = time.perf_counter()
    ref_cache = work / "reference"
    shutil.rmtree(ref_cache, ignore_errors=True)
    rc, t_ref = runner.run_to_end(runner.run_args(ref_cache), work / "reference.log")
    if rc != 0:
        raise SystemExit(f"the reference run exited {rc}; see {work / 'reference.log'}")
    ref = complete_stores(ref_cache)
    result: dict = {"dataset": args.dataset, "only": args.only, "force": args.force, "seed": args.seed,
                    "min_delay_s": args.min_delay, "max_delay_s": args.max_delay, "int_grace_s": args.int_grace,
                    "reference_stores": len(ref), "work": str(work), "code_sha256": code_digest,
                    "git_head": subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True,
                                               text=True).stdout.strip()}
    if "KILL" in args.signals:
        result["kill"] = kill_rounds(runner, rng, ref, t_ref)
    if "INT" in args.signals:
        result["sigint"] = sigint_trials(runner, rng)
    if "CORRUPT" in args.signals:
        result["corrupt"] = corrupt_rounds(runner, rng, ref, ref_cache)
    result["wall_s"] = round(time.perf_counter() - start, 1)
    write_report(command, result, args.report)
    print(json.dumps({k: v for k, v in result.items() if k not in ("kill", "sigint")}, indent=1))
    kill, damage = result.get("kill", {}), result.get("corrupt", {})
    return 1 if (kill.get("mismatches") or kill.get("leftovers") or kill.get("absent_polls")
                 or damage.get("results_from_damaged") or damage.get("mismatches")) else 0


if __name__ == "__main__":
    sys.exit(main())
