"""The model file: a trained network as one torch file holding plain data only (so ``torch.load(weights_only=True)``
reads it): format, label, the network config, the flat weights and their layout, and the global sample size r' the
training draws used. ``normals export-model`` writes it; ``normals estimate --method model`` reads it.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.errors import InputError

FORMAT = "normals-model/1"


@dataclass(frozen=True)
class ModelFile:
    """label: the table row name; network: TrainConfig.network as JSON; weights (W,) f32; layout: their places;
    r_prime: the size of the global draws whose first R points the network was trained on."""

    label: str
    network: dict
    weights: np.ndarray
    layout: list[dict]
    r_prime: int


def save_model_file(path: Path, model: ModelFile) -> None:
    """Write ``model`` to ``path`` atomically (a temporary file renamed into place)."""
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


