"""Stage ``pretrained``: a network shipped with the package (stages/pretrained) predicting a test shape's evaluation
points -> one normal row (stages/normal_rows.py): normals (1,P,3) f32 in the world frame, family ``network`` with
the card's label marked as pretrained (so ``orient.sources=[network]`` orients it too). Off unless ``model`` names a
shipped model (the default dataset's manifest entry does: the main job shows it beside the model it trains).

It reads the cached kNN and global draws but makes its own PCA frames at the network's patch size K: the dataset's
``pca_frames`` follow the model trained in it (``train.profile``), whose K may differ. The model file's checksum is
in the key (an input file), as is the torch build of the forward pass (one thread, as ``predict``).
"""
from __future__ import annotations

from pathlib import Path

from pydantic import Field

from pipeline.context import Context
from pipeline.datasets import DatasetView
from pipeline.stage import Dep, Derived, Params, Result, Stage
from stages import pretrained
from stages.formats.model_file import load_model_file
from stages.normal_rows import KIND, OUTPUT, Row, declare_family, rows_result
from stages.selectors import is_test_shape
from stages.training.inference import network_from_parts, predict_normals
from stages.training.shape_inputs import shape_arrays
from stages.training.threads import torch_build
from stages.training.trainer import patch_setting

NAME = "pretrained"
# bumped whenever the same inputs would give other bytes, so no store of other code is reused (the git log of this
# file says what each bump changed)
VERSION = 2
OUTPUTS = (OUTPUT,)


class PretrainedParams(Params):
    model: str | None = Field(None, description="a shipped model's name (stages/pretrained); None: no row")


def row_label(card: pretrained.Card) -> str:
    """The table row name: the card's label marked as shipped, e.g. ``Ours(N) [cpu] (pretrained on synth)``."""
    return f"{card.label} (pretrained on {card.trained.get('dataset', '?')})"


def compute(ctx: Context, params: PretrainedParams) -> Result:
    card = pretrained.card(params.model)
    model_file = load_model_file(card.verified_file())
    arrays = shape_arrays(ctx.load, card.patch_points, card.global_points, draws=1, frames="computed",
                          **patch_setting(model_file.network))
    network = network_from_parts(model_file.network, model_file.weights, model_file.layout)
    normals = predict_normals(network, arrays, model_file.network["global_branch"])
    return rows_result([Row("network", train=row_label(card))], normals[None], len(normals))


def has_model(view: DatasetView, params: PretrainedParams) -> bool:
    return params.model is not None


def model_files(view: DatasetView, shape: str | None, params: PretrainedParams) -> dict[str, Path]:
    return {} if params.model is None else {params.model: pretrained.card(params.model).file}


def reached_neighbours(model: str | None) -> int | None:
    """The neighbours the shipped network's patches span: knn.k's lower bound."""
    if model is None:
        return None
    card = pretrained.card(model)
    return max(card.patch_points * card.patch_reach, card.frame_points or 0)


def global_points(model: str | None) -> int | None:
    return None if model is None else pretrained.card(model).global_points


def key_extra(view: DatasetView, shape: str | None, params: PretrainedParams) -> dict:
    return torch_build(uses_cuda=False)



declare_family("network")  # its rows carry no parameters: ``network`` selects them all

STAGE = Stage(NAME, VERSION, compute, OUTPUTS, params=PretrainedParams, key_extra=key_extra,
              input_files=model_files,
              deps=(Dep("source"), Dep("queries"),
                    Dep("knn", derive=(Derived("k", ("model",), reached_neighbours, True),)),
                    Dep("global_sampling", derive=(Derived("r", ("model",), global_points, True),
                                                   Derived("keep", ("model",), global_points, True)))),
              applies=is_test_shape, enabled=has_model, provides=(KIND,),
              description="a shipped pretrained network's normals at the evaluation points")
