"""The ``pretrained`` stage and the cards of shipped models, with a throw-away model in a card folder of the test's
own: a card is checked against its file, and the stage gives the same normals as an independent prediction on a tiny
dataset (the shipped model itself: test_shipped_model.py)."""
from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest

from pipeline.errors import InputError, SetupError
from stages import pretrained
from stages.formats.model_file import ModelFile, load_model_file, save_model_file
from tests.tiny import tiny_workspace


def test_a_card_whose_digest_differs_is_refused(tmp_path, monkeypatch):
    folder = _card_folder(tmp_path, tamper=True)
    monkeypatch.setattr(pretrained, "FOLDER", folder)
    with pytest.raises(InputError, match="differs from its card"):
        pretrained.card("toy").verified_file()
    with pytest.raises(SetupError, match=r"no shipped model 'nosuch' \(shipped: toy\)"):
        pretrained.card("nosuch")


def _card_folder(tmp_path, tamper: bool = False):
    """A card folder with one untrained quick network, ``toy``."""
    from stages.training.trainer import PROFILES, build_model, config_json, flatten_state

    config = PROFILES["quick"]
    weights, layout = flatten_state(build_model(config))
    folder = tmp_path / "cards"
    network = config_json(config)["network"]
    save_model_file(folder / "toy.pt", ModelFile("Toy [quick]", network, weights, layout, 128))
    digest = hashlib.sha256((folder / "toy.pt").read_bytes()).hexdigest()
    card = {"file": "toy.pt", "sha256": "0" * 64 if tamper else digest, "label": "Toy [quick]",
            "patch_points": network["patch_points"], "global_points": network["global_points"], "r_prime": 128,
            "trained": {"dataset": "nowhere"}, "accuracy": {}}
    (folder / "toy.json").write_text(json.dumps(card))
    return folder


def test_the_stage_predicts_as_an_independent_computation_and_joins_the_tables(tmp_path, monkeypatch):
    from stages.ops.patches import ShapeArrays
    from stages.ops.pca import pca_frames
    from stages.training.inference import network_from_parts, predict_normals

    monkeypatch.setattr(pretrained, "FOLDER", _card_folder(tmp_path))
    params = {"knn": {"k": 128}, "global_sampling": {"r": 128}, "queries": {"pool": 100},
              "baseline": {"pca_k": [18]}, "pretrained": {"model": "toy"}, "train": {"epochs": 1}}
    ws, _ = tiny_workspace(tmp_path, "points: 2000\npidx: 80\ntrain: [torus]\ntest: [d20]\nanalytic: []\n"
                           "train_noise: [0.0]", params, only=("pretrained",))
    shape = "d202k_noise_white_5.00e-02"
    stored = ws.open("pretrained", "tiny", shape, params=params)
    assert stored.attrs["methods"] == ["Toy [quick] (pretrained on nowhere)"]
    model = load_model_file(tmp_path / "cards" / "toy.pt")
    source, knn = ws.open("source", "tiny", shape, params=params), ws.open("knn", "tiny", shape, params=params)
    sample = ws.open("global_sampling", "tiny", shape, params=params)
    k, r = model.network["patch_points"], model.network["global_points"]
    idx = knn["idx"][:, :k]
    radius = np.linalg.norm(source["points"][idx[:, -1]] - source["points"][idx[:, 0]], axis=1).astype(np.float32)
    arrays = ShapeArrays(source["points"], source["normals"], ws.open("queries", "tiny", shape, params=params)["ids"],
                         idx, radius, pca_frames(source["points"], idx, radius),
                         np.ascontiguousarray(sample["idx"][:1, :, :r]), sample["dmax"])
    expected = predict_normals(network_from_parts(model.network, model.weights, model.layout), arrays,
                               model.network["global_branch"])
    np.testing.assert_array_equal(stored["normals"][0], expected)
    # its row reaches the evaluation, and no pretrained unit exists without a model
    assert ws.run(datasets=["tiny"], params=params, only=["evaluate"], scheduler="sync").ok
    evaluated = ws.open("evaluate", "tiny", shape, params=params)
    assert "Toy [quick] (pretrained on nowhere)" in evaluated.attrs["methods"]
    off = {**params, "pretrained": {"model": None}}
    assert not [i for i in ws.plan(["tiny"], params=off) if i.unit.stage == "pretrained"]
