"""Named experiments: parameter overrides on top of a base setting (the profile, epochs, ... given by ``-p``), one
trained network each, and the table of the paper each belongs to (docs/method.md §6 Table 4, §9.6-9.7 Table 5,
§9.14 Figure 1 (B)).

An experiment's row enters the report when its ``train`` unit is complete for base + overrides ("renders whichever
were trained"); ``normals experiments --run NAME`` trains and evaluates one. Experiments whose overrides give the
same parameters share one cached network (``unweighted`` is Table 4's "+ neighbour-sin", ``ours_s`` its
"+ surface confidence"). With ``--seeds N`` each runs and is listed under N training seeds, and the spread over seeds
and the paired intervals of the paper's comparisons are written (stages/commands/seed_report.py).
"""
from __future__ import annotations

import argparse
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pipeline.cli import Command
from pipeline.params import build_params, merge_params
from pipeline.keys import canonical_json

TABLE_TITLES = {"table1": "Table 1 (confidence weighting)",
                "table4": "Table 4: ablation, Average unoriented RMSE (degrees)",
                "table5": "Table 5: confidence sigma sweep, Average unoriented RMSE (degrees)",
                "fig1": "Figure 1 (B): four training strategies, unoriented RMSE (degrees)"}


@dataclass(frozen=True)
class Experiment:
    """``overrides``: stage -> field -> value over the base parameters; ``quoted``: the paper's PCPNet Average."""

    name: str
    table: str
    title: str
    overrides: dict[str, dict[str, Any]] = field(default_factory=dict)
    quoted: float | None = None

    def params(self, base: dict[str, dict[str, Any]]) -> dict[str, dict[str, Any]]:
        return merge_params(base, self.overrides)


def _train(**values: Any) -> dict[str, dict[str, Any]]:
    return {"train": values}


# Table 4 is cumulative: a baseline without QSTN, z-loss or the sine consistency, then each addition in turn.
_BASELINE = {"weighting": "none", "qstn": False, "lambda_z": 0.0, "consistency": "mse"}
_BEST = {"weighting": "none"}
_SIGMAS = (0.01, 0.02, 0.05, 0.06, 0.1)
_QUOTED_SIGMA_S = {0.1: 11.75, 0.06: 9.85, 0.05: 9.66, 0.02: 11.49, 0.01: 9.77}
_QUOTED_SIGMA_N = {0.06: 9.65, 0.05: 9.70}

EXPERIMENTS: dict[str, Experiment] = {e.name: e for e in (
    Experiment("ours_n", "table1", "Ours(N)", _train(weighting="c_n"), 9.65),
    Experiment("ours_s", "table1", "Ours(S)", _train(weighting="c_s"), 9.66),
    Experiment("unweighted", "table1", "Ours (unweighted)", _train(weighting="none")),
    Experiment("t4_single_baseline", "table4", "single branch: baseline",
               _train(**_BASELINE, global_branch=False), 9.89),
    Experiment("t4_single_best", "table4", "single branch: best", _train(**_BEST, global_branch=False), 9.83),
    Experiment("t4_single_surf", "table4", "single branch: best + surface confidence",
               _train(weighting="c_s", global_branch=False), 9.73),
    Experiment("t4_single_norm", "table4", "single branch: best + normal confidence (sigma_N = 0.05)",
               {"train": {"weighting": "c_n", "global_branch": False}, "confidence": {"sigma_n": 0.05}}, 9.72),
    Experiment("t4_baseline", "table4", "two branch: baseline", _train(**_BASELINE), 9.97),
    Experiment("t4_qstn", "table4", "+ QSTN", _train(**{**_BASELINE, "qstn": True}), 10.07),
    Experiment("t4_z", "table4", "+ z-loss", _train(weighting="none", consistency="mse"), 9.82),
    Experiment("t4_sin", "table4", "+ neighbour-sin (best)", _train(**_BEST), 9.72),
    Experiment("t4_cnd", "table4", "+ modified GT", _train(**_BEST, target="cnd"), 9.87),
    Experiment("t4_surf", "table4", "+ surface confidence (sigma_S = 0.05)", _train(weighting="c_s"), 9.66),
    Experiment("t4_norm", "table4", "+ normal confidence (sigma_N = 0.05)",
               {"train": {"weighting": "c_n"}, "confidence": {"sigma_n": 0.05}}, 9.70),
    *(Experiment(f"t5_sigma_s_{s:g}", "table5", f"surface confidence, sigma_S = {s:g}",
                 {"train": {"weighting": "c_s"}, "confidence": {"sigma_s": s}}, _QUOTED_SIGMA_S.get(s))
      for s in _SIGMAS),
    *(Experiment(f"t5_sigma_n_{s:g}", "table5", f"normal confidence, sigma_N = {s:g}",
                 {"train": {"weighting": "c_n"}, "confidence": {"sigma_n": s}}, _QUOTED_SIGMA_N.get(s))
      for s in _SIGMAS),
    # Figure 1 (B): A is `unweighted`, C is t4_cnd, D is ours_n (they share those models); B trains on the noise-free
    # training clouds alone. The figure's numbers are an image, so none is quoted.
    Experiment("fig1_a", "fig1", "A: whole training set, unweighted", _train(weighting="none")),
    Experiment("fig1_b", "fig1", "B: noise-free training clouds only", _train(weighting="none", columns=["None"])),
    Experiment("fig1_c", "fig1", "C: targets corrected toward the surface (CND)",
               _train(weighting="none", target="cnd")),
    Experiment("fig1_d", "fig1", "D: confidence weighted (Ours(N))", _train(weighting="c_n")),
)}


