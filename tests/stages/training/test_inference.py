"""The whole-cloud estimate: its normals do not depend on how many blocks are in flight (that they are the predict
stage's is tests/stages/test_evaluation_stages.py's)."""
import numpy as np

from stages.formats.model_file import ModelFile
from stages.model.config import NetworkConfig
from stages.training.inference import cloud_normals
from stages.training.trainer import TrainConfig, build_model, config_json, flatten_state


def _tiny_model_file() -> ModelFile:
    config = TrainConfig(network=NetworkConfig.tiny())
    weights, layout = flatten_state(build_model(config).eval())
    return ModelFile("tiny", config_json(config)["network"], weights, layout, r_prime=96)


def test_cloud_normals_do_not_depend_on_the_blocks_in_flight():
    rng = np.random.default_rng(0)
    points = rng.normal(size=(2500, 3))
    points = (points / np.linalg.norm(points, axis=1, keepdims=True)).astype(np.float32)
    model = _tiny_model_file()
    calls = []
    one = cloud_normals(points, model, seed=1, workers=1)
    two = cloud_normals(points, model, seed=1, workers=2, on_block=calls.append)
    assert one.tobytes() == two.tobytes()
    assert calls == [1024, 1024, 452] and np.isfinite(one).all()
    assert np.allclose(np.linalg.norm(one, axis=1), 1, atol=1e-5)


def test_a_fine_scale_network_comes_back_from_its_model_file_parts_and_a_plain_one_keeps_its_header():
    import torch

    from stages.training.inference import network_from_parts

    fine = TrainConfig(network=NetworkConfig.tiny(fine_points=32))
    assert "fine_points" not in config_json(TrainConfig(network=NetworkConfig.tiny()))["network"]
    assert config_json(fine)["network"]["fine_points"] == 32
    model = build_model(fine).eval()
    weights, layout = flatten_state(model)
    again = network_from_parts(config_json(fine)["network"], weights, layout)
    assert again.fine_encoder is not None
    patch = torch.rand(3, 64, 3) - 0.5
    patch = patch[:, patch[0].norm(dim=1).argsort()]
    sample = torch.rand(3, 64, 3) - 0.5
    with torch.no_grad():
        assert torch.equal(model(patch, sample).normal, again(patch, sample).normal)
