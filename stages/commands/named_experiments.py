"""The named experiments: parameter overrides on top of a base setting (the profile, epochs, ... given by ``-p``),
one trained network each, and the table of the paper each belongs to (docs/method.md §6 Table 4, §9.6-9.7 Table 5,
§9.14 Figure 1 (B)); and which of them are trained in a cache.

Experiments whose overrides give the same parameters share one cached network (``unweighted`` is Table 4's
"+ neighbour-sin", ``ours_s`` its "+ surface confidence"). ``normals experiments`` (stages/commands/experiments.py)
lists and trains them; the report and the seed tables render whichever are trained.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from pipeline.keys import canonical_json
from pipeline.params import build_params, merge_params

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
