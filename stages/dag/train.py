"""Stage ``train`` (one unit per dataset): the two-branch network trained on the cached patches of every training
shape, with per-sample confidence weights (docs/method.md §2-4, §7-9) -> weights (W,) f32, the flattened state of the
trained network (attrs ``layout`` rebuilds it); log (S, C) f64, one row per step of the reproducible columns
(attrs ``log_columns``: epoch, step, lr, loss and its terms). The full per-step CSV, timings included (patches/s,
data-wait seconds), is the unit's ``log.csv`` in its log folder (``normals inspect train`` shows it).

The profile picks the setting: ``paper`` (700 / 1200 points, batch 145, 800 epochs; for a GPU), ``cpu`` (reduced,
about an hour on 2 cores) or ``quick`` (minutes). The patches use the first K cached neighbours and the frames of
``pca_frames`` at that K, the global samples the first R of the cached eq. 1 draws (the draw order is sequential, so a
prefix is itself a weighted draw without replacement). Both follow from the profile, so the Deps declare them: the plan
sets ``pca_frames.k`` = K (for predict's test shapes too), refuses a ``global_sampling.r`` below R, and has the draws
store their first R ids only (``global_sampling.keep``, unless a reader needs more). Checkpoints live in the unit's
workdir, so a killed run resumes.

The weights read one confidence (or none), so only its sigma enters the key (``keyed_by``): with ``weighting=c_s`` a
new ``confidence.sigma_n`` recomputes the cheap confidences and reuses this unit, its predictions and evaluations.

``columns`` picks the training clouds by noise column (``[None]``: the noise-free ones, Figure 1 (B)'s strategy B;
unset: every training cloud): the Deps read those clouds only (``select``), so no other cloud's stores are made for
it. Unset, it is no part of the key (``added_field``), so the stores of every run that does not set it keep their
keys.

Beyond the paper, each keyed only when set: ``reach`` / ``reach_frame`` (patches spanning reach x K neighbours),
``frame_points`` (PCA frames fitted to more neighbours than a patch holds), ``patch_points`` / ``global_points`` (K and
R instead of the profile's); the Deps derive the knn, pca_frames and global-sampling sizes from them, and the network
config, so the model file, records them (docs/method.md §2.3). ``init`` starts from a model file's weights
(fine-tuning): the file is an input file of the unit (its sha256 in the key), checked against the network when the
plan is made.

The bytes depend on torch's intra-op thread count, so the stage fixes it (``threads``, default 1: one thread per
training degrades gracefully on a shared machine, reports/benchmarks/threads.md) instead of taking the
environment's; what cannot be fixed (torch version, device, CPU kernels) is part of the key (``key_extra``), as is
the whole setting the profile and params resolve to.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import Field, model_validator

from pipeline.context import Context
from pipeline.datasets import DatasetView
from pipeline.errors import InputError, SetupError
from pipeline.stage import Dep, Derived, Output, Params, Result, Stage, added_field
from pipeline.validation import SEED_MAX
from stages import pretrained
from stages.datasets import NOISE_COLUMNS
from stages.formats.model_file import ModelFile, load_model_file
from stages.naming import parse_shape_name
from stages.training.init_model import network_mismatch
from stages.training.shape_inputs import shape_arrays
from stages.training.stream import TrainingShape
from stages.training.threads import torch_build
from stages.training.trainer import (
    BAND_WIDTH,
    PROFILES,
    REPRODUCIBLE_COLUMNS,
    TrainConfig,
    config_json,
    flatten_state,
    frame_points,
    global_points,
    neighbours_read,
    patch_points,
    patch_setting,
    train,
)

NAME = "train"
# bumped whenever the same inputs would give other bytes, so no store of other code is reused (the git log of this
# file says what each bump changed)
VERSION = 4
# bumped when the same inputs would give a band-frame run (train.frame_rule=band) other bytes but no other run: it
# enters the key of band runs alone, so the stores of every other setting keep theirs
BAND_VERSION = 2


class TrainParams(Params):
    profile: Literal["quick", "cpu", "paper"] = "quick"
    weighting: Literal["c_s", "c_n", "none"] = Field("c_n", description="per-sample confidence: Ours(S), Ours(N)")
    target: Literal["gt", "cnd"] = Field("gt", description="'cnd': CMG-Net's modified GT as the targets (§8)")
    epochs: int | None = Field(None, ge=1, description="override the profile's epochs")
    seed: int = Field(2022, ge=0, le=SEED_MAX)
    workers: int = Field(0, ge=0, description="DataLoader workers (batches are the same for any count)")
    threads: int = Field(1, ge=1, description="torch intra-op threads; the weights depend on it, so it is fixed")
    global_branch: bool = True
    qstn: bool = True
    lambda_z: float | None = Field(None, ge=0, description="override the z-loss weight (0: Table 4 without z-loss)")
    consistency: Literal["sin", "mse"] = "sin"
    columns: tuple[Literal["None", "0.12%", "0.6%", "1.2%"], ...] | None = added_field(
        None, min_length=1, description="the noise columns whose training clouds it trains on (unset: all); "
                                        "[None]: the noise-free clouds only")
    qstn_start: Literal["identity", "default"] = added_field(
        "identity", description="'default': the QSTN's last layer keeps PyTorch's default init (train version 2's "
                                "start) instead of starting at no rotation")
    patch_points: int | None = added_field(
        None, ge=16, le=4096, description="K, points per local patch, instead of the profile's (unset: the profile's)")
    global_points: int | None = added_field(
        None, ge=8, le=4096, description="R, points per global sample, instead of the profile's (unset: the "
                                        "profile's)")
    reach: int = added_field(
        1, ge=1, le=8, description="the local patch's K points span the reach x K nearest: the K - K // 2 nearest and "
                                   "K // 2 spread over the rest (1: the K nearest, the paper's patch)")
    frame_points: int | None = added_field(
        None, ge=3, le=4096, description="the PCA frame of each patch is fitted to this many nearest points instead "
                                         "of the patch's own (the plan sets pca_frames.k to it)")
    frame_rule: Literal["wide", "residual", "band"] = added_field(
        "wide", description="with frame_points, 'wide': every patch's frame is that of the frame_points nearest; "
                            "'residual': only where the wide plane fit's residual looks like noise, else the patch's "
                            "own; 'band': that of those of the frame_points nearest that lie near the patch's own "
                            "plane (docs/method.md §2.3)")
    band_points: int | None = added_field(
        None, ge=3, le=4096, description="with frame_rule 'band', the band is about the plane of this many nearest "
                                         "(unset: the patch's K)")
    band_width: float = added_field(
        BAND_WIDTH, gt=0, le=100, description="with frame_rule 'band', the band's half-width in deviations of that "
                                              "plane's residual")
    fine_points: int | None = added_field(
        None, ge=16, le=4096, description="a second, finer scale: the patch's this many nearest points, rescaled to "
                                          "their own unit ball, through an encoder of their own (docs/method.md "
                                          "§3.1; unset: none, the paper's network)")
    frame_prior: bool = added_field(
        False, description="the network regresses a correction of its patch frame's normal, starting at that normal, "
                           "instead of the normal itself (docs/method.md §3.1)")
    reach_frame: Literal["spread", "nearest"] = added_field(
        "spread", description="with reach > 1, whose radius and PCA frame normalise a patch: 'spread', the K points "
                              "it takes; 'nearest', the K nearest (the far points then lie beyond radius 1)")
    init: str | None = added_field(
        None, description="a model file (normals export-model) or a shipped network's name: training starts from its "
                          "weights (fine-tuning); its network must be the one this run trains")
    milestones: Literal["scaled", "profile"] = added_field(
        "scaled", description="with epochs set, 'scaled' moves the profile's learning-rate steps to the same "
                              "fractions of the run; 'profile' keeps them at the profile's epochs")

    @model_validator(mode="after")
    def _frames_and_scales_fit_the_patch(self) -> TrainParams:
        k = patch_points(self.profile, self.patch_points)
        if self.frame_rule != "wide" and (self.frame_points or 0) <= k:
            raise ValueError(f"frame_rule = '{self.frame_rule}' needs frame_points > K = {k}; got frame_points = "
                             f"{self.frame_points}")
        if (self.band_points is not None or self.band_width != BAND_WIDTH) and self.frame_rule != "band":
            raise ValueError(f"band_points and band_width need frame_rule = 'band'; got frame_rule = "
                             f"'{self.frame_rule}'")
        if self.band_points is not None and self.band_points >= (self.frame_points or 0):
            raise ValueError(f"band_points must be below frame_points = {self.frame_points}; got "
                             f"{self.band_points}")
        if self.frame_rule == "band" and self.reach != 1:
            raise ValueError(f"frame_rule = 'band' needs reach = 1 (its narrow plane is the K nearest's); got reach = "
                             f"{self.reach}")
        knn = PROFILES[self.profile].network.encode_knn
        if self.fine_points is not None and not knn < self.fine_points < k:
            raise ValueError(f"fine_points must lie between the profile's encode_knn = {knn} and K = {k}; got "
                             f"{self.fine_points}")
        if self.fine_points is not None and self.reach != 1:
            raise ValueError(f"fine_points needs reach = 1 (its points are the patch's nearest); got reach = "
                             f"{self.reach}")
        return self


OUTPUTS = (Output("weights", ("W",), "float32"), Output("log", ("S", len(REPRODUCIBLE_COLUMNS)), "float64"))


def training_shapes(view: DatasetView, shape: str | None, params: TrainParams) -> list[str]:
    """The training clouds ``params.columns`` names (all where unset), by the noise level their names give; a
    SetupError when it names none of the dataset's."""
    shapes = list(view.groups.get("train", ()))
    if params.columns is None:
        return shapes
    noise = {NOISE_COLUMNS[column] for column in params.columns}
    chosen = [s for s in shapes if parse_shape_name(s).noise in noise]
    if shapes and not chosen:
        raise SetupError(f"train.columns={list(params.columns)}: dataset {view.name!r} has no training cloud of "
                         f"those noise levels")
    return chosen


