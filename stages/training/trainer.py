"""The trainer: Adam with a step schedule, a checkpoint every epoch, resume after a kill, a per-step log.

``train(shapes, config, workdir)`` trains a ``stages.model.network.Network`` on the stream of
``stages.training.stream`` and returns (model, log). Everything random is seeded: the epoch plans by the sampler,
torch's initialisation by ``config.seed``. The checkpoint (``workdir/checkpoint.pt``, replaced atomically at the end
of each epoch) holds the model, optimiser, schedule and sampler states and the log so far, so a run killed at any
point resumes from its last finished epoch and, on CPU, continues bit-identically. The run uses
``config.threads`` torch intra-op threads whatever the environment says, because the count changes the bytes.
The shapes' arrays live on the training device (``TrainingBatches``), where each batch is assembled in the main
process; only on the CPU with ``config.workers`` > 0 do DataLoader workers assemble them instead (the batches are
the same either way; a worker cannot use a CUDA device, so on CUDA ``workers`` is not used).
Each step first checks ``pipeline.interrupts.check_interrupted``, so an interrupted run stops within one step (the
checkpoint of the last finished epoch stays).

Log rows (``LOG_COLUMNS``): epoch, step, lr, loss, the five loss terms, patches_per_s, data_wait_s, step_s, where
data_wait_s is the time the step waited for its batch.
"""
from __future__ import annotations

import dataclasses
import os
import threading
import time
from collections.abc import Sequence
from dataclasses import field
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
from pydantic import Field

from pipeline.interrupts import check_interrupted
from pipeline.validation import Float, Int, config_dataclass
from stages.model.config import BAND_WIDTH, TERMS, LossConfig, NetworkConfig
from stages.training.stream import EpochSampler, PlannedBatches, TrainingBatches, TrainingShape
from stages.training.threads import fixed_threads

LOG_COLUMNS = ("epoch", "step", "lr", "loss", *TERMS, "patches_per_s", "data_wait_s", "step_s")
# the columns a rerun reproduces exactly; the timings are not
REPRODUCIBLE_COLUMNS = LOG_COLUMNS[:4 + len(TERMS)]


