"""Which shapes of a dataset a stage reads or applies to: shared selectors, so no stage imports another for them."""
from __future__ import annotations

from pathlib import Path

from pipeline.datasets import DatasetView
from stages.naming import parse_shape_name


def is_test_shape(view: DatasetView, shape: str) -> bool:
    """True for the shapes a table evaluates (group ``test`` or ``test/<column>``)."""
    return view.in_group(shape, "test")


def is_training_shape(view: DatasetView, shape: str) -> bool:
    """True for the shapes the network trains on (group ``train``)."""
    return view.in_group(shape, "train")


def clean_twin(view: DatasetView, shape: str | None) -> list[str]:
    """The noise-free shape a noisy one was made from (itself for a clean shape), as a one-shape dependency."""
    return [parse_shape_name(shape).clean_twin]


def imported_methods(view: DatasetView) -> dict[str, Path]:
    """method name -> folder of its .normals files, from the dataset's manifest entry."""
    return {name: Path(folder) for name, folder in (view.entry.model.imported or {}).items()}


def has_imports(view: DatasetView, shape: str) -> bool:
    """True for a test shape of a dataset that names other tools' normals to import."""
    return bool(imported_methods(view)) and is_test_shape(view, shape)