def label(params: TrainParams) -> str:
    """The table row name: Ours(S) / Ours(N) / Ours (unweighted), with the profile and any ablation."""
    name = {"c_s": "Ours(S)", "c_n": "Ours(N)", "none": "Ours (unweighted)"}[params.weighting]
    notes = [] if params.profile == "paper" else [params.profile]
    notes += [n for n, on in (("single branch", not params.global_branch), ("no QSTN", not params.qstn),
                              ("modified GT", params.target == "cnd")) if on]
    if params.lambda_z is not None:
        notes.append(f"lambda_z={params.lambda_z:g}")
    if params.consistency != "sin":
        notes.append(f"consistency={params.consistency}")
    if params.columns is not None:
        notes.append("trained on " + ", ".join(params.columns))
    if params.milestones != "scaled":
        notes.append("profile LR steps")
    if params.qstn_start != "identity":
        notes.append("QSTN default start")
    notes += [f"{letter}={value}" for letter, value in (("K", params.patch_points), ("R", params.global_points))
              if value is not None]
    if params.frame_points is not None:
        rule = {"wide": "", "residual": " where noisy", "band": " in a band"}[params.frame_rule]
        about = [f"{value:g}{unit}" for value, unit, unset in ((params.band_width, " deviations", BAND_WIDTH),
                                                             (params.band_points, " nearest", None))
                 if value != unset]
        notes.append(f"frame of {params.frame_points}{rule}" + (f" ({' about the '.join(about)})" if about else ""))
    if params.fine_points is not None:
        notes.append(f"fine scale of {params.fine_points}")
    if params.frame_prior:
        notes.append("correcting its frame's normal")
    if params.reach != 1:
        notes.append(f"reach {params.reach}x" + (", nearest frame" if params.reach_frame == "nearest" else ""))
    if params.init is not None:
        notes.append(f"from {Path(params.init).stem}")
    return name + (f" [{', '.join(notes)}]" if notes else "")