@config_dataclass
class TrainConfig:
    """Everything that decides a trained model (docs/method.md §4). milestones: epochs after which the LR is multiplied
    by ``gamma`` (not below ``lr_floor``); samples_per_shape: patches per shape per epoch (the epoch draws
    samples_per_shape x shapes samples uniformly without replacement from all shapes' queries, §2.2); workers:
    DataLoader workers assembling batches on the CPU (none on CUDA); threads:
    torch intra-op threads on CPU (the reductions of a step split by it, so it decides the bits); qstn_start:
    ``identity`` (the QSTN's last layer starts at zero: no rotation) or ``default`` (PyTorch's default init of that
    layer, the start of train version 2; docs/method.md §3.2). A bad value raises ValueError (``pipeline.validation``
    wording)."""

    network: NetworkConfig = field(default_factory=NetworkConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    epochs: Int = Field(800, ge=1)
    batch_size: Int = Field(145, ge=1)
    samples_per_shape: Int = Field(1000, ge=1)
    lr: Float = Field(0.0009, gt=0, allow_inf_nan=False)
    milestones: tuple[Annotated[Int, Field(ge=0)], ...] = (400, 600, 800)
    gamma: Float = Field(0.2, gt=0, allow_inf_nan=False)
    lr_floor: Float = Field(1e-6, ge=0, allow_inf_nan=False)
    seed: Int = Field(2022, ge=0)
    workers: Int = Field(0, ge=0)
    threads: Int = Field(1, ge=1)
    qstn_start: Literal["identity", "default"] = "identity"


# fields added after stores were keyed by the config: left out of its JSON at their default, so those keys stand
_ADDED_DEFAULTS = {"qstn_start": "identity"}
_ADDED_NETWORK_DEFAULTS = {"patch_reach": 1, "patch_frame": "spread", "frame_points": None, "frame_rule": "wide",
                           "fine_points": None, "band_points": None, "band_width": BAND_WIDTH, "frame_prior": False}


# Measured here (2 CPU cores): the cpu network takes 0.50 s per batch of 64 (127 patches/s), so 50 epochs of
# 250 patches per shape on synth's 36 training shapes is about an hour; the quick network 0.16 s per batch of 64.
PROFILES = {
    "paper": TrainConfig(),
    # reduced for 2 CPU cores, about an hour on synth (not the paper setting; docs/method.md §4 CPU note)
    "cpu": TrainConfig(network=NetworkConfig(patch_points=128, global_points=192, encode_knn=8, conv_channels=16,
                                             growth_rate=8, position_width=32, fusion_width=96, fusion_out=32,
                                             encoder_width=64, decoder_width=64, attention_width=32,
                                             qstn_widths=(32, 64, 128, 64, 32)),
                       epochs=50, batch_size=64, samples_per_shape=250, milestones=(25, 40)),
    # about a minute on synth-mini: the default main job's model. Its 128-point patches are what lets it beat PCA
    # (k=112) there: 64-point ones scored an Average of 12.65 against PCA's 10.30 whatever the schedule, 128 gives
    # 10.08 at this schedule and 9.96 at 10 epochs of batch 32 (twice the time; docs/method.md §4)
    "quick": TrainConfig(network=NetworkConfig.tiny(patch_points=128, global_points=128), epochs=6, batch_size=64,
                         samples_per_shape=200, milestones=(5,)),
}


def patch_points(profile: str, points: int | None = None) -> int:
    """K of the network: ``points`` where given (``train.patch_points``), else ``profile``'s; pca_frames.k for every
    shape the model reads."""
    return PROFILES[profile].network.patch_points if points is None else points


def frame_points(profile: str, points: int | None = None, frame: int | None = None) -> int:
    """The neighbours a network's PCA frames are fitted to: ``frame`` (``train.frame_points``) where given, else its
    K (``patch_points``); pca_frames.k for every shape the model reads."""
    return patch_points(profile, points) if frame is None else frame


def neighbours_read(profile: str, reach: int, points: int | None = None, frame: int | None = None) -> int:
    """The most neighbours a network's patches read: reach x K (``patch_ranks``) or its frame's; knn.k's lower
    bound."""
    return max(reach * patch_points(profile, points), frame or 0)


def patch_setting(network: dict) -> dict:
    """How the patches of a network (TrainConfig.network as JSON, its added fields absent at their defaults) are
    built: ``shape_arrays``' keywords reach, scale, frame_k, frame_rule, band_k and band_width."""
    full = {**_ADDED_NETWORK_DEFAULTS, **network}
    return {"reach": full["patch_reach"], "scale": full["patch_frame"], "frame_k": full["frame_points"],
            "frame_rule": full["frame_rule"], "band_k": full["band_points"], "band_width": full["band_width"]}


def global_points(profile: str, points: int | None = None) -> int:
    """R of the network: ``points`` where given (``train.global_points``), else ``profile``'s; the fewest points per
    global sample (global_sampling.r) it can read."""
    return PROFILES[profile].network.global_points if points is None else points


def _device():
    import torch

    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


def _save_atomic(state: dict, path: Path) -> None:
    import torch

    tmp = path.with_name(path.name + ".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)


def build_model(config: TrainConfig):
    """The network of ``config``, its weights initialised from ``config.seed`` alone.

    torch's layers draw their initial weights from its one process-wide generator, which every thread shares. Under
    the threads scheduler a pretrained or predict unit builds its network (and so seeds and draws) while a train
    unit builds its own, and an interleaving gave the train unit other initial weights (one main job in four trained
    another Ours(N) [quick]). So every build holds ``_GENERATOR_LOCK`` and runs in ``torch.random.fork_rng``, which
    also hands the generator back as it was."""
    import torch

    from stages.model.network import Network

    with _GENERATOR_LOCK, torch.random.fork_rng(devices=[]):
        torch.manual_seed(config.seed)
        model = Network(config.network)
        if config.qstn_start == "default" and model.qstn is not None:
            # drawn after the whole network, so every other layer starts as under the identity start
            model.qstn.head[-1].reset_parameters()
    return model


# held by each build_model: the only code here that draws from torch's process-wide generator
_GENERATOR_LOCK = threading.Lock()


def _append_csv(path: Path, rows: list[list[float]]) -> None:
    new = not path.exists()
    with open(path, "a", encoding="utf-8") as fh:
        if new:
            fh.write(",".join(LOG_COLUMNS) + "\n")
        fh.writelines(",".join(f"{v:.6g}" for v in row) + "\n" for row in rows)


def train(shapes: Sequence[TrainingShape], config: TrainConfig, workdir: Path, log_csv: Path | None = None,
          init=None):
    """Train on ``shapes``; returns (model in eval mode on the CPU, log (S, len(LOG_COLUMNS)) float64). Each
    finished epoch's rows are appended to ``log_csv`` (with header), so a long run can be watched. ``init``: a
    ``ModelFile`` of ``config.network`` whose weights the run starts from (fine-tuning) instead of the seeded
    initialisation; a resumed run starts from its checkpoint either way."""
    with fixed_threads(config.threads):
        return _train(shapes, config, workdir, log_csv, init)


def _train(shapes: Sequence[TrainingShape], config: TrainConfig, workdir: Path, log_csv: Path | None, init):
    import torch

    from stages.model.losses import LossTargets, total_loss

    device = _device()
    model = build_model(config)
    if init is not None:
        load_state(model, init.weights, init.layout)
    model = model.to(device)
    optimiser = torch.optim.Adam(model.parameters(), lr=config.lr)
    schedule = torch.optim.lr_scheduler.LambdaLR(
        optimiser, lambda epoch: max(config.gamma ** sum(epoch >= m for m in config.milestones),
                                     config.lr_floor / config.lr))
    sampler = EpochSampler([len(s.arrays.ids) for s in shapes], [s.arrays.global_idx.shape[0] for s in shapes],
                           config.samples_per_shape * len(shapes), config.batch_size, config.seed)
    rows: list[list[float]] = []
    start_epoch = 0
    Path(workdir).mkdir(parents=True, exist_ok=True)
    checkpoint = Path(workdir) / "checkpoint.pt"
    if checkpoint.exists():
        state = torch.load(checkpoint, map_location=device, weights_only=False)
        model.load_state_dict(state["model"])
        optimiser.load_state_dict(state["optimiser"])
        schedule.load_state_dict(state["schedule"])
        sampler.set_state(state["sampler"])
        torch.set_rng_state(state["torch_rng"])
        rows, start_epoch = state["log"], state["epoch"]
    batches = TrainingBatches(shapes, config.network.neighbours, device)
    for epoch in range(start_epoch, config.epochs):
        first_row = len(rows)
        model.train()
        plan = sampler.epoch()
        if config.workers and device.type == "cpu":
            # its own generator for the workers' base seed: the process-wide one belongs to build_model
            loader = torch.utils.data.DataLoader(PlannedBatches(batches, plan), batch_size=None,
                                                 num_workers=config.workers, persistent_workers=False,
                                                 generator=torch.Generator().manual_seed(config.seed + epoch))
        else:
            loader = (batches(*planned) for planned in plan)
        waited = time.perf_counter()
        for step, batch in enumerate(loader):
            check_interrupted()
            began = time.perf_counter()
            outputs = model(batch["patch"], batch["global_sample"] if config.network.global_branch else None)
            targets = LossTargets(batch["normal"], batch["neighbour_normals"], batch["patch"])
            loss, terms = total_loss(outputs, targets, batch["weight"], config.loss)
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            optimiser.step()
            # read back before the clock stops: on a GPU this waits for the step's kernels, so that step_s holds
            # the step and data_wait_s only the time to get the next batch
            losses = [float(loss.detach()), *(float(terms[t].detach()) for t in TERMS)]
            done = time.perf_counter()
            rows.append([epoch, step, optimiser.param_groups[0]["lr"], *losses, len(batch["patch"]) / (done - waited),
                         began - waited, done - began])
            waited = time.perf_counter()
        schedule.step()
        _save_atomic({"model": model.state_dict(), "optimiser": optimiser.state_dict(),
                      "schedule": schedule.state_dict(), "sampler": sampler.state(),
                      "torch_rng": torch.get_rng_state(), "log": rows, "epoch": epoch + 1}, checkpoint)
        if log_csv is not None:
            _append_csv(log_csv, rows[first_row:])
    return model.cpu().eval(), np.asarray(rows, dtype=np.float64).reshape(-1, len(LOG_COLUMNS))


def flatten_state(model) -> tuple[np.ndarray, list[dict]]:
    """A model's state as one float32 vector (W,) and its layout [{name, shape, dtype, offset}] to rebuild it."""
    parts, layout, offset = [], [], 0
    for name, tensor in model.state_dict().items():
        values = tensor.detach().cpu().numpy()
        layout.append({"name": name, "shape": list(values.shape), "dtype": str(values.dtype), "offset": offset})
        parts.append(values.astype(np.float32).ravel())
        offset += values.size
    return (np.concatenate(parts) if parts else np.zeros(0, np.float32)), layout


def load_state(model, weights: np.ndarray, layout: list[dict]) -> None:
    """Inverse of ``flatten_state``: load the vector into ``model`` (integer buffers cast back exactly)."""
    import torch

    state = {}
    for entry in layout:
        size = int(np.prod(entry["shape"])) if entry["shape"] else 1
        values = weights[entry["offset"]:entry["offset"] + size].reshape(entry["shape"])
        state[entry["name"]] = torch.from_numpy(values.astype(entry["dtype"]))
    model.load_state_dict(state)


def config_json(config: TrainConfig) -> dict:
    """The config as JSON, without the added fields, its own or its network's, that hold their default (see
    ``_ADDED_DEFAULTS``)."""
    def kept(value: dict, added: dict) -> dict:
        return {name: v for name, v in value.items() if name not in added or v != added[name]}

    json = kept(dataclasses.asdict(config), _ADDED_DEFAULTS)
    json["network"] = kept(json["network"], _ADDED_NETWORK_DEFAULTS)
    return json
