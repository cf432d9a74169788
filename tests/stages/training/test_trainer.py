"""The trainer: one paper-profile step on CPU, bit-identical resume after a stop, the same weights whether
DataLoader workers or the main process assemble the batches, state round trip."""
import dataclasses

import numpy as np
import pytest
import torch

from benchmarks.fixtures import noisy_sphere_training_shape as _training_shape
from stages.training.stream import TrainingShape
from stages.training.trainer import LOG_COLUMNS, PROFILES, build_model, flatten_state, load_state, train


def test_one_paper_profile_step_on_cpu(tmp_path):
    config = dataclasses.replace(PROFILES["paper"], epochs=1, batch_size=2, samples_per_shape=2)
    shapes = [_training_shape(1300, 700, 1200, q=4)]
    model, log = train(shapes, config, tmp_path)
    assert log.shape == (1, len(LOG_COLUMNS)) and np.isfinite(log).all()
    row = dict(zip(LOG_COLUMNS, log[0]))
    assert row["loss"] > 0 and row["lr"] == pytest.approx(0.0009) and row["patches_per_s"] > 0
    out = model(torch.zeros(1, 700, 3), torch.zeros(1, 1200, 3))
    assert out.normal.shape == (1, 3) and out.neighbour_normals.shape == (1, 43, 3)


def _quick(epochs):
    return dataclasses.replace(PROFILES["quick"], epochs=epochs, batch_size=8, samples_per_shape=16, milestones=(1,))


def test_resume_after_a_stop_continues_bit_identically(tmp_path):
    shapes = [_training_shape(300, 128, 128, q=24, seed=s) for s in range(2)]
    straight, straight_log = train(shapes, _quick(3), tmp_path / "straight")
    train(shapes, _quick(1), tmp_path / "resumed")  # stops after epoch 1, checkpoint on disk
    resumed, resumed_log = train(shapes, _quick(3), tmp_path / "resumed")
    for a, b in zip(straight.state_dict().values(), resumed.state_dict().values()):
        assert torch.equal(a, b)
    columns = [LOG_COLUMNS.index(c) for c in ("epoch", "step", "lr", "loss", "center")]
    assert np.array_equal(straight_log[:, columns], resumed_log[:, columns])
    assert sorted(set(straight_log[:, 0])) == [0, 1, 2] and straight_log[-1, 2] == pytest.approx(0.0009 * 0.2)


def test_workers_assembling_the_batches_train_the_same_weights(tmp_path):
    shapes = [_training_shape(300, 128, 128, q=24, seed=s) for s in range(2)]
    in_process, _ = train(shapes, _quick(1), tmp_path / "main")
    by_workers, _ = train(shapes, dataclasses.replace(_quick(1), workers=2), tmp_path / "workers")
    for a, b in zip(in_process.state_dict().values(), by_workers.state_dict().values()):
        assert torch.equal(a, b)


def test_confidence_zero_samples_do_not_move_the_weights_through_weighted_terms(tmp_path):
    shape = _training_shape(300, 128, 128, q=16)
    zero = TrainingShape(shape.arrays, np.zeros(16, np.float32))
    config = dataclasses.replace(_quick(1), loss=dataclasses.replace(PROFILES["quick"].loss, lambda_transform=0.0,
                                                                     lambda_z=0.0))
    before = build_model(config)
    after, log = train([zero], config, tmp_path)
    weighted = [LOG_COLUMNS.index(c) for c in ("center", "weight", "consistency", "loss")]
    assert np.all(log[:, weighted] == 0)
    for (name, a), b in zip(before.state_dict().items(), after.state_dict().values()):
        if "running" not in name and "num_batches" not in name:
            assert torch.equal(a, b), name


def test_state_flattens_and_loads_back_exactly():
    model = build_model(PROFILES["quick"])
    weights, layout = flatten_state(model)
    other = build_model(dataclasses.replace(PROFILES["quick"], seed=7))
    load_state(other, weights, layout)
    for a, b in zip(model.state_dict().values(), other.state_dict().values()):
        assert torch.equal(a, b)


def test_an_interrupted_run_stops_before_its_next_step_and_keeps_the_last_checkpoint(tmp_path):
    from pipeline import interrupts

    shapes = [_training_shape(300, 128, 128, q=24)]
    train(shapes, _quick(1), tmp_path)
    checkpoint = (tmp_path / "checkpoint.pt").read_bytes()
    interrupts.CANCELLED.set()
    try:
        with pytest.raises(interrupts.Interrupted):
            train(shapes, _quick(3), tmp_path)
    finally:
        interrupts.CANCELLED.clear()
    assert (tmp_path / "checkpoint.pt").read_bytes() == checkpoint


def test_a_network_built_beside_other_builds_gets_its_seeds_weights():
    """Networks built in two threads at once (the threads scheduler's train unit beside pretrained units) each get
    the weights of their seed alone, and the process's generator is left as it was."""
    import threading

    configs = [dataclasses.replace(PROFILES["quick"], seed=s) for s in (7, 2022)]
    alone = [flatten_state(build_model(c))[0] for c in configs]
    before = torch.get_rng_state()
    built: list[list[np.ndarray]] = [[], []]

    def build(i):
        for _ in range(15):
            built[i].append(flatten_state(build_model(configs[i]))[0])

    threads = [threading.Thread(target=build, args=(i,)) for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not np.array_equal(*alone)
    for i in range(2):
        assert len(built[i]) == 15 and all(np.array_equal(w, alone[i]) for w in built[i])
    assert torch.equal(torch.get_rng_state(), before)
