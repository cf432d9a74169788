"""``normals experiments``: list the named experiments (stages/commands/named_experiments.py) and whether each is
trained, or train and evaluate some.

An experiment's row enters the report when its ``train`` unit is complete for base + overrides ("renders whichever
were trained"); ``normals experiments --run NAME`` trains and evaluates one. With ``--seeds N`` each runs and is
listed under N training seeds, and the spread over seeds and the paired intervals of the paper's comparisons are
written (stages/commands/seed_report.py).
"""
from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from pipeline.cli import Command, parse_overrides
from pipeline.errors import SetupError
from stages.commands.named_experiments import EXPERIMENTS, trained_experiments
from stages.commands.seed_report import seed_values, trained_seeds, with_seed, write_seed_report


def _seed_count(text: str) -> int:
    if not text.isdigit() or int(text) < 1:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 1; got {text!r}")
    return int(text)


def _experiments_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--run", nargs="+", default=[], metavar="NAME", help="train and evaluate these experiments")
    parser.add_argument("--seeds", type=_seed_count, default=None, metavar="N",
                        help="under N training seeds, train.seed = base (-p train.seed, default 2022) + 0..N-1: "
                             "--run trains each, the listing shows each, and after --run the seed tables are written")
    parser.add_argument("--report", action="store_true",
                        help="write the seed tables (seeds_table1, paired_intervals) of what is trained, without "
                             "--run (under --seeds N, default 1)")
    parser.add_argument("--out", type=Path, default=None, help="folder of the seed tables (default reports/<dataset>)")


def cmd_experiments(args: argparse.Namespace, ws: Any) -> int:
    base = parse_overrides(args.params)
    dataset = ws.dataset_names([args.dataset] if args.dataset else None)[0]
    unknown = [n for n in args.run if n not in EXPERIMENTS]
    if unknown:
        raise SetupError(f"unknown experiment {unknown[0]!r}; the experiments are {', '.join(EXPERIMENTS)}")
    # the seed tables are written after a --run under --seeds, or on --report; otherwise --out would be ignored
    report = args.report or (args.seeds is not None and bool(args.run))
    if args.out is not None and not report:
        raise SetupError("--out is the folder of the seed tables: give --run with --seeds N, or --report")
    if args.seeds is None and not args.report:
        return _single_seed(args, ws, dataset, base)

    seeds = seed_values(base, args.seeds or 1)
    for name in args.run:
        for seed in seeds:
            if not _train(args, ws, dataset, EXPERIMENTS[name].params(with_seed(base, seed)), f"{name} (seed {seed})"):
                return 1
    if not args.run:
        found = trained_seeds(ws, dataset, base, seeds)
        for experiment in EXPERIMENTS.values():
            have = found[experiment.name]
            lacking = [s for s in seeds if s not in have]
            state = "; ".join(part for part in (have and f"trained {' '.join(map(str, have))}",
                                                lacking and f"not trained {' '.join(map(str, lacking))}") if part)
            print(f"{experiment.name:22} {experiment.table:6}  {state}  {experiment.title}")
    if report:
        files = write_seed_report(ws, dataset, args.out or Path("reports") / dataset, base, len(seeds),
                                  getattr(args, "scheduler", "threads"), getattr(args, "workers", None))
        print(files[2].read_text())
        print(f"wrote {len(files)} files to {files[0].parent}")
    return 0


def _single_seed(args: argparse.Namespace, ws: Any, dataset: str, base: dict[str, dict[str, Any]]) -> int:
    """Without --seeds: train --run's experiments under the base setting, or list whether each is trained."""
    for name in args.run:
        if not _train(args, ws, dataset, EXPERIMENTS[name].params(base), name):
            return 1
    if not args.run:
        trained = {e.name for e, _ in trained_experiments(ws, dataset, base)}
        for experiment in EXPERIMENTS.values():
            state = "trained" if experiment.name in trained else "not trained"
            print(f"{experiment.name:22} {experiment.table:6}  {state:11}  {experiment.title}")
    return 0


def _train(args: argparse.Namespace, ws: Any, dataset: str, params: dict[str, dict[str, Any]], what: str) -> bool:
    """Train and evaluate one setting up to its tables (a report afterwards only reads them); False: units failed,
    and the first failure is printed."""
    report = ws.run([dataset], only=["tables"], params=params, scheduler=getattr(args, "scheduler", "threads"),
                    workers=getattr(args, "workers", None), keep_going=True)
    if report.failures:
        first = report.failures[0]
        print(f"{what}: {len(report.failures)} units failed, e.g. {first.unit}: {first.error}")
        return False
    print(f"{what}: trained and evaluated")
    return True


# -p is the base setting every experiment's overrides go on top of; --run trains, so it computes
COMMANDS = (Command("experiments", "list the named experiments (Tables 1, 4, 5, Figure 1 (B)) and whether each is "
                    "trained, or run them, under one or --seeds N training seeds (-p: the base setting under every "
                    "experiment's overrides)", _experiments_args,
                    cmd_experiments, params=True, datasets="one", compute=True),)
