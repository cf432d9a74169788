"""Networks shipped with the package, each a model file (stages/formats/model_file.py) and its card.

A card ``<name>.json`` beside ``<name>.pt`` holds what a plan needs without loading torch (the network's patch and
global sample sizes, the label) and what a user needs to trust it: the file's sha256, the command and cache keys
that trained it, its training data and its measured accuracy (the human-readable card is ``MODEL_CARD.md``).
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pipeline.errors import InputError, SetupError

FOLDER = Path(__file__).resolve().parent
# what `normals estimate --method model` and the `pretrained` stage use when no other model is named
DEFAULT = "ours_n_cpu_ridged_synth"


@dataclass(frozen=True)
class Card:
    """name; file: the model file; sha256 of it; label: the table row name; patch_points K and global_points R of
    the network; r_prime: the global draws' size it was trained on; accuracy: {dataset: {column: RMSE}};
    trained: how it was made (dataset, command, keys); patch_reach: the patches span the patch_reach x K nearest
    (``stages.ops.patches.patch_ranks``; 1 on a card that does not say); frame_points: the neighbours its PCA frames
    are fitted to (None: the patch's own)."""

    name: str
    file: Path
    sha256: str
    label: str
    patch_points: int
    global_points: int
    r_prime: int
    accuracy: dict[str, dict[str, float]]
    trained: dict[str, Any]
    patch_reach: int = 1
    frame_points: int | None = None

    def verified_file(self) -> Path:
        """The model file, after checking it against the card's digest (InputError if it differs or is gone)."""
        if not self.file.is_file():
            raise InputError(f"{self.file}: the shipped model {self.name!r} is missing (reinstall the package)")
        digest = hashlib.sha256(self.file.read_bytes()).hexdigest()
        if digest != self.sha256:
            raise InputError(f"{self.file}: sha256 {digest[:12]}… differs from its card's {self.sha256[:12]}…")
        return self.file


def names(folder: Path | None = None) -> list[str]:
    """The shipped models' names (their cards' stems)."""
    return sorted(p.stem for p in (folder or FOLDER).glob("*.json"))


def card(name: str, folder: Path | None = None) -> Card:
    """The card of shipped model ``name``; SetupError naming the known ones if there is none."""
    path = (folder or FOLDER) / f"{name}.json"
    if not path.is_file():
        known = ", ".join(names(folder)) or "none"
        raise SetupError(f"no shipped model {name!r} (shipped: {known})")
    data = json.loads(path.read_text())
    return Card(name, path.with_name(data["file"]), data["sha256"], data["label"], data["patch_points"],
                data["global_points"], data["r_prime"], data.get("accuracy", {}), data.get("trained", {}),
                data.get("patch_reach", 1), data.get("frame_points"))
