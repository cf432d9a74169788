"""The ``normals`` application: this domain's stages and dataset kinds bound to the engine's CLI and API.

The only module that sees every package: the stages (``stages.dag``), the commands and inspectors that orchestrate
them (``stages.commands``), and the dataset kinds. Inspectors are attached here, so no stage imports a command.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

from pipeline.api import Workspace
from pipeline.datasets import DatasetView
from pipeline.manifest import ManifestEntry, manifests_in_effect
from pipeline.stage import Derived, Pipeline, Stage
from stages.commands import denoise, estimate, experiments, export, model, reconstruct, report, ship
from stages.commands.inspect_confidence import inspect_confidence
from stages.commands.inspect_denoise import inspect_denoise
from stages.commands.inspect_training import inspect_training
from stages.commands.run_summary import summarise_run
from stages.dag import (
    baseline,
    confidence,
    denoise_tables,
    evaluate,
    global_sampling,
    imported,
    knn,
    neural_field,
    orient,
    pca_frames,
    predict,
    pretrained,
    queries,
    source,
    tables,
    train,
    twin_match,
)
from stages.dag import denoise as denoise_stage
from stages.datasets import SCHEMAS, resolve_dataset

SHIPPED_MANIFEST = Path(__file__).resolve().parents[1] / "data_manifest.yaml"

def _sources_resolved(sources: tuple[str, ...], pca_k: tuple[int, ...], jet_k: int, jet_degree: int) -> None:
    """orient.sources against the rows the baselines will have under their settled params; asks nothing."""
    orient.refuse_unmatched_sources(sources, baseline.method_rows(
        baseline.BaselineParams(pca_k=pca_k, jet_k=jet_k, jet_degree=jet_degree)))


def _with_sources_check(stage: Stage) -> Stage:
    """``orient`` with its selectors resolved when the plan is made: a ``Derived`` rule on its source Dep, because
    the plan calls those with the settled params of the consumer and of the stages they name (it returns None, so
    nothing is derived). Attached here, where both stages are seen, as no stage imports another."""
    rule = Derived("normal_tolerance", ("sources", "baseline.pca_k", "baseline.jet_k", "baseline.jet_degree"),
                   _sources_resolved)
    return dataclasses.replace(stage, deps=tuple(dataclasses.replace(d, derive=(*d.derive, rule))
                                                 if d.stage == "source" else d for d in stage.deps))


def _resolve(entry: ManifestEntry, name: str) -> DatasetView:
    """The entry's view, its ``params`` checked first, so that a bad one names the datasets file's entry."""
    PIPELINE.check_params(entry.params, f"{entry.where}: dataset {name!r} params")
    return resolve_dataset(entry, name)


PIPELINE = Pipeline(
    stages=(source.STAGE, queries.STAGE, knn.STAGE, global_sampling.STAGE, pca_frames.STAGE, twin_match.STAGE,
            dataclasses.replace(confidence.STAGE, inspector=inspect_confidence), baseline.STAGE,
            dataclasses.replace(train.STAGE, inspector=inspect_training), predict.STAGE, pretrained.STAGE,
            neural_field.STAGE,
            _with_sources_check(orient.STAGE), imported.STAGE, evaluate.STAGE, tables.STAGE, denoise_stage.STAGE,
            dataclasses.replace(denoise_tables.STAGE, inspector=inspect_denoise)),
    resolve_dataset=_resolve,
    dataset_kinds=SCHEMAS,
    summarise=summarise_run,
    results=("train", "tables"),
)


def workspace(cache: Path | str | None = None, manifests: list[Path | str] = ()) -> Workspace:
    """The notebook entry: this pipeline, the manifests a command would merge (the shipped one, the project's
    datasets file if there is one) plus ``manifests``, and a cache folder."""
    return Workspace(PIPELINE, manifests_in_effect(SHIPPED_MANIFEST, [Path(m) for m in manifests]), cache)


# the domain's commands beside the engine's own (pipeline.cli.ENGINE_COMMANDS), in the order --help lists them
COMMANDS = (*export.COMMANDS, *report.COMMANDS, *experiments.COMMANDS, *estimate.COMMANDS, *denoise.COMMANDS,
            *model.COMMANDS,
            *reconstruct.COMMANDS, *ship.COMMANDS)


def main(argv: list[str] | None = None) -> int:
    from pipeline.cli import main as engine_main

    return engine_main(argv, pipeline=PIPELINE, shipped_manifest=SHIPPED_MANIFEST, prog="normals", extra=COMMANDS)
