"""A trained network as one file, for ``normals estimate --method model --checkpoint FILE`` on users' own clouds.

``normals export-model --dataset D -p ... --out FILE.pt`` writes the ``train`` unit of those parameters as a
torch file holding plain data only (so ``torch.load(weights_only=True)`` reads it): format, label, the network
config, the flat weights and their layout, and the global sample size r' the training draws used.
``cloud_normals`` then estimates a whole cloud: per block of points (kd-tree leaf order) the K-point patches and
their PCA frames, the eq. 1 global draws (r' ids, the first R used, as the stages do), and the network's normals.
"""
from __future__ import annotations

import argparse
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.errors import InputError, SetupError

FORMAT = "normals-model/1"
BLOCK = 1024


@dataclass(frozen=True)
class ModelFile:
    """label: the table row name; network: TrainConfig.network as JSON; weights (W,) f32; layout: their places;
    r_prime: the size of the global draws whose first R points the network was trained on."""

    label: str
    network: dict
    weights: np.ndarray
    layout: list[dict]
    r_prime: int

    def model(self):
        from stages.predict import network_from_parts

        return network_from_parts(self.network, self.weights, self.layout)


def save_model_file(path: Path, model: ModelFile) -> None:
    import torch

    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_name(path.name + ".tmp")
    torch.save({"format": FORMAT, "label": model.label, "network": model.network, "layout": model.layout,
                "weights": torch.from_numpy(np.array(model.weights, dtype=np.float32)),
                "r_prime": model.r_prime}, temporary)
    temporary.replace(path)


def load_model_file(path: Path) -> ModelFile:
    """Read a file of ``save_model_file``; InputError naming the file if it is missing or not one."""
    import torch

    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise InputError(f"{path}: no such checkpoint file") from None
    except Exception as exc:  # torch raises many types for foreign or damaged files
        raise InputError(f"{path}: not a readable torch file ({type(exc).__name__}: {str(exc)[:80]})") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise InputError(f"{path}: not a normals model file (expected format {FORMAT!r}; "
                         f"write one with `normals export-model`)")
    return ModelFile(data["label"], data["network"], data["weights"].numpy(), data["layout"], int(data["r_prime"]))


def cloud_normals(points: np.ndarray, model_file: ModelFile, *, seed: int | Sequence[int] = 0,
                  on_block=None) -> np.ndarray:
    """(N,3) f32 world-frame normals of every point of ``points`` (N,3) by the network of ``model_file``.
    ``seed``: the global draws' entropy (a stage's [global_sampling.seed, crc32(shape)] repeats its draws)."""
    from stages.ops.global_sampling import global_sample
    from stages.ops.knn import KnnIndex
    from stages.ops.patches import ShapeArrays
    from stages.ops.pca import pca_frames
    from stages.predict import predict_normals

    network = model_file.network
    k, r = network["patch_points"], network["global_points"]
    if len(points) < k:
        raise ValueError(f"the model's patches have {k} points; the cloud has only {len(points)}")
    model = model_file.model()
    index = KnnIndex(points)
    order = index.locality_order(np.arange(len(points), dtype=np.int64))
    zeros = np.zeros((len(points), 3), dtype=np.float32)  # GT normals: unknown, and unused by a prediction
    normals = np.empty((len(points), 3), dtype=np.float32)
    for start in range(0, len(points), BLOCK):
        ids = order[start:start + BLOCK]
        found = index.query(ids, k)
        radius = found.dist[:, -1]
        sample = global_sample(points, ids, model_file.r_prime, draws=1, seed=seed)
        arrays = ShapeArrays(points, zeros, ids, found.idx, radius, pca_frames(points, found.idx, radius),
                             np.ascontiguousarray(sample.idx[:, :, :r]), sample.dmax)
        normals[ids] = predict_normals(model, arrays, network["global_branch"])
        if on_block is not None:
            on_block(len(ids))
    return normals


def export_model(ws: Any, dataset: str | None, params: dict, out: Path) -> ModelFile:
    """Write the ``train`` unit of ``dataset`` under ``params`` (computed if missing) to ``out``."""
    name = ws.dataset_names([dataset] if dataset else None)[0]
    report = ws.run(datasets=[name], only=["train"], params=params, keep_going=True)
    if report.failures:
        raise SetupError(f"cannot export: training failed: {report.failures[0].error}")
    store = ws.open("train", name, None, params=params)
    # r' is global_sampling's parameter as the plan resolved it (manifest defaults and -p merged)
    sampling = next(i for i in ws.plan([name], only=["global_sampling"], params=params)
                    if i.unit.stage == "global_sampling")
    model = ModelFile(store.attrs["label"], store.attrs["config"]["network"], np.asarray(store["weights"]),
                      store.attrs["layout"], int(sampling.params.r))
    save_model_file(out, model)
    return model


def _args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--dataset")
    parser.add_argument("-p", dest="params", action="append", default=[], metavar="STAGE.PARAM=VALUE")
    parser.add_argument("--out", type=Path, required=True, help="the model file to write (.pt)")


def cmd_export_model(args: argparse.Namespace, ws: Any) -> int:
    from pipeline.cli import parse_overrides

    model = export_model(ws, args.dataset, parse_overrides(args.params), args.out)
    print(f"{model.label}: {len(model.weights)} weights -> {args.out}")
    return 0


COMMANDS = (("export-model", "write a trained network to one file for `normals estimate --method model`", _args,
             cmd_export_model),)
