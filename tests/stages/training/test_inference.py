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
