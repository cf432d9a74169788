"""Stage ``predict``: the trained network's normals at a test shape's evaluation points -> one normal row
(stages/normal_rows.py): normals (1,P,3) f32 in the world frame (n = n'' @ R.T @ U.T, docs/method.md §9.9), family
``network`` with the train unit's label.

Each query's patch is its first K cached neighbours with the ``pca_frames`` frame, and its global sample the first
R points of draw 0 (test shapes have one draw; stages/training/shape_inputs.py). K and R are the network's, which
its profile decides: the Deps derive ``pca_frames.k`` and bound ``global_sampling.r`` by the ``train.profile`` of the
dataset whose network it reads (``model``), so a network this dataset's stores cannot serve (its own training at
another K) is refused when the plan is made.

The forward pass runs on one torch thread (``THREADS``), whatever the environment says: the normals then cannot
depend on the thread count, and test shapes predicted side by side by several workers do not oversubscribe the
cores. The torch build (version, CPU kernels) is part of the key.
"""
from __future__ import annotations

from pydantic import Field

from pipeline.context import Context
from pipeline.datasets import DatasetView
from pipeline.errors import InputError
from pipeline.stage import Dep, Derived, Params, Result, Stage
from stages.normal_rows import KIND, OUTPUT, Row, declare_family, rows_result
from stages.selectors import is_test_shape
from stages.training.inference import load_network, predict_normals
from stages.training.shape_inputs import shape_arrays
from stages.training.threads import torch_build
from stages.training.trainer import frame_points, global_points, neighbours_read, patch_setting

NAME = "predict"
# the trainer's settings that decide the network's R (the profile's, or its override)
RESOLVED_R = ("train.profile", "train.global_points")
RESOLVED_K = ("train.profile", "train.reach", "train.patch_points")
FRAMED_BY = ("train.profile", "train.patch_points", "train.frame_points")
# bumped whenever the same inputs would give other bytes, so no store of other code is reused (the git log of this
# file says what each bump changed)
VERSION = 3
OUTPUTS = (OUTPUT,)


class PredictParams(Params):
    model: str | None = Field(None, description="the dataset whose trained network predicts (None: this one's)")


def compute(ctx: Context, params: PredictParams) -> Result:
    trained = ctx.load("train")
    network = trained.attrs["config"]["network"]
    k, r, setting = network["patch_points"], network["global_points"], patch_setting(network)
    frames = ctx.load("pca_frames")
    # the plan sizes the frames by the model's train.profile: stores of another plan (a spread patch computes its own)
    if (setting["reach"] == 1 or setting["scale"] == "nearest") and frames.attrs["k"] != (setting["frame_k"] or k):
        raise InputError(f"{ctx.member}: the network ({trained.attrs['label']}) reads {k}-point patches, but this "
                         f"dataset's frames are for {frames.attrs['k']} points: give -p train.profile as the model "
                         f"was trained")
    arrays = shape_arrays(ctx.load, k, r, draws=1, **setting)
    normals = predict_normals(load_network(trained), arrays, network["global_branch"])
    return rows_result([Row("network", train=trained.attrs["label"])], normals[None], len(normals))


def key_extra(view: DatasetView, shape: str | None, params: PredictParams) -> dict:
    """The torch build the normals come from (the forward pass runs on the CPU)."""
    return torch_build(uses_cuda=False)


def model_dataset(params: PredictParams) -> str | None:
    return params.model


def own_model(view: DatasetView, params: PredictParams) -> PredictParams:
    """A model named by this dataset's own name is its own model: one key for both spellings."""
    return params.model_copy(update={"model": None}) if params.model == view.name else params


def has_model(view: DatasetView, params: PredictParams) -> bool:
    """A network to predict with: another dataset's, or this one's when it has training shapes (a test-only dataset
    without ``model`` has baseline rows only)."""
    return params.model is not None or bool(view.groups.get("train"))



declare_family("network")  # its rows carry no parameters: ``network`` selects them all

STAGE = Stage(NAME, VERSION, compute, OUTPUTS, params=PredictParams, key_extra=key_extra,
              deps=(Dep("source"), Dep("queries"),
                    Dep("knn", derive=(Derived("k", (*RESOLVED_K, "train.frame_points"), neighbours_read,
                                               at_least=True),)),
                    Dep("global_sampling", derive=(Derived("r", RESOLVED_R, global_points, at_least=True),
                                                   Derived("keep", RESOLVED_R, global_points, at_least=True))),
                    Dep("pca_frames", derive=(Derived("k", FRAMED_BY, frame_points),)),
                    Dep("train", dataset=model_dataset)),
              applies=is_test_shape, enabled=has_model, in_dataset=own_model, provides=(KIND,),
              description="the trained network's normals at the evaluation points")