def train_config(params: TrainParams) -> TrainConfig:
    """The profile's setting with this unit's changes. An ``epochs`` other than the profile's scales its learning-rate
    milestones with it (docs/method.md §4): a shortened run still ends at the profile's lowest rate instead of
    stopping at the first, so rows trained under one budget are compared at the end of their schedules.
    ``milestones="profile"`` keeps the profile's epochs instead (a run shorter than them never steps down)."""
    base = PROFILES[params.profile]
    network = dataclasses.replace(base.network, global_branch=params.global_branch, qstn=params.qstn,
                                  patch_reach=params.reach, patch_frame=params.reach_frame,
                                  patch_points=patch_points(params.profile, params.patch_points),
                                  global_points=global_points(params.profile, params.global_points),
                                  frame_points=params.frame_points, frame_rule=params.frame_rule,
                                  fine_points=params.fine_points, band_points=params.band_points,
                                  band_width=params.band_width, frame_prior=params.frame_prior)
    loss = dataclasses.replace(base.loss, consistency=params.consistency,
                               **({} if params.lambda_z is None else {"lambda_z": params.lambda_z}))
    epochs = params.epochs or base.epochs
    milestones = base.milestones if params.milestones == "profile" else scaled_milestones(base.milestones,
                                                                                         base.epochs, epochs)
    return dataclasses.replace(base, network=network, loss=loss, epochs=epochs, milestones=milestones,
                               seed=params.seed, workers=params.workers, threads=params.threads,
                               qstn_start=params.qstn_start)


def scaled_milestones(milestones: tuple[int, ...], base_epochs: int, epochs: int) -> tuple[int, ...]:
    """``milestones`` of a ``base_epochs`` schedule at the same fractions of ``epochs`` (rounded, at least 1 so that a
    milestone is never the first epoch, and kept in order)."""
    return tuple(max(1, round(m * epochs / base_epochs)) for m in milestones)


