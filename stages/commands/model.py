"""``normals export-model --dataset D -p ... --out FILE.pt``: the ``train`` unit of those parameters as one model
file (stages/formats/model_file.py) for ``normals estimate --method model --checkpoint FILE`` on users' own clouds.
"""
from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.cli import Command
from pipeline.errors import SetupError
from stages.formats.model_file import ModelFile, save_model_file


def export_model(ws: Any, dataset: str | None, params: dict, out: Path, scheduler: str = "threads",
                 workers: int | None = None) -> ModelFile:
    """Write the ``train`` unit of ``dataset`` under ``params`` (computed if missing) to ``out``."""
    name = ws.dataset_names([dataset] if dataset else None)[0]
    plan = ws.plan([name], only=["train"], params=params)
    if any(item.action == "run" for item in plan):
        report = ws.run(plan=plan, scheduler=scheduler, workers=workers, keep_going=True)
        if report.failures:
            raise SetupError(f"cannot export: training failed: {report.failures[0].error}")
    store = ws.open_many("train", name, params=params, plan=plan)[None]
    # r' is global_sampling's parameter as the plan resolved it (manifest defaults and -p merged)
    sampling = next(i for i in plan if i.unit.stage == "global_sampling")
    model = ModelFile(store.attrs["label"], store.attrs["config"]["network"], np.asarray(store["weights"]),
                      store.attrs["layout"], int(sampling.params.r))
    save_model_file(out, model)
    return model


def _args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, required=True, help="the model file to write (.pt)")


def cmd_export_model(args: argparse.Namespace, ws: Any) -> int:
    from pipeline.cli import parse_overrides

    model = export_model(ws, args.dataset, parse_overrides(args.params), args.out,
                         getattr(args, "scheduler", "threads"), getattr(args, "workers", None))
    print(f"{model.label}: {len(model.weights)} weights -> {args.out}")
    return 0


# it trains the network when the cache has none for these parameters
COMMANDS = (Command("export-model", "write a trained network to one file for `normals estimate --method model`", _args,
                    cmd_export_model, params=True, datasets="one", compute=True),)
