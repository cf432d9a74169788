"""The network shipped in the package (stages/pretrained): its file matches its card, it loads, and it predicts a
known cloud, a sphere, radially."""
from __future__ import annotations

import hashlib

import numpy as np

from stages import pretrained
from stages.formats.model_file import load_model_file


def _sphere(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    points = rng.normal(size=(n, 3))
    return (points / np.linalg.norm(points, axis=1, keepdims=True)).astype(np.float32)


def _angles(normals: np.ndarray, points: np.ndarray) -> np.ndarray:
    cos = np.abs((normals * points).sum(1)) / np.linalg.norm(normals, axis=1) / np.linalg.norm(points, axis=1)
    return np.degrees(np.arccos(np.clip(cos, 0, 1)))


def test_the_shipped_model_matches_its_card_and_predicts_a_sphere_radially():
    from stages.training.inference import cloud_normals

    card = pretrained.card(pretrained.DEFAULT)
    path = card.verified_file()
    assert hashlib.sha256(path.read_bytes()).hexdigest() == card.sha256
    model = load_model_file(path)
    assert model.label == card.label and model.network["patch_points"] == card.patch_points
    assert model.network["global_points"] == card.global_points and model.r_prime == card.r_prime
    assert path.stat().st_size < 6_000_000  # a few MB at most in the package
    points = _sphere(3000)
    normals = cloud_normals(points, model)
    errors = _angles(normals, points)
    # a unit sphere of 3000 points: PCA at k = 112 is within a few degrees; the network must be as radial
    assert np.sqrt(np.mean(errors ** 2)) < 5.0, np.sqrt(np.mean(errors ** 2))
    # the card measures at least the test clouds of the dataset that trained it
    assert card.trained["dataset"] in card.accuracy and "network" in card.accuracy[card.trained["dataset"]]