def load_training_shape(ctx: Context, shape: str, config: TrainConfig, params: TrainParams) -> TrainingShape:
    """One shape's arrays for the stream: patches of the first K neighbours, global samples of the first R draws (the
    plan made pca_frames.k = K and global_sampling.r, keep >= R, so the stores fit), built by the network's
    ``patch_setting`` as its predictions are, so that it trains on the frames it is run on."""
    network = config.network
    arrays = shape_arrays(lambda stage: ctx.load(stage, shape), network.patch_points, network.global_points,
                          targets=params.target, **patch_setting(dataclasses.asdict(network)))
    if params.weighting == "none":
        weight = np.ones(len(arrays.ids), np.float32)
    else:
        weight = ctx.load("confidence", shape)[params.weighting][arrays.ids]
    return TrainingShape(arrays, weight)


def compute(ctx: Context, params: TrainParams) -> Result:
    config = train_config(params)
    shapes = ctx.dep_members("source")
    data = [load_training_shape(ctx, s, config, params) for s in shapes]
    start = None if params.init is None else fitting_model(init_path(params.init), config.network)
    model, log = train(data, config, ctx.workdir(), ctx.logdir() / "log.csv", init=start)
    weights, layout = flatten_state(model)
    return Result({"weights": weights, "log": np.ascontiguousarray(log[:, :len(REPRODUCIBLE_COLUMNS)])},
                  {"layout": layout, "config": config_json(config), "label": label(params),
                   "log_columns": list(REPRODUCIBLE_COLUMNS), "shapes": shapes})


def confidence_read(params: TrainParams) -> tuple[str, ...]:
    """The confidence parameter deciding the one array the weighting reads (c_s: sigma_s, c_n: sigma_n; none)."""
    return {"c_s": ("sigma_s",), "c_n": ("sigma_n",), "none": ()}[params.weighting]


_DEPS = (*(Dep(name, select=training_shapes) for name in ("source", "queries", "twin_match")),
         Dep("knn", select=training_shapes, derive=(Derived("k", ("profile", "reach", "patch_points", "frame_points"),
                                                            neighbours_read, at_least=True),)),
         Dep("global_sampling", select=training_shapes,
             derive=(Derived("r", ("profile", "global_points"), global_points, at_least=True),
                     Derived("keep", ("profile", "global_points"), global_points, at_least=True))),
         Dep("pca_frames", select=training_shapes,
             derive=(Derived("k", ("profile", "patch_points", "frame_points"), frame_points),)),
         Dep("confidence", select=training_shapes, keyed_by=confidence_read))


def key_extra(view: DatasetView, shape: str | None, params: TrainParams) -> dict:
    """The whole training setting (so that a profile's edit reruns its units instead of reusing them), and the
    torch build and device the weights come from (the trainer uses CUDA when torch sees a device)."""
    band = {"band_version": BAND_VERSION} if params.frame_rule == "band" else {}
    return {"config": config_json(train_config(params)), **torch_build(uses_cuda=True), **band}


def init_path(init: str) -> Path:
    """The model file ``train.init`` names: a shipped network's (checked against its card) or a path; SetupError if
    it names neither."""
    if init in pretrained.names():
        try:
            return pretrained.card(init).verified_file()
        except InputError as exc:
            raise SetupError(f"train.init={init}: {exc}") from None
    path = Path(init).expanduser()
    if not path.is_file():
        raise SetupError(f"train.init={init}: no such model file, nor a shipped network "
                         f"(shipped: {', '.join(pretrained.names()) or 'none'})")
    return path.resolve()


def fitting_model(path: Path, network) -> ModelFile:
    """The model file at ``path`` if its network is ``network``; SetupError naming the file and what differs (or
    that it is no model file) otherwise."""
    try:
        model = load_model_file(path)
    except InputError as exc:
        raise SetupError(str(exc)) from None
    mismatch = network_mismatch(dict(model.network), network)
    if mismatch is not None:
        raise SetupError(f"{path}: {mismatch}: train.init needs a model of the same profile and switches")
    return model


def init_file(view: DatasetView, shape: str | None, params: TrainParams) -> dict[str, Path]:
    """The model file training starts from, checked when the plan is made to fit the network this unit trains
    (``stages.training.init_model``); none unless ``init`` is set, so no other key changes."""
    if params.init is None:
        return {}
    path = init_path(params.init)
    fitting_model(path, train_config(params).network)
    return {"init": path}


def has_training_shapes(view: DatasetView, member: None) -> bool:
    """A dataset gets a train unit only where it has training shapes (a test-only dataset reads another's)."""
    return bool(view.groups.get("train"))


STAGE = Stage(NAME, VERSION, compute, OUTPUTS, params=TrainParams, deps=_DEPS, scope="global",
              applies=has_training_shapes,
              key_extra=key_extra, input_files=init_file,
              description="the two-branch network trained with confidence weights")
