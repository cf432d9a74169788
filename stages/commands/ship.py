"""``normals ship-model`` (maintainers): a trained network into the package as a shipped pretrained model: its model
file, its card (JSON, read by the ``pretrained`` stage and ``normals estimate``), from the cache that trained and
evaluated it:

    normals ship-model --train synth --test synth --test meshes -p train.profile=cpu [--name NAME]

It trains or evaluates nothing itself: the training unit and every test dataset's ``tables`` must be complete
(``normals report --train ... --test ...`` makes them), so the card's figures are the report's.
stages/pretrained/MODEL_CARD.md, beside the files, is written by hand from the card.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import shlex
import sys
from pathlib import Path
from typing import Any

from pipeline.cli import Command, parse_overrides
from stages import pretrained
from stages.commands.model import export_model
from stages.commands.report_tables import paper_table, per_shape_frame
from stages.datasets import table_columns
from stages.training.trainer import patch_setting

PCA = "PCA (k=112)"


def _averages(ws: Any, dataset: str, params: dict, label: str) -> dict[str, dict[str, float]]:
    """{row: {column: RMSE}} of the network row ``label`` and PCA (k=112) in ``dataset``'s Table 1."""
    tables = ws.open("tables", dataset, params=params)
    table = paper_table(per_shape_frame(tables), "rmse", table_columns(ws.view(dataset)))
    return {key: {c: round(float(v), 2) for c, v in table.loc[row].items()}
            for key, row in (("network", label), ("pca_k112", PCA))}


def ship(ws: Any, train: str, tests: list[str], params: dict, name: str, command: str) -> Path:
    """Write ``name``.pt and ``name``.json into the package from ``train``'s model under ``params``."""
    out = pretrained.FOLDER / f"{name}.pt"
    model = export_model(ws, train, params, out)
    item = next(i for i in ws.plan([train], only=["train"], params=params) if i.unit.stage == "train")
    figures = {}
    for test in tests:
        on = params if test == train else {**params, "predict": {**params.get("predict", {}), "model": train}}
        figures[test] = _averages(ws, test, on, model.label)
    setting = patch_setting(model.network)
    card = {"file": out.name, "sha256": hashlib.sha256(out.read_bytes()).hexdigest(), "label": model.label,
            "patch_points": model.network["patch_points"], "global_points": model.network["global_points"],
            "patch_reach": setting["reach"], "frame_points": setting["frame_k"],
            "r_prime": model.r_prime, "weights": len(model.weights), "dtype": "float32",
            "trained": {"dataset": train, "command": command, "train_key": item.key,
                        "params": item.provenance["params"],
                        "shapes": ws.open("train", train, params=params).attrs["shapes"],
                        "torch": item.provenance["extra"]},
            "accuracy": {test: {"network": f["network"]["Average"], "pca_k112": f["pca_k112"]["Average"]}
                         for test, f in figures.items()},
            "columns": figures}
    (pretrained.FOLDER / f"{name}.json").write_text(json.dumps(card, indent=1) + "\n")
    return out


def _args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--train", required=True, help="the dataset whose network is shipped")
    parser.add_argument("--test", action="append", required=True, help="a test dataset measured on the card")
    parser.add_argument("--name", default=pretrained.DEFAULT, help=f"the shipped name (default {pretrained.DEFAULT})")


def cmd_ship(args: argparse.Namespace, ws: Any) -> int:
    command = "normals ship-model " + " ".join(shlex.quote(a) for a in sys.argv[2:])
    out = ship(ws, args.train, args.test, parse_overrides(args.params), args.name, command)
    print(f"wrote {out} and {out.with_suffix('.json')}")
    return 0


COMMANDS = (Command("ship-model", "(maintainers) put a trained network into the package as a pretrained model, with "
                    "its card", _args, cmd_ship, params=True),)
