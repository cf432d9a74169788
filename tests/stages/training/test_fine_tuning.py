"""Fine-tuning (``train.init``): training starts from a model file's weights, the file's bytes enter the train key
(and nothing else's), and a file whose network is not the one the run trains is refused when the plan is made."""
import dataclasses

import numpy as np
import pytest

from benchmarks.fixtures import noisy_sphere_training_shape as _training_shape
from stages.formats.model_file import ModelFile, save_model_file
from stages.training.trainer import LOG_COLUMNS, PROFILES, build_model, config_json, flatten_state, load_state, train
from tests.stages.test_training_keys import BASE, FIELDS, _keys, _with


def _quick(epochs=1, seed=2022):
    return dataclasses.replace(PROFILES["quick"], epochs=epochs, batch_size=8, samples_per_shape=16, milestones=(1,),
                               seed=seed)


def _model_file(path, config, seed):
    weights, layout = flatten_state(build_model(dataclasses.replace(config, seed=seed)))
    save_model_file(path, ModelFile("test", config_json(config)["network"], weights, layout, 128))
    return path


def test_the_first_step_of_a_fine_tuning_run_is_the_loaded_models_loss_on_that_batch(tmp_path):
    import torch

    from stages.formats.model_file import load_model_file
    from stages.model.losses import LossTargets, total_loss
    from stages.training.stream import EpochSampler, TrainingBatches
    from stages.training.threads import fixed_threads

    shapes = [_training_shape(300, 128, 128, q=24, seed=s) for s in range(2)]
    config = _quick()
    start = load_model_file(_model_file(tmp_path / "start.pt", config, seed=7))
    _, log = train(shapes, config, tmp_path / "tuned", init=start)
    _, fresh_log = train(shapes, config, tmp_path / "fresh")

    model = build_model(config)  # the seeded draws a run makes before loading, so the RNG stream is the run's
    load_state(model, start.weights, start.layout)
    model.train()
    sampler = EpochSampler([len(s.arrays.ids) for s in shapes], [s.arrays.global_idx.shape[0] for s in shapes],
                           config.samples_per_shape * len(shapes), config.batch_size, config.seed)
    batch = TrainingBatches(shapes, config.network.neighbours)(*sampler.epoch()[0])
    with torch.no_grad(), fixed_threads(config.threads):  # the run's thread count: it decides the sums' bits
        outputs = model(batch["patch"], batch["global_sample"])
        loss, _ = total_loss(outputs, LossTargets(batch["normal"], batch["neighbour_normals"], batch["patch"]),
                             batch["weight"], config.loss)
    column = LOG_COLUMNS.index("loss")
    assert log[0, column] == float(loss)
    assert fresh_log[0, column] != log[0, column]  # the seeded start is another model


@pytest.fixture(scope="module")
def ws(tmp_path_factory):
    from pipeline.api import Workspace
    from stages.app import PIPELINE, SHIPPED_MANIFEST

    root = tmp_path_factory.mktemp("tune")
    manifest = root / "tiny.yaml"
    manifest.write_text("datasets:\n  tiny:\n    kind: generated\n"
                        + "".join(f"    {line}\n" for line in FIELDS.splitlines()))
    return Workspace(PIPELINE, [SHIPPED_MANIFEST, manifest], root / "cache")


def test_the_init_files_bytes_decide_the_train_key_and_only_what_reads_it(ws, tmp_path):
    from stages.dag.train import TrainParams, train_config

    config = train_config(TrainParams(**BASE["train"]))
    path = _model_file(tmp_path / "start.pt", config, 1)
    unset = _keys(ws, BASE)
    tuned = _with(BASE, "train", init=str(path))
    first = _keys(ws, tuned)
    differs = {unit.split(":")[0] for unit in unset if first[unit] != unset[unit]}
    assert {"train", "predict", "evaluate"} <= differs
    assert not differs & {"source", "queries", "knn", "global_sampling", "pca_frames", "confidence"}
    _model_file(path, config, 2)  # other weights, same file name
    second = _keys(ws, tuned)
    trained = next(unit for unit in unset if unit.startswith("train:"))
    assert second[trained] != first[trained]
    assert {u: k for u, k in second.items() if u.split(":")[0] not in differs} == {
        u: k for u, k in first.items() if u.split(":")[0] not in differs}


def test_a_model_file_of_another_network_is_refused_by_plan_in_one_line(tmp_path, capsys):
    from stages.app import main
    from stages.dag.train import TrainParams, train_config

    manifest = tmp_path / "tiny.yaml"
    manifest.write_text("datasets:\n  tiny:\n    kind: generated\n"
                        + "".join(f"    {line}\n" for line in FIELDS.splitlines()))
    cpu = _model_file(tmp_path / "cpu.pt", train_config(TrainParams(profile="cpu")), 1)
    cache = tmp_path / "cache"
    code = main(["plan", "--manifest", str(manifest), "--cache", str(cache), "--dataset", "tiny",
                 "-p", f"train.init={cpu}", "-p", "knn.k=128"])
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert code == 2 and len(err) == 1
    assert err[0] == (f"normals: error: {cpu}: its network has global_points = 192, the run trains one with "
                      f"global_points = 128: train.init needs a model of the same profile and switches")
    assert not (cache / "stores").exists()
    code = main(["plan", "--manifest", str(manifest), "--cache", str(cache), "--dataset", "tiny",
                 "-p", f"train.init={tmp_path / 'none.pt'}"])
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert code == 2 and len(err) == 1 and "no such model file, nor a shipped network" in err[0]


def test_a_file_that_is_no_model_is_refused_naming_it(tmp_path):
    from pipeline.errors import SetupError
    from stages.dag.train import fitting_model
    from stages.model.config import NetworkConfig

    junk = tmp_path / "junk.pt"
    junk.write_bytes(np.arange(10, dtype=np.uint8).tobytes())
    with pytest.raises(SetupError, match=f"{junk}: not a readable torch file"):
        fitting_model(junk, NetworkConfig.tiny())