def in_table(table: str) -> list[Experiment]:
    return [e for e in EXPERIMENTS.values() if e.table == table]


def resolved_params(ws: Any, dataset: str, params: dict[str, dict[str, Any]]) -> str:
    """The canonical JSON of every stage's parameters for ``dataset`` under ``params``, the manifest entry's under
    them as a plan merges them: two settings that resolve alike have the same units (``ours_n`` is the default)."""
    entry = getattr(ws.view(dataset).entry, "params", None) or {}
    return canonical_json(build_params(ws.pipeline, merge_params(entry, params)))


def experiment_settings(ws: Any, dataset: str, base: dict[str, dict[str, Any]]
                        ) -> tuple[dict[str, str], dict[str, dict[str, dict[str, Any]]]]:
    """(experiment name -> its resolved setting (``resolved_params``), resolved setting -> the parameters of the
    first experiment with it), in ``EXPERIMENTS`` order: experiments that resolve alike share one model."""
    of, settings = {}, {}
    for experiment in EXPERIMENTS.values():
        params = experiment.params(base)
        of[experiment.name] = same = resolved_params(ws, dataset, params)
        settings.setdefault(same, params)
    return of, settings


def train_checks(ws: Any, dataset: str, settings: dict[str, dict[str, dict[str, Any]]]) -> dict[str, list]:
    """resolved setting -> its plan of the ``train`` closure (the training shapes' units and ``train``), all from
    one ``Workspace.plan_many``."""
    plans = ws.plan_many([dataset], [(["train"], params) for params in settings.values()])
    return dict(zip(settings, plans))


def trained_experiments(ws: Any, dataset: str, base: dict[str, dict[str, Any]],
                        plans: dict[str, list] | None = None) -> list[tuple[Experiment, str]]:
    """(experiment, its model's label) for every experiment whose ``train`` unit is complete in the cache for base +
    overrides, in ``EXPERIMENTS`` order. plans: resolved setting -> a plan containing its ``train`` unit, made for
    the cache as it is now (``train_checks``' by default: one plan of the train closures of every distinct
    setting)."""
    of, settings = experiment_settings(ws, dataset, base)
    plans = plans if plans is not None else train_checks(ws, dataset, settings)
    labels: dict[str, str | None] = {}
    for same, params in settings.items():
        item = next(i for i in plans[same] if i.unit.stage == "train" and i.unit.dataset == dataset)
        labels[same] = (ws.open_many("train", dataset, params=params, plan=[item])[None].attrs["label"]
                        if item.action == "reuse" else None)
    return [(e, labels[of[e.name]]) for e in EXPERIMENTS.values() if labels[of[e.name]] is not None]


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
    from pipeline.cli import parse_overrides
    from pipeline.errors import SetupError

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

    from stages.commands.seed_report import seed_values, trained_seeds, with_seed, write_seed_report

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
COMMANDS = (Command("experiments", "list the named experiments (Tables 1, 4, 5, Figure 1 (B)) and whether each is trained, or run "
                    "them, under one or --seeds N training seeds (-p: the base setting under every experiment's "
                    "overrides)", _experiments_args,
                    cmd_experiments, params=True, datasets="one", compute=True),)
